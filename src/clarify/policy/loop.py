"""The training loop of every policy learner: updates, loss averages, evaluations, checkpoints.

A learner hands ``run_updates`` its one-update function and what it does at an evaluation point;
the loop does the rest the same way for all of them (IQL, OPPO): it averages the update's losses
over every ``log_every`` updates, evaluates every ``eval_every`` updates and after the last one,
tells ``on_eval`` each score, then hands ``on_checkpoint`` a resumable state, and shows progress
(a bar on a terminal, a plain line an evaluation otherwise). ``LoopState`` is the part of a
checkpoint that belongs to the loop; each learner lays out its own checkpoint around it.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import torch


@dataclass
class LoopState:
    """Where a loop stands: all a checkpoint needs of the loop to continue it exactly."""

    loss_names: tuple[str, ...]
    step: int = 0
    """Updates done."""
    curve: list[tuple[int, float]] = field(default_factory=list)
    """(update, score) of every evaluation so far."""
    loss_history: list[tuple[int, dict[str, float]]] = field(default_factory=list)
    """(update, losses averaged over the preceding ``log_every`` updates)."""
    last_losses: dict[str, float] = field(default_factory=dict)
    loss_sum: torch.Tensor | None = None
    """The losses summed since the last log point (on the learner's device)."""
    loss_count: int = 0

    def __post_init__(self) -> None:
        self.last_losses = self.last_losses or dict.fromkeys(self.loss_names, float("nan"))


@dataclass
class LoopTimes:
    train_s: float = 0.0
    """Seconds of updates (evaluations, their callbacks and checkpoints excluded)."""
    eval_s: float = 0.0
    """Seconds of evaluations, their callbacks and checkpoints."""


def run_updates(
    update: Callable[[], torch.Tensor],
    state: LoopState,
    *,
    num_updates: int,
    eval_every: int,
    log_every: int,
    device: torch.device,
    evaluate: Callable[[int], float] | None,
    on_eval: Callable[[int, float, dict[str, float]], None] | None,
    checkpoint: Callable[[LoopState], dict[str, Any]] | None,
    on_checkpoint: Callable[[dict], None] | None,
    name: str,
    progress: bool,
) -> LoopTimes:
    """Run updates ``state.step + 1 .. num_updates``, advancing ``state`` in place.

    ``update()`` does one update and returns its losses (a tensor in ``state.loss_names`` order).
    At every evaluation point ``evaluate(step)`` (if given) scores the live policy, ``on_eval(step,
    score, losses)`` is told, and ``on_checkpoint(checkpoint(state))`` receives a resumable state
    (``checkpoint`` builds the learner's own layout around ``state``).
    """
    if state.loss_sum is None:
        state.loss_sum = torch.zeros(len(state.loss_names), device=device)
    bar = _progress_bar(name, num_updates, state.step, progress)
    times = LoopTimes()
    tick = time.perf_counter()
    for step in range(state.step + 1, num_updates + 1):
        state.loss_sum += update()
        state.loss_count += 1
        state.step = step
        is_last = step == num_updates
        if step % log_every == 0 or is_last:
            state.last_losses = dict(zip(state.loss_names, (state.loss_sum / state.loss_count).tolist()))
            state.loss_history.append((step, state.last_losses))
            state.loss_sum.zero_()
            state.loss_count = 0
            if bar is not None:
                postfix = {k.removesuffix("_loss"): f"{v:.3g}" for k, v in state.last_losses.items()}
                bar.set_postfix(postfix, refresh=False)
        if bar is not None:
            bar.update(1)
        if step % eval_every == 0 or is_last:
            _synchronize(device)
            now = time.perf_counter()
            times.train_s += now - tick
            score = None
            if evaluate is not None:
                score = float(evaluate(step))
                state.curve.append((step, score))
                if on_eval is not None:
                    on_eval(step, score, state.last_losses)
            if on_checkpoint is not None and checkpoint is not None:
                on_checkpoint(checkpoint(state))
            if bar is None and progress:  # not a terminal: plain log lines
                line = f"{name} update {step}/{num_updates}" + ("" if score is None else f" score {score:.4g}")
                print(line + "".join(f" {k} {v:.4g}" for k, v in state.last_losses.items()), flush=True)
            tick = time.perf_counter()
            times.eval_s += tick - now
    _synchronize(device)
    times.train_s += time.perf_counter() - tick
    if bar is not None:
        bar.close()
    return times


def _progress_bar(name: str, total: int, initial: int, progress: bool):
    if not progress or not sys.stderr.isatty():
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, desc=name, unit="upd", mininterval=1.0)


def _synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)
