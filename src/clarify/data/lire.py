"""Import LiRE's pickled SAC replay buffers (the datasets the paper used; NOTES.md).

A LiRE task directory holds ``saved_replay_buffer_1000000_seed{0,1,2}.pkl``, each a dict of numpy
arrays ``observations, actions, next_observations, rewards, dones`` (rewards and dones shaped
``(N, 1)``) written in env-step order. Quality q keeps the first q x 100,000 transitions of each
seed; the seeds are concatenated in order 0, 1, 2. Episodes are cut every ``horizon`` steps (LiRE's
envs only truncate), so terminals are all False and each episode's last step is a timeout.
LiRE's buffers carry no success flag.

LiRE's Metaworld data came from v2 envs with the goal observable (39-dim observations); current
Metaworld has v3 only, so policies trained on it are evaluated on v3.
"""

from __future__ import annotations

import os
import pickle
from pathlib import Path

import numpy as np

from clarify.data.dataset import OfflineDataset
from clarify.errors import ClarifyError
from clarify.tasks import TaskSpec, get_task

LIRE_SEEDS = (0, 1, 2)
STEPS_PER_QUALITY = 100_000
"""Quality q keeps the first q x 100,000 transitions of each seed."""


def lire_filename(seed: int) -> str:
    return f"saved_replay_buffer_1000000_seed{seed}.pkl"


class _NumpyOnlyUnpickler(pickle.Unpickler):
    """Unpickles plain containers and numpy arrays only: a pickle can run arbitrary code otherwise."""

    _ALLOWED_BUILTINS = {"dict", "list", "tuple", "set", "frozenset", "int", "float", "bool", "complex", "slice"}

    def find_class(self, module: str, name: str):
        if module == "numpy" or module.startswith("numpy."):
            return super().find_class(module, name)
        if module == "builtins" and name in self._ALLOWED_BUILTINS:
            return super().find_class(module, name)
        if module == "collections" and name == "OrderedDict":
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"refusing to load {module}.{name} (only numpy arrays are expected)")


def _read_buffer(path: Path) -> dict:
    if not path.is_file():
        raise ClarifyError(f"{path}: missing LiRE replay buffer file")
    try:
        with open(path, "rb") as f:
            buffer = _NumpyOnlyUnpickler(f).load()
    except Exception as exc:  # a corrupt pickle can raise almost anything
        detail = str(exc).strip().splitlines()
        raise ClarifyError(
            f"{path}: not a readable pickle ({type(exc).__name__}: {detail[0] if detail else 'no detail'})"
        ) from None
    if not isinstance(buffer, dict):
        raise ClarifyError(f"{path}: expected a dict of arrays, found {type(buffer).__name__}")
    return buffer


def _field(buffer: dict, path: Path, key: str, width: int, keep: int, task: str) -> np.ndarray:
    """The first ``keep`` rows of ``buffer[key]`` as ``(keep, width)`` float32, validated."""
    if key not in buffer:
        raise ClarifyError(f"{path}: '{key}': missing (keys present: {', '.join(map(str, buffer)) or 'none'})")
    try:
        array = np.asarray(buffer[key])
    except Exception:
        raise ClarifyError(f"{path}: '{key}': not an array") from None
    if array.dtype.kind not in "biuf":
        raise ClarifyError(f"{path}: '{key}': dtype {array.dtype}, expected numbers")
    # rewards and dones are (N, 1) in LiRE's files; accept (N,) as well.
    if width == 1 and array.ndim == 1:
        array = array[:, None]
    if array.ndim != 2 or array.shape[1] != width:
        raise ClarifyError(f"{path}: '{key}': shape {array.shape}, expected (N, {width}) for {task}")
    if len(array) < keep:
        raise ClarifyError(f"{path}: '{key}': has {len(array):,} transitions, the quality needs the first {keep:,}")
    array = np.array(array[:keep], dtype=np.float32)
    bad = ~np.isfinite(array)
    if bad.any():
        raise ClarifyError(f"{path}: '{key}': {int(bad.sum())} non-finite value(s), first at row {int(np.argwhere(bad)[0][0])}")
    return array


def transitions_per_seed(spec: TaskSpec, quality: float) -> int:
    """How many leading transitions of each seed a quality keeps; whole episodes only."""
    if not (np.isfinite(quality) and quality > 0):
        raise ClarifyError(f"quality must be > 0, got {quality}")
    keep = round(quality * STEPS_PER_QUALITY)
    if abs(keep - quality * STEPS_PER_QUALITY) > 1e-6 * max(1.0, keep) or keep % spec.horizon:
        raise ClarifyError(
            f"quality {quality:g} keeps {quality * STEPS_PER_QUALITY:g} transitions per seed, "
            f"not a whole number of {spec.horizon}-step {spec.name} episodes"
        )
    return keep


def import_lire(directory: str | os.PathLike, task: str, quality: float | None = None) -> OfflineDataset:
    """Read the three LiRE buffers of ``task`` in ``directory``; ``quality`` defaults to the paper's."""
    spec = get_task(task)
    quality = spec.paper_quality if quality is None else float(quality)
    keep = transitions_per_seed(spec, quality)
    directory = Path(directory)
    if not directory.is_dir():
        raise ClarifyError(f"{directory}: no such LiRE dataset directory")
    paths = [directory / lire_filename(seed) for seed in LIRE_SEEDS]
    for path in paths:  # fail on a missing file before spending time reading the others
        if not path.is_file():
            raise ClarifyError(f"{path}: missing LiRE replay buffer file")

    widths = {
        "observations": spec.obs_dim,
        "actions": spec.act_dim,
        "next_observations": spec.obs_dim,
        "rewards": 1,
        "dones": 1,
    }
    parts: dict[str, list[np.ndarray]] = {"observations": [], "actions": [], "rewards": []}
    for path in paths:
        buffer = _read_buffer(path)
        fields = {key: _field(buffer, path, key, width, keep, spec.name) for key, width in widths.items()}
        del buffer  # a full buffer is hundreds of MB; keep only the slices
        parts["observations"].append(fields["observations"])
        parts["actions"].append(fields["actions"])
        parts["rewards"].append(fields["rewards"][:, 0])

    n = keep * len(paths)
    timeouts = np.zeros(n, bool)
    timeouts[spec.horizon - 1 :: spec.horizon] = True
    return OfflineDataset(
        task=spec.name,
        observations=np.concatenate(parts["observations"]),
        actions=np.concatenate(parts["actions"]),
        rewards=np.concatenate(parts["rewards"]),
        terminals=np.zeros(n, bool),
        timeouts=timeouts,
        source="lire",
        quality=quality,
    )
