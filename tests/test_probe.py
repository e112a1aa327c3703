"""``clarify data probe``: the dataset's headroom from three trainings (true reward, constant reward, BC)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from clarify.cli import main
from clarify.configs import resolve
from clarify.data import save_dataset
from clarify.data.segments import SegmentIndex
from clarify.feedback.teacher import ScriptedTeacher
from clarify.methods import Ingredients, build_parts, get_method
from clarify.probe import (
    PROBE_FILE,
    PROBE_REWARDS,
    meets_regime,
    mr_ratio_ok,
    paper_mr_ratio,
    probe,
    row_config,
    summarise,
)
from clarify.seeds import Seeds
from conftest import synthetic_dataset


@pytest.fixture(scope="module")
def dataset_file(tmp_path_factory):
    return save_dataset(synthetic_dataset(episodes=3, length=500, seed=2), tmp_path_factory.mktemp("d") / "d.h5")


def parts_of(method: str, dataset, **overrides):
    config = resolve("smoke", {"task": dataset.task, "method": method, **overrides})
    view = dataset.view()
    segments = SegmentIndex.of(view, config.segment_length)
    teacher = ScriptedTeacher(dataset, segments, config.teacher, np.random.default_rng(0))
    return build_parts(get_method(method), Ingredients(config, view, segments, teacher, Seeds(0)), 100)


def test_constant_reward_ignores_the_dataset_reward():
    dataset = synthetic_dataset(episodes=2, length=500)
    rewards = parts_of("iql-zero", dataset).reward.relabel()
    assert rewards.shape == (len(dataset.rewards),)
    assert np.all(rewards == rewards[0])  # whatever the true reward, one value everywhere
    assert parts_of("iql-zero", dataset).feedback is None  # asks nothing


def test_bc_trains_iql_with_uniform_weights_whatever_beta_says():
    dataset = synthetic_dataset(episodes=2, length=500)
    assert parts_of("bc", dataset, iql={"beta": 3.0}).policy.config.beta == 0.0
    assert parts_of("iql-zero", dataset, iql={"beta": 3.0}).policy.config.beta == 3.0


@pytest.mark.parametrize(
    ("true", "trivial", "metric", "expected"),
    [
        (78.0, 15.0, "success_rate", True),
        (78.0, 26.0, "success_rate", True),  # above 25 but below a third of 78
        (60.0, 25.0, "success_rate", True),
        (59.0, 5.0, "success_rate", False),  # the true reward itself fails
        (90.0, 31.0, "success_rate", False),  # cloning already gets a third of it
        (600.0, 150.0, "episode_return", True),
        (600.0, 250.0, "episode_return", False),
    ],
)
def test_regime(true, trivial, metric, expected):
    assert meets_regime(true, trivial, metric) is expected


def test_the_mr_row_asks_the_task_budget_at_the_papers_skip_rate():
    config = row_config("mr", "hammer", 3, "long", "cpu")  # the long profile's own feedback is 500
    assert (config.method, config.seed, config.feedback, config.teacher.skip_rate) == ("mr", 3, 0, 0.5)
    assert row_config("true", "hammer", 3, "long", "cpu").feedback == 500  # the other rows keep the profile's


@pytest.mark.parametrize(
    ("task", "ratio", "expected"),
    [
        ("hammer", 0.27, True),
        ("dial-turn", 0.77, False),  # mr close to the true reward: the labels hardly matter
        ("sweep-into", 0.5, True),
        ("box-close", 0.2, False),  # the paper's MR is 0.003 of IQL-GT there
        ("drawer-open", 0.60, True),  # near the paper's 0.51
        ("drawer-open", 0.30, False),
        ("handle-pull-side", 0.80, True),
    ],
)
def test_mr_ratio(task, ratio, expected):
    assert mr_ratio_ok(task, ratio) is expected


def test_paper_mr_ratio_is_table1s_mr_over_iql_gt():
    assert paper_mr_ratio("drawer-open") == pytest.approx(50.47 / 98.60)
    assert paper_mr_ratio("no-such-task") is None


def fake_result(row: str, score: float) -> dict:
    return {"row": row, "seed": 0, "run_dir": f"/r/{row}", "score": score}


def test_the_mr_row_joins_the_regime_verdict():
    info = {"source": "subskill", "quality": 5.0, "episodes": 300, "episode_success_rate": 0.2}
    trivial = [fake_result("true", 80.0), fake_result("zero", 10.0), fake_result("bc", 12.0)]
    without = summarise(trivial, "hammer", "success_rate", "long", info, "f.h5")
    assert without["regime"] is True and "mr_ratio" not in without
    low = summarise([*trivial, fake_result("mr", 20.0)], "hammer", "success_rate", "long", info, "f.h5")
    assert (low["mr_ratio"], low["mr_ratio_ok"], low["regime"]) == (0.25, True, True)
    high = summarise([*trivial, fake_result("mr", 60.0)], "hammer", "success_rate", "long", info, "f.h5")
    assert (high["mr_ratio"], high["mr_ratio_ok"], high["regime"]) == (0.75, False, False)


def test_probe_trains_each_row_and_writes_its_figures(dataset_file, tmp_path):
    out = tmp_path / "probe"
    seen = []
    report = probe(dataset_file, out, profile="smoke", seeds=(0,), on_result=seen.append)
    assert sorted(report["rows"]) == sorted(PROBE_REWARDS)
    assert [r["row"] for r in seen] == list(PROBE_REWARDS)
    for row, method in PROBE_REWARDS.items():
        run = out / f"{row}-seed0"
        summary = json.loads((run / "summary.json").read_text())
        assert summary["method"] == method
        assert report["rows"][row]["scores"] == [summary["policy"]["last5_mean"]]
    on_disk = json.loads((out / PROBE_FILE).read_text())
    assert on_disk["rows"].keys() == report["rows"].keys()
    assert on_disk["headroom"] == pytest.approx(
        report["rows"]["true"]["mean"] - max(report["rows"]["zero"]["mean"], report["rows"]["bc"]["mean"])
    )
    # A second probe reads the finished runs back: same figures, no new training.
    assert probe(dataset_file, out, profile="smoke", seeds=(0,))["rows"] == report["rows"]


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--rows", "true,bogus"], "unknown probe row(s) bogus; known: true, zero, bc, mr"),
        (["--rows", "true,true"],
         "probe rows must be distinct and at least one, among true, zero, bc, mr, got true,true"),
        (["--seeds", "0,x"], "--seeds takes comma-separated integers, got '0,x'"),
        (["--seeds", "1,1"], "probe seeds must be distinct"),
        (["--seeds", "-1"], "seed"),
        (["--workers", "0"], "workers must be >= 1, got 0"),
    ],
)
def test_bad_probe_options_exit_2_and_write_nothing(dataset_file, tmp_path, capsys, argv, message):
    out = tmp_path / "probe"
    assert main(["data", "probe", str(dataset_file), "--profile", "smoke", "--out", str(out), *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]
    assert not out.exists()


def test_clarify_report_lists_every_probe_folder(tmp_path):
    from clarify.report import write_report
    from clarify.runs import write_json

    info = {"source": "subskill", "quality": 5.0, "episodes": 300, "episode_success_rate": 0.2}
    trivial = [fake_result("true", 80.0), fake_result("zero", 10.0), fake_result("bc", 12.0)]
    import shutil
    from pathlib import Path

    committed_run = Path(__file__).parents[1] / "results/probes-regime/hammer-subskill-300ep-seed0/true-seed0"
    shutil.copytree(committed_run, tmp_path / "a" / "true-seed0")  # a probe folder holds its runs
    (tmp_path / "b").mkdir()
    write_json(tmp_path / "a" / PROBE_FILE,
               summarise([*trivial, fake_result("mr", 60.0)], "hammer", "success_rate", "long", info, "a.h5"))
    write_json(tmp_path / "b" / PROBE_FILE, summarise(trivial, "dial-turn", "success_rate", "long", info, "b.h5"))
    report = write_report(tmp_path)
    table = next(t for t in report.tables if t.name == "probes")
    assert [row[0] for row in table.rows] == ["a", "b"]
    hammer, dial_turn = table.rows
    assert hammer[6:13] == ["80.0 (1)", "10.0 (1)", "12.0 (1)", "60.0 (1)", "0.75 (0.002)", "68.0", "no"]
    assert dial_turn[9:13] == ["–", "–", "68.0", "yes (mr not run)"]
    assert (tmp_path / "report" / "probes.md").read_text() == table.markdown()
    assert "probes,a,mr_ratio,value,0.75,,,,,,finished,0.0019" in (tmp_path / "report" / "probes.csv").read_text()
