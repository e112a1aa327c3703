"""Experiments as data: a sweep's cells and the demo's runs are jobs, and "finished?" is asked of pipeline.Run."""

import pytest

from clarify.configs import resolve
from clarify.errors import ClarifyError
from clarify.pipeline import Run
from clarify.sweep import build_grid, demo_jobs
from test_report import fake_run


def test_the_demo_is_a_preset_with_the_directories_and_dataset_it_always_had():
    """Demo folders written before it became a preset resume: the same run paths, dataset file and configs."""
    jobs = demo_jobs(("dial-turn",), ("mr", "clarify"), 2, "fast", 0.5)
    assert [job.path for job in jobs] == ["dial-turn/mr-seed0", "dial-turn/clarify-seed0", "dial-turn/mr-seed1",
                                          "dial-turn/clarify-seed1"]
    assert {job.dataset for job in jobs} == {"data/dial-turn-scripted-300ep-seed0.h5"}
    assert (jobs[0].data.source, jobs[0].data.episodes, jobs[0].data.seed) == ("scripted", 300, 0)
    assert jobs[3].config == resolve("fast", {"task": "dial-turn", "method": "clarify", "seed": 1,
                                              "teacher": {"skip_rate": 0.5}})
    assert all(job.profile == "fast" and job.record is None for job in jobs)


def test_a_cell_job_records_its_sweep_entry_and_runs_its_own_config():
    cell = build_grid(tasks="dial-turn", methods="mr", seeds="3", skip_rates="0.7", profile="smoke").cells[0]
    job = cell.job()
    assert (job.path, job.dataset, job.record) == (cell.path, "data/dial-turn-scripted-q3.5-seed0.h5", cell.to_dict())
    assert job.config == cell.config() and job.config.seed == 3 and job.config.teacher.skip_rate == 0.7


def test_run_answers_whether_its_run_finished_without_a_dataset(tmp_path):
    config = resolve("smoke", {"task": "dial-turn", "method": "mr", "seed": 0, "teacher": {"skip_rate": 0.5}})
    assert Run.finished_summary(config, tmp_path / "absent", "smoke") is None
    finished = fake_run(tmp_path / "finished", method="mr", seed=0, score=42.0)
    assert Run.finished_summary(config, finished, "smoke")["policy"]["last5_mean"] == 42.0
    unfinished = fake_run(tmp_path / "unfinished", method="mr", seed=0, status="running")
    assert Run.finished_summary(config, unfinished, "smoke") is None
    other = resolve("smoke", {"task": "dial-turn", "method": "mr", "seed": 0, "teacher": {"skip_rate": 0.7}})
    with pytest.raises(ClarifyError, match=r"holds a run with a different config \(differs in: teacher.skip_rate\)"):
        Run.finished_summary(other, finished, "smoke")
