"""Task registry, seeded environment construction and offscreen rendering."""

from clarify.tasks.registry import TASKS, TaskSpec, get_task, task_names

__all__ = ["TASKS", "TaskSpec", "get_task", "task_names"]
