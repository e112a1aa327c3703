"""Experiments as data: the paper's grids (Tables 1-4 and 6) as blocks of axes, and the demo's runs.

A preset is a function that returns what to run; budgets (0 = Table 8's, whatever the profile) and dataset
qualities (Table 7's) come from the task registry.
"""

from __future__ import annotations

from pathlib import Path

from clarify.configs import resolve
from clarify.errors import ClarifyError
from clarify.paper_results import TABLE1_METHODS
from clarify.sweep.grid import Block, DataSpec
from clarify.sweep.schedule import Job

PAPER_SEEDS = [0, 1, 2, 3, 4, 5]
"""The paper runs 6 seeds (Section 5.1, Appendix C)."""
TABLE3_METHODS = ["clarify", "mr", "oprl", "pt"]
TABLE2_BUDGETS: list[int | None] = [100, 500, 1000, 2000]
ABLATION_TASKS = ["dial-turn", "sweep-into"]
PRESETS = ("table1", "table2", "table3", "ablations")


def preset_blocks(name: str) -> list[Block]:
    """The paper's grid ``name`` (one of :data:`PRESETS`)."""
    from clarify.tasks import task_names

    if name == "table1":
        return [Block(task_names(), list(TABLE1_METHODS), PAPER_SEEDS, [0.5, 0.7], feedback=[0])]
    if name == "table2":
        return [Block(["dial-turn", "sweep-into"], ["clarify", "mr"], PAPER_SEEDS, [0.5], feedback=TABLE2_BUDGETS)]
    if name == "table3":
        return [Block(["dial-turn", "hammer", "sweep-into", "walker-walk"], TABLE3_METHODS, PAPER_SEEDS, [0.5],
                      feedback=[0])]
    if name == "ablations":
        return [
            # Table 6: CLARIFY with and without L_amb and L_quad (both on: CLARIFY itself).
            Block(ABLATION_TASKS, ["clarify"], PAPER_SEEDS, [0.5], feedback=[0],
                  sets={"encoder.use_amb_loss": [True, False], "encoder.use_quad_loss": [True, False]}),
            # Table 4: rho_clr-density selection instead of rejection sampling (whose row is the cell above
            # with both losses on).
            Block(ABLATION_TASKS, ["clarify"], PAPER_SEEDS, [0.5], feedback=[0],
                  sets={"selection.selector": ["density"]}),
        ]
    raise ClarifyError(f"unknown preset {name!r}; known: {', '.join(PRESETS)}")


DEMO_EPISODES = 300
"""Episodes of each demo dataset (a small scripted dataset: minutes to generate, not the paper's size)."""


def demo_jobs(tasks: tuple[str, ...], methods: tuple[str, ...], seeds: int, profile: str,
              skip_rate: float) -> list[Job]:
    """``clarify demo``'s runs: for each task (a small scripted dataset, ``data/<task>-scripted-300ep-seed0.h5``)
    and seed, each method at one skip rate, in ``<task>/<method>-seed<k>``. Builds (and so checks) every config."""
    jobs = []
    for task in tasks:
        data = DataSpec(task, "scripted", _paper_quality(task), 0, DEMO_EPISODES)
        dataset = str(Path("data") / f"{task}-scripted-{DEMO_EPISODES}ep-seed0.h5")
        for seed in range(seeds):
            for method in methods:
                config = resolve(profile, {"task": task, "method": method, "seed": seed,
                                           "teacher": {"skip_rate": skip_rate}})
                jobs.append(Job(f"{task}/{method}-seed{seed}", config, profile, data, dataset))
    return jobs


def _paper_quality(task: str) -> float:
    from clarify.tasks import get_task

    return get_task(task).paper_quality
