"""clarify report: the paper's tables from run directories (hand-made here, so every number is known)."""

from __future__ import annotations

import csv
import json
import warnings
from pathlib import Path

import pytest

from clarify.cli import main
from clarify.configs import as_dict, resolve
from clarify.errors import ClarifyError
from clarify.report import collect_runs, write_report
from clarify.sweep import ERROR_FILE, build_grid, check_or_write_sweep_file, extend_grid


def fake_run(root: Path, task="dial-turn", method="mr", seed=0, skip=0.5, score=50.0, clarity=0.5, feedback=None,
             profile="smoke", settings=None, status="finished") -> Path:
    """A run directory as the pipeline leaves it (config.json, metrics.jsonl, summary.json when finished)."""
    overrides = {"task": task, "method": method, "seed": seed, "teacher": {"skip_rate": skip}, **(settings or {})}
    if feedback is not None:
        overrides["feedback"] = feedback
    config = as_dict(resolve(profile, overrides))
    config |= {"feedback": config["feedback"] or 1000, "profile": profile, "dataset": f"/data/{task}.h5",
               "dataset_sha256": f"sha-{task}"}
    root.mkdir(parents=True, exist_ok=True)
    (root / "config.json").write_text(json.dumps(config))
    events = [{"event": "round", "round": 0, "labels_total": 50, "batch_clarity_ratio": clarity,
               "clarity_ratio": clarity},
              {"event": "eval", "step": 10, "score": score / 2}, {"event": "eval", "step": 20, "score": score}]
    (root / "metrics.jsonl").write_text("".join(json.dumps(e) + "\n" for e in events))
    if status == "finished":
        total = config["feedback"] if method != "iql-gt" else 0
        summary = {"task": task, "method": method, "seed": seed, "skip_rate": skip,
                   "labels": {"total": total, "clear": int(total * clarity), "no_cop": total - int(total * clarity),
                              "clarity_ratio": clarity if total else None},
                   "reward": {"pair_accuracy": 0.9, "return_spearman": 0.8},
                   "policy": {"metric": "success_rate", "last5_mean": score, "curve": [[10, score / 2], [20, score]]},
                   "wall_time_s": 1.0}
        (root / "summary.json").write_text(json.dumps(summary))
    elif status == "failed":
        (root / ERROR_FILE).write_text(json.dumps({"error": "boom: dataset is broken"}))
    return root


def row(markdown: str, label: str) -> list[str]:
    """The cells of the table row whose Algorithm column is ``label``."""
    for line in markdown.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) > 2 and cells[1] == label:
            return cells[2:]
    raise AssertionError(f"no row {label!r} in\n{markdown}")


def test_table1_on_a_plain_tree_of_run_directories(tmp_path):
    results = tmp_path / "results"
    for seed, (mr, oprl, clarify) in enumerate([(10.0, 40.0, 70.0), (20.0, 60.0, 90.0), (30.0, 50.0, 80.0)]):
        fake_run(results / "a" / f"mr-{seed}", method="mr", seed=seed, score=mr)
        fake_run(results / "b" / "nested" / f"oprl-{seed}", method="oprl", seed=seed, score=oprl)
        fake_run(results / f"clarify-{seed}", method="clarify", seed=seed, score=clarify)
        # A second task where clarify has two seeds only and oprl none at all.
        if seed < 2:
            fake_run(results / f"hammer-clarify-{seed}", task="hammer", method="clarify", seed=seed, score=5.0)
        fake_run(results / f"hammer-mr-{seed}", task="hammer", method="mr", seed=seed, score=1.0)
        fake_run(results / f"gt-{seed}", method="iql-gt", seed=seed, score=90.0, skip=0.7)  # no skip rate of its own
    (results / "a" / "mr-0" / "checkpoints" / "junk").mkdir(parents=True)  # not searched: inside a run
    report = write_report(results, paper=True)
    table = report.tables[0].markdown()
    # mean ± population std [95 % t-interval: 20 ± t(0.975, 2) * 10 / sqrt(3)]; below the best (80 ± 8.16) beyond noise
    assert row(table, "mr")[0].startswith("20.00 ± 8.16 [-4.84, 44.84] ↓ (paper 14.46 ± 5.27)")
    assert "| - | iql-gt | 90.00 ± 0.00 [90.00, 90.00] (paper 76.50 ± 1.73) | missing (paper 72.00 ± 2.35) |" in table
    assert "| 0.7 |" not in table
    assert row(table, "oprl")[0].startswith("_50.00 ± 8.16 [25.16, 74.84]_ ↓")  # second best, resolved: p = 0.02
    assert row(table, "clarify")[0].startswith("**80.00 ± 8.16 [55.16, 104.84]**")  # best
    assert row(table, "clarify")[1].startswith("**5.00 ± 0.00 [5.00, 5.00] (2/3 seeds)**")
    assert row(table, "oprl")[1].startswith("missing")
    assert "0.00" not in row(table, "oprl")[1]
    with open(results / "report" / "table1.csv") as f:
        records = list(csv.DictReader(f))
    hammer_oprl = next(r for r in records if r["row"] == "oprl" and r["column"] == "hammer")
    assert (hammer_oprl["status"], hammer_oprl["mean"], hammer_oprl["seeds_finished"]) == ("missing", "", "0")
    assert (results / "report" / "figures" / "learning_curves_eps0.5.png").is_file()
    assert (results / "report" / "figures" / "clarity_per_round_eps0.5.png").is_file()


def test_sweep_cells_missing_failed_and_unfinished_are_shown_as_such(tmp_path, capsys):
    grid = build_grid(tasks="dial-turn,hammer", methods="mr,clarify", seeds="0,1", skip_rates="0.5", profile="smoke")
    check_or_write_sweep_file(tmp_path, grid, ["test"])
    paths = {c.path: c for c in grid.cells}
    fake_run(tmp_path / "dial-turn/mr/eps0.5/seed0", method="mr", seed=0, score=40.0, clarity=0.4)
    fake_run(tmp_path / "dial-turn/mr/eps0.5/seed1", method="mr", seed=1, score=60.0, clarity=0.6)
    fake_run(tmp_path / "dial-turn/clarify/eps0.5/seed0", method="clarify", seed=0, score=70.0, clarity=0.8)
    fake_run(tmp_path / "dial-turn/clarify/eps0.5/seed1", method="clarify", seed=1, status="failed")
    fake_run(tmp_path / "hammer/mr/eps0.5/seed0", task="hammer", method="mr", seed=0, status="failed")
    fake_run(tmp_path / "hammer/mr/eps0.5/seed1", task="hammer", method="mr", seed=1, status="unfinished")
    assert len(paths) == 8
    assert main(["report", str(tmp_path), "--out", str(tmp_path / "tables")]) == 0
    out = capsys.readouterr().out
    table1 = out.split("### Table 3")[0]
    assert row(table1, "mr") == ["_50.00 ± 10.00 [-77.06, 177.06]_", "failed (1/2)"]
    assert row(table1, "clarify") == ["**70.00 (1/2 seeds; 1 failed)**", "missing"]
    table3 = out.split("### Table 3")[1].split("###")[0]
    assert row(table3, "mr")[0] == "_50.0% ± 10.0% [-77.1, 177.1]_"
    assert row(table3, "clarify")[0] == "**80.0% (1/2 seeds; 1 failed)**"
    assert "| finished | 3 |" in out and "| failed | 2 |" in out and "| missing | 2 |" in out
    assert "| unfinished | 1 |" in out and "boom: dataset is broken" in out
    assert (tmp_path / "tables" / "table1.md").is_file() and not (tmp_path / "report").exists()


def test_sweeps_in_subfolders_show_their_missing_cells(tmp_path, capsys):
    """results/NAME holds several sweeps side by side (a grid and its variants): each one's cells count."""
    for folder, methods in (("grid", "mr,clarify"), ("variant", "oprl")):
        grid = build_grid(tasks="dial-turn", methods=methods, seeds="0,1", skip_rates="0.5", profile="smoke")
        (tmp_path / folder).mkdir()
        check_or_write_sweep_file(tmp_path / folder, grid, ["test"])
    fake_run(tmp_path / "grid/dial-turn/mr/eps0.5/seed0", method="mr", seed=0, score=40.0)
    fake_run(tmp_path / "variant/dial-turn/oprl/eps0.5/seed1", method="oprl", seed=1, score=60.0)
    assert main(["report", str(tmp_path)]) == 0
    table1 = capsys.readouterr().out.split("### Table 3")[0]
    assert row(table1, "mr") == ["_40.00 (1/2 seeds)_"]
    assert row(table1, "oprl") == ["**60.00 (1/2 seeds)**"]
    assert row(table1, "clarify") == ["missing"]
    runs = (tmp_path / "report" / "report.md").read_text().split("### Runs")[1]
    assert "| finished | 2 |" in runs and "| missing | 4 |" in runs  # grid: mr seed 1, clarify 0 and 1; oprl seed 0


def test_a_sweep_row_counts_the_seeds_its_sweep_asked_for_not_the_tables_most(tmp_path, capsys):
    """Issue 18's grid asks 3 seeds of some methods and, by an extension, 5 of others: a row whose 3 seeds
    are all in is whole, one with 2 of its 3 is not; loose run directories keep the table's largest count."""
    grid = build_grid(tasks="dial-turn", methods="mr,oppo", seeds="0-2", skip_rates="0.5", profile="smoke")
    (tmp_path / "grid").mkdir()
    check_or_write_sweep_file(tmp_path / "grid", grid, ["test"])
    more = build_grid(tasks="dial-turn", methods="mr", seeds="3-4", skip_rates="0.5", profile="smoke")
    check_or_write_sweep_file(tmp_path / "grid", extend_grid(tmp_path / "grid", more), ["test"], extend=True)
    for seed in range(5):
        fake_run(tmp_path / f"grid/dial-turn/mr/eps0.5/seed{seed}", method="mr", seed=seed, score=40.0)
    for seed in range(2):
        fake_run(tmp_path / f"grid/dial-turn/oppo/eps0.5/seed{seed}", method="oppo", seed=seed, score=10.0)
    for seed in range(2):  # loose runs: nothing says how many seeds were asked
        fake_run(tmp_path / f"loose/pt-{seed}", method="pt", seed=seed, score=20.0)
    assert main(["report", str(tmp_path)]) == 0
    table1 = capsys.readouterr().out.split("### Table 3")[0]
    assert row(table1, "mr") == ["**40.00 ± 0.00 [40.00, 40.00]**"]
    assert row(table1, "oppo") == ["10.00 ± 0.00 [10.00, 10.00] (2/3 seeds) ↓"]  # no spread: resolved below mr
    assert row(table1, "pt") == ["_20.00 ± 0.00 [20.00, 20.00] (2/5 seeds)_ ↓"]
    with open(tmp_path / "report" / "table1.csv") as f:
        asked = {r["row"]: int(r["seeds_asked"]) for r in csv.DictReader(f)}
    assert (asked["mr"], asked["oppo"], asked["pt"]) == (5, 3, 5)


def test_budget_and_ablation_tables_appear_when_the_runs_are_there(tmp_path):
    for seed in (0, 1):
        for budget, mr, clarify in ((100, 10.0, 30.0), (500, 20.0, 60.0)):
            fake_run(tmp_path / f"fb{budget}/mr{seed}", method="mr", seed=seed, score=mr, feedback=budget)
            fake_run(tmp_path / f"fb{budget}/clarify{seed}", method="clarify", seed=seed, score=clarify,
                     feedback=budget)
        for amb, quad, score in ((False, False, 1.0), (True, False, 2.0), (False, True, 3.0)):
            fake_run(tmp_path / f"abl-{amb}-{quad}/{seed}", method="clarify", seed=seed, score=score, feedback=500,
                     settings={"encoder": {"use_amb_loss": amb, "use_quad_loss": quad}})
        fake_run(tmp_path / f"density/{seed}", method="clarify", seed=seed, score=4.0, feedback=500,
                 settings={"selection": {"selector": "density"}})
    tables = {t.name: t for t in write_report(tmp_path, paper=True).tables}
    assert set(tables) == {"table1", "claims", "table2", "table3", "answered", "reward", "table4", "table6", "cost",
                           "status"}
    budget = tables["table2"].markdown()
    assert "| 100 |  | 10.00 ± 0.00 (paper 49.50 ± 10.16) | 30.00 ± 0.00 (paper 59.50 ± 4.67) |" in budget
    components = tables["table6"].markdown()
    assert "| L_amb on, L_quad on |  | **60.00 ± 0.00** (paper 77.50 ± 3.01) |" in components
    assert "| L_amb off, L_quad off |  | 1.00 ± 0.00 (paper 63.20 ± 4.79) |" in components
    selection = tables["table4"].markdown()
    assert "| density-based |  | _4.00 ± 0.00_ (paper 61.33 ± 5.31) |" in selection
    main_table = tables["table1"].markdown()
    assert "clarify (use_amb_loss=false, use_quad_loss=false)" in main_table
    assert "clarify (selector=density)" in main_table
    assert "Feedback budgets: dial-turn 500 (paper 1000)" in main_table  # the most common budget, said so


def test_the_paper_mr_column_of_the_budget_table_comes_with_its_caveat(tmp_path, capsys):
    for budget in (500, 1000):
        fake_run(tmp_path / f"fb{budget}/mr", method="mr", score=10.0, feedback=budget)
        fake_run(tmp_path / f"fb{budget}/clarify", method="clarify", score=30.0, feedback=budget)
    caveat = ("The paper's MR at 1,000 queries (dial-turn 57.33 ± 5.02, sweep-into 61.00 ± 7.52) is Table 1's "
              "OPRL row (57.33 ± 25.02, 61.00 ± 7.52), not its MR row (14.46 ± 5.27, 23.25 ± 9.67)")
    assert main(["report", str(tmp_path), "--paper"]) == 0
    budget_table = capsys.readouterr().out.split("### Table 2")[1].split("###")[0]
    assert "| 1000 |  | 10.00 (paper 57.33 ± 5.02) |" in budget_table
    assert caveat in budget_table
    assert main(["report", str(tmp_path)]) == 0  # no paper numbers, no caveat
    assert caveat not in capsys.readouterr().out
    for budget in (500, 1000):  # CLARIFY's paper column alone has no caveat
        fake_run(tmp_path / f"clarify-only/fb{budget}", method="clarify", score=30.0, feedback=budget)
    assert main(["report", str(tmp_path / "clarify-only"), "--paper"]) == 0
    budget_table = capsys.readouterr().out.split("### Table 2")[1].split("###")[0]
    assert "| 1000 |  | 30.00 (paper 77.50 ± 3.01) |" in budget_table and caveat not in budget_table


@pytest.mark.parametrize("where", ["a run", "a sweep", "the runs' folder", "above the runs' folder"])
def test_report_refuses_an_out_folder_that_holds_a_run_a_sweep_or_the_runs(tmp_path, capsys, where):
    root = tmp_path / "runs"
    run = fake_run(root / "mr" / "seed0")
    (tmp_path / "sweep").mkdir()
    (tmp_path / "sweep" / "sweep.json").write_text("{}")
    out, held = {"a run": (run, "config.json"), "a sweep": (tmp_path / "sweep", "sweep.json"),
                 "the runs' folder": (root, None), "above the runs' folder": (tmp_path, None)}[where]
    before = sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*"))
    assert main(["report", str(root), "--out", str(out)]) == 2
    expected = (f"--out {out} holds {held} (a run's, sweep's or probe's folder); write the report into another folder"
                if held else f"--out {out} holds {root}, whose runs the report reads; write it into another folder")
    assert capsys.readouterr().err == f"clarify: error: {expected}\n"
    assert sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*")) == before


def test_report_refuses_a_folder_without_runs(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(ClarifyError, match="no run directories found"):
        collect_runs(tmp_path / "empty")
    with pytest.raises(ClarifyError, match="not a directory"):
        collect_runs(tmp_path / "nope")


def test_a_finished_run_without_a_value_is_not_a_zero(tmp_path):
    run = fake_run(tmp_path / "r0", method="mr", score=0.0)
    summary = json.loads((run / "summary.json").read_text())
    summary["policy"]["last5_mean"] = None  # a run that trained no policy (iql.num_updates=0)
    (run / "summary.json").write_text(json.dumps(summary))
    fake_run(tmp_path / "r1", method="oprl", score=0.0)
    table = write_report(tmp_path).tables[0].markdown()
    assert row(table, "mr") == ["n/a (1 finished without a value)"]
    assert row(table, "oprl") == ["0.00"]  # the only value: nothing to rank it against


def test_runs_of_the_same_seed_are_never_dropped_silently(tmp_path, capsys):
    """The same grid run twice under one parent (other data): every run is shown or named, and mixed data flagged."""
    for grid, data, scores in (("first", "sha-a", (10.0, 20.0)), ("second", "sha-b", (70.0, 90.0))):
        for seed, score in enumerate(scores):
            run = fake_run(tmp_path / grid / f"mr-{seed}", method="mr", seed=seed, score=score)
            config = json.loads((run / "config.json").read_text())
            (run / "config.json").write_text(json.dumps(config | {"dataset_sha256": data}))
    assert main(["report", str(tmp_path)]) == 0
    captured = capsys.readouterr()
    table1 = captured.out.split("### Table 3")[0]
    # the first grid's seeds, flagged as mixed data
    assert row(table1, "mr") == ["15.00 ± 5.00 [-48.53, 78.53] (2 datasets)"]
    for seed in (0, 1):
        dropped, kept = tmp_path / "second" / f"mr-{seed}", tmp_path / "first" / f"mr-{seed}"
        line = (f"left out: `{dropped}` (finished, seed {seed} (a different dataset)): "
                f"the cell shows `{kept}` (finished) for that seed")
        assert f"- {line}" in table1
        assert captured.err.count(f"clarify: warning: {line}\n") == 1  # once, though Tables 1 and 3 both leave it out


def _edit(path: Path, change) -> None:
    payload = json.loads(path.read_text())
    change(payload)
    path.write_text(json.dumps(payload))


BAD_FILES = {
    "truncated summary": ("summary.json", lambda p: p.write_text(p.read_text()[:40]),
                          "summary.json: not valid JSON ("),
    "empty summary": ("summary.json", lambda p: p.write_text(""), "summary.json: not valid JSON ("),
    "policy null": ("summary.json", lambda p: _edit(p, lambda s: s.update(policy=None)),
                    "summary.json: field 'policy' must be an object, got null"),
    "string seed": ("summary.json", lambda p: _edit(p, lambda s: s.update(seed="0")),
                    "summary.json: field 'seed' must be an integer, got \"0\""),
    "string score": ("summary.json", lambda p: _edit(p, lambda s: s["policy"].update(last5_mean="55")),
                     "summary.json: field 'policy.last5_mean' must be a finite number or null, got \"55\""),
    "missing labels": ("summary.json", lambda p: _edit(p, lambda s: s.pop("labels")),
                       "summary.json: missing field 'labels'"),
    "cost without rounds": ("summary.json", lambda p: _edit(p, lambda s: s.update(cost={"load_s": 1.0})),
                            "summary.json: missing field 'cost.rounds'"),
    "config seed string": ("config.json", lambda p: _edit(p, lambda c: c.update(seed="1")),
                           "config.json: field 'seed' must be an integer, got \"1\""),
    "config a list": ("config.json", lambda p: p.write_text("[1]"),
                      "config.json: not valid JSON (expected an object, found a list)"),
    "error.json without error": ("error.json", lambda p: p.write_text('{"cell": {}}'),
                                 "error.json: missing field 'error'"),
}


@pytest.mark.parametrize("case", list(BAD_FILES))
def test_a_run_file_of_the_wrong_shape_is_one_line_naming_file_and_field(tmp_path, capsys, case):
    name, spoil, message = BAD_FILES[case]
    fake_run(tmp_path / "good", method="mr", score=40.0)
    bad = fake_run(tmp_path / "bad", method="oprl", seed=1, status="failed" if name == "error.json" else "finished")
    spoil(bad / name)
    assert main(["report", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"clarify: error: {bad / message}") and err.count("\n") == 1
    assert not (tmp_path / "report").exists()


@pytest.mark.parametrize(("change", "message"), [
    (lambda s: s.update(cells="notalist"), "sweep.json: field 'cells' must be a list, got \"notalist\""),
    (lambda s: s["cells"].__setitem__(1, 7), "sweep.json: cells[1]: expected an object, found a number"),
    (lambda s: s["cells"][0].update(seed="0"), "sweep.json: cells[0]: field 'seed' must be an integer, got \"0\""),
    (lambda s: s["blocks"][0].update(seeds=3), "sweep.json: blocks[0]: field 'seeds' must be a list, got 3"),
    (lambda s: s.pop("format"), "sweep.json: missing field 'format'"),
])
def test_a_sweep_file_of_the_wrong_shape_is_one_line_for_report_and_sweep(tmp_path, capsys, change, message):
    grid = build_grid(tasks="dial-turn", methods="mr", seeds="0,1", skip_rates="0.5", profile="smoke")
    check_or_write_sweep_file(tmp_path, grid, ["test"])
    fake_run(tmp_path / "dial-turn/mr/eps0.5/seed0", method="mr", seed=0)
    _edit(tmp_path / "sweep.json", change)
    before = (tmp_path / "sweep.json").read_text()
    sweep = ["sweep", "--tasks", "dial-turn", "--methods", "mr", "--seeds", "0,1", "--skip-rates", "0.5",
             "--profile", "smoke", "--out", str(tmp_path)]
    for argv in (["report", str(tmp_path)], [*sweep, "--dry-run"], sweep, [*sweep, "--extend"]):
        assert main(argv) == 2, argv
        assert capsys.readouterr().err == f"clarify: error: {tmp_path / message}\n", argv
    assert (tmp_path / "sweep.json").read_text() == before and not (tmp_path / "report").exists()


def _cost(load=1.0, selection=2.0, encoder=0.0, updates=10.0, evaluation=4.0, resumed=False) -> dict:
    """summary.json["cost"] as the pipeline writes it."""
    rounds = {"selection_s": selection, "teacher_s": 0.5, "encoder_s": encoder, "reward_s": 3.0,
              "diagnostics_s": 1.0, "checkpoints_s": 0.1, "closed": 2}
    policy = {"compile_s": 0.0, "updates_s": updates, "evaluation_s": evaluation, "checkpoints_s": 0.2}
    parts = load + sum(v for k, v in rounds.items() if k != "closed") + 0.25 + sum(policy.values())
    return {"load_s": load, "rounds": rounds, "relabel_s": 0.25, "policy": policy, "other_s": 0.05,
            "total_s": parts + 0.05, "resumed": resumed}


def test_the_cost_table_shows_mean_seconds_per_section_and_n_a_without_a_breakdown(tmp_path, capsys):
    for seed, (updates, evaluation) in enumerate([(10.0, 4.0), (20.0, 6.0)]):
        run = fake_run(tmp_path / f"mr-{seed}", method="mr", seed=seed)
        _edit(run / "summary.json", lambda s: s.update(cost=_cost(updates=updates, evaluation=evaluation)))
        run = fake_run(tmp_path / f"clarify-{seed}", method="clarify", seed=seed)
        _edit(run / "summary.json", lambda s: s.update(cost=_cost(encoder=30.0, resumed=seed == 1)))
    fake_run(tmp_path / "oprl-0", method="oprl")  # a summary from before the breakdown
    fake_run(tmp_path / "clarify-2", method="clarify", seed=2, status="unfinished")
    assert main(["report", str(tmp_path)]) == 0
    markdown = capsys.readouterr().out.split("### Cost per run (seconds)")[1].split("###")[0]
    header = [c.strip() for c in markdown.strip().splitlines()[0].strip("|").split("|")]
    assert header == ["Task", "Method", "Skip rate", "Labels", "Seeds", "Matmul", "Load", "Selection", "Teacher",
                      "Encoder", "Reward", "Diagnostics", "Relabel", "Compile", "Updates", "Evaluation", "Total"]
    # Load 1, selection 2, teacher 0.5, encoder, reward 3, diagnostics 1, relabel 0.25, compile 0, updates, evaluation
    assert row(markdown, "mr") == ["0.5", "100", "2/2", "-", "1.00", "2.00", "0.50", "0.00", "3.00", "1.00", "0.25",
                                   "0.00", "15.0", "5.00", "28.1"]  # total: (22.1 + 34.1) / 2
    assert row(markdown, "clarify")[2:6] == ["2/3 (1 resumed)", "-", "1.00", "2.00"]  # seed 2 has not finished
    assert row(markdown, "clarify")[7] == "30.0"
    assert row(markdown, "oprl")[2:] == ["0/1", "-", *["n/a"] * 11]
    with open(tmp_path / "report" / "cost.csv") as f:
        csv_rows = {(r["row"], r["column"]): r for r in csv.DictReader(f)}
    updates = csv_rows[("mr ε=0.5", "policy.updates_s")]
    assert (float(updates["mean"]), float(updates["std"]), updates["seeds_finished"]) == (15.0, 5.0, "2")
    assert csv_rows[("oprl ε=0.5", "total_s")]["status"] == "n/a" and csv_rows[("oprl ε=0.5", "total_s")]["mean"] == ""


def test_a_cell_whose_seeds_ran_different_matmul_precisions_says_so(tmp_path, capsys):
    precisions = [{"policy_matmul": "float32", "encoder_matmul": None}] * 2 + [{"policy_matmul": "bfloat16"}]
    for seed, precision in enumerate(precisions):
        run = fake_run(tmp_path / f"lire-{seed}", method="lire", seed=seed, score=50.0 + seed)
        _edit(run / "summary.json", lambda s, p=precision: s.update(precision=p))
        run = fake_run(tmp_path / f"mr-{seed}", method="mr", seed=seed, score=20.0 + seed)
        _edit(run / "summary.json", lambda s: s.update(precision={"policy_matmul": "float32"}))
    assert main(["report", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    table1 = out.split("### Table 1")[1].split("###")[0]
    assert "[48.52, 53.48] (2 precisions)" in row(table1, "lire")[0]
    assert "precisions" not in row(table1, "mr")[0]
    assert "N precisions: the cell's seeds ran their hidden-layer matmuls in different dtypes" in table1
    cost = out.split("### Cost per run (seconds)")[1].split("###")[0]
    assert row(cost, "lire")[3] == "bfloat16 ×1, float32 ×2"
    assert row(cost, "mr")[3] == "float32"


def test_the_claims_table_says_which_differences_the_seeds_resolve(tmp_path):
    from scipy import stats

    results = tmp_path / "results"
    scores = {"clarify": [70.0, 90.0, 80.0], "mr": [10.0, 20.0, 30.0], "oprl": [85.0, 95.0, 75.0],
              "lire": [60.0, 70.0, 65.0]}
    for method, values in scores.items():
        for seed, score in enumerate(values):
            fake_run(results / f"{method}-{seed}", method=method, seed=seed, score=score)
            if method in ("clarify", "mr"):  # hammer: one seed each, nothing to resolve
                fake_run(results / f"hammer-{method}-{seed}", task="hammer", method=method, seed=0, score=score)
    fake_run(results / "variant-0", method="clarify", seed=0, score=100.0,
             settings={"selection": {"after_accept": "weighted"}})  # a variant is not the method's row
    report = write_report(results, paper=True)
    claims = next(t for t in report.tables if t.name == "claims")
    lines = {tuple(c.strip() for c in line.strip("|").split("|")[:3]): line for line in claims.markdown().splitlines()}
    welch_mr = stats.ttest_ind(scores["clarify"], scores["mr"], equal_var=False)
    low, high = welch_mr.confidence_interval(0.95)
    assert lines[("0.5", "dial-turn", "MR")] == (
        f"| 0.5 | dial-turn | MR | 80.00 (3) | 20.00 (3) | +60.00 [{low:+.2f}, {high:+.2f}] | {welch_mr.pvalue:.3f} "
        "| CLARIFY better | +63.04 |")  # the paper: 77.50 - 14.46
    assert welch_mr.pvalue < 0.05
    best = lines[("0.5", "dial-turn", "best baseline (oprl)")]  # oprl's 85 beats lire's 65
    assert "| 80.00 (3) | 85.00 (3) | -5.00 [" in best and best.endswith("| not resolved | +20.17 |")
    hammer = [line for line in claims.markdown().splitlines() if "| hammer |" in line]  # mr is its only baseline
    assert hammer == ["| 0.5 | hammer | MR, the best baseline | 70.00 (1) | 10.00 (1) | +60.00 | - | too few seeds "
                      "| +26.61 |"]  # seed 0 is the first run found of each
    with open(results / "report" / "claims.csv") as f:
        rows = list(csv.DictReader(f))
    dial_mr = next(r for r in rows if r["task"] == "dial-turn" and r["against"] == "mr")
    assert (float(dial_mr["difference"]), dial_mr["verdict"], int(dial_mr["clarify_seeds"])) == (
        60.0, "CLARIFY better", 3)


def test_answered_and_reward_tables_show_each_method_and_variant_with_labels(tmp_path):
    results = tmp_path / "results"
    for seed, (clarity, accuracy) in enumerate([(0.7, 0.95), (0.8, 0.97)]):
        run = fake_run(results / f"clarify-{seed}", method="clarify", seed=seed, clarity=clarity)
        summary = json.loads((run / "summary.json").read_text())
        summary["reward"]["pair_accuracy"] = accuracy
        (run / "summary.json").write_text(json.dumps(summary))
    fake_run(results / "weighted-0", method="clarify", seed=0, clarity=0.6,
             settings={"selection": {"after_accept": "weighted"}})
    fake_run(results / "iql-gt-0", method="iql-gt", seed=0)  # no labels, no reward model: in neither table
    oppo = fake_run(results / "oppo-0", method="oppo", seed=0, clarity=0.4)
    summary = json.loads((oppo / "summary.json").read_text())
    summary["reward"] = {"pair_accuracy": None, "return_spearman": None}  # as OPPO's runs write it
    (oppo / "summary.json").write_text(json.dumps(summary))
    report = write_report(results)
    answered = next(t for t in report.tables if t.name == "answered").markdown()
    reward = next(t for t in report.tables if t.name == "reward").markdown()
    # fake_run answers int(100 x clarity) of the smoke profile's 100 labels
    assert row(answered, "clarify")[0].startswith("**75.0 ± 5.0 [")
    assert row(answered, "clarify (after_accept=weighted)")[0] == "_60.0 (1/2 seeds)_"
    assert row(answered, "oppo")[0] == "40.0 (1/2 seeds)"
    assert row(reward, "clarify")[0].startswith("**96.0% ± 1.0% [")
    assert row(reward, "clarify (after_accept=weighted)")[0] == "_90.0% (1/2 seeds)_"
    assert "| oppo |" not in reward and "| iql-gt |" not in answered and "| iql-gt |" not in reward
    assert (results / "report" / "reward.csv").is_file() and (results / "report" / "answered.csv").is_file()


def test_welch_against_a_set_without_spread_is_computed_without_a_precision_warning():
    """Two seeds with the same clarity (every pair MR's, PT's and OPPO's teachers share) are exact: the
    report must not print scipy's catastrophic-cancellation warning, and the test rests on the other set."""
    from scipy import stats

    from clarify.report.stats import welch

    spread, constant = [0.659, 0.747], [0.5, 0.5]
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        p_value, low, high = welch(spread, constant)
    half_width = stats.t.ppf(0.975, 1) * stats.sem(spread)
    assert p_value == pytest.approx(stats.ttest_1samp(spread, 0.5).pvalue)
    assert (low, high) == pytest.approx((0.703 - 0.5 - half_width, 0.703 - 0.5 + half_width))


def test_a_method_keeps_its_colour_in_every_panel_whichever_methods_a_task_lacks():
    from clarify.report.figures import line_colours
    from clarify.report.records import RunRecord

    def record(task: str, method: str, variant: str = "") -> RunRecord:
        return RunRecord(Path(f"{task}-{method}"), "finished", task, method, 0, 0.5, 100, "smoke", {},
                         variant=variant)

    runs = [record("hammer", "iql-gt"), record("hammer", "mr"), record("hammer", "clarify"),
            record("hammer", "clarify", "after_accept=weighted"), record("dial-turn", "mr"),
            record("dial-turn", "clarify")]
    colours = line_colours(runs)
    assert list(colours) == [("iql-gt", ""), ("mr", ""), ("clarify", ""), ("clarify", "after_accept=weighted")]
    # one mapping for every panel: dial-turn's mr and clarify draw in hammer's C1 and C2, not in C0 and C1
    assert [colours[("mr", "")], colours[("clarify", "")]] == ["C1", "C2"]
    assert len(set(colours.values())) == 4
