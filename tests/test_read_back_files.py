"""Every file the project reads back, spoilt (truncated, emptied, wrong types, extra or missing keys), fed to
every command that reads it: exit 2 with one line naming the file, never a traceback or a silently different
result; or, where the project tolerates a spoilt file on purpose, exactly that (issue 20, Done when).

The directories are built once per module (one smoke run, one human run, one hand-made sweep) and copied
for each case."""

from __future__ import annotations

import json
import shutil
import sqlite3
import warnings
from pathlib import Path

import numpy as np
import pytest

from clarify.cli import main
from clarify.configs import resolve
from clarify.data import save_dataset
from clarify.errors import ClarifyError
from clarify.feedback import load_labels
from clarify.runs import CONFIG_SCHEMA, SUMMARY_SCHEMA
from clarify.sweep import SWEEP_SCHEMA, build_grid, check_or_write_sweep_file
from conftest import synthetic_dataset
from test_label_app import free_port
from test_report import fake_run

H, M, BUDGET = 10, 3, 6
RUN_OPTIONS = {"task": "dial-turn", "method": "mr", "feedback": BUDGET, "query_batch": M, "segment_length": H}


def fake_video(start: int, out: Path) -> None:
    out.write_bytes(b"mp4 of segment %d" % start)


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    """dial.h5; finished/run (clarify train), unfinished/run (one round, then a kill), human/run (a person's
    run, one answer given), sweep/ (a one-cell sweep with its cell finished and cells.jsonl)."""
    from clarify.label_app.service import run_session
    from clarify.pipeline import Run

    root = tmp_path_factory.mktemp("base")
    ds = synthetic_dataset(episodes=4, length=200, seed=1)
    n = len(ds)
    ds.qpos, ds.qvel, ds.variation = np.zeros((n, 10)), np.zeros((n, 10)), np.zeros(n, np.int16)
    dataset = save_dataset(ds, root / "dial.h5")
    config = resolve("smoke", RUN_OPTIONS)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        Run(config, dataset, root / "finished" / "run", progress=False, profile="smoke").execute()
        run = Run(config, dataset, root / "unfinished" / "run", progress=False, profile="smoke")
        with run.dir.lock():
            run.open()
            run.answer(run.scripted_teacher.label(run.pending()))
            run._writer.close()
        with run_session(root / "human" / "run", config, dataset, "smoke", renderer=fake_video,
                         log=lambda line: None) as session:
            session.wait_idle(60)
            query = session._open.queries[0]
            session.answer("ann", session._open.id, query.id, query.start0, query.start1, "right", 1.0)
    grid = build_grid(tasks="dial-turn", methods="mr", seeds="0", skip_rates="0.5", profile="smoke")
    (root / "sweep").mkdir()
    check_or_write_sweep_file(root / "sweep", grid, ["test"])
    fake_run(root / "sweep" / grid.cells[0].path, method="mr", seed=0)
    # The cell's summary carries every optional object a real run writes, so each nested field can be spoilt.
    fake_summary = root / "sweep" / grid.cells[0].path / "summary.json"
    real = json.loads((root / "finished" / "run" / "summary.json").read_text())
    fake_summary.write_text(json.dumps(json.loads(fake_summary.read_text()) | {"cost": real["cost"]}))
    (root / "sweep" / "cells.jsonl").write_text(
        '{"time": "t", "cell": "seed0", "status": "submitted"}\n{"time": "t", "cell": "seed0", "status": "finished"}\n')
    return root


def copy_of(base: Path, tmp_path: Path, which: str) -> Path:
    shutil.copytree(base / which, tmp_path / which)
    return tmp_path / which


# -- the commands ------------------------------------------------------------------------------------
def report(folder: Path) -> list[str]:
    return ["report", str(folder)]


def train(run_dir: Path, dataset: Path) -> list[str]:
    options = [x for k, v in RUN_OPTIONS.items() for x in (f"--{k}", str(v))]
    return ["train", *options, "--dataset", str(dataset), "--out", str(run_dir), "--profile", "smoke"]


def sweep(folder: Path, *extra: str) -> list[str]:
    return ["sweep", "--tasks", "dial-turn", "--methods", "mr", "--seeds", "0", "--skip-rates", "0.5",
            "--profile", "smoke", "--out", str(folder), *extra]


@pytest.fixture
def quiet_server(monkeypatch):
    """`label serve` without a web server or a renderer: it returns once the session has started."""
    from clarify.label_app import service

    started = []
    monkeypatch.setattr(service, "_uvicorn", lambda *args, **kwargs: started.append(True))
    monkeypatch.setattr(service, "check_renderable", lambda *args: None)
    monkeypatch.setattr(service, "DatasetRenderer", lambda *args: fake_video)
    return started


def outcome(argv: list[str], capsys) -> tuple[int, str, str]:
    capsys.readouterr()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        code = main(argv)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def assert_one_line_naming(result: tuple[int, str, str], path: Path) -> None:
    code, out, err = result
    assert code == 2, (out, err)
    assert err.startswith(f"clarify: error: {path}") and err.count("\n") == 1, err
    assert "Traceback" not in out + err


# -- how a file is spoilt -------------------------------------------------------------------------------
def _wrong(kinds: str):
    """A JSON value of none of ``kinds`` (``str|null``)."""
    from clarify.runs import _KINDS

    return next(v for v in ([], "x", 1.5, {}, True) if not any(_KINDS[k](v) for k in kinds.split("|")))


def json_spoilers(schema: dict) -> dict:
    """Truncated, emptied, not an object, each field of ``schema`` of the wrong type, each required one missing."""
    cases = {
        "truncated": lambda p: p.write_text(p.read_text()[: len(p.read_text()) // 2]),
        "emptied": lambda p: p.write_text(""),
        "a list": lambda p: p.write_text("[]"),
    }
    for dotted, kinds in schema.items():
        field = dotted.rstrip("?")
        cases[f"{field} of the wrong type"] = lambda p, f=field, k=kinds: _edit(
            p, f, lambda node, key: node.__setitem__(key, _wrong(k)))
        if not dotted.endswith("?"):
            cases[f"{field} missing"] = lambda p, f=field: _edit(p, f, lambda node, key: node.pop(key))
    return cases


def _edit(path: Path, dotted: str, change) -> None:
    payload = json.loads(path.read_text())
    *parents, key = dotted.split(".")
    node = payload
    for parent in parents:
        node = node.setdefault(parent, {})
    change(node, key)
    path.write_text(json.dumps(payload))


def with_extra_key(path: Path) -> None:
    payload = json.loads(path.read_text())
    payload["written_by_a_later_version"] = {"anything": [1, 2]}
    path.write_text(json.dumps(payload))


# -- summary.json, config.json: report, train, sweep ----------------------------------------------------
@pytest.mark.parametrize("case", list(json_spoilers(SUMMARY_SCHEMA)))
def test_a_spoilt_summary_is_one_line_for_report_and_train_and_a_failed_cell_for_sweep(base, tmp_path, capsys,
                                                                                       case):
    spoil = json_spoilers(SUMMARY_SCHEMA)[case]
    finished = copy_of(base, tmp_path, "finished")
    summary = finished / "run" / "summary.json"
    spoil(summary)
    assert_one_line_naming(outcome(report(finished), capsys), summary)
    assert_one_line_naming(outcome(train(finished / "run", base / "dial.h5"), capsys), summary)
    folder = copy_of(base, tmp_path, "sweep")
    summary = next(folder.rglob("summary.json"))
    spoil(summary)
    assert_one_line_naming(outcome(report(folder), capsys), summary)
    code, out, err = outcome(sweep(folder), capsys)  # documented: the cell fails with the line, exit 1
    assert code == 1 and f"failed dial-turn/mr/eps0.5/seed0: {summary}" in out and "Traceback" not in out + err


@pytest.mark.parametrize("case", list(json_spoilers(CONFIG_SCHEMA)))
def test_a_spoilt_config_is_one_line_for_report_train_and_label_commands(base, tmp_path, capsys, quiet_server,
                                                                         case):
    spoil = json_spoilers(CONFIG_SCHEMA)[case]
    finished = copy_of(base, tmp_path, "finished")
    spoil(finished / "run" / "config.json")
    config = finished / "run" / "config.json"
    assert_one_line_naming(outcome(report(finished), capsys), config)
    assert_one_line_naming(outcome(train(finished / "run", base / "dial.h5"), capsys), config)
    human = copy_of(base, tmp_path, "human")
    spoil(human / "run" / "config.json")
    serve = ["label", "serve", "--run", str(human / "run"), "--port", str(free_port())]
    for argv in (serve, ["label", "train", str(human / "run")]):
        assert_one_line_naming(outcome(argv, capsys), human / "run" / "config.json")
    assert not quiet_server
    folder = copy_of(base, tmp_path, "sweep")
    cell_config = next(folder.rglob("config.json"))
    spoil(cell_config)
    code, out, err = outcome(sweep(folder), capsys)
    assert code == 1 and f"failed dial-turn/mr/eps0.5/seed0: {cell_config}" in out and "Traceback" not in out + err


def test_extra_keys_in_a_summary_change_nothing_and_in_a_config_name_another_run(base, tmp_path, capsys):
    finished = copy_of(base, tmp_path, "finished")
    intact = outcome(report(finished), capsys)
    assert intact[0] == 0
    shutil.rmtree(finished / "report")
    with_extra_key(finished / "run" / "summary.json")
    assert outcome(report(finished), capsys) == intact  # a later version's field: the same table
    assert outcome(train(finished / "run", base / "dial.h5"), capsys)[0] == 0
    with_extra_key(finished / "run" / "config.json")
    code, out, err = outcome(train(finished / "run", base / "dial.h5"), capsys)
    assert code == 2 and err == (f"clarify: error: {finished / 'run'} holds a run with a different config (differs "
                                 "in: written_by_a_later_version); use another --out or the same options\n")


# -- sweep.json: report, sweep, sweep --dry-run -----------------------------------------------------------
@pytest.mark.parametrize("case", list(json_spoilers(SWEEP_SCHEMA)))
def test_a_spoilt_sweep_file_is_one_line_for_report_and_sweep(base, tmp_path, capsys, case):
    folder = copy_of(base, tmp_path, "sweep")
    json_spoilers(SWEEP_SCHEMA)[case](folder / "sweep.json")
    before = (folder / "sweep.json").read_bytes()
    for argv in (report(folder), sweep(folder, "--dry-run"), sweep(folder)):
        assert_one_line_naming(outcome(argv, capsys), folder / "sweep.json")
    assert (folder / "sweep.json").read_bytes() == before


def test_cells_log_is_never_read_back_and_a_cut_line_is_ended_before_the_next(base, tmp_path, capsys):
    folder = copy_of(base, tmp_path, "sweep")
    intact = outcome(report(folder), capsys)
    shutil.rmtree(folder / "report")
    log = folder / "cells.jsonl"
    for spoilt in (b"", b'{"time": "t", "cell": 7, "status"', b'[1, 2]\n{"status": null}\n{"ce'):
        log.write_bytes(spoilt)
        assert outcome(report(folder), capsys) == intact
        shutil.rmtree(folder / "report")
        assert outcome(sweep(folder, "--dry-run"), capsys)[0] == 0
        code, out, err = outcome(sweep(folder), capsys)
        assert code == 0 and "0 run, 1 already finished, 0 failed" in out
        lines = log.read_bytes().split(b"\n")
        assert lines[:-1][-1].startswith(b'{"time": ') and json.loads(lines[-2])["status"] == "skipped"
        assert lines[-1] == b"" and (not spoilt or spoilt.endswith(b"\n") or lines[-3] == spoilt.split(b"\n")[-1])


# -- metrics.jsonl: report, train (finished and resumed) -----------------------------------------------
METRICS_SPOILERS = {
    "partial last line": lambda text: text + '{"event": "eval", "step": 9',
    "emptied": lambda text: "",
    "a record of wrong types": lambda text: text + '{"event": "round", "round": "x", "labels_total": null}\n',
    "an eval of wrong types": lambda text: text + '{"event": "eval", "step": "9", "score": [1]}\n',
    "not an object": lambda text: text + "[1, 2]\n",
    "an event that is not a string": lambda text: text + '{"event": 5}\n',
    "a record without keys": lambda text: text + "{}\n",
    "extra keys": lambda text: text + '{"event": "eval", "step": 1, "score": 0.5, "later": 1}\n',
}


@pytest.mark.parametrize("case", list(METRICS_SPOILERS))
def test_a_spoilt_metrics_log_changes_no_table_and_no_finished_summary(base, tmp_path, capsys, case):
    finished = copy_of(base, tmp_path, "finished")
    intact_report = outcome(report(finished), capsys)
    intact_train = outcome(train(finished / "run", base / "dial.h5"), capsys)
    shutil.rmtree(finished / "report")
    metrics = finished / "run" / "metrics.jsonl"
    metrics.write_text(METRICS_SPOILERS[case](metrics.read_text()))
    # The tables come from summary.json; a figure drawn from the log may be left out (an emptied log).
    assert tables(outcome(report(finished), capsys)) == tables(intact_report)
    assert outcome(train(finished / "run", base / "dial.h5"), capsys) == intact_train


def tables(result: tuple[int, str, str]) -> tuple[int, list[str], str]:
    code, out, err = result
    return code, [line for line in out.splitlines() if "/figures/" not in line], err


@pytest.mark.parametrize("case, warning", [
    ("partial last line", "ignored a partial last line"),
    ("a record of wrong types", "ignored 1 malformed line(s)"),
    ("an eval of wrong types", "ignored 1 malformed line(s)"),
])
def test_a_resumed_run_drops_a_partial_or_malformed_record_with_one_warning(base, tmp_path, capsys, case, warning):
    unfinished = copy_of(base, tmp_path, "unfinished")
    metrics = unfinished / "run" / "metrics.jsonl"
    metrics.write_text(METRICS_SPOILERS[case](metrics.read_text()))
    capsys.readouterr()
    with pytest.warns(UserWarning) as caught:
        assert main(train(unfinished / "run", base / "dial.h5")) == 0
    assert [str(w.message) for w in caught if str(metrics) in str(w.message)] == [f"{metrics}: {warning}"]
    records = [json.loads(line) for line in metrics.read_text().splitlines()]  # every line whole JSON again
    assert sum(r["event"] == "finished" for r in records) == 1


# -- labels.npz: written, never read back by a command; one reader checks it ----------------------------
def _npz(path: Path, **changes) -> None:
    arrays = load_labels(path)
    arrays.update(changes)
    np.savez(path, **{k: v for k, v in arrays.items() if v is not None})


LABELS_SPOILERS = {
    "truncated": (lambda p: p.write_bytes(p.read_bytes()[:100]), "not a valid labels.npz"),
    "emptied": (lambda p: p.write_bytes(b""), "not a valid labels.npz"),
    "a single array": (lambda p: np.save(open(p, "wb"), np.zeros(3)), "not a labels.npz archive"),
    "label as float": (lambda p: _npz(p, label=np.zeros(BUDGET)), "array 'label' must be one-dimensional int8"),
    "start0 as int32": (lambda p: _npz(p, start0=np.zeros(BUDGET, np.int32)), "array 'start0' must be"),
    "round 2-d": (lambda p: _npz(p, round=np.zeros((BUDGET, 1), np.int32)), "array 'round' must be one-dimensional"),
    "a label outside 0..3": (lambda p: _npz(p, label=np.full(BUDGET, 4, np.int8)), "label 4 at index 0 is not one"),
    "unequal lengths": (lambda p: _npz(p, start1=np.zeros(1, np.int64)), "arrays of different lengths"),
    "negative start": (lambda p: _npz(p, start0=np.full(BUDGET, -1, np.int64)), "array 'start0' holds a negative"),
    "round missing": (lambda p: _npz(p, round=None), "holds arrays label, start0, start1, expected"),
    "an extra array": (lambda p: _npz(p, extra=np.zeros(2)), "holds arrays extra, label, round, start0, start1"),
    "pickled objects": (lambda p: _npz(p, label=np.array([{"a": 1}] * BUDGET, dtype=object)),
                        "not a valid labels.npz"),
}


@pytest.mark.parametrize("case", list(LABELS_SPOILERS))
def test_a_spoilt_labels_file_is_one_line_from_its_reader_and_changes_no_command(base, tmp_path, capsys, case):
    spoil, message = LABELS_SPOILERS[case]
    finished = copy_of(base, tmp_path, "finished")
    intact_report = outcome(report(finished), capsys)
    intact_train = outcome(train(finished / "run", base / "dial.h5"), capsys)
    shutil.rmtree(finished / "report")
    labels = finished / "run" / "labels.npz"
    spoil(labels)
    with pytest.raises(ClarifyError) as caught:
        load_labels(labels)
    assert str(caught.value).startswith(f"{labels}: {message}") and "\n" not in str(caught.value)
    assert outcome(report(finished), capsys) == intact_report
    assert outcome(train(finished / "run", base / "dial.h5"), capsys) == intact_train


def test_labels_file_of_a_run_reads_back_through_the_checker(base):
    arrays = load_labels(base / "finished" / "run" / "labels.npz")
    assert {k: (v.dtype.name, len(v)) for k, v in arrays.items()} == {
        "start0": ("int64", BUDGET), "start1": ("int64", BUDGET), "label": ("int8", BUDGET), "round": ("int32", BUDGET)}


def test_a_resumed_run_rewrites_a_spoilt_labels_file_from_its_checkpoint(base, tmp_path, capsys):
    unfinished = copy_of(base, tmp_path, "unfinished")
    (unfinished / "run" / "labels.npz").write_bytes(b"")
    assert outcome(train(unfinished / "run", base / "dial.h5"), capsys)[0] == 0
    assert len(load_labels(unfinished / "run" / "labels.npz")["label"]) == BUDGET


# -- labels.sqlite: report, label export / serve / train ----------------------------------------------------
def _sql(*statements: str):
    def spoil(path: Path) -> None:
        db = sqlite3.connect(path)
        for statement in statements:
            db.execute(statement)
        db.commit()
        db.close()

    return spoil


SQLITE_SPOILERS = {
    "truncated": lambda p: p.write_bytes(p.read_bytes()[:3000]),
    "emptied": lambda p: p.write_bytes(b""),
    "not a database": lambda p: p.write_text("hello"),
    "a text label": _sql("UPDATE answers SET label = 'x'"),
    "a label that is not its answer's": _sql("UPDATE answers SET label = 0"),
    "a text segment start": _sql("UPDATE queries SET start0 = 'a'"),
    "a negative round": _sql("UPDATE batches SET round = -1"),
    "a binary labeler": _sql("UPDATE answers SET labeler = x'ff00'"),
    "an answer to no query": _sql("PRAGMA foreign_keys = OFF", "UPDATE answers SET query = 999"),
    "a table missing": _sql("DROP TABLE submissions"),
    "a column missing": _sql("ALTER TABLE answers DROP COLUMN seconds"),
    "the schema record missing": _sql("DELETE FROM meta WHERE key = 'schema'"),
}


@pytest.mark.parametrize("case", list(SQLITE_SPOILERS))
def test_a_spoilt_label_database_is_one_line_for_report_and_every_label_command(base, tmp_path, capsys,
                                                                                quiet_server, case):
    human = copy_of(base, tmp_path, "human")
    database = human / "run" / "labels.sqlite"
    SQLITE_SPOILERS[case](database)
    before = database.read_bytes(), (human / "run" / "labels.npz").read_bytes()
    for argv in (report(human), ["label", "export", str(human / "run")], ["label", "train", str(human / "run")],
                 ["label", "serve", "--run", str(human / "run"), "--port", str(free_port())]):
        assert_one_line_naming(outcome(argv, capsys), database)
    assert (database.read_bytes(), (human / "run" / "labels.npz").read_bytes()) == before
    assert not quiet_server


def test_extra_columns_and_records_in_the_label_database_change_nothing(base, tmp_path, capsys, quiet_server):
    human = copy_of(base, tmp_path, "human")
    intact = [outcome(argv, capsys) for argv in (report(human), ["label", "export", str(human / "run")])]
    shutil.rmtree(human / "report")
    _sql("ALTER TABLE answers ADD COLUMN note TEXT", "INSERT INTO meta (key, value) VALUES ('later', 'x')")(
        human / "run" / "labels.sqlite")
    assert [outcome(argv, capsys) for argv in (report(human), ["label", "export", str(human / "run")])] == intact
    serve = ["label", "serve", "--run", str(human / "run"), "--port", str(free_port())]
    assert outcome(serve, capsys)[0] == 0 and quiet_server
