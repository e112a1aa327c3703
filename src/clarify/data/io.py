"""HDF5 dataset files (DESIGN.md's contract) and their validation.

Every way a file can be malformed becomes one ``ClarifyError`` naming the file and the field.
"""

from __future__ import annotations

import os
from pathlib import Path

import h5py
import numpy as np

from clarify.data.dataset import OfflineDataset
from clarify.errors import ClarifyError
from clarify.tasks import get_task

FORMAT_VERSION = 1

_REQUIRED = {
    # key: (dtype kind, ndim)
    "observations": (np.float32, 2),
    "actions": (np.float32, 2),
    "rewards": (np.float32, 1),
    "terminals": (np.bool_, 1),
    "timeouts": (np.bool_, 1),
}
_OPTIONAL = {
    "success": (np.bool_, 1),
    "infos/qpos": (np.float64, 2),
    "infos/qvel": (np.float64, 2),
    "infos/variation": (np.int16, 1),
}
_ATTRS = ("task", "source", "quality", "seed", "format_version")


def save_dataset(dataset: OfflineDataset, path: str | os.PathLike) -> Path:
    """Write ``dataset`` atomically (a temp file renamed into place, so nothing is half-written)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    arrays = {
        "observations": dataset.observations,
        "actions": dataset.actions,
        "rewards": dataset.rewards,
        "terminals": dataset.terminals,
        "timeouts": dataset.timeouts,
        "success": dataset.success,
        "infos/qpos": dataset.qpos,
        "infos/qvel": dataset.qvel,
        "infos/variation": dataset.variation,
    }
    specs = _REQUIRED | _OPTIONAL
    with h5py.File(tmp, "w") as f:
        for key, value in arrays.items():
            if value is not None:
                f.create_dataset(key, data=np.asarray(value, specs[key][0]), compression="gzip", compression_opts=1)
        f.attrs["task"] = dataset.task
        f.attrs["source"] = dataset.source
        f.attrs["quality"] = float(dataset.quality)
        f.attrs["seed"] = int(dataset.seed)
        f.attrs["format_version"] = FORMAT_VERSION
    os.replace(tmp, path)
    return path


def load_dataset(path: str | os.PathLike) -> OfflineDataset:
    """Read and validate a dataset file."""
    path = Path(path)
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
    expected_dims = {"observations": spec.obs_dim, "actions": spec.act_dim}
    for key, dim in expected_dims.items():
        if arrays[key].shape[1] != dim:
            raise fail(f"'{key}'", f"shape {arrays[key].shape}, task {spec.name} needs (N, {dim})")
    for key in ("observations", "actions", "rewards"):
        bad = ~np.isfinite(arrays[key])
        if bad.any():
            row = int(np.argwhere(bad)[0][0])
            raise fail(f"'{key}'", f"{int(bad.sum())} non-finite value(s), first at row {row}")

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
        source=source.decode() if isinstance(source, bytes) else str(source),
        quality=quality,
        seed=int(f.attrs["seed"]),
        qpos=arrays.get("infos/qpos"),
        qvel=arrays.get("infos/qvel"),
        variation=arrays.get("infos/variation"),
    )
