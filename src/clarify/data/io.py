"""HDF5 dataset files (DESIGN.md's contract) and their validation.

Every way a file can be malformed becomes one ``ClarifyError`` naming the file and the field, and
so does every OS error while writing one. A file is built in memory and then written through a
temp file in the same directory, renamed into place (``clarify.runs.atomic_write``): a full disk or
a kill never leaves a half-written dataset, nor a ``.tmp`` file, and HDF5 never writes to disk
itself (on a full disk it fails inside its own cache and can crash the interpreter at exit).
"""

from __future__ import annotations

import io
import logging
import os
from pathlib import Path

import h5py
import numpy as np

from clarify import runs
from clarify.data.dataset import OfflineDataset, action_range_problem
from clarify.errors import ClarifyError
from clarify.tasks import SEED_LIMIT, get_task
from clarify.tasks.registry import N_VARIATIONS

FORMAT_VERSION = 1

_REQUIRED = {
    # key: (dtype, ndim)
    "observations": (np.float32, 2),
    "actions": (np.float32, 2),
    "rewards": (np.float32, 1),
    "terminals": (np.bool_, 1),
    "timeouts": (np.bool_, 1),
}
_OPTIONAL = {
    "next_observations": (np.float32, 2),
    "success": (np.bool_, 1),
    "infos/qpos": (np.float64, 2),
    "infos/qvel": (np.float64, 2),
    "infos/variation": (np.int16, 1),
}
_ATTRS = ("task", "source", "quality", "seed", "format_version")
_VIRTUAL_FILE_SYSTEMS = ("/proc", "/sys")

logger = logging.getLogger(__name__)


def check_writable(path: str | os.PathLike) -> Path:
    """Make sure the dataset file ``path`` can be written before any long work starts.

    Creates the parent directory if needed and writes and removes a probe file there
    (``clarify.runs.check_writable``). Raises a one-line ``ClarifyError`` naming the path when
    ``path`` is an existing directory, a parent is a file, it lies inside /proc or /sys, or the
    directory is not writable.
    """
    path = Path(path)
    absolute = Path(os.path.abspath(path))
    if any(absolute == Path(root) or Path(root) in absolute.parents for root in _VIRTUAL_FILE_SYSTEMS):
        root = absolute.parts[0] + absolute.parts[1]
        raise ClarifyError(f"{path}: inside {root}, a virtual file system; choose another path")
    return runs.check_writable(path, directory=False)


def save_dataset(dataset: OfflineDataset, path: str | os.PathLike) -> Path:
    """Write ``dataset`` atomically; any OS error (full disk, permissions) is one ``ClarifyError``.

    The caller that generates a dataset holds ``clarify.runs.RunLock(path, directory=False)``
    around generation and saving (``clarify.data.scripted.generate_scripted_file``).
    """
    path = check_writable(path)
    arrays = {
        "observations": dataset.observations,
        "actions": dataset.actions,
        "rewards": dataset.rewards,
        "terminals": dataset.terminals,
        "timeouts": dataset.timeouts,
        "next_observations": dataset.next_observations if dataset.next_observations_recorded else None,
        "success": dataset.success,
        "infos/qpos": dataset.qpos,
        "infos/qvel": dataset.qvel,
        "infos/variation": dataset.variation,
    }
    specs = _REQUIRED | _OPTIONAL
    image = io.BytesIO()  # the whole (compressed) file in memory first: see the module docstring
    try:
        with h5py.File(image, "w") as f:
            for key, value in arrays.items():
                if value is not None:
                    f.create_dataset(key, data=np.asarray(value, specs[key][0]), compression="gzip", compression_opts=1)
            f.attrs["task"] = dataset.task
            f.attrs["source"] = dataset.source
            f.attrs["quality"] = float(dataset.quality)
            f.attrs["seed"] = int(dataset.seed)
            f.attrs["format_version"] = FORMAT_VERSION
    except OSError as error:
        raise runs.os_error(path, error) from None
    return runs.atomic_write(path, lambda tmp: tmp.write_bytes(image.getbuffer()))


def load_dataset(path: str | os.PathLike) -> OfflineDataset:
    """Read and validate a dataset file."""
    path = Path(path)
    if path.is_dir():
        raise ClarifyError(f"{path}: a directory, not a dataset file")
    if not path.is_file():
        raise ClarifyError(f"{path}: no such dataset file")
    try:
        with h5py.File(path, "r") as f:
            return _read(f, path)
    except ClarifyError:
        raise
    except (OSError, KeyError, ValueError, TypeError) as exc:  # h5py raises these for corrupt files
        raise ClarifyError(f"{path}: not a readable HDF5 dataset ({_first_line(exc)})") from None


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


def _read(f: h5py.File, path: Path) -> OfflineDataset:
    def fail(field: str, what: str) -> ClarifyError:
        return ClarifyError(f"{path}: {field}: {what}")

    for attr in _ATTRS:
        if attr not in f.attrs:
            raise fail(f"attribute '{attr}'", "missing")
    version = int(f.attrs["format_version"])
    if version != FORMAT_VERSION:
        raise fail("attribute 'format_version'", f"is {version}, this version reads {FORMAT_VERSION}")
    task_name = f.attrs["task"]
    task_name = task_name.decode() if isinstance(task_name, bytes) else str(task_name)
    try:
        spec = get_task(task_name)
    except ClarifyError as exc:
        raise fail("attribute 'task'", str(exc)) from None

    seed = int(f.attrs["seed"])
    if not -1 <= seed < SEED_LIMIT:
        raise fail("attribute 'seed'", f"is {seed}, expected -1 (unknown) or a seed in [0, 2**32)")

    arrays: dict[str, np.ndarray] = {}
    for key, (dtype, ndim) in (_REQUIRED | _OPTIONAL).items():
        if key not in f:
            if key in _REQUIRED:
                raise fail(f"'{key}'", "missing")
            continue
        node = f[key]
        if not isinstance(node, h5py.Dataset):
            raise fail(f"'{key}'", "is a group, expected an array")
        if node.dtype != dtype:
            raise fail(f"'{key}'", f"dtype {node.dtype}, expected {np.dtype(dtype)}")
        if node.ndim != ndim:
            raise fail(f"'{key}'", f"shape {node.shape}, expected {ndim} dimension(s)")
        arrays[key] = node[()]

    n = len(arrays["observations"])
    if n == 0:
        raise fail("'observations'", "empty")
    for key, value in arrays.items():
        if len(value) != n:
            raise fail(f"'{key}'", f"has {len(value)} rows, 'observations' has {n}")
    widths = {
        "observations": (spec.obs_dim, "task"),
        "next_observations": (spec.obs_dim, "task"),
        "actions": (spec.act_dim, "task"),
        "infos/qpos": (spec.nq, "the simulator's nq for"),
        "infos/qvel": (spec.nv, "the simulator's nv for"),
    }
    for key, (width, what) in widths.items():
        if key in arrays and arrays[key].shape[1] != width:
            raise fail(f"'{key}'", f"shape {arrays[key].shape}, {what} {spec.name} needs (N, {width})")
    if ("infos/qpos" in arrays) != ("infos/qvel" in arrays):
        present, absent = ("infos/qpos", "infos/qvel") if "infos/qpos" in arrays else ("infos/qvel", "infos/qpos")
        raise fail(f"'{absent}'", f"missing, but '{present}' is present (a physics state needs both)")
    for key in ("observations", "next_observations", "actions", "rewards", "infos/qpos", "infos/qvel"):
        if key not in arrays:
            continue
        bad = ~np.isfinite(arrays[key])
        if bad.any():
            row = int(np.argwhere(bad)[0][0])
            raise fail(f"'{key}'", f"{int(bad.sum())} non-finite value(s), first at row {row}")
    if problem := action_range_problem(arrays["actions"]):
        raise fail("'actions'", problem)
    if "infos/variation" in arrays:
        variation = arrays["infos/variation"]
        if spec.suite != "metaworld":
            raise fail("'infos/variation'", f"present, but {spec.name} has no task variations")
        outside = (variation < 0) | (variation >= N_VARIATIONS)
        if outside.any():
            row = int(np.argmax(outside))
            raise fail(
                "'infos/variation'",
                f"{int(outside.sum())} value(s) outside 0..{N_VARIATIONS - 1} (MT1's variations), "
                f"first at row {row}: {int(variation[row])}",
            )

    ends = arrays["timeouts"] | arrays["terminals"]
    if not ends[-1]:
        raise fail("'timeouts'", "the last transition does not end an episode")
    starts = np.concatenate([[0], np.flatnonzero(ends)[:-1] + 1])
    lengths = np.flatnonzero(ends) + 1 - starts
    if lengths.max() > spec.horizon:
        episode = int(np.argmax(lengths > spec.horizon))
        raise fail(
            "'timeouts'",
            f"episode {episode} has {int(lengths[episode])} steps, more than the horizon {spec.horizon}",
        )
    if spec.suite == "metaworld" and arrays["terminals"].any():
        raise fail("'terminals'", "Metaworld episodes end by truncation only, but terminals are set")
    if "next_observations" not in arrays:
        logger.warning(
            "%s: no 'next_observations' (a file from before the key existed): s' is the next row's "
            "observation, and an episode's last step repeats its own state",
            path,
        )

    quality = float(f.attrs["quality"])
    source = f.attrs["source"]
    return OfflineDataset(
        task=spec.name,
        observations=arrays["observations"],
        actions=arrays["actions"],
        rewards=arrays["rewards"],
        terminals=arrays["terminals"],
        timeouts=arrays["timeouts"],
        success=arrays.get("success"),
        next_observations=arrays.get("next_observations"),
        source=source.decode() if isinstance(source, bytes) else str(source),
        quality=quality,
        seed=seed,
        qpos=arrays.get("infos/qpos"),
        qvel=arrays.get("infos/qvel"),
        variation=arrays.get("infos/variation"),
    )
