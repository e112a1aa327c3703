"""Run directories and file writing: atomic writes, safe checkpoint loading, locks, metrics, configs."""

from __future__ import annotations

import errno
import hashlib
import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from clarify import runs
from clarify.errors import ClarifyError
from clarify.runs import (
    LockHeld,
    RunDir,
    RunLock,
    atomic_write,
    check_writable,
    config_diff,
    exclusive_lock,
    file_digest,
    load_torch,
    save_npz,
    save_torch,
    write_json,
)


def one_line(error: pytest.ExceptionInfo, *parts: str) -> str:
    """The error's message, asserted to be one line containing every part."""
    message = str(error.value)
    assert "\n" not in message and message.strip() == message, message
    for part in parts:
        assert part in message, message
    return message


def listing(root: Path) -> list[str]:
    """Every file and folder under root (hidden ones included), relative, sorted."""
    return sorted(str(p.relative_to(root)) for p in root.rglob("*"))


def no_temp_files(root: Path) -> None:
    leftovers = [name for name in listing(root) if ".tmp" in name or "write-probe" in name]
    assert not leftovers, leftovers


def run_python(code: str, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)], check=False, capture_output=True, text=True, **kwargs
    )


def test_importing_runs_loads_no_torch():
    result = run_python("import clarify.runs, sys; assert 'torch' not in sys.modules, 'torch imported'")
    assert result.returncode == 0, result.stderr


# -- atomic_write ----------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["labels.npz", "loop.pt", "config.json", "data.h5", "NOSUFFIX"])
def test_atomic_write_temp_keeps_suffix_and_is_replaced(tmp_path, name):
    seen = []

    def write(tmp: Path) -> None:
        seen.append(tmp)
        tmp.write_text("new")

    target = tmp_path / name
    target.write_text("old")
    assert atomic_write(target, write) == target
    assert target.read_text() == "new"
    (tmp,) = seen
    assert tmp.parent == tmp_path and tmp.name.startswith(".") and tmp.name != target.name
    assert tmp.name.endswith(".tmp" + target.suffix)
    assert listing(tmp_path) == [name]


def test_atomic_write_other_exception_is_reraised_and_cleans_up(tmp_path):
    target = tmp_path / "x.json"
    target.write_text("old")

    def write(tmp: Path) -> None:
        tmp.write_text("half")
        raise ValueError("boom")

    with pytest.raises(ValueError, match="boom"):
        atomic_write(target, write)
    assert target.read_text() == "old"  # the previous version survives
    assert listing(tmp_path) == ["x.json"]


def test_atomic_write_cleans_up_on_keyboard_interrupt(tmp_path):
    def write(tmp: Path) -> None:
        tmp.write_text("half")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        atomic_write(tmp_path / "x.pt", write)
    assert listing(tmp_path) == []


def test_atomic_write_os_error_is_one_line_naming_the_target(tmp_path):
    def write(tmp: Path) -> None:
        tmp.write_bytes(b"partial")
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    with pytest.raises(ClarifyError) as error:
        atomic_write(tmp_path / "loop.pt", write)
    assert one_line(error, str(tmp_path / "loop.pt"), "No space left on device") == (
        f"{tmp_path / 'loop.pt'}: No space left on device"
    )
    assert listing(tmp_path) == []


@pytest.mark.parametrize("case", ["missing parent", "directory in the way", "parent is a file"])
def test_atomic_write_bad_target_is_one_line(tmp_path, case):
    if case == "missing parent":
        target = tmp_path / "nope" / "config.json"
    elif case == "directory in the way":
        target = tmp_path / "config.json"
        target.mkdir()
    else:
        (tmp_path / "file").write_text("")
        target = tmp_path / "file" / "config.json"
    before = listing(tmp_path)
    with pytest.raises(ClarifyError) as error:
        write_json(target, {"a": 1})
    one_line(error, str(target))
    assert listing(tmp_path) == before


def test_real_write_failures_leave_nothing(tmp_path):
    """A file-size limit makes every real writer hit an OS error mid-write (as a full disk would)."""
    code = f"""
        import resource, signal, sys
        import numpy as np, torch
        from clarify.runs import save_torch, save_npz, write_json
        from clarify.errors import ClarifyError
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (4096, 4096))
        root = {str(tmp_path)!r}
        for name, write in [
            ("loop.pt", lambda p: save_torch(p, {{"w": torch.zeros(100_000)}})),
            ("labels.npz", lambda p: save_npz(p, a=np.zeros(100_000))),
            ("summary.json", lambda p: write_json(p, {{"x": list(range(100_000))}})),
        ]:
            try:
                write(root + "/" + name)
            except ClarifyError as error:
                print(error)
            else:
                sys.exit(name + " did not fail")
    """
    result = run_python(code)
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    assert [line.split(": ", 1)[0] for line in lines] == [
        str(tmp_path / n) for n in ("loop.pt", "labels.npz", "summary.json")
    ]
    assert all(line.endswith(": File too large") for line in lines), lines
    assert listing(tmp_path) == []


def test_write_json_is_strict_json(tmp_path):
    path = write_json(
        tmp_path / "s.json",
        {"nan": math.nan, "inf": -math.inf, "np": np.float32(0.5), "arr": np.arange(3), "t": (1, 2), "p": tmp_path},
    )
    assert json.loads(path.read_text()) == {
        "nan": None,
        "inf": None,
        "np": 0.5,
        "arr": [0, 1, 2],
        "t": [1, 2],
        "p": str(tmp_path),
    }
    assert listing(tmp_path) == ["s.json"]


def test_save_npz_writes_exactly_the_target(tmp_path):
    save_npz(tmp_path / "labels.npz", start0=np.arange(4), label=np.array([0, 1, 2, 3], np.int8))
    assert listing(tmp_path) == ["labels.npz"]
    with np.load(tmp_path / "labels.npz") as data:
        assert data["label"].dtype == np.int8 and data["start0"].tolist() == [0, 1, 2, 3]


# -- checkpoints -----------------------------------------------------------------------------------


def test_checkpoint_round_trip_holds_rng_states(tmp_path):
    rng = np.random.default_rng(7)
    rng.random(3)
    generator = torch.Generator().manual_seed(3)
    state = {
        "round": 4,
        "buffer": {"label": torch.tensor([0, 2, 1], dtype=torch.int8)},
        "rngs": {"selection": rng.bit_generator.state, "torch": generator.get_state()},
        "curve": [(1000, 0.5), (2000, float("nan"))],
    }
    save_torch(tmp_path / "loop.pt", state)
    loaded = load_torch(tmp_path / "loop.pt")
    restored = np.random.default_rng(0)
    restored.bit_generator.state = loaded["rngs"]["selection"]
    assert restored.random(5).tolist() == rng.random(5).tolist()
    assert torch.equal(loaded["buffer"]["label"], state["buffer"]["label"])
    assert torch.equal(loaded["rngs"]["torch"], generator.get_state())
    assert loaded["round"] == 4 and loaded["curve"][0] == (1000, 0.5)
    assert listing(tmp_path) == ["loop.pt"]


class _RunsCommand:
    """Unpickling this object would run a shell command (the classic malicious checkpoint)."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


@pytest.mark.parametrize("zipfile", [True, False], ids=["zip", "legacy"])
def test_checkpoint_that_would_run_code_is_refused(tmp_path, zipfile):
    marker = tmp_path / "PWNED"
    path = tmp_path / "loop.pt"
    torch.save({"reward": _RunsCommand(marker)}, path, _use_new_zipfile_serialization=zipfile)
    with pytest.raises(ClarifyError) as error:
        load_torch(path)
    one_line(error, str(path), "not a valid checkpoint", "system")
    assert not marker.exists()


@pytest.mark.parametrize("content", ["truncated", "empty", "garbage"])
def test_corrupt_checkpoint_is_one_line(tmp_path, content):
    path = tmp_path / "loop.pt"
    save_torch(path, {"w": torch.arange(1000.0)})
    data = path.read_bytes()
    path.write_bytes({"truncated": data[: len(data) // 2], "empty": b"", "garbage": b"hello world"}[content])
    with pytest.raises(ClarifyError) as error:
        load_torch(path)
    assert one_line(error) == f"{path}: not a valid checkpoint (truncated or corrupt)"


def test_missing_checkpoint_is_one_line(tmp_path):
    with pytest.raises(ClarifyError) as error:
        load_torch(tmp_path / "nope.pt")
    one_line(error, str(tmp_path / "nope.pt"), "No such file")
    assert RunDir(tmp_path).load_checkpoint("nope.pt") is None


def test_run_dir_checkpoints(tmp_path):
    run = RunDir(tmp_path / "run")
    run.create()
    run.save_checkpoint("policy.pt", {"w": torch.ones(2)})
    assert torch.equal(run.load_checkpoint("policy.pt")["w"], torch.ones(2))
    no_temp_files(tmp_path)


def test_file_digest_is_sha256_of_the_content(tmp_path):
    data = os.urandom(3 * 2**20 + 17)  # several 1 MiB chunks and a remainder
    path = tmp_path / "data.h5"
    path.write_bytes(data)
    assert file_digest(path) == hashlib.sha256(data).hexdigest()
    path.write_bytes(data[:-1] + bytes([data[-1] ^ 1]))
    assert file_digest(path) != hashlib.sha256(data).hexdigest()
    with pytest.raises(ClarifyError) as error:
        file_digest(tmp_path / "gone.h5")
    one_line(error, str(tmp_path / "gone.h5"))


# -- check_writable --------------------------------------------------------------------------------


def test_check_writable_creates_the_directory_and_nothing_else(tmp_path):
    out = tmp_path / "a" / "b" / "run"
    assert check_writable(out) == out
    assert listing(tmp_path) == ["a", "a/b", "a/b/run"]
    check_writable(tmp_path / "sub" / "data.h5", directory=False)
    assert listing(tmp_path) == ["a", "a/b", "a/b/run", "sub"]


def _deny(fn):
    def denied(path, *args, **kwargs):
        raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(path))

    return denied


@pytest.mark.parametrize(
    "case", ["file at --out", "inside /proc", "parent is a file", "cannot mkdir", "cannot write", "no space"]
)
def test_check_writable_failures_are_one_line_and_leave_nothing(tmp_path, monkeypatch, case):
    out = tmp_path / "new" / "run"
    expected = "not writable"
    if case == "file at --out":
        out = tmp_path / "existing"
        out.write_text("")
        expected = "exists and is not a directory"
    elif case == "inside /proc":
        if not Path("/proc/self").is_dir():
            pytest.skip("no /proc")
        out = Path("/proc/clarify-test") / "run"
    elif case == "parent is a file":
        (tmp_path / "file").write_text("")
        out = tmp_path / "file" / "run"
        expected = "is not a directory"
    elif case == "cannot mkdir":
        monkeypatch.setattr(runs.os, "mkdir", _deny(os.mkdir))
        expected = "not writable (Permission denied)"
    elif case == "cannot write":
        monkeypatch.setattr(runs.os, "open", _deny(os.open))
        expected = "not writable (Permission denied)"
    else:
        before = listing(tmp_path)
        with pytest.raises(ClarifyError) as error:
            check_writable(out, need_bytes=2**62)
        one_line(error, str(out), "MiB free")
        assert listing(tmp_path) == before
        return
    before = listing(tmp_path)
    with pytest.raises(ClarifyError) as error:
        check_writable(out)
    one_line(error, str(out), expected)
    assert listing(tmp_path) == before


@pytest.mark.skipif(os.geteuid() == 0, reason="root may write anywhere")
def test_check_writable_read_only_parent(tmp_path):
    parent = tmp_path / "ro"
    parent.mkdir()
    parent.chmod(0o555)
    try:
        with pytest.raises(ClarifyError) as error:
            check_writable(parent / "run")
        one_line(error, str(parent / "run"), "Permission denied")
        assert listing(parent) == []
    finally:
        parent.chmod(0o755)


def test_check_writable_file_target_that_is_a_directory(tmp_path):
    (tmp_path / "data.h5").mkdir()
    with pytest.raises(ClarifyError) as error:
        check_writable(tmp_path / "data.h5", directory=False)
    one_line(error, str(tmp_path / "data.h5"), "is a directory")


@pytest.mark.parametrize("wrong", ["config.json", "metrics.jsonl", "checkpoints"])
def test_run_dir_check_writable_finds_the_wrong_kind_of_entry(tmp_path, wrong):
    run = RunDir(tmp_path / "run")
    run.root.mkdir()
    if wrong == "checkpoints":
        (run.root / wrong).write_text("")
    else:
        (run.root / wrong).mkdir()
    with pytest.raises(ClarifyError) as error:
        run.check_writable()
    one_line(error, str(run.root / wrong))
    assert listing(run.root) == [wrong]


# -- locks -----------------------------------------------------------------------------------------

_HOLDER = """
    import sys, time
    from clarify.runs import RunLock
    lock = RunLock(sys.argv[1], directory=sys.argv[2] == "dir").acquire()
    print("locked", flush=True)
    time.sleep(120)
"""


def _start_holder(path: Path, kind: str) -> subprocess.Popen:
    holder = subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(_HOLDER), str(path), kind, "--marker-arg"],
        stdout=subprocess.PIPE,
        text=True,
    )
    assert holder.stdout is not None and holder.stdout.readline().strip() == "locked"
    return holder


@pytest.mark.parametrize("kind", ["dir", "file"])
def test_second_process_is_told_who_holds_the_lock_and_a_killed_holder_is_taken_over(tmp_path, kind):
    target = tmp_path / ("run" if kind == "dir" else "data.h5")
    holder = _start_holder(target, kind)
    try:
        with pytest.raises(ClarifyError) as error, exclusive_lock(target, directory=kind == "dir"):
            pass
        one_line(
            error,
            f"{target} is in use by pid {holder.pid}",
            "--marker-arg",
            "since ",
            f"; wait for it to finish or use another {'folder' if kind == 'dir' else 'file'}",
        )
        assert "--out" not in str(error.value)  # label serve (--run), label export (a path) have no --out
    finally:
        os.kill(holder.pid, signal.SIGKILL)
        holder.wait()
    lock_file = target / ".lock" if kind == "dir" else tmp_path / "data.h5.lock"
    assert json.loads(lock_file.read_text())["pid"] == holder.pid  # stale details left by the killed holder
    with exclusive_lock(target, directory=kind == "dir") as lock:
        assert lock.held and json.loads(lock_file.read_text())["pid"] == os.getpid()
    assert not lock_file.exists()
    assert listing(tmp_path) == (["run"] if kind == "dir" else [])


def test_lock_is_exclusive_within_one_process_too(tmp_path):
    run = RunDir(tmp_path / "run")
    with run.lock():
        with pytest.raises(ClarifyError) as error:
            RunLock(run.root).acquire()
        one_line(error, f"is in use by pid {os.getpid()}")
    with run.lock():  # released, so free again
        pass


def test_wait_takes_the_lock_once_its_holder_is_gone_and_raises_any_other_error_at_once(tmp_path):
    """A held lock is told apart by its type (LockHeld), not by its message: ``wait`` polls through it only."""
    import threading

    target = tmp_path / "data.h5"
    holder = _start_holder(target, "file")
    taken: list[RunLock] = []
    waiter = threading.Thread(target=lambda: taken.append(RunLock(target, directory=False).wait(poll_s=0.01)))
    try:
        with pytest.raises(LockHeld, match=f"is in use by pid {holder.pid}"):
            RunLock(target, directory=False).acquire()
        waiter.start()
        waiter.join(timeout=0.5)
        assert waiter.is_alive() and not taken  # the holder lives: still waiting
    finally:
        os.kill(holder.pid, signal.SIGKILL)
        holder.wait()
    waiter.join(timeout=60)
    assert taken and taken[0].held and json.loads((tmp_path / "data.h5.lock").read_text())["pid"] == os.getpid()
    taken[0].release()
    (tmp_path / "file").write_text("")
    with pytest.raises(ClarifyError) as error:  # not a held lock: raised, not waited on
        RunLock(tmp_path / "file" / "run").wait(poll_s=0.01)
    assert not isinstance(error.value, LockHeld)


# -- metrics.jsonl ---------------------------------------------------------------------------------


def _run_with_metrics(tmp_path: Path, text: str) -> RunDir:
    run = RunDir(tmp_path / "run")
    run.create()
    run.metrics.write_text(text)
    return run


def test_log_appends_whole_json_lines(tmp_path):
    run = RunDir(tmp_path)
    run.log("round", round=0, loss=math.nan, x=np.float32(2.0))
    run.log("eval", step=1000, score=0.5)
    lines = run.metrics.read_text().splitlines()
    assert [json.loads(line)["event"] for line in lines] == ["round", "eval"]
    assert json.loads(lines[0])["loss"] is None and json.loads(lines[0])["x"] == 2.0
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert [r["event"] for r in run.read_metrics()] == ["round", "eval"]


def test_partial_last_line_is_dropped_with_one_warning_and_never_merged(tmp_path):
    run = _run_with_metrics(tmp_path, '{"event": "round", "round": 0}\n{"event": "round", "rou')
    with pytest.warns(UserWarning) as caught:
        assert run.read_metrics() == [{"event": "round", "round": 0}]
    assert len(caught) == 1 and "partial last line" in str(caught[0].message)
    assert "\n" not in str(caught[0].message)

    fresh = RunDir(run.root)  # a resumed process
    with pytest.warns(UserWarning, match="removed a partial last line"):
        fresh.log("round", round=1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        records = fresh.read_metrics()
    assert [r.get("round") for r in records] == [0, 1]
    assert all(json.loads(line) for line in run.metrics.read_text().splitlines())


def test_complete_record_without_newline_counts_as_partial(tmp_path):
    # A record only counts once its newline is written: read_metrics and repair_metrics agree.
    run = _run_with_metrics(tmp_path, '{"event": "a"}\n{"event": "b"}')
    with pytest.warns(UserWarning):
        assert [r["event"] for r in run.read_metrics()] == ["a"]
    with pytest.warns(UserWarning):
        assert run.repair_metrics() is True
    assert run.metrics.read_text() == '{"event": "a"}\n'
    assert run.repair_metrics() is False


def test_malformed_lines_are_ignored_with_one_warning(tmp_path):
    run = _run_with_metrics(tmp_path, '{"event": "a"}\nnot json\n[1, 2]\n\n\xff\n{"event": "b"}\n')
    with pytest.warns(UserWarning) as caught:
        assert [r["event"] for r in run.read_metrics()] == ["a", "b"]
    assert len(caught) == 1 and "3 malformed line(s)" in str(caught[0].message)


def test_drop_metrics_removes_what_was_logged_after_the_checkpoint(tmp_path):
    run = RunDir(tmp_path)
    for r in range(3):
        run.log("round", round=r)
    run.log("eval", step=1000)
    # Checkpoint after round 1: round 2 and the evaluation will be redone.
    dropped = run.drop_metrics(lambda rec: rec.get("round", 0) >= 2 or rec["event"] == "eval")
    assert dropped == 2
    run.log("round", round=2)
    assert [r.get("round") for r in run.read_metrics()] == [0, 1, 2]
    assert listing(tmp_path) == ["metrics.jsonl"]
    assert RunDir(tmp_path / "none").drop_metrics(lambda rec: True) == 0


def test_rewrite_metrics_replaces_the_log(tmp_path):
    run = _run_with_metrics(tmp_path, '{"event": "a"}\n{"eve')
    run.rewrite_metrics([{"event": "b", "x": math.nan}])
    assert run.metrics.read_text() == '{"event": "b", "x": null}\n'
    no_temp_files(tmp_path)


# -- config.json, summary.json ---------------------------------------------------------------------

PAYLOAD = {
    "task": "dial-turn",
    "method": "clarify",
    "seed": 0,
    "profile": "fast",
    "device": "cpu",
    "dataset": {"path": "/data/dial-turn.h5", "sha256": "ab" * 32},
    "reward": {"lr": 3e-4, "hidden": (256, 256), "clip": math.nan},
}


def test_config_is_written_once_and_compared_after(tmp_path):
    run = RunDir(tmp_path)
    assert run.check_or_write_config(PAYLOAD) is False
    assert run.read_config()["reward"]["hidden"] == [256, 256]
    # The same run again, on another device and profile name: accepted.
    assert run.check_or_write_config({**PAYLOAD, "device": "cuda", "profile": None}) is True
    assert listing(tmp_path) == ["config.json"]


def test_a_different_config_is_refused_naming_the_dotted_keys(tmp_path):
    run = RunDir(tmp_path)
    run.check_or_write_config(PAYLOAD)
    other = {
        **PAYLOAD,
        "seed": 1,
        "dataset": {**PAYLOAD["dataset"], "sha256": "cd" * 32},
        "reward": {"lr": 1e-3, "hidden": [256, 256], "clip": None},
        "new": True,
    }
    with pytest.raises(ClarifyError) as error:
        run.check_or_write_config(other)
    assert one_line(error) == (
        f"{tmp_path} holds a run with a different config (differs in: dataset.sha256, new, reward.lr, seed); "
        "use another --out or the same options"
    )
    assert json.loads(run.config.read_text())["seed"] == 0  # untouched


def test_config_diff_leaves():
    assert config_diff({"a": {"b": 1, "c": [1, 2]}}, {"a": {"b": 1.0, "c": [1, 2]}}) == []
    assert config_diff({"a": {"b": True}}, {"a": {"b": 1}}) == ["a.b"]
    assert config_diff({"a": {"b": 1}}, {"a": 5}) == ["a"]
    assert config_diff({"a": [1, 2]}, {"a": [1, 2, 3]}) == ["a"]
    assert config_diff({"a": "x"}, {"a": None}) == ["a"]


def test_a_setting_the_stored_config_predates_is_the_same_run_at_its_default(tmp_path):
    """A config.json written before a setting existed matches a payload holding that setting's default."""
    defaults = {"reward": {"lr": 3e-4, "activation": "relu"}, "oppo": {"pooling": "mean"}}
    stored = {"reward": {"lr": 3e-4}}
    assert config_diff({"reward": {"lr": 3e-4, "activation": "relu"}}, stored, defaults=defaults) == []
    # Not at its default, or no default known, or a key only the stored file has: a different run.
    assert config_diff({"reward": {"lr": 3e-4, "activation": "tanh"}}, {"reward": {"lr": 3e-4}},
                       defaults=defaults) == ["reward.activation"]
    assert config_diff({"reward": {"lr": 3e-4, "activation": "relu"}}, {"reward": {"lr": 3e-4}}) == [
        "reward.activation"]
    assert config_diff({"reward": {"lr": 3e-4}}, {"reward": {"lr": 3e-4, "activation": "relu"}},
                       defaults=defaults) == ["reward.activation"]
    # A whole section the stored file lacks, at its defaults.
    assert config_diff({"oppo": {"pooling": "mean"}, "seed": 0}, {"seed": 0}, defaults=defaults) == []
    run = RunDir(tmp_path)
    run.check_or_write_config(PAYLOAD)
    newer = {**PAYLOAD, "reward": {**PAYLOAD["reward"], "activation": "relu"}}
    assert run.check_or_write_config(newer, defaults=defaults) is True
    with pytest.raises(ClarifyError) as error:
        run.check_or_write_config(newer)
    assert "(differs in: reward.activation)" in one_line(error)


def test_a_finished_directory_answers_only_for_its_own_run(tmp_path):
    run = RunDir(tmp_path)
    assert run.is_finished(PAYLOAD) is False
    run.check_or_write_config(PAYLOAD)
    assert run.is_finished(PAYLOAD) is False
    run.write_summary({"task": "dial-turn"})
    assert run.is_finished({**PAYLOAD, "device": "cuda"}) is True
    for change in ({"task": "door-open"}, {"method": "mr"}, {"dataset": {"path": "/data/dial-turn.h5", "sha256": ""}}):
        with pytest.raises(ClarifyError) as error:
            run.is_finished({**PAYLOAD, **change})
        one_line(error, "holds a run with a different config", next(iter(change)))


def test_summary_without_config_is_refused(tmp_path):
    run = RunDir(tmp_path)
    run.write_summary({"task": "x"})
    with pytest.raises(ClarifyError) as error:
        run.is_finished(PAYLOAD)
    one_line(error, str(tmp_path), "no config.json")


@pytest.mark.parametrize("which", ["config", "summary"])
@pytest.mark.parametrize("content", ['{"task": "dial-t', "", "[1, 2]", "\xff\xfe"])
def test_corrupt_config_or_summary_is_one_line(tmp_path, which, content):
    run = RunDir(tmp_path)
    path = run.config if which == "config" else run.summary
    path.write_bytes(content.encode("latin-1"))
    with pytest.raises(ClarifyError) as error:
        run.read_config() if which == "config" else run.read_summary()
    one_line(error, f"{path}: not valid JSON")
    if content == '{"task": "dial-t':  # the decoder's message, then where: "starting at: line 1 column 10"
        assert one_line(error).endswith("(Unterminated string starting at: line 1 column 10)")
    if which == "config":
        for call in (lambda: run.check_or_write_config(PAYLOAD), lambda: run.is_finished(PAYLOAD)):
            with pytest.raises(ClarifyError) as error:
                call()
            one_line(error, f"{path}: not valid JSON")
    assert listing(tmp_path) == [path.name]


# -- clarify plot ----------------------------------------------------------------------------------


@pytest.mark.parametrize("case", ["missing", "empty", "config only", "metrics only"])
def test_plot_run_refuses_what_is_not_a_run_and_creates_nothing(tmp_path, case):
    from clarify.report import plot_run

    root = tmp_path / "typo"
    if case != "missing":
        root.mkdir()
    if case == "config only":
        (root / "config.json").write_text("{}")
    if case == "metrics only":
        (root / "metrics.jsonl").write_text("")
    before = listing(tmp_path)
    with pytest.raises(ClarifyError) as error:
        plot_run(root)
    missing = "config.json" if case == "metrics only" else "metrics.jsonl"
    expected = f"{root}: no such run directory" if case == "missing" else f"{root}: not a run directory (no {missing})"
    assert one_line(error) == expected
    assert listing(tmp_path) == before


def test_plot_run_survives_a_partial_last_line_and_odd_records(tmp_path):
    from clarify.report import plot_run

    run = RunDir(tmp_path / "run")
    run.create()
    write_json(run.config, PAYLOAD)
    run.log(
        "round",
        round=0,
        labels_total=50,
        batch_clarity_ratio=0.5,
        clarity_ratio=0.5,
        heldout_pair_accuracy=0.7,
        heldout_return_spearman=None,
        selection={"density": "not a dict"},
    )
    run.log("round", round=1)  # a record missing its fields is skipped, not a KeyError
    run.log("eval", step=1000, score=10.0)
    run.summary.write_text("{corrupt")
    with run.metrics.open("a") as f:
        f.write('{"event": "eval", "step": 2000, "sc')
    with pytest.warns(UserWarning, match="partial last line"):
        written = plot_run(run.root)
    assert sorted(p.name for p in written) == ["feedback.png", "policy_curve.png"]
    assert all(p.stat().st_size > 0 for p in written)
    no_temp_files(run.root)


def test_a_directory_lock_removes_the_temp_files_a_killed_writer_left_and_keeps_a_live_ones(tmp_path):
    # A writer killed mid-write (SIGKILL: no clean-up runs) leaves its temp file under its own pid.
    script = ("import sys, time; from clarify.runs import atomic_write; "
              "atomic_write(sys.argv[1], lambda tmp: (tmp.write_text('half'), print(tmp, flush=True), time.sleep(60)))")
    run = RunDir(tmp_path / "run")
    (run.root / "videos").mkdir(parents=True)
    writer = subprocess.Popen([sys.executable, "-c", script, str(run.root / "videos" / "7.mp4")],
                              stdout=subprocess.PIPE, text=True)
    assert writer.stdout is not None
    left = Path(writer.stdout.readline().strip())
    os.kill(writer.pid, signal.SIGKILL)
    writer.wait()
    live = runs.temp_path(run.root / "checkpoints" / "loop.pt")  # this process's: a write in progress
    live.parent.mkdir()
    live.write_text("in progress")
    other = run.root / ".notes.tmp"  # not a name temp_path makes: not ours to remove
    other.write_text("keep")
    assert left.is_file() and left.name.startswith(".7.") and left.suffix == ".mp4"
    with run.lock():
        assert not left.exists() and live.is_file() and other.is_file()
    assert sorted(p.name for p in (run.root / "videos").iterdir()) == []
