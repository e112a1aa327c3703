"""The preference buffer D_p: labelled queries in the order they were asked (DESIGN.md's ``labels.npz``)."""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np

from clarify.errors import ClarifyError, one_line
from clarify.feedback.labels import Label, is_answered

FIELDS = {"start0": np.int64, "start1": np.int64, "label": np.int8, "round": np.int32}
"""The arrays of ``labels.npz`` and their dtypes."""


def load_labels(path: str | Path) -> dict[str, np.ndarray]:
    """The arrays of a ``labels.npz`` checked against the run contract (exactly :data:`FIELDS` with their
    dtypes, one dimension each, equal lengths, every label a :class:`Label`, segment starts and rounds
    >= 0), or one ClarifyError line naming the file and what is wrong. Nothing in it is unpickled."""
    path = Path(path)
    try:
        archive = np.load(path, allow_pickle=False)
        if not isinstance(archive, np.lib.npyio.NpzFile):
            raise ClarifyError(f"{path}: not a labels.npz archive (it holds a single array)")
        with archive:
            names = sorted(archive.files)
            if names != sorted(FIELDS):
                raise ClarifyError(f"{path}: holds arrays {', '.join(names) or 'none'}, expected "
                                   f"{', '.join(sorted(FIELDS))}")
            arrays = {name: archive[name] for name in FIELDS}
    except OSError as error:
        raise ClarifyError(f"{path}: {one_line(error.strerror or str(error), 120)}") from None
    except (ValueError, EOFError, zipfile.BadZipFile) as error:  # truncated, empty, pickled objects, not an npz
        raise ClarifyError(f"{path}: not a valid labels.npz ({one_line(str(error) or type(error).__name__, 120)})"
                           ) from None
    for name, dtype in FIELDS.items():
        if arrays[name].dtype != np.dtype(dtype) or arrays[name].ndim != 1:
            raise ClarifyError(f"{path}: array {name!r} must be one-dimensional {np.dtype(dtype)}, got "
                               f"{arrays[name].ndim}-d {arrays[name].dtype}")
    lengths = {name: len(a) for name, a in arrays.items()}
    if len(set(lengths.values())) > 1:
        raise ClarifyError(f"{path}: arrays of different lengths ({', '.join(f'{k} {v}' for k, v in lengths.items())})")
    outside = ~np.isin(arrays["label"], [int(label) for label in Label])
    if outside.any():
        at = int(np.flatnonzero(outside)[0])
        raise ClarifyError(f"{path}: label {int(arrays['label'][at])} at index {at} is not one of "
                           f"{min(Label)}..{max(Label)} ({', '.join(label.name.lower() for label in Label)})")
    for name in ("start0", "start1", "round"):
        if (arrays[name] < 0).any():
            raise ClarifyError(f"{path}: array {name!r} holds a negative value")
    return arrays


class PreferenceBuffer:
    """Growing arrays ``start0, start1, label, round``."""

    def __init__(self) -> None:
        self.start0 = np.zeros(0, np.int64)
        self.start1 = np.zeros(0, np.int64)
        self.label = np.zeros(0, np.int8)
        self.round = np.zeros(0, np.int32)

    def __len__(self) -> int:
        return len(self.label)

    def add(self, queries: np.ndarray, labels: np.ndarray, round_index: int) -> None:
        queries = np.asarray(queries, np.int64).reshape(-1, 2)
        labels = np.asarray(labels, np.int8)
        if len(queries) != len(labels):
            raise ValueError("queries and labels differ in length")
        self.start0 = np.concatenate([self.start0, queries[:, 0]])
        self.start1 = np.concatenate([self.start1, queries[:, 1]])
        self.label = np.concatenate([self.label, labels])
        self.round = np.concatenate([self.round, np.full(len(labels), round_index, np.int32)])

    @property
    def queries(self) -> np.ndarray:
        return np.stack([self.start0, self.start1], axis=1)

    def counts(self) -> dict:
        clear = int(is_answered(self.label).sum())
        total = len(self)
        return {
            "total": total,
            "clear": clear,
            "no_cop": total - clear,
            "clarity_ratio": clear / total if total else float("nan"),
        }

    def state_dict(self) -> dict[str, np.ndarray]:
        """The four arrays (copies), exactly the ``labels.npz`` contract."""
        return {name: getattr(self, name).copy() for name in FIELDS}

    def load_state_dict(self, state: dict) -> None:
        try:
            # An empty list (the checkpoint of a run with a pending batch and no label yet) reads back as float64.
            arrays = {name: np.asarray(state[name]).astype(dtype, casting="same_kind" if len(state[name]) else "unsafe")
                      for name, dtype in FIELDS.items()}
        except (KeyError, TypeError, ValueError) as exc:
            raise ClarifyError(f"not a preference buffer state ({exc})") from None
        if len({len(a) for a in arrays.values()}) != 1 or any(a.ndim != 1 for a in arrays.values()):
            raise ClarifyError("not a preference buffer state (arrays of different lengths)")
        for name, array in arrays.items():
            setattr(self, name, array)
