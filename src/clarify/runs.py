"""Run directories and the files the project writes (DESIGN.md contract).

Layout of a run directory: config.json, metrics.jsonl, labels.npz, summary.json, checkpoints/,
figures/, tensorboard/, and ``.lock`` while a process owns it.

Every file the project writes goes through :func:`atomic_write` (a temp file in the same directory,
fsynced, then renamed), so a reader or a resumed run never sees half a file and a failure leaves no
``.tmp`` behind (a SIGKILL does: the next process to lock the directory removes it). Every checkpoint
is read with :func:`load_torch`, which refuses anything but plain
tensors and containers: a file we read can never run code. OS errors a user can cause (a full disk,
an unwritable or mistyped path) become one-line :class:`ClarifyError` messages naming the path.

This module imports nothing of ours but ``clarify.errors`` and no torch at import time.
"""

from __future__ import annotations

import contextlib
import datetime
import fcntl
import hashlib
import json
import math
import os
import re
import secrets
import shlex
import socket
import sys
import time
import warnings
from collections.abc import Callable, Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any, Self

from clarify.errors import ClarifyError, one_line

PathLike = str | os.PathLike

# --------------------------------------------------------------------------------------------------
# Atomic writes
# --------------------------------------------------------------------------------------------------


def os_error(path: PathLike, error: OSError) -> ClarifyError:
    """``error`` as a one-line ClarifyError naming ``path`` (e.g. ``out/loop.pt: No space left on device``)."""
    return ClarifyError(f"{path}: {one_line(error.strerror or str(error) or type(error).__name__, 200)}")


def temp_path(path: PathLike) -> Path:
    """A unique hidden temp name next to ``path`` that keeps its suffix (``.loop.<pid>-<tag>.tmp.pt``).

    Keeping the suffix last matters: ``np.savez`` appends ``.npz`` unless the name ends in it, and
    ``savefig`` picks the format from it.
    """
    path = Path(path)
    stem = path.name[: -len(path.suffix)] if path.suffix else path.name
    return path.with_name(f".{stem}.{os.getpid()}-{secrets.token_hex(4)}.tmp{path.suffix}")


_TEMP_NAME = re.compile(r"^\..+\.(\d+)-[0-9a-f]{8}\.tmp(\.[^.]+)?$")


def remove_stale_temps(root: PathLike) -> list[Path]:
    """Remove the temp files (:func:`temp_path` names) under ``root`` whose writer is no longer running: what
    a SIGKILL leaves (:func:`atomic_write` cleans up after every other failure). Returns those removed."""
    removed = []
    for path in Path(root).rglob(".*.tmp*"):
        match = _TEMP_NAME.match(path.name)
        if match is None or not path.is_file() or _pid_alive(int(match.group(1))):
            continue
        with contextlib.suppress(OSError):
            path.unlink()
            removed.append(path)
    return removed


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process: alive
        pass
    return True


def _fsync_dir(directory: Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass  # some file systems cannot fsync a directory; the rename is still atomic
    finally:
        os.close(fd)


def _os_error_behind(error: BaseException) -> OSError | None:
    """The OSError that ``error`` is or arose from (torch.save, for one, masks a full disk with a
    RuntimeError raised while closing the half-written archive)."""
    seen: set[int] = set()
    current: BaseException | None = error
    while current is not None and id(current) not in seen:
        if isinstance(current, OSError):
            return current
        seen.add(id(current))
        current = current.__cause__ or current.__context__
    return None


def atomic_write(path: PathLike, write: Callable[[Path], object]) -> Path:
    """Write ``path`` all-or-nothing: ``write(tmp)`` fills a temp file beside it, then it is renamed.

    On any exception the temp file is removed; an ``OSError`` (full disk, missing or unwritable
    directory, a directory in the way), or an exception raised while handling one, becomes a
    one-line ClarifyError naming ``path``; anything else is re-raised unchanged. Returns ``path``.
    """
    path = Path(path)
    tmp = temp_path(path)
    try:
        write(tmp)
        if not tmp.is_file():
            raise RuntimeError(f"atomic_write: the writer did not create {tmp}")
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except BaseException as error:
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)
        cause = _os_error_behind(error) if isinstance(error, Exception) else None
        if cause is not None:
            raise os_error(path, cause) from None
        raise
    _fsync_dir(path.parent)
    return path


def jsonable(value: Any) -> Any:
    """JSON-ready copy: NaN/inf → null, tuples → lists, numpy/torch scalars and arrays → Python values."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if hasattr(value, "tolist") and callable(value.tolist):  # numpy / torch scalars and arrays
        return jsonable(value.tolist())
    if hasattr(value, "item") and callable(value.item):
        return jsonable(value.item())
    return value


def write_json(path: PathLike, payload: Any) -> Path:
    """Atomic JSON write (NaN and inf written as null, so the file is strict JSON)."""
    text = json.dumps(jsonable(payload), indent=2, allow_nan=False) + "\n"
    return atomic_write(path, lambda tmp: tmp.write_text(text))


def read_json(path: PathLike) -> Any:
    """Parse a JSON file; a missing, unreadable or corrupt file is a one-line ClarifyError."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as error:
        raise os_error(path, error) from None
    except UnicodeDecodeError:
        raise ClarifyError(f"{path}: not valid JSON (not UTF-8 text)") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as error:
        where = f"line {error.lineno} column {error.colno}"
        raise ClarifyError(f"{path}: not valid JSON ({error.msg}: {where})") from None


# --------------------------------------------------------------------------------------------------
# What a file read back must hold
# --------------------------------------------------------------------------------------------------

Schema = Mapping[str, str]
"""Dotted field -> kind: ``str``, ``int``, ``number`` (finite, not a bool), ``bool``, ``object``, ``list``,
or several joined by ``|`` (``number|null``). A field ending in ``?`` may be absent; a parent is listed
before its fields. Fields the schema does not name are allowed (files from later versions)."""

_KINDS: dict[str, Callable[[Any], bool]] = {
    "str": lambda v: isinstance(v, str),
    "int": lambda v: isinstance(v, int) and not isinstance(v, bool),
    "number": lambda v: isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v),
    "bool": lambda v: isinstance(v, bool),
    "object": lambda v: isinstance(v, dict),
    "list": lambda v: isinstance(v, list),
    "null": lambda v: v is None,
}
_KIND_NAMES = {"str": "a string", "int": "an integer", "number": "a finite number", "bool": "true or false",
               "object": "an object", "list": "a list", "null": "null"}


def check_schema(where: str, payload: Any, schema: Schema, entry: bool = False) -> dict:
    """``payload`` if it is an object holding ``schema``'s fields, else one ClarifyError line naming ``where``
    (a file, or with ``entry`` a file and an entry of it, ``sweep.json: cells[3]``) and the field."""
    if not isinstance(payload, dict):
        found = f"expected an object, found {_json_kind(payload)}"
        raise ClarifyError(f"{where}: {found}" if entry else f"{where}: not valid JSON ({found})")
    for dotted, kinds in schema.items():
        optional = dotted.endswith("?")
        dotted = dotted.rstrip("?")
        *parents, name = dotted.split(".")
        node: Any = payload
        for parent in parents:
            node = node.get(parent) if isinstance(node, dict) else None
        if not isinstance(node, dict):
            continue  # an optional parent that is absent
        if name not in node:
            if optional:
                continue
            raise ClarifyError(f"{where}: missing field {dotted!r}")
        value = node[name]
        if not any(_KINDS[kind](value) for kind in kinds.split("|")):
            expected = " or ".join(_KIND_NAMES[kind] for kind in kinds.split("|"))
            shown = one_line(json.dumps(value, default=str), 40)
            raise ClarifyError(f"{where}: field {dotted!r} must be {expected}, got {shown}")
    return payload


def _json_kind(value: Any) -> str:
    for kind in ("null", "bool", "str", "list"):
        if _KINDS[kind](value):
            return {"null": "null", "bool": "a boolean", "str": "a string", "list": "a list"}[kind]
    return "a number"


SUMMARY_SCHEMA: Schema = {
    "task": "str", "method": "str", "seed": "int", "skip_rate": "number", "profile?": "str|null",
    "labels": "object", "labels.total": "int", "labels.clear": "int", "labels.no_cop": "int",
    "labels.clarity_ratio": "number|null",
    "reward": "object", "reward.pair_accuracy": "number|null", "reward.return_spearman": "number|null",
    "policy": "object", "policy.metric": "str", "policy.last5_mean": "number|null", "policy.curve?": "list",
    "precision?": "object", "wall_time_s": "number",
    # Where the time went (docs/performance.md); summaries written before it existed have none.
    "cost?": "object", "cost.load_s": "number", "cost.rounds": "object", "cost.rounds.selection_s": "number",
    "cost.rounds.teacher_s": "number", "cost.rounds.encoder_s": "number", "cost.rounds.reward_s": "number",
    "cost.rounds.diagnostics_s": "number", "cost.relabel_s": "number", "cost.policy": "object",
    "cost.policy.compile_s": "number", "cost.policy.updates_s": "number", "cost.policy.evaluation_s": "number",
    "cost.total_s": "number",
}
"""``summary.json`` as the pipeline writes it (what ``clarify report`` and ``clarify sweep`` read back)."""
CONFIG_SCHEMA: Schema = {
    "task": "str", "method": "str", "seed": "int", "feedback?": "int|null", "device?": "str",
    "teacher?": "object", "teacher.skip_rate?": "number", "profile?": "str|null", "dataset_sha256?": "str",
}
"""The fields of ``config.json`` that name a run (the rest is checked by ``clarify.configs.from_dict``)."""


METRICS_SCHEMAS: Mapping[str, Schema] = {
    "": {"event?": "str", "time?": "number"},
    "round": {"round?": "int", "labels_total?": "int", "batch_clarity_ratio?": "number|null",
              "clarity_ratio?": "number|null"},
    "eval": {"step?": "int", "score?": "number|null"},
}
"""A ``metrics.jsonl`` record's fields that resuming runs and figures read: every record (``""``), and per
event. Any may be absent (older versions logged fewer); one of the wrong kind makes the record malformed."""


def _is_metrics_record(record: Any) -> bool:
    if not isinstance(record, dict):
        return False
    try:
        check_schema("metrics.jsonl", record, METRICS_SCHEMAS[""], entry=True)
        event = record.get("event")
        if event in METRICS_SCHEMAS and event:
            check_schema("metrics.jsonl", record, METRICS_SCHEMAS[event], entry=True)
    except ClarifyError:
        return False
    return True


def save_torch(path: PathLike, obj: Any) -> Path:
    """``torch.save`` through :func:`atomic_write`.

    Store only what :func:`load_torch` accepts back: tensors, numbers, strings, None and
    dicts/lists/tuples of them (numpy RNG states are plain dicts of ints, so they qualify).
    """
    import torch

    def write(tmp: Path) -> None:
        # A Python file object, so that a full disk surfaces as OSError rather than a C++ RuntimeError.
        with open(tmp, "wb") as f:
            torch.save(obj, f)

    return atomic_write(path, write)


def save_npz(path: PathLike, **arrays: Any) -> Path:
    """``np.savez`` through :func:`atomic_write` (the temp name ends in .npz, so numpy adds nothing)."""
    import numpy as np

    return atomic_write(path, lambda tmp: np.savez(tmp, **arrays))


_GLOBAL = re.compile(r"GLOBAL\s+([\w.]+)")


def load_torch(path: PathLike) -> Any:
    """Load a checkpoint written by :func:`save_torch`, on the CPU, refusing anything that could run code.

    ``weights_only=True`` allows tensors and plain containers only; a checkpoint that names any
    other global (e.g. ``os.system`` through ``__reduce__``), a truncated or corrupt file, or a
    missing one is a one-line ClarifyError naming the path.
    """
    import torch

    path = Path(path)
    try:
        return torch.load(path, weights_only=True, map_location="cpu")
    except OSError as error:
        raise os_error(path, error) from None
    except Exception as error:  # noqa: BLE001 - whatever a corrupt file triggers, the answer is the same
        message = str(error)
        found = _GLOBAL.search(message)
        if found:
            reason = f"it names {found.group(1)}, which a checkpoint may not load"
        elif "Weights only load failed" in message:
            reason = "it holds objects other than tensors and plain containers"
        else:
            reason = "truncated or corrupt"
        raise ClarifyError(f"{path}: not a valid checkpoint ({reason})") from None


def file_digest(path: PathLike) -> str:
    """SHA-256 of a file's content, hex (streamed in 1 MiB chunks)."""
    path = Path(path)
    digest = hashlib.sha256()
    try:
        with path.open("rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                digest.update(chunk)
    except OSError as error:
        raise os_error(path, error) from None
    return digest.hexdigest()


# --------------------------------------------------------------------------------------------------
# Writable output locations
# --------------------------------------------------------------------------------------------------


RUN_FILES = ("config.json", "summary.json")
"""Files that make a folder a run directory."""
OWNED_FOLDER_FILES = (*RUN_FILES, "error.json", "sweep.json", "probe.json")
"""Files that make a folder a run's, a failed sweep cell's, a sweep's or a probe's: no place for another's files."""


def owner_file(folder: PathLike, names: tuple[str, ...] = OWNED_FOLDER_FILES) -> str | None:
    """The first of ``names`` that ``folder`` holds (the file that says whose folder it is), or None."""
    return next((name for name in names if (Path(folder) / name).exists()), None)


def require_directory(path: PathLike, what: str = "run directory") -> Path:
    """``path`` as a Path when it is an existing directory; else the ClarifyError that says what it is instead."""
    path = Path(path)
    if not path.exists():
        raise ClarifyError(f"{path}: no such {what}")
    if not path.is_dir():
        raise ClarifyError(f"{path}: a file, not a {what}")
    return path


def check_writable(path: PathLike, *, directory: bool = True, need_bytes: int = 0) -> Path:
    """Before long work: make sure ``path`` can be written, or raise one ClarifyError line naming it.

    ``directory=True``: ``path`` is (or will be) a directory; it is created and a probe file written
    and removed in it. ``directory=False``: ``path`` is a file to be written; its parent is checked
    that way and ``path`` must not be a directory. ``need_bytes`` > 0 also requires that much free
    space. A failing check removes every directory it created, so it leaves nothing behind; a
    passing one leaves the (empty) directory.
    """
    path = Path(path)
    created: list[Path] = []
    try:
        if directory:
            if path.exists() and not path.is_dir():
                raise ClarifyError(f"{path}: exists and is not a directory")
            folder = path
        else:
            if path.is_dir():
                raise ClarifyError(f"{path}: is a directory (expected a file)")
            folder = path.parent
        missing = []
        ancestor = folder
        while not ancestor.exists():
            missing.append(ancestor)
            if ancestor.parent == ancestor:
                break
            ancestor = ancestor.parent
        if ancestor.exists() and not ancestor.is_dir():
            raise ClarifyError(f"{path}: {ancestor} is not a directory")
        for level in reversed(missing):
            os.mkdir(level)
            created.append(level)
        probe = folder / f".write-probe.{os.getpid()}-{secrets.token_hex(4)}"
        fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        try:
            os.write(fd, b"x")
            os.fsync(fd)
        finally:
            os.close(fd)
            with contextlib.suppress(OSError):
                os.unlink(probe)
        if need_bytes > 0:
            stat = os.statvfs(folder)
            free = stat.f_bavail * stat.f_frsize
            if free < need_bytes:
                raise ClarifyError(f"{path}: needs {need_bytes / 2**20:.0f} MiB free, {free / 2**20:.0f} MiB left")
    except BaseException as error:
        for level in reversed(created):
            with contextlib.suppress(OSError):
                os.rmdir(level)
        if isinstance(error, OSError):
            raise ClarifyError(f"{path}: not writable ({one_line(error.strerror or str(error), 200)})") from None
        raise
    return path


# --------------------------------------------------------------------------------------------------
# One writer per run directory / dataset
# --------------------------------------------------------------------------------------------------


def lock_file_for(path: PathLike, *, directory: bool = True) -> Path:
    """Where the lock of ``path`` lives: ``<dir>/.lock`` for a directory, ``<file>.lock`` beside a file."""
    path = Path(path)
    return path / ".lock" if directory else path.with_name(path.name + ".lock")


def _holder_line(lock_file: Path) -> str:
    try:
        holder = json.loads(lock_file.read_text())
    except (OSError, ValueError):
        return "another process"  # the holder has not written its details yet
    if not isinstance(holder, dict):
        return "another process"
    where = "" if holder.get("host") in (None, socket.gethostname()) else f" on {holder['host']}"
    return f"pid {holder.get('pid', '?')}{where} ({holder.get('command', '?')}, since {holder.get('since', '?')})"


class LockHeld(ClarifyError):
    """Another process holds the lock (the message names it: pid, host, command, since when)."""


class RunLock:
    """Exclusive ``flock`` on a run directory or an output file, held while the ``with`` block runs.

    The lock file records the holder's pid, host, command line and start time, so a second process
    is told who is in the way. A lock left by a killed process is free (the kernel drops a dead
    process's flocks) and is simply taken over, and a directory's lock removes the temp files that dead
    writers left in it (:func:`remove_stale_temps`). The lock file is removed on release.
    """

    def __init__(self, path: PathLike, *, directory: bool = True):
        self.path = Path(path)
        self.directory = directory
        self.lock_file = lock_file_for(self.path, directory=directory)
        self._fd: int | None = None

    def acquire(self) -> Self:
        if self._fd is not None:
            raise RuntimeError(f"{self.path}: this RunLock is already held")
        if self.directory:
            try:
                self.path.mkdir(parents=True, exist_ok=True)
            except OSError as error:
                raise os_error(self.path, error) from None
        while True:
            try:
                fd = os.open(self.lock_file, os.O_RDWR | os.O_CREAT, 0o644)
            except OSError as error:
                raise os_error(self.lock_file, error) from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                raise LockHeld(
                    # No option named: train, sweep, label serve/export/calibrate and data generate lock alike.
                    f"{self.path} is in use by {_holder_line(self.lock_file)}; wait for it to finish or use "
                    f"another {'folder' if self.directory else 'file'}"
                ) from None
            except OSError as error:
                os.close(fd)
                raise os_error(self.lock_file, error) from None
            # The previous holder unlinks the file on release: make sure we locked the file that is
            # still at that name, or a third process could lock a fresh one beside us.
            try:
                same = os.path.samestat(os.fstat(fd), os.stat(self.lock_file))
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        holder = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "command": one_line(shlex.join([Path(sys.argv[0]).name, *sys.argv[1:]]) if sys.argv else "?", 120),
            "since": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
        }
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, (json.dumps(holder) + "\n").encode(), 0)
            os.fsync(fd)
        except OSError as error:
            self._close(fd)
            raise os_error(self.lock_file, error) from None
        self._fd = fd
        if self.directory:  # we are its only writer now: a killed earlier writer's temp files are litter
            remove_stale_temps(self.path)
        return self

    def wait(self, poll_s: float = 1.0) -> Self:
        """:meth:`acquire`, waiting while another process holds the lock (any other error is raised)."""
        while True:
            try:
                return self.acquire()
            except LockHeld:
                time.sleep(poll_s)

    def _close(self, fd: int) -> None:
        with contextlib.suppress(OSError):
            os.unlink(self.lock_file)  # while still holding the lock, so nobody else's file is removed
        os.close(fd)

    def release(self) -> None:
        if self._fd is not None:
            fd, self._fd = self._fd, None
            self._close(fd)

    @property
    def held(self) -> bool:
        return self._fd is not None

    def __enter__(self) -> Self:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()


@contextlib.contextmanager
def exclusive_lock(path: PathLike, *, directory: bool = True) -> Iterator[RunLock]:
    """``with exclusive_lock(out):`` — :class:`RunLock` as a context manager (``directory=False`` for a file)."""
    with RunLock(path, directory=directory) as lock:
        yield lock


# --------------------------------------------------------------------------------------------------
# Config comparison
# --------------------------------------------------------------------------------------------------


def config_diff(mine: Any, theirs: Any, prefix: str = "", defaults: Any = None) -> list[str]:
    """Dotted paths of the leaves where two JSON-like configs differ (a key on one side only counts).

    ``defaults`` (same layout as ``mine``): a key that ``theirs`` (the stored config) lacks is no
    difference when ``mine`` holds that key's default there. The stored config was then written before
    the setting existed, and a new setting's default keeps the behaviour that came before it, so the
    run is the same one (resuming it, or a sweep counting it finished, stays possible).
    """
    if isinstance(mine, dict) and isinstance(theirs, dict):
        changed: list[str] = []
        for key in sorted(set(mine) | set(theirs), key=str):
            where = f"{prefix}.{key}" if prefix else str(key)
            default = defaults.get(key, _NO_DEFAULT) if isinstance(defaults, dict) else _NO_DEFAULT
            if key in mine and key not in theirs and default is not _NO_DEFAULT and _same_leaf(mine[key], default):
                continue
            if key not in mine or key not in theirs:
                changed.append(where)
            else:
                changed.extend(config_diff(mine[key], theirs[key], where, None if default is _NO_DEFAULT else default))
        return changed
    return [] if _same_leaf(mine, theirs) else [prefix or "<config>"]


_NO_DEFAULT = object()


def _same_leaf(a: Any, b: Any) -> bool:
    # JSON keeps 1 and 1.0 apart but a config means the same by both; True and 1 are different settings.
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same_leaf(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, dict) and isinstance(b, dict):
        return not config_diff(a, b)
    return isinstance(a, bool) == isinstance(b, bool) and type(a) in (type(b), int, float) and a == b


def _without(payload: dict, ignore: Iterable[str]) -> dict:
    """``payload`` as JSON would store it, minus the dotted keys in ``ignore``."""
    result = json.loads(json.dumps(jsonable(payload), allow_nan=False))
    for dotted in ignore:
        *parents, last = dotted.split(".")
        node = result
        for key in parents:
            node = node.get(key) if isinstance(node, dict) else None
        if isinstance(node, dict):
            node.pop(last, None)
    return result


# --------------------------------------------------------------------------------------------------
# The run directory
# --------------------------------------------------------------------------------------------------

DEFAULT_IGNORE = ("profile", "device")


class RunDir:
    """One run's directory: paths, its config, its metrics log, its checkpoints and its lock."""

    FILES = ("config.json", "metrics.jsonl", "labels.npz", "summary.json")
    FOLDERS = ("checkpoints", "figures", "tensorboard")

    def __init__(self, root: PathLike):
        self.root = Path(root)
        self._metrics_repaired = False

    config = property(lambda self: self.root / "config.json")
    metrics = property(lambda self: self.root / "metrics.jsonl")
    labels = property(lambda self: self.root / "labels.npz")
    summary = property(lambda self: self.root / "summary.json")
    checkpoints = property(lambda self: self.root / "checkpoints")
    figures = property(lambda self: self.root / "figures")
    tensorboard = property(lambda self: self.root / "tensorboard")

    # -- setup -----------------------------------------------------------------------------------
    def check_writable(self, need_bytes: int = 0) -> None:
        """:func:`check_writable` on the root, plus no directory where a file belongs and vice versa."""
        check_writable(self.root, need_bytes=need_bytes)
        for name in self.FILES:
            if (self.root / name).is_dir():
                raise ClarifyError(f"{self.root / name}: is a directory (expected a file)")
        for name in self.FOLDERS:
            if (self.root / name).exists() and not (self.root / name).is_dir():
                raise ClarifyError(f"{self.root / name}: exists and is not a directory")

    def create(self) -> None:
        for path in (self.root, self.checkpoints, self.figures):
            try:
                path.mkdir(parents=True, exist_ok=True)
            except OSError as error:
                raise os_error(path, error) from None

    def lock(self) -> RunLock:
        """An exclusive lock on this directory (``with run.lock(): ...``); creates the directory."""
        return RunLock(self.root, directory=True)

    # -- config and summary ----------------------------------------------------------------------
    def read_config(self) -> dict:
        return check_schema(str(self.config), read_json(self.config), CONFIG_SCHEMA)

    def read_summary(self) -> dict:
        return check_schema(str(self.summary), read_json(self.summary), SUMMARY_SCHEMA)

    def write_summary(self, summary: dict) -> Path:
        return write_json(self.summary, summary)

    def config_differences(
        self, payload: dict, ignore: Iterable[str] = DEFAULT_IGNORE, defaults: dict | None = None
    ) -> list[str]:
        """Dotted keys where ``payload`` differs from the stored config.json (which must exist); a setting
        the stored file lacks is no difference where ``payload`` holds its value in ``defaults``."""
        ignore = tuple(ignore)
        return config_diff(_without(payload, ignore), _without(self.read_config(), ignore), defaults=defaults)

    def _require_same_config(self, payload: dict, ignore: Iterable[str], defaults: dict | None) -> None:
        changed = self.config_differences(payload, ignore, defaults)
        if changed:
            raise ClarifyError(
                f"{self.root} holds a run with a different config (differs in: {', '.join(changed)}); "
                "use another --out or the same options"
            )

    def check_or_write_config(
        self, payload: dict, ignore: Iterable[str] = DEFAULT_IGNORE, defaults: dict | None = None
    ) -> bool:
        """Write config.json when absent (returns False); when present, it must equal ``payload``
        apart from the ``ignore``d dotted keys and settings it predates that hold their ``defaults``
        (returns True), or a ClarifyError lists what differs."""
        if self.config.exists():
            self._require_same_config(payload, ignore, defaults)
            return True
        write_json(self.config, payload)
        return False

    def is_finished(
        self, payload: dict, ignore: Iterable[str] = DEFAULT_IGNORE, defaults: dict | None = None
    ) -> bool:
        """True when this directory holds the finished run of ``payload``.

        A directory holding another run (another task, method, dataset content, ...) raises the
        same ClarifyError as :meth:`check_or_write_config`, finished or not: it answers only for its own run.
        """
        if self.config.exists():
            self._require_same_config(payload, ignore, defaults)
            return self.summary.exists()
        if self.summary.exists():
            raise ClarifyError(f"{self.root}: has summary.json but no config.json; use another --out")
        return False

    # -- checkpoints -----------------------------------------------------------------------------
    def save_checkpoint(self, name: str, state: Any) -> Path:
        """``checkpoints/<name>`` written atomically (see :func:`save_torch` for what it may hold)."""
        return save_torch(self.checkpoints / name, state)

    def load_checkpoint(self, name: str) -> Any | None:
        """``checkpoints/<name>`` through :func:`load_torch`, or None when there is none yet."""
        path = self.checkpoints / name
        return load_torch(path) if path.exists() else None

    # -- metrics.jsonl ---------------------------------------------------------------------------
    def log(self, event: str, **fields: Any) -> dict:
        """Append one JSON line to metrics.jsonl, flushed and fsynced (a kill loses at most this line)."""
        if not self._metrics_repaired:
            self.repair_metrics()
        record = {"event": event, "time": round(time.time(), 3), **fields}
        line = json.dumps(jsonable(record), allow_nan=False) + "\n"
        try:
            with self.metrics.open("a") as f:
                f.write(line)
                f.flush()
                os.fsync(f.fileno())
        except OSError as error:
            raise os_error(self.metrics, error) from None
        return record

    def _metrics_bytes(self) -> bytes:
        try:
            return self.metrics.read_bytes()
        except FileNotFoundError:
            return b""
        except OSError as error:
            raise os_error(self.metrics, error) from None

    def repair_metrics(self) -> bool:
        """Cut an unterminated last line (a kill mid-write) so the next record starts on its own line.

        Returns True when something was cut. :meth:`log` calls this before its first append.
        """
        self._metrics_repaired = True
        data = self._metrics_bytes()
        if not data or data.endswith(b"\n"):
            return False
        keep = data.rfind(b"\n") + 1
        try:
            os.truncate(self.metrics, keep)
        except OSError as error:
            raise os_error(self.metrics, error) from None
        warnings.warn(f"{self.metrics}: removed a partial last line ({len(data) - keep} bytes)", stacklevel=2)
        return True

    def read_metrics(self) -> list[dict]:
        """The records of metrics.jsonl, oldest first.

        An unterminated last line (a kill mid-write) and malformed lines (not JSON, not an object, or a
        field of :data:`METRICS_SCHEMAS` of the wrong kind) are left out with one warning.
        """
        data = self._metrics_bytes()
        lines = data.split(b"\n")
        partial = lines.pop() != b""  # the text after the last newline: empty when the file is whole
        records, malformed = [], 0
        for line in lines:
            if not line.strip():
                continue
            try:
                record = json.loads(line)
            except ValueError:  # JSONDecodeError and UnicodeDecodeError
                record = None
            if _is_metrics_record(record):
                records.append(record)
            else:
                malformed += 1
        problems = ["a partial last line"] if partial else []
        if malformed:
            problems.append(f"{malformed} malformed line(s)")
        if problems:
            warnings.warn(f"{self.metrics}: ignored {' and '.join(problems)}", stacklevel=2)
        return records

    def rewrite_metrics(self, records: Iterable[dict]) -> Path:
        """Replace metrics.jsonl by ``records`` atomically (used on resume to de-duplicate)."""
        text = "".join(json.dumps(jsonable(r), allow_nan=False) + "\n" for r in records)
        self._metrics_repaired = True
        return atomic_write(self.metrics, lambda tmp: tmp.write_text(text))

    def drop_metrics(self, drop: Callable[[dict], bool]) -> int:
        """Remove every record for which ``drop(record)`` is true (atomically); returns how many went.

        On resume from a checkpoint, drop what was logged after it, e.g.
        ``run.drop_metrics(lambda r: r["event"] == "round" and r["round"] >= finished_rounds)``, so that
        after any kill each round and each evaluation appears once. Malformed and partial lines go too.
        """
        records = self.read_metrics()
        kept = [r for r in records if not drop(r)]
        if self.metrics.exists():
            self.rewrite_metrics(kept)
        return len(records) - len(kept)
