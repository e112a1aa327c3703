"""clarify sweep: grids, validation before any file, kill and restart, failed cells, the Ray backend."""

from __future__ import annotations

import dataclasses
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np
import pytest

from clarify.cli import main
from clarify.errors import ClarifyError
from clarify.sweep import (
    ERROR_FILE,
    SWEEP_FILE,
    Progress,
    build_grid,
    check_cell,
    check_or_write_sweep_file,
    extend_grid,
    parse_list,
    parse_set,
)

# Tiny runs: a few IQL updates and one evaluation episode, on 4-episode scripted datasets.
TINY = ["--profile", "smoke", "--set", "iql.num_updates=20", "--set", "iql.eval_every=10",
        "--set", "iql.eval_episodes=1", "--episodes", "4"]
GRID = ["--tasks", "dial-turn,hammer", "--methods", "mr,oprl", "--seeds", "0,1", "--skip-rates", "0.5"]


def sweep_command(out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "clarify.cli", "sweep", *GRID, *TINY, "--workers", "2", *extra, "--out", str(out)]


def child_env() -> dict[str, str]:
    return os.environ | {"MUJOCO_GL": "egl", "RAY_USAGE_STATS_ENABLED": "0", "PYTHONUNBUFFERED": "1"}


def summaries(root: Path) -> dict[str, float]:
    return {str(p.parent.relative_to(root)): p.stat().st_mtime_ns for p in root.rglob("summary.json")}


# -- grids ----------------------------------------------------------------------------------------


def test_grid_names_what_varies_and_runs_queryless_methods_once():
    grid = build_grid(tasks="dial-turn", methods="clarify,iql-gt", seeds="0-1", skip_rates="0.5,0.7",
                      profile="smoke", sets=["encoder.use_amb_loss=true,false", "iql.num_updates=20"])
    paths = [c.path for c in grid.cells]
    assert "dial-turn/clarify/eps0.7_use_amb_loss=false/seed1" in paths
    assert not any("num_updates" in p for p in paths)  # a fixed override is in the config, not the path
    gt = [c for c in grid.cells if c.method == "iql-gt"]
    # iql-gt reads neither the skip rate nor the encoder: one cell per seed, at the first of each.
    assert sorted((c.seed, c.skip_rate, dict(c.overrides)["encoder.use_amb_loss"]) for c in gt) == [
        (0, 0.5, True), (1, 0.5, True)]
    assert len(paths) == len(set(paths)) == 2 * 2 * 2 + 2
    assert "encoder.use_amb_loss changes nothing for iql-gt: one cell per seed there, at its first value" in grid.notes
    assert [c.seed for c in grid.cells] == sorted(c.seed for c in grid.cells)  # seed-major order
    assert all(c.config().iql.num_updates == 20 for c in grid.cells)


def test_presets_lay_out_the_paper_grids():
    table2 = build_grid(preset="table2")
    assert {c.feedback for c in table2.cells} == {100, 500, 1000, 2000}
    assert {c.task for c in table2.cells} == {"dial-turn", "sweep-into"}
    assert len(table2.cells) == 2 * 2 * 4 * 6
    table1 = build_grid(preset="table1", seeds="0")
    walker = next(c for c in table1.cells if c.task == "walker-walk")
    assert (walker.data.source, walker.data.quality, walker.config().feedback) == ("sac", 1.0, 0)
    assert next(c for c in table1.cells if c.task == "box-close").data.quality == 9.0
    ablations = build_grid(preset="ablations", seeds="0", tasks="dial-turn")
    settings = sorted(tuple(sorted(dict(c.overrides).items())) for c in ablations.cells)
    assert len(settings) == 5 and (("selection.selector", "density"),) in settings


@pytest.mark.parametrize(
    ("options", "message"),
    [
        (["--set", "iql.nope=1"], "no setting 'nope' in iql"),
        (["--set", "iql.num_updates=ten"], "'ten' is not a valid int"),
        (["--set", "teacher.skip_rate=0.1"], "use --skip-rates"),
        (["--feedback", "10"], "smaller than one round"),
        (["--set", "selection.selector=rejection"], "trains no encoder"),
        (["--set", "reward.members=0"], "reward.members must be >= 1"),
    ],
)
def test_a_bad_grid_fails_in_one_line_and_writes_nothing(tmp_path, capsys, options, message):
    out = tmp_path / "sweep"
    code = main(["sweep", "--tasks", "dial-turn", "--methods", "mr", "--seeds", "0", "--skip-rates", "0.5",
                 *options, "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


@pytest.mark.parametrize(
    ("options", "message"),
    [
        (["--methods", "mr,oprl", "--set", "encoder.lambda_amb=0.1,0.2"],
         "--set encoder.lambda_amb: no method of the grid reads it (mr, oprl: reads no encoder.* setting), so its "
         "2 values would be the same run"),
        (["--methods", "lire", "--set", "reward.loss=bt,linear_bt"],
         "--set reward.loss: no method of the grid reads it (lire: sets reward.loss=linear_bt itself), so its 2 "
         "values would be the same run"),
        (["--methods", "bc", "--set", "iql.beta=1,3"],
         "--set iql.beta: no method of the grid reads it (bc: sets iql.beta=0.0 itself), so its 2 values would be "
         "the same run"),
        (["--methods", "iql-gt,iql-zero,bc", "--set", "teacher.rationality=1,2"],
         "--set teacher.rationality: no method of the grid reads it (iql-gt, iql-zero, bc: asks no queries), so its "
         "2 values would be the same run"),
        (["--methods", "iql-gt", "--set", "query_batch=10,20"],
         "--set query_batch: no method of the grid reads it (iql-gt: asks no queries), so its 2 values would be the "
         "same run"),
        (["--methods", "iql-gt", "--set", "selection.n_bins=8,16"],
         "--set selection.n_bins: no method of the grid reads it (iql-gt: reads no selection.* setting), so its 2 "
         "values would be the same run"),
        (["--methods", "oppo", "--set", "iql.num_updates=10,20"],
         "--set iql.num_updates: no method of the grid reads it (oppo: does not read iql.num_updates), so its 2 "
         "values would be the same run"),
        (["--methods", "oppo", "--set", "heldout_pairs=10,20"],
         "--set heldout_pairs: no method of the grid reads it (oppo: does not read heldout_pairs), so its 2 values "
         "would be the same run"),
        (["--methods", "mr,pt", "--set", "listwise.comparisons_per_list=1,100"],
         "--set listwise.comparisons_per_list: no method of the grid reads it (mr, pt: reads no listwise.* "
         "setting), so its 2 values would be the same run"),
        (["--methods", "mr", "--set", "pt.epochs=1,2"],
         "--set pt.epochs: no method of the grid reads it (mr: reads no pt.* setting), so its 2 values would be the "
         "same run"),
        (["--methods", "mr", "--set", "oppo.alpha=0.1,0.5"],
         "--set oppo.alpha: no method of the grid reads it (mr: reads no oppo.* setting), so its 2 values would be "
         "the same run"),
        (["--methods", "mr", "--set", "encoder.segment_length=10,20"],
         "--set encoder.segment_length: a run always sets it to its segment_length; use --set segment_length=..."),
        (["--methods", "oppo", "--set", "oppo.context_length=10"],
         "--set oppo.context_length: a run always sets it to its segment_length; use --set segment_length=..."),
        (["--methods", "lire", "--set", "selection.selector=uniform"],
         "cell dial-turn/lire/eps0.5/seed0: method 'lire' does not pick pairs with a selector; selection.selector "
         "does not apply"),
    ],
)
def test_an_axis_that_changes_nothing_is_refused_before_anything_is_written(tmp_path, capsys, options, message):
    """Issue 20 item 5: its cells would be identical runs in separate folders; refused by the dry run and the run."""
    out = tmp_path / "sweep"
    argv = ["sweep", "--tasks", "dial-turn", "--seeds", "0", "--skip-rates", "0.5", *TINY, *options,
            "--out", str(out)]
    for extra in (["--dry-run"], []):
        assert main([*argv, *extra]) == 2
        assert capsys.readouterr().err == f"clarify: error: {message}\n"
        assert not out.exists()


def test_an_axis_some_methods_read_runs_once_for_the_others_and_a_fixed_unread_value_is_allowed():
    grid = build_grid(tasks="dial-turn", methods="mr,oppo,bc", seeds="0", skip_rates="0.5", profile="smoke",
                      sets=["reward.lr=0.001,0.0003", "iql.eval_episodes=1,2", "encoder.lambda_amb=0.2"])
    runs = sorted((c.method, dict(c.overrides)["reward.lr"], c.config().iql.eval_episodes) for c in grid.cells)
    assert runs == [("bc", 0.001, 1), ("bc", 0.001, 2), ("mr", 0.0003, 1), ("mr", 0.0003, 2), ("mr", 0.001, 1),
                    ("mr", 0.001, 2), ("oppo", 0.001, 1), ("oppo", 0.001, 2)]
    assert "reward.lr changes nothing for oppo, bc: one cell per seed there, at its first value" in grid.notes
    assert all(c.config().encoder.lambda_amb == 0.2 for c in grid.cells)  # in the config, harmless, no extra cell


def test_a_set_value_that_does_not_reach_the_run_config_is_refused():
    """The backstop for any setting another one overwrites (built by hand: parse_set refuses the known ones)."""
    cell = build_grid(tasks="dial-turn", methods="clarify", seeds="0", skip_rates="0.5", profile="smoke").cells[0]
    cell = dataclasses.replace(cell, overrides=(("encoder.segment_length", 10),))
    with pytest.raises(ClarifyError, match=r"^cell dial-turn/clarify/eps0.5/seed0: --set encoder.segment_length=10 "
                                           r"does not reach the run config \(another setting makes it 50\)$"):
        check_cell(cell)


def test_method_settings_match_the_part_factories_of_methods():
    """configs.METHOD_SETTINGS (torch-free, read by the sweep) says what methods.METHODS' parts read."""
    from clarify import methods as m
    from clarify.configs import METHOD_SETTINGS

    reward_reads = {m.mlp_ensemble: {"reward"}, m.linear_bt_ensemble: {"reward"}, m.preference_transformer: {"pt"},
                    m.ground_truth: set(), m.constant_reward: set(), None: set()}
    policy_reads = {m.iql: {"iql"}, m.behaviour_cloning: {"iql"}, m.oppo: {"oppo", "iql.eval_episodes"}}
    forced = {m.linear_bt_ensemble: {"reward.loss": "linear_bt"}, m.behaviour_cloning: {"iql.beta": 0.0}}
    assert set(METHOD_SETTINGS) == set(m.METHODS)
    for name, method in m.METHODS.items():
        sections = reward_reads[method.reward_model] | policy_reads[method.policy]
        if method.feedback is not None:
            sections |= {"feedback", "query_batch", "segment_length", "teacher"}
            sections |= {"listwise"} if method.feedback is m.listwise else {"selection"}
        if method.reward_model not in (None, m.ground_truth, m.constant_reward) or method.uses_encoder:
            sections |= {"heldout_pairs", "heldout_segments"}  # the held-out diagnostics
        if method.uses_encoder:
            sections |= {"encoder"}
        settings = METHOD_SETTINGS[name]
        assert set(settings.reads) == sections, name
        assert dict(settings.forces) == forced.get(method.reward_model, {}) | forced.get(method.policy, {}), name


@pytest.mark.parametrize(
    ("options", "message"),
    [
        (["--seeds", "0-1000"], "--seeds: 1,001 seeds, more than the limit of 1,000 seeds per sweep"),
        # Counted, never built: on a range this size the list alone is a MemoryError.
        (["--seeds", "0-99999999999999"], "--seeds: 100,000,000,000,000 seeds, more than the limit of 1,000 seeds "
                                          "per sweep"),
        (["--seeds", "0", "--feedback", "100-99999999999999"],
         "--feedback: 99,999,999,999,900 values, more than the limit of 10,000 values per sweep"),
        (["--seeds", "0-999", "--tasks", "dial-turn,hammer,sweep-into", "--skip-rates", "0.5,0.7"],
         "the grid has 12,000 cells, more than the limit of 10,000 cells per sweep; split it into several sweeps"),
    ],
)
def test_a_grid_too_large_is_one_line_before_it_is_expanded(tmp_path, capsys, options, message):
    out = tmp_path / "sweep"
    axes = {"--tasks": "dial-turn", "--methods": "mr,oprl", "--seeds": "0", "--skip-rates": "0.5"}
    for flag, value in zip(options[::2], options[1::2]):
        axes[flag] = value
    argv = ["sweep", *[part for item in axes.items() for part in item], "--profile", "smoke", "--dry-run",
            "--out", str(out)]
    assert main(argv) == 2
    assert capsys.readouterr().err == f"clarify: error: {message}\n"
    assert not out.exists()


def _cuda_here() -> bool:
    import torch

    return torch.cuda.is_available()


@pytest.mark.parametrize(
    ("options", "message"),
    [
        pytest.param(["--set", "device=cuda"], "cell dial-turn/mr/eps0.5/seed0: device 'cuda' requested but CUDA is "
                     "not available here (the local backend runs every cell on this machine)",
                     marks=pytest.mark.skipif(_cuda_here(), reason="this machine has CUDA")),
        (["--data-seed", "-1"], "--data-seed must be in [0, 2**32), got -1"),
        (["--workers", "0"], "--workers must be >= 1, got 0"),
        (["--cpus-per-cell", "0"], "--cpus-per-cell must be > 0, got 0.0"),
        (["--out-under-a-file"], "{out}: {file} is not a directory"),
        (["--out-a-run"], "--out {out} holds a run (config.json), not a sweep; choose another folder"),
    ],
)
def test_a_dry_run_makes_every_check_of_a_real_run(tmp_path, capsys, options, message):
    """Both refuse in the same line before writing anything, so a dry run that passes means the sweep starts."""
    out = tmp_path / "sweep"
    if options == ["--out-under-a-file"]:
        (tmp_path / "file").write_text("")
        out, options = tmp_path / "file" / "sweep", []
    if options == ["--out-a-run"]:  # a run directory given as the sweep's folder: its files stay as they were
        out.mkdir()
        (out / "config.json").write_text("{}")
        options = []
    message = message.format(out=out, file=tmp_path / "file")
    argv = ["sweep", "--tasks", "dial-turn", "--methods", "mr", "--seeds", "0", "--skip-rates", "0.5", *TINY,
            *options, "--out", str(out)]
    for extra in (["--dry-run"], []):
        assert main([*argv, *extra]) == 2
        assert capsys.readouterr().err == f"clarify: error: {message}\n"
        assert sorted(p.name for p in tmp_path.iterdir()) == (["file"] if out.parent.name == "file" else
                                                              ["sweep"] if out.exists() else [])
        if out.exists():
            assert sorted(p.name for p in out.iterdir()) == ["config.json"]


def test_parsers():
    assert parse_list("0-2,5", "--seeds", int) == [0, 1, 2, 5]
    assert parse_set("encoder.use_quad_loss=True,false") == ("encoder.use_quad_loss", [True, False])
    assert parse_set("teacher.rationality=none,2") == ("teacher.rationality", [None, 2.0])
    with pytest.raises(ClarifyError, match="given more than once"):
        parse_list("1,1", "--seeds", int)
    with pytest.raises(ClarifyError, match=r"^--seeds: 3, 4 given more than once$"):
        parse_list("0-5,4,3", "--seeds", int)
    with pytest.raises(ClarifyError, match="not one of"):
        parse_set("iql.actor=stochastic")


def test_another_grid_on_the_same_directory_is_refused(tmp_path):
    grid = build_grid(tasks="dial-turn", methods="mr", seeds="0,1", skip_rates="0.5", profile="smoke")
    assert check_or_write_sweep_file(tmp_path, grid, ["clarify"]) is False
    same = build_grid(tasks="dial-turn", methods="mr", seeds="1,0", skip_rates="0.5", profile="smoke")
    assert check_or_write_sweep_file(tmp_path, same, ["clarify"]) is True
    other = build_grid(tasks="dial-turn", methods="mr", seeds="0,1,2", skip_rates="0.5", profile="smoke")
    with pytest.raises(ClarifyError, match=r"holds another sweep \(this grid adds 1 cell"):
        check_or_write_sweep_file(tmp_path, other, ["clarify"])
    before = (tmp_path / SWEEP_FILE).read_text()
    assert main(["sweep", "--tasks", "dial-turn", "--methods", "mr", "--seeds", "0", "--skip-rates", "0.5",
                 "--profile", "smoke", "--out", str(tmp_path)]) == 2
    assert (tmp_path / SWEEP_FILE).read_text() == before


def test_extend_adds_cells_and_refuses_to_move_stored_ones(tmp_path, capsys):
    grid = build_grid(tasks="dial-turn", methods="mr,iql-gt", seeds="0", skip_rates="0.5", profile="smoke")
    check_or_write_sweep_file(tmp_path, grid, ["first"])
    before = (tmp_path / SWEEP_FILE).read_text()
    more = ["sweep", "--tasks", "dial-turn", "--methods", "oprl", "--seeds", "0,1", "--skip-rates", "0.5",
            "--profile", "smoke", "--out", str(tmp_path)]
    assert main([*more, "--dry-run"]) == 2  # a dry run checks the stored grid too
    assert "use another --out, the same grid, or --extend" in capsys.readouterr().err
    assert main([*more, "--dry-run", "--extend"]) == 0
    listed = capsys.readouterr().out.splitlines()
    assert listed[-1] == "4 cells (0 finished, 4 to run); nothing written"
    assert {"dial-turn/mr/eps0.5/seed0", "dial-turn/iql-gt/eps0.5/seed0", "dial-turn/oprl/eps0.5/seed1"} <= set(listed)
    assert (tmp_path / SWEEP_FILE).read_text() == before

    union = extend_grid(tmp_path, build_grid(tasks="dial-turn", methods="oprl", seeds="0,1", skip_rates="0.5",
                                             profile="smoke"))
    assert check_or_write_sweep_file(tmp_path, union, ["second"], extend=True) is True
    stored = json.loads((tmp_path / SWEEP_FILE).read_text())
    assert len(stored["cells"]) == 4 and len(stored["blocks"]) == 2
    assert stored["command"] == ["first"] and [e["command"] for e in stored["extended"]] == [["second"]]
    # the same union again is a plain resume; the original grid alone is now "another sweep"
    assert check_or_write_sweep_file(tmp_path, union, ["third"]) is True
    with pytest.raises(ClarifyError, match="drops 2 cell"):
        check_or_write_sweep_file(tmp_path, grid, ["fourth"])

    # a second profile would put the profile into every path: the stored cells' directories would move
    after = (tmp_path / SWEEP_FILE).read_text()
    assert main(["sweep", "--tasks", "dial-turn", "--methods", "mr", "--seeds", "0", "--skip-rates", "0.5",
                 "--profile", "fast", "--extend", "--out", str(tmp_path)]) == 2
    assert "would move 4 of the stored cells" in capsys.readouterr().err
    assert (tmp_path / SWEEP_FILE).read_text() == after


def test_an_extended_sweep_runs_only_the_new_cells(tmp_path, capsys):
    out = tmp_path / "sweep"
    options = ["sweep", "--tasks", "dial-turn", "--seeds", "0", "--skip-rates", "0.5", *TINY, "--workers", "1",
               "--out", str(out)]
    assert main([*options, "--methods", "mr"]) == 0
    first = summaries(out)
    assert list(first) == ["dial-turn/mr/eps0.5/seed0"]
    capsys.readouterr()
    assert main([*options, "--methods", "oprl", "--extend", "--dry-run"]) == 0
    assert capsys.readouterr().out.splitlines()[-2:] == [
        "dial-turn/oprl/eps0.5/seed0", "2 cells (1 finished, 1 to run); nothing written"]
    assert main([*options, "--methods", "oprl", "--extend"]) == 0
    printed = capsys.readouterr().out
    assert "(1 finished before, 1 to run) " in printed and "[extended by 1 cell(s)]" in printed
    assert len(json.loads((out / SWEEP_FILE).read_text())["blocks"]) == 2
    after = summaries(out)
    assert set(after) == {"dial-turn/mr/eps0.5/seed0", "dial-turn/oprl/eps0.5/seed0"}
    assert after["dial-turn/mr/eps0.5/seed0"] == first["dial-turn/mr/eps0.5/seed0"]  # not re-run
    assert len(list((out / "data").glob("*.h5"))) == 1  # the dataset is shared, not made again
    assert main(["report", str(out)]) == 0
    table = (out / "report" / "table1.md").read_text()
    assert "| 0.5 | mr |" in table and "| 0.5 | oprl |" in table

    # A new machine: the small files committed under results/ (no checkpoints, no dataset) are finished cells.
    copy = tmp_path / "copied"
    copy.mkdir()
    shutil.copy2(out / SWEEP_FILE, copy / SWEEP_FILE)
    for cell in after:
        (copy / cell).mkdir(parents=True)
        for name in ("config.json", "summary.json", "metrics.jsonl", "labels.npz"):
            shutil.copy2(out / cell / name, copy / cell / name)
    capsys.readouterr()
    assert main([*options[:-1], str(copy), "--methods", "oprl", "--extend", "--dry-run"]) == 0
    assert capsys.readouterr().out.splitlines() == [
        "dial-turn/mr/eps0.5/seed0 (finished)", "dial-turn/oprl/eps0.5/seed0 (finished)",
        "2 cells (2 finished, 0 to run); nothing written"]


def test_cells_run_seed_major_across_datasets(tmp_path):
    """Two tasks (two datasets) on one worker: the cells start in grid order, every task's seed 0 before
    any seed 1, so a sweep stopped early leaves whole tables with fewer seeds."""
    out = tmp_path / "sweep"
    assert main(["sweep", "--tasks", "dial-turn,hammer", "--methods", "mr", "--seeds", "0,1", "--skip-rates", "0.5",
                 *TINY, "--workers", "1", "--out", str(out)]) == 0
    log = [json.loads(line) for line in (out / "cells.jsonl").read_text().splitlines()]
    started = [r["cell"] for r in log if r["status"] == "submitted"]
    assert started == ["dial-turn/mr/eps0.5/seed0", "hammer/mr/eps0.5/seed0",
                       "dial-turn/mr/eps0.5/seed1", "hammer/mr/eps0.5/seed1"]
    assert [r["cell"] for r in log if r["status"] == "finished"] == started  # one worker: one at a time


def test_progress_lines_and_eta_off_a_terminal():
    stream = io.StringIO()
    board = Progress(total=6, done=1, workers=2, live=False, stream=stream)
    board.update(running=2, pending=3)
    board.durations.append(40.0)  # one cell took 40 s: (3 pending + 2 running / 2) x 40 s / 2 workers
    board.done, board.failed = 2, 1
    board.update(running=2, pending=1)
    board.update(running=2, pending=1)  # nothing changed: no new line
    lines = stream.getvalue().splitlines()
    assert len(lines) == 2
    assert lines[0].endswith("1/6 cells: 1 done, 2 running, 0 failed, 3 pending; ETA ?")
    assert lines[1].endswith("3/6 cells: 2 done, 2 running, 1 failed, 1 pending; ETA 40s")


# -- running --------------------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_sweep_survives_a_kill_and_resumes(tmp_path):
    """2 tasks x 2 methods x 2 seeds on the local backend, killed once a cell has finished and another
    has checkpointed a round, then restarted: nothing finished runs again, no label is lost."""
    out = tmp_path / "sweep"
    command = sweep_command(out, "--feedback", "150")  # three rounds: a kill lands between rounds
    first = subprocess.Popen(command, env=child_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                             start_new_session=True)
    interrupted: dict[str, dict] = {}
    deadline = time.time() + 600
    try:
        while time.time() < deadline and first.poll() is None:
            done = summaries(out) if out.exists() else {}
            checkpointed = [p.parent.parent for p in out.glob("*/*/*/*/checkpoints/loop.pt")]
            running = [p for p in checkpointed if not (p / "summary.json").exists()]
            if done and running:
                os.killpg(first.pid, signal.SIGKILL)
                break
            time.sleep(0.05)
    finally:
        if first.poll() is None:
            os.killpg(first.pid, signal.SIGKILL)
        first.wait()
    assert first.returncode == -signal.SIGKILL, "the sweep ended before a kill could land"
    finished_before = summaries(out)
    time.sleep(0.5)  # let the killed workers' files settle; the kernel has already dropped their locks
    for run in (p.parent.parent for p in out.glob("*/*/*/*/checkpoints/loop.pt")):
        if not (run / "summary.json").exists() and (run / "labels.npz").exists():
            labels = np.load(run / "labels.npz")
            interrupted[str(run.relative_to(out))] = {k: labels[k].copy() for k in labels.files}
    assert finished_before and interrupted

    second = subprocess.run(command, env=child_env(), capture_output=True, text=True, timeout=600)
    assert second.returncode == 0, second.stdout + second.stderr
    assert f"{len(finished_before)} finished before" in second.stdout
    after = summaries(out)
    assert len(after) == 8
    assert all(after[name] == mtime for name, mtime in finished_before.items())  # not re-run
    for name, labels in interrupted.items():
        resumed = np.load(out / name / "labels.npz")
        assert len(resumed["label"]) == 150
        n = len(labels["label"])
        for key in labels:
            np.testing.assert_array_equal(resumed[key][:n], labels[key])  # the labels given before the kill stay
        events = [json.loads(line) for line in (out / name / "metrics.jsonl").read_text().splitlines()]
        assert any(e["event"] == "resume" for e in events)
        assert sorted(e["round"] for e in events if e["event"] == "round") == [0, 1, 2]
    log = [json.loads(line) for line in (out / "cells.jsonl").read_text().splitlines()]
    assert {r["cell"] for r in log if r["status"] in ("finished", "skipped")} == set(after)
    assert not any(r["status"] == "failed" for r in log)

    again = subprocess.run(command, env=child_env(), capture_output=True, text=True, timeout=300)
    assert again.returncode == 0 and "8 finished before, 0 to run" in again.stdout
    assert summaries(out) == after

    assert main(["report", str(out)]) == 0
    table = (out / "report" / "table1.md").read_text()
    assert "| 0.5 | mr |" in table and "| 0.5 | oprl |" in table and "missing" not in table
    assert (out / "report" / "figures" / "learning_curves_eps0.5.png").is_file()


def _children(pid: int) -> dict[int, str]:
    """The processes whose parent is ``pid`` (Linux /proc), with their command lines."""
    found = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                    found[int(entry.name)] = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode()
            except (OSError, ValueError, IndexError):
                pass  # ended while we looked
    return found


def _running(pids: Iterable[int]) -> list[int]:
    """Those of ``pids`` that still run (a zombie has ended: it waits only for a parent to reap it)."""
    alive = []
    for pid in pids:
        try:
            if Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z":
                alive.append(pid)
        except OSError:
            pass
    return alive


def _start_small_sweep(tmp_path: Path, until: Callable[[Path, dict[int, str]], bool]):
    """One long smoke cell on one worker, its output in files (a pipe would be held open by orphans); returns
    the sweep process and its children once ``until(out, children)`` holds."""
    out = tmp_path / "sweep"
    command = [sys.executable, "-m", "clarify.cli", "sweep", "--tasks", "dial-turn", "--methods", "mr", "--seeds", "0",
               "--skip-rates", "0.5", "--profile", "smoke", "--episodes", "4", "--set", "iql.num_updates=1000000",
               "--workers", "1", "--out", str(out)]
    with open(tmp_path / "stdout", "w") as stdout, open(tmp_path / "stderr", "w") as stderr:
        # A terminal's shell starts a command with SIGINT at its default; a background job of a script (say,
        # `make test &`) inherits it ignored, and Python then never raises KeyboardInterrupt. Start as a terminal does.
        sweep = subprocess.Popen(command, env=child_env(), stdout=stdout, stderr=stderr, start_new_session=True,
                                 preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.time() + 300
    children: dict[int, str] = {}
    while time.time() < deadline and sweep.poll() is None:
        children = _children(sweep.pid)
        if until(out, children):
            return sweep, children
        time.sleep(0.02)
    sweep.kill()
    raise AssertionError(f"the sweep ended or stalled before it could be stopped: {(tmp_path / 'stderr').read_text()}")


def _gone_within(pids: Iterable[int], seconds: float) -> list[int]:
    deadline = time.time() + seconds
    while (alive := _running(pids)) and time.time() < deadline:
        time.sleep(0.1)
    return alive


def _has_worker(out: Path, children: dict[int, str]) -> bool:
    return any("spawn_main" in command for command in children.values())


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.timeout(400)
def test_a_sweep_killed_in_its_first_seconds_leaves_no_process(tmp_path):
    """Issue 20 item 9: SIGKILL the sweep as soon as its worker exists (still importing, before any cell):
    the worker and the pool's resource tracker end with it instead of running on under init."""
    sweep, children = _start_small_sweep(tmp_path, _has_worker)
    try:
        sweep.kill()
        sweep.wait()
        assert _gone_within(children, 15) == [], children
    finally:
        for pid in _running(children):
            os.kill(pid, signal.SIGKILL)


@pytest.mark.skipif(not hasattr(signal, "pthread_sigmask"), reason="needs POSIX signal masks")
@pytest.mark.timeout(120)
def test_a_worker_interrupted_while_it_starts_survives_to_run_its_job():
    """Ctrl-C reaches every process of the group; a worker still in its imports (before its initializer ignores
    SIGINT) used to die of it and break the pool, turning the sweep's exit 130 into a failed cell and exit 1."""
    from clarify.sweep.executor import LocalExecutor

    executor = LocalExecutor(workers=1)
    try:
        future = executor.submit(os.getpid)  # spawns the worker
        (worker,) = executor._pool._processes.values()
        os.kill(worker.pid, signal.SIGINT)  # at once: the new interpreter is still starting
        assert future.result(timeout=60) == worker.pid
        assert executor.submit(os.getpid).result(timeout=60) == worker.pid  # the same worker, not a new pool
    finally:
        executor.shutdown(interrupted=True)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.timeout(400)
@pytest.mark.parametrize("when", ["worker starting", "cell running"])
def test_ctrl_c_stops_the_sweep_and_its_workers_in_one_line(tmp_path, when):
    """SIGINT to the sweep's process group (what Ctrl-C on a terminal sends): exit 130 with one line and no
    traceback or leaked-semaphore warning from the workers or the resource tracker, and no process left."""
    def cell_running(out: Path, children: dict[int, str]) -> bool:
        return any(out.glob("dial-turn/mr/*/seed0/metrics.jsonl"))

    sweep, children = _start_small_sweep(tmp_path, _has_worker if when == "worker starting" else cell_running)
    try:
        os.killpg(sweep.pid, signal.SIGINT)
        assert sweep.wait(timeout=60) == 130
        assert (tmp_path / "stderr").read_text() == "clarify: interrupted; re-run the same command to resume\n"
        assert _gone_within(children, 15) == [], children
    finally:
        for pid in _running(children):
            os.kill(pid, signal.SIGKILL)
        if sweep.poll() is None:
            sweep.kill()


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_a_failed_cell_is_recorded_and_retried(tmp_path, capsys):
    """A corrupt dataset fails that task's cell only; the report shows it failed; a re-run retries it."""
    out = tmp_path / "sweep"
    options = ["sweep", "--tasks", "dial-turn,hammer", "--methods", "mr", "--seeds", "0", "--skip-rates", "0.5",
               *TINY, "--workers", "2", "--out", str(out)]
    (out / "data").mkdir(parents=True)
    corrupt = out / "data" / "hammer-scripted-q5-seed0-4ep.h5"
    corrupt.write_bytes(b"not an HDF5 file")
    assert main(options) == 1
    error = json.loads((out / "hammer/mr/eps0.5/seed0" / ERROR_FILE).read_text())
    assert "hammer-scripted-q5-seed0-4ep.h5" in error["error"] and error["cell"]["task"] == "hammer"
    assert (out / "dial-turn/mr/eps0.5/seed0/summary.json").is_file()
    capsys.readouterr()
    assert main(["report", str(out)]) == 0
    report = capsys.readouterr().out
    assert "| 0.5 | mr |" in report and "failed (1/1)" in report
    assert "failed: " in report and "hammer/mr/eps0.5/seed0" in report

    corrupt.unlink()
    assert main(options) == 0
    assert (out / "hammer/mr/eps0.5/seed0/summary.json").is_file()
    assert not (out / "hammer/mr/eps0.5/seed0" / ERROR_FILE).exists()


def _ray_available() -> str | None:
    try:
        import ray  # noqa: F401
    except ImportError:
        return "ray is not installed (pip install ray)"
    probe = subprocess.run(["unshare", "-n", "sh", "-c", "ip link set lo up"], capture_output=True)
    if probe.returncode != 0:
        return "needs root and unshare to run Ray in a loopback-only network namespace"
    return None


@pytest.mark.slow
@pytest.mark.timeout(900)
@pytest.mark.skipif(_ray_available() is not None, reason=str(_ray_available()))
def test_ray_backend_in_a_loopback_only_namespace(tmp_path):
    """Ray probes public and cloud-metadata addresses when it starts: run it where only loopback exists."""
    out = tmp_path / "sweep"
    ray_tmp = tmp_path / "ray"
    ray_tmp.mkdir()
    # Ray's Unix sockets live in its temp dir and their paths may not exceed 107 bytes: reach the test's
    # folder through a short symlink.
    link = Path(tempfile.mkdtemp(prefix="ray", dir="/tmp")) / "t"
    link.symlink_to(ray_tmp)
    inner = " ".join(map(_quote, sweep_command(out, "--backend", "ray", "--ray-temp-dir", str(link))))
    env = child_env() | {"HOME": str(tmp_path)}  # Ray writes ~/.ray/auth_token: keep it in the test's folder
    try:
        result = subprocess.run(["unshare", "-n", "sh", "-c", f"ip link set lo up && exec {inner}"], env=env,
                                capture_output=True, text=True, timeout=800)
    finally:
        link.unlink()
        link.parent.rmdir()
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert "on Ray at 127.0.0.1" in result.stdout
    assert len(summaries(out)) == 8
    assert any(ray_tmp.glob("session_*"))  # Ray kept its files in the test's folder
    assert main(["report", str(out)]) == 0
    assert "| 0.5 | oprl |" in (out / "report" / "table1.md").read_text()


def _quote(text: str) -> str:
    import shlex

    return shlex.quote(text)


def test_a_cell_with_a_broken_summary_is_failed_not_skipped_as_finished(tmp_path, capsys):
    from test_report import fake_run

    argv = ["sweep", "--tasks", "dial-turn", "--methods", "mr", "--seeds", "0", "--skip-rates", "0.5",
            "--profile", "smoke", "--out", str(tmp_path)]
    cell = fake_run(tmp_path / "dial-turn/mr/eps0.5/seed0", method="mr", seed=0)
    summary = cell / "summary.json"
    summary.write_text(summary.read_text()[:50])  # cut by hand: the pipeline's writes are atomic
    assert main([*argv, "--dry-run"]) == 0  # the sweep would start, and fail this cell
    listed, last = capsys.readouterr().out.splitlines()
    assert listed.startswith(f"dial-turn/mr/eps0.5/seed0 (fails: {summary}: not valid JSON (")
    assert last == "1 cells (0 finished, 1 to run); nothing written"
    assert main(argv) == 1
    out = capsys.readouterr().out
    assert f"  failed dial-turn/mr/eps0.5/seed0: {summary}: not valid JSON (" in out
    assert "0 run, 0 already finished, 1 failed" in out
