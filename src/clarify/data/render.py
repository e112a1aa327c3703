"""Frames for a stored segment, by replaying its recorded simulator states, and the files
``clarify data render`` writes from them (a PNG strip, an H.264 MP4 or a GIF)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from clarify.data.dataset import OfflineDataset
from clarify.data.io import check_writable
from clarify.errors import ClarifyError
from clarify.runs import atomic_write
from clarify.tasks.render import StateRenderer, render_states

FORMATS = (".png", ".mp4", ".gif")
"""What ``write_render`` writes, by the output's extension."""
MIN_SIZE = 16
MAX_SIZE = 480
"""Frames are square; DMControl's offscreen framebuffer is 640 x 480, so 480 is the largest size every task renders."""


def check_segment(dataset: OfflineDataset, start: int, length: int) -> None:
    """A one-line ``ClarifyError`` unless ``[start, start + length)`` lies inside one episode of a
    dataset with recorded simulator states."""
    if dataset.qpos is None or dataset.qvel is None:
        raise ClarifyError(
            f"dataset of task {dataset.task} (source {dataset.source}) has no recorded simulator states "
            "(infos/qpos, infos/qvel), so its segments cannot be rendered"
        )
    n = len(dataset)
    if length < 1:
        raise ClarifyError(f"segment length must be >= 1, got {length}")
    if not 0 <= start < n:
        raise ClarifyError(f"segment start {start} lies outside the dataset (rows 0..{n - 1})")
    episode = int(np.searchsorted(dataset.episode_starts, start, side="right")) - 1
    episode_end = int(dataset.episode_starts[episode] + dataset.episode_lengths[episode])
    if start + length > episode_end:
        where = "the dataset's end" if episode_end == n else f"the end of episode {episode}"
        raise ClarifyError(
            f"segment [{start}, {start + length}) crosses {where} at row {episode_end}: "
            f"at most {episode_end - start} steps fit from row {start}"
        )


def render_segment(dataset: OfflineDataset, start: int, length: int, size: int = 128) -> np.ndarray:
    """``(length, size, size, 3)`` uint8 frames of ``dataset[start:start + length]``."""
    check_segment(dataset, start, length)
    return _render_rows(dataset, np.arange(start, start + length), size)


def render_seed(dataset: OfflineDataset) -> int:
    """The seed whose env has the dataset's Metaworld variations (an unseeded file renders with 0)."""
    return max(dataset.seed, 0)


def _render_rows(dataset: OfflineDataset, rows: np.ndarray, size: int,
                 renderer: StateRenderer | None = None) -> np.ndarray:
    assert dataset.qpos is not None and dataset.qvel is not None
    variation = None if dataset.variation is None else int(dataset.variation[rows[0]])
    if renderer is None:
        return render_states(dataset.task, dataset.qpos[rows], dataset.qvel[rows], variation, size,
                             seed=render_seed(dataset))
    if (renderer.spec.name, renderer.size, renderer.seed) != (dataset.task, size, render_seed(dataset)):
        raise ValueError(f"a renderer of {renderer.spec.name} at {renderer.size} px, seed {renderer.seed}, "
                         f"cannot render {dataset.task} at {size} px, seed {render_seed(dataset)}")
    return renderer.frames(dataset.qpos[rows], dataset.qvel[rows], variation)


def write_render(
    dataset: OfflineDataset,
    start: int,
    length: int,
    out: str | os.PathLike,
    size: int = 128,
    tiles: int = 8,
    fps: int = 33,
    renderer: StateRenderer | None = None,
) -> int:
    """Render ``dataset[start:start + length]`` to ``out`` and return the number of frames written.

    ``.png``: a strip of ``min(tiles, length)`` evenly spaced frames side by side (only those are
    rendered); ``.mp4``: H.264 in ``yuv420p`` (what browsers play) at ``fps``, an odd ``size``
    padded by one pixel; ``.gif``: every frame at ``fps``. Everything is checked before rendering;
    the file is written through a temp file and renamed into place. ``renderer``: an open
    :class:`StateRenderer` of the dataset's task, ``size`` and :func:`render_seed` to reuse (else a
    temporary one).
    """
    out = Path(out)
    suffix = out.suffix.lower()
    if suffix not in FORMATS:
        given = out.suffix or "(no extension)"
        raise ClarifyError(f"{out}: unknown output format {given!r}; use one of {', '.join(FORMATS)}")
    if not MIN_SIZE <= size <= MAX_SIZE:
        raise ClarifyError(f"frame size must be in [{MIN_SIZE}, {MAX_SIZE}] pixels, got {size}")
    if tiles < 1:
        raise ClarifyError(f"tiles must be >= 1, got {tiles}")
    if fps < 1:
        raise ClarifyError(f"fps must be >= 1, got {fps}")
    check_segment(dataset, start, length)
    check_writable(out)

    import imageio.v2 as imageio

    if suffix == ".png":
        rows = start + np.unique(np.linspace(0, length - 1, min(tiles, length)).round().astype(int))
        frames = _render_rows(dataset, rows, size, renderer)
    else:
        frames = _render_rows(dataset, np.arange(start, start + length), size, renderer)
    def write(tmp: Path) -> None:
        if suffix == ".png":
            imageio.imwrite(tmp, np.concatenate(list(frames), axis=1), format="png")
        elif suffix == ".mp4":
            even = np.pad(frames, ((0, 0), (0, size % 2), (0, size % 2), (0, 0)), mode="edge")
            imageio.mimwrite(
                tmp, list(even), format="FFMPEG", fps=fps, codec="libx264", pixelformat="yuv420p",
                macro_block_size=2, ffmpeg_params=["-movflags", "+faststart"],
            )
        else:
            imageio.mimwrite(tmp, list(frames), format="GIF", duration=1000 / fps, loop=0)

    atomic_write(out, write)
    return len(frames)
