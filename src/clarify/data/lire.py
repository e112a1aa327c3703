"""Import LiRE's pickled SAC replay buffers (the datasets the paper used; NOTES.md).

A LiRE task directory holds ``saved_replay_buffer_1000000_seed{0,1,2}.pkl``, each a dict of numpy
arrays ``observations, actions, next_observations, rewards, dones`` (rewards and dones shaped
``(N, 1)``) written in env-step order; ``next_observations`` (the env's true s', also at an
episode's last step) is kept. Unpickling names only the globals that rebuild numpy arrays.
Quality q keeps the first q x 100,000 transitions of each seed; the seeds are concatenated in order
0, 1, 2. Episodes are cut every ``horizon`` steps (LiRE's envs only truncate), so terminals are all
False and each episode's last step is a timeout. LiRE's buffers carry no success flag.

LiRE's Metaworld data came from v2 envs with the goal observable (39-dim observations); current
Metaworld has v3 only, so policies trained on it are evaluated on v3.
"""

from __future__ import annotations

import importlib
import os
import pickle
from pathlib import Path

import numpy as np

from clarify.data.dataset import OfflineDataset, action_range_problem
from clarify.errors import ClarifyError
from clarify.tasks import TaskSpec, get_task

LIRE_SEEDS = (0, 1, 2)
STEPS_PER_QUALITY = 100_000
"""Quality q keeps the first q x 100,000 transitions of each seed."""


def lire_filename(seed: int) -> str:
    return f"saved_replay_buffer_1000000_seed{seed}.pkl"


_ALLOWED_GLOBALS = frozenset(
    {
        # How numpy pickles an array (protocol <= 4: _reconstruct + ndarray + dtype; protocol 5: _frombuffer),
        # under numpy 2's module names and numpy 1's (numpy.core was renamed numpy._core).
        ("numpy._core.multiarray", "_reconstruct"),
        ("numpy.core.multiarray", "_reconstruct"),
        ("numpy._core.numeric", "_frombuffer"),
        ("numpy.core.numeric", "_frombuffer"),
        ("numpy._core.multiarray", "scalar"),
        ("numpy.core.multiarray", "scalar"),
        ("numpy", "ndarray"),
        ("numpy", "dtype"),
        ("_codecs", "encode"),  # protocol 2 stores an array's raw bytes as a latin-1 string
        # The containers LiRE's buffers use.
        ("builtins", "dict"),
        ("builtins", "list"),
        ("collections", "OrderedDict"),
    }
)
"""The only globals a LiRE pickle may name. Everything else is refused: any other callable (even
inside numpy, e.g. ``numpy.testing._private.utils.runstring``) could run code while loading."""


class _RefusedGlobal(Exception):
    def __init__(self, module: str, name: str):
        super().__init__(f"{module}.{name}")


class _ArraysOnlyUnpickler(pickle.Unpickler):
    """Rebuilds numpy arrays inside dicts and lists, and nothing else (``_ALLOWED_GLOBALS``)."""

    def find_class(self, module: str, name: str):
        if (module, name) not in _ALLOWED_GLOBALS:
            raise _RefusedGlobal(module, name)
        if module.startswith("numpy.core.") and hasattr(np, "_core"):  # numpy 1 pickle read by numpy 2
            module = "numpy._core." + module.removeprefix("numpy.core.")
        return getattr(importlib.import_module(module), name)

    def persistent_load(self, pid):
        raise _RefusedGlobal("persistent id", repr(pid)[:40])


def _read_buffer(path: Path) -> dict:
    if not path.is_file():
        raise ClarifyError(f"{path}: missing LiRE replay buffer file")
    try:
        with open(path, "rb") as f:
            buffer = _ArraysOnlyUnpickler(f).load()
    except _RefusedGlobal as refused:
        raise ClarifyError(
            f"{path}: refusing to load {refused} (a LiRE buffer holds only numpy arrays; other globals could run code)"
        ) from None
    except Exception as exc:  # noqa: BLE001  # a corrupt pickle can raise almost anything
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
    except Exception:  # noqa: BLE001  # whatever the object is, it is not an array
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
        first = int(np.argwhere(bad)[0][0])
        raise ClarifyError(f"{path}: '{key}': {int(bad.sum())} non-finite value(s), first at row {first}")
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
    parts: dict[str, list[np.ndarray]] = {"observations": [], "actions": [], "next_observations": [], "rewards": []}
    for path in paths:
        buffer = _read_buffer(path)
        fields = {key: _field(buffer, path, key, width, keep, spec.name) for key, width in widths.items()}
        del buffer  # a full buffer is hundreds of MB; keep only the slices
        if problem := action_range_problem(fields["actions"]):
            raise ClarifyError(f"{path}: 'actions': {problem}")
        for key in ("observations", "actions", "next_observations"):
            parts[key].append(fields[key])
        parts["rewards"].append(fields["rewards"][:, 0])

    n = keep * len(paths)
    timeouts = np.zeros(n, bool)
    timeouts[spec.horizon - 1 :: spec.horizon] = True
    return OfflineDataset(
        task=spec.name,
        observations=np.concatenate(parts["observations"]),
        next_observations=np.concatenate(parts["next_observations"]),
        actions=np.concatenate(parts["actions"]),
        rewards=np.concatenate(parts["rewards"]),
        terminals=np.zeros(n, bool),
        timeouts=timeouts,
        source="lire",
        quality=quality,
    )
