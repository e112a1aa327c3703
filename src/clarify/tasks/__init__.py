"""Task registry, seeded environment construction and offscreen rendering."""

from clarify.tasks.registry import SEED_LIMIT, TASKS, TaskSpec, check_seed, feedback_budget, get_task, task_names

__all__ = ["SEED_LIMIT", "TASKS", "TaskSpec", "check_seed", "feedback_budget", "get_task", "task_names"]
