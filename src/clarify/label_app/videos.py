"""Videos of stored segments, rendered once and cached on disk by segment start.

Every video of a run has the same length (the run's segment length H) and frame rate: the paper
showed 50-step segments as 1.5-second clips, so the rate is H / 1.5 frames per second (33 for
H = 50). The cache folder is keyed by H and frame size, so a video is never reused at another
length. Rendering uses ``clarify.data.render.write_render`` (H.264, yuv420p, written atomically).
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterable
from pathlib import Path

from clarify.data.dataset import OfflineDataset

CLIP_SECONDS = 1.5
"""How long one segment plays (the paper's 50 steps in 1.5 s)."""
DEFAULT_SIZE = 256
"""Frame size in pixels (square)."""

Renderer = Callable[[int, Path], None]
"""``render(start, out)`` writes the MP4 of the segment starting at row ``start`` to ``out``."""


def clip_fps(segment_length: int) -> int:
    return max(1, round(segment_length / CLIP_SECONDS))


def dataset_renderer(dataset: OfflineDataset, segment_length: int, size: int = DEFAULT_SIZE) -> Renderer:
    from clarify.data.render import write_render

    fps = clip_fps(segment_length)

    def render(start: int, out: Path) -> None:
        write_render(dataset, int(start), segment_length, out, size=size, fps=fps)

    return render


class VideoCache:
    """``<root>/h<H>-s<size>/<start>.mp4``; renders missing videos on request, one at a time."""

    def __init__(self, root: str | Path, segment_length: int, size: int, render: Renderer):
        self.folder = Path(root) / f"h{segment_length}-s{size}"
        self.fps = clip_fps(segment_length)
        self._render = render
        self._lock = threading.Lock()

    def path(self, start: int) -> Path:
        return self.folder / f"{int(start)}.mp4"

    def ready(self, start: int) -> bool:
        return self.path(start).is_file()

    def ensure(self, starts: Iterable[int], on_done: Callable[[int], None] | None = None) -> None:
        """Render every start that has no video yet, in the order given."""
        for start in starts:
            with self._lock:
                if not self.ready(start):
                    self.folder.mkdir(parents=True, exist_ok=True)
                    self._render(int(start), self.path(start))
            if on_done is not None:
                on_done(int(start))
