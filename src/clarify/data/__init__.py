"""Offline datasets: the container, HDF5 I/O with validation, generators, LiRE import, segments."""

from clarify.data.dataset import OfflineDataset, TransitionView
from clarify.data.io import load_dataset, save_dataset
from clarify.data.segments import SegmentIndex

__all__ = ["OfflineDataset", "SegmentIndex", "TransitionView", "load_dataset", "save_dataset"]
