"""A sweep's live progress: cells done / running / failed and an ETA, as a tqdm bar on a terminal and as
``[HH:MM:SS] n/N cells: ...; ETA ...`` lines otherwise (a line only when a count changes)."""

from __future__ import annotations

import math
import sys
import time


def duration(seconds: float | None) -> str:
    """``42s``, ``3m07s``, ``2h05m``; ``?`` when unknown."""
    if seconds is None or not math.isfinite(seconds):
        return "?"
    seconds = int(round(seconds))
    if seconds >= 3600:
        return f"{seconds // 3600}h{seconds % 3600 // 60:02d}m"
    return f"{seconds // 60}m{seconds % 60:02d}s" if seconds >= 60 else f"{seconds}s"


class Progress:
    """Cells done / running / failed and an ETA: a tqdm bar on a terminal, plain lines otherwise."""

    def __init__(self, total: int, done: int, workers: int, live: bool | None = None, stream=None):
        self.total, self.done, self.failed, self.workers = total, done, 0, workers
        self.stream = stream or sys.stdout
        self.live = self.stream.isatty() if live is None else live
        self.durations: list[float] = []
        self._last = ""
        self._bar = None
        if self.live:
            from tqdm.auto import tqdm

            self._bar = tqdm(total=total, initial=done, unit="cell", desc="sweep", file=self.stream)

    def eta(self, running: int, pending: int) -> float | None:
        if not self.durations:
            return None
        per_cell = sum(self.durations) / len(self.durations)
        return per_cell * (pending + running / 2) / max(1, self.workers)

    def line(self, running: int, pending: int) -> str:
        return (f"{self.done + self.failed}/{self.total} cells: {self.done} done, {running} running, "
                f"{self.failed} failed, {pending} pending; ETA {duration(self.eta(running, pending))}")

    def update(self, running: int, pending: int) -> None:
        if self._bar is not None:
            self._bar.n = self.done + self.failed
            self._bar.set_postfix_str(f"running {running}, failed {self.failed}, "
                                      f"ETA {duration(self.eta(running, pending))}")
            return
        text = self.line(running, pending)
        if text.split(";")[0] != self._last.split(";")[0]:
            print(f"[{time.strftime('%H:%M:%S')}] {text}", file=self.stream, flush=True)
        self._last = text

    def note(self, text: str) -> None:
        if self._bar is not None:
            self._bar.write(text, file=self.stream)
        else:
            print(text, file=self.stream, flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
