"""Videos of stored segments, rendered once and cached on disk by segment start.

Every video of a run has the same length (the run's segment length H) and frame rate: the paper
showed 50-step segments as 1.5-second clips, so the rate is H / 1.5 frames per second (33 for
H = 50). The cache folder is keyed by H and frame size, so a video is never reused at another
length. Rendering uses ``clarify.data.render.write_render`` (H.264, yuv420p, written atomically).
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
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


class DatasetRenderer:
    """``render(start, out)`` for one dataset: one env and GL context, kept on one thread of its own.

    Making the env costs seconds per video otherwise (2.3 s of a 6-step dial-turn clip's 6.3 s
    here), and an OpenGL context must stay on the thread that made it, whichever thread asks.
    """

    def __init__(self, dataset: OfflineDataset, segment_length: int, size: int = DEFAULT_SIZE):
        from clarify.data.render import render_seed
        from clarify.tasks.render import StateRenderer

        self.dataset, self.segment_length, self.size = dataset, segment_length, size
        self._states = StateRenderer(dataset.task, size, render_seed(dataset))
        self._thread = ThreadPoolExecutor(max_workers=1, thread_name_prefix="clarify-render")

    def __call__(self, start: int, out: Path) -> None:
        self._thread.submit(self._write, int(start), out).result()

    def _write(self, start: int, out: Path) -> None:
        from clarify.data.render import write_render

        write_render(self.dataset, start, self.segment_length, out, size=self.size,
                     fps=clip_fps(self.segment_length), renderer=self._states)

    def close(self) -> None:
        """Free the env on its own thread and stop the thread."""
        self._thread.submit(self._states.close).result()
        self._thread.shutdown()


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

    def close(self) -> None:
        """Free what the renderer holds (a :class:`DatasetRenderer`'s env); other renderers hold nothing."""
        close = getattr(self._render, "close", None)
        if close is not None:
            close()
