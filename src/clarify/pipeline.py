"""Algorithm 1 for one run of any method: label rounds → reward model (→ encoder) → relabel → policy → evaluate.

``Run(config, dataset, out)`` loads the dataset and builds every part of the method (``methods``)
before anything is written, so a config or dataset a user got wrong fails with one line and
leaves no file. ``Run.execute()`` then locks the run directory and runs or resumes it:

- a round is asked as batches of pending queries (``pending()``, answered by ``answer(labels)``):
  the scripted teacher answers at once, a person through the labelling app whenever they like;
  after every proposal and every answer the labels, the RNG states, the feedback protocol and the
  pending batch are checkpointed (``checkpoints/loop.pt``; ``labels.npz`` is rewritten), and after
  every round the models (``checkpoints/models.pt``), so a restart shows the same pending batch;
- the policy learner checkpoints at every evaluation (``checkpoints/policy_state.pt``);
- re-running resumes from the last checkpoint; records logged after it are dropped from
  ``metrics.jsonl`` so each round and evaluation appears once; a finished run answers with its
  summary, but only for the same config and dataset content.

``summary.json["cost"]`` says where this process's wall-clock time went (``Stopwatch`` sections, see
``Run.cost_breakdown``; docs/performance.md).

The pipeline knows no method by name: the method's parts decide what happens in each phase.
"""

from __future__ import annotations

import functools
import json
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
from scipy.stats import spearmanr

from clarify.configs import RunConfig, as_dict
from clarify.data.io import load_dataset
from clarify.data.segments import SegmentIndex
from clarify.errors import ClarifyError
from clarify.feedback.buffer import PreferenceBuffer
from clarify.feedback.labels import Label, is_answered
from clarify.feedback.queries import sample_queries
from clarify.feedback.teacher import ScriptedTeacher, Teacher
from clarify.methods import Ingredients, LabelRounds, Parts, build_parts, get_method
from clarify.policy.base import LabelledPairs
from clarify.policy.evaluate import PolicyEvaluator
from clarify.reward.base import RewardModel
from clarify.runs import DEFAULT_IGNORE, RunDir, file_digest, jsonable, save_npz, save_torch
from clarify.seeds import Seeds
from clarify.selection.diagnostics import round_diagnostics
from clarify.selection.types import SelectionContext
from clarify.tasks import feedback_budget, get_task

LOOP_CHECKPOINT = "loop.pt"
MODELS_CHECKPOINT = "models.pt"
POLICY_CHECKPOINT = "policy_state.pt"


def heldout_queries(
    segments: SegmentIndex, teacher: ScriptedTeacher, rng: np.random.Generator, n_pairs: int, n_segments: int
) -> tuple[np.ndarray, np.ndarray]:
    """Random pairs the teacher would not skip, and random segments; drawn from their own stream."""
    pairs = np.zeros((0, 2), np.int64)
    for _ in range(100):
        if len(pairs) >= n_pairs:
            break
        pool = sample_queries(segments, rng, 4 * n_pairs)
        returns = teacher.segment_returns(pool.ravel()).reshape(-1, 2)
        clear = np.abs(returns[:, 0] - returns[:, 1]) >= teacher.skip_threshold
        pairs = np.concatenate([pairs, pool[clear]])
    return pairs[:n_pairs], segments.sample(rng, n_segments)


def reward_quality(model: RewardModel, teacher: ScriptedTeacher, pairs: np.ndarray, segments: np.ndarray) -> dict:
    """pair_accuracy and return_spearman on held-out data (evaluation: may read true returns)."""
    out: dict[str, float | None] = {"pair_accuracy": None, "return_spearman": None}
    if len(pairs):
        predicted = model.predict_segment_returns(pairs.ravel()).reshape(-1, 2)
        true = teacher.segment_returns(pairs.ravel()).reshape(-1, 2)
        out["pair_accuracy"] = float(((predicted[:, 1] > predicted[:, 0]) == (true[:, 1] > true[:, 0])).mean())
    if len(segments) > 1:
        rho = spearmanr(model.predict_segment_returns(segments), teacher.segment_returns(segments)).statistic
        out["return_spearman"] = None if np.isnan(rho) else float(rho)
    return out


class Stopwatch:
    """Wall-clock seconds (``time.perf_counter``) per named section, summed over every time it ran.

    Each second is counted once: a section that runs inside another is taken out of the outer one,
    so the sections add up to at most the time they span.
    """

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self._inner: list[float] = []
        """For each open section, innermost last: the seconds of the sections that ran inside it."""

    @contextmanager
    def section(self, name: str) -> Iterator[None]:
        start = time.perf_counter()
        self._inner.append(0.0)
        try:
            yield
        finally:
            elapsed = time.perf_counter() - start
            self.add(name, elapsed - self._inner.pop())
            if self._inner:
                self._inner[-1] += elapsed

    def add(self, name: str, seconds: float) -> None:
        self.seconds[name] = self.seconds.get(name, 0.0) + seconds

    def move(self, source: str, target: str, seconds: float) -> None:
        """Count ``seconds`` of ``source``'s time (at most all of it) as ``target``'s."""
        seconds = min(max(seconds, 0.0), self[source])
        self.add(source, -seconds)
        self.add(target, seconds)

    def __getitem__(self, name: str) -> float:
        return self.seconds.get(name, 0.0)


COST_SECTIONS = {
    "load_s": "load",
    "rounds": {
        "selection_s": "rounds.selection",
        "teacher_s": "rounds.teacher",
        "encoder_s": "rounds.encoder",
        "reward_s": "rounds.reward",
        "diagnostics_s": "rounds.diagnostics",
        "checkpoints_s": "rounds.checkpoints",
    },
    "relabel_s": "relabel",
    "policy": {
        "compile_s": "policy.compile",
        "updates_s": "policy.updates",
        "evaluation_s": "policy.evaluation",
        "checkpoints_s": "policy.checkpoints",
    },
}
"""``summary.json["cost"]``'s fields -> the ``Stopwatch`` section each reports (docs/performance.md)."""


DATASET_KEYS = ("dataset", "dataset_sha256")
"""The keys of ``config.json`` that name the run's dataset file and its content."""


def config_payload(config: RunConfig, profile: str | None, dataset_path: Path | None = None) -> dict:
    """What ``config.json`` holds for ``config``: its settings with the budget resolved (0 -> the paper's), the
    profile, and the dataset's path and sha256 (left out when ``dataset_path`` is None)."""
    payload = as_dict(config)
    payload["feedback"] = feedback_budget(config.task, config.feedback)
    payload["profile"] = profile
    if dataset_path is not None:
        payload["dataset"] = str(dataset_path.resolve())
        payload["dataset_sha256"] = file_digest(dataset_path)
    return payload


@functools.cache
def setting_defaults() -> dict:
    """Every setting's default, laid out as ``config.json``: a stored config that predates a setting is
    the same run as one holding that setting's default (``runs.config_diff``)."""
    return json.loads(json.dumps(jsonable(as_dict(RunConfig()))))


class Run:
    """One run of Algorithm 1 on one dataset, resumable after every round and every evaluation."""

    def __init__(
        self,
        config: RunConfig,
        dataset_path: str | Path,
        out_dir: str | Path,
        teacher: Teacher | None = None,
        progress: bool = True,
        profile: str | None = None,
    ):
        self._started = time.perf_counter()
        self.cost = Stopwatch()
        """Where this process's time went (``summary.json["cost"]``)."""
        self._rounds_closed_here = 0
        self._resumed = False
        # Everything a user can get wrong is checked here, before anything is written.
        self.config, self.profile, self.progress = config, profile, progress
        self.spec = get_task(config.task)
        self.method = get_method(config.method)
        self.dataset_path = Path(dataset_path)
        with self.cost.section("load"):  # the dataset and every part of the method
            self.dataset = load_dataset(self.dataset_path)
            if self.dataset.task != self.spec.name:
                raise ClarifyError(
                    f"{self.dataset_path}: dataset is for task {self.dataset.task!r}, "
                    f"but the run asks for {self.spec.name!r}"
                )
            self.dir = RunDir(out_dir)
            self.budget = feedback_budget(config.task, config.feedback)
            self.seeds = Seeds(config.seed)
            self.view = self.dataset.view()
            self.segments = SegmentIndex.of(self.view, config.segment_length)
            self.rngs = {"selection": self.seeds.rng("selection"), "teacher": self.seeds.rng("teacher")}
            self.scripted_teacher = ScriptedTeacher(
                self.dataset, self.segments, config.teacher, self.rngs["teacher"]
            )
            self.teacher = teacher or self.scripted_teacher
            self.parts: Parts = build_parts(
                self.method,
                Ingredients(config, self.view, self.segments, self.scripted_teacher, self.seeds),
                self.budget,
            )
        self.buffer = PreferenceBuffer()
        self.round_index = 0
        """The round being asked (rounds before it are closed or, after a kill, about to be)."""
        self.closed_rounds = 0
        self._pending: np.ndarray | None = None
        self.quality: dict | None = None
        self._heldout_cache: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._payload = self._config_payload()
        self._writer: Any = None
        self._bar: Any = None

    # -- bookkeeping ---------------------------------------------------------------------------
    def _config_payload(self) -> dict:
        return config_payload(self.config, self.profile, self.dataset_path)

    @staticmethod
    def finished_summary(config: RunConfig, out_dir: str | Path, profile: str | None = None) -> dict | None:
        """The summary of ``config``'s finished run in ``out_dir``, or None when it has not finished there: what
        ``execute`` would answer, without loading a dataset or building a part (so its file and content are not
        compared; ``execute`` does that). A directory holding another run, or files that do not hold what a run
        writes, raise the ClarifyError ``execute`` would raise."""
        run_dir = RunDir(out_dir)
        payload = config_payload(config, profile)
        if not run_dir.is_finished(payload, ignore=(*DEFAULT_IGNORE, *DATASET_KEYS), defaults=setting_defaults()):
            return None
        return run_dir.read_summary()

    def _scalar(self, tag: str, value: Any, step: int) -> None:
        if self._writer is not None and value is not None:
            self._writer.add_scalar(tag, float(value), step)

    # -- state on disk ----------------------------------------------------------------------
    def _save_progress(self) -> None:
        """The loop's progress (small; after every proposal and answer): labels, RNGs, protocol, pending batch."""
        with self.cost.section("rounds.checkpoints"):
            self._write_progress()

    def _write_progress(self) -> None:
        parts = self.parts
        state = {
            "round": self.round_index,
            "buffer": {k: np.asarray(v).tolist() for k, v in self.buffer.state_dict().items()},
            "rngs": {k: g.bit_generator.state for k, g in self.rngs.items()},
            "feedback": parts.feedback.state_dict() if parts.feedback else None,
            "pending": None if self._pending is None else self._pending.tolist(),
        }
        self.dir.save_checkpoint(LOOP_CHECKPOINT, state)
        # The checkpoint holds the buffer too, so labels.npz can always be rewritten from it.
        save_npz(self.dir.labels, **self.buffer.state_dict())

    def _save_models(self) -> None:
        """The models after the last closed round (larger; once per round)."""
        parts = self.parts
        with self.cost.section("rounds.checkpoints"):
            self.dir.save_checkpoint(
                MODELS_CHECKPOINT,
                {
                    "closed_rounds": self.closed_rounds,
                    "reward": parts.reward.state_dict() if parts.reward else None,
                    "encoder": parts.encoder.state_dict() if parts.encoder else None,
                },
            )

    def _restore(self) -> None:
        """Continue from the checkpoints: the models of the last closed round, then the loop's progress."""
        parts = self.parts
        models = self.dir.load_checkpoint(MODELS_CHECKPOINT)
        if models is not None:
            for part, saved in ((parts.reward, models["reward"]), (parts.encoder, models["encoder"])):
                if part is not None and saved is not None:
                    part.load_state_dict(saved)
            self.closed_rounds = int(models["closed_rounds"])
        progress = self.dir.load_checkpoint(LOOP_CHECKPOINT)
        if progress is not None:
            self.buffer.load_state_dict({k: np.asarray(v) for k, v in progress["buffer"].items()})
            for key, value in progress["rngs"].items():
                self.rngs[key].bit_generator.state = value
            if parts.feedback is not None and progress["feedback"] is not None:
                parts.feedback.load_state_dict(progress["feedback"])
            self.round_index = int(progress["round"])
            self._pending = None if progress["pending"] is None else np.asarray(progress["pending"], np.int64)
        dropped = self.dir.drop_metrics(
            lambda r: r.get("event") == "round" and r.get("round", -1) >= self.closed_rounds
        )
        if models is not None or progress is not None:  # a kill before the first answer resumes too
            self._resumed = True
            self.dir.log(
                "resume",
                closed_rounds=self.closed_rounds,
                labels=len(self.buffer),
                pending=0 if self._pending is None else len(self._pending),
                dropped_records=dropped,
            )
        target = self._round_target()
        if target > 0 and self.closed_rounds <= self.round_index and self._answered_in_round() == target:
            self._close_round()  # killed after the round's last answer, before its models were saved

    # -- phase 1: label rounds, one batch of pending queries at a time -------------------------
    @property
    def budget_spent(self) -> bool:
        return self.parts.feedback is None or len(self.buffer) >= self.budget

    def _round_target(self) -> int:
        """Labels the current round asks for: M, or what is left of the budget."""
        before = int((self.buffer.round < self.round_index).sum())
        return min(self.config.query_batch, self.budget - before)

    def _answered_in_round(self) -> int:
        return int((self.buffer.round == self.round_index).sum())

    def pending(self) -> np.ndarray | None:
        """The ``(k, 2)`` queries waiting for answers; proposed (and persisted) when none wait; None once the
        budget is spent. A restart shows the same pending batch, not a new draw."""
        if self._pending is None and not self.budget_spent:
            parts = self.parts
            assert parts.feedback is not None
            context = SelectionContext(
                self.segments,
                self.buffer,
                disagreement=parts.reward.disagreement if parts.reward else None,
                embed=parts.encoder.embed if parts.encoder else None,
            )
            remaining = self._round_target() - self._answered_in_round()
            with self.cost.section("rounds.selection"):
                proposed = parts.feedback.propose(
                    context, self.rngs["selection"], remaining, first_round=self.round_index == 0
                )
            self._pending = np.asarray(proposed, np.int64).reshape(-1, 2)
            self._save_progress()
        return self._pending

    def answer(self, labels: np.ndarray) -> bool:
        """Answers to every pending query, in order; returns True when they closed the round (models trained)."""
        queries = self._pending
        if queries is None:
            raise ClarifyError("no queries are pending")
        labels = np.asarray(labels).reshape(-1)
        if len(labels) != len(queries) or not np.isin(labels, [int(v) for v in Label]).all():
            raise ClarifyError(f"expected {len(queries)} labels in {{0, 1, 2, 3}}, got {labels.tolist()}")
        labels = labels.astype(np.int8)
        assert self.parts.feedback is not None
        self.parts.feedback.receive(queries, labels)
        self.buffer.add(queries, labels, self.round_index)
        self._pending = None
        closed = self._answered_in_round() == self._round_target()
        if closed:
            self._close_round()
        else:
            self._save_progress()
        return closed

    def _close_round(self) -> None:
        """Train on the round's labels (encoder, then reward model), log the round, checkpoint."""
        cfg, parts = self.config, self.parts
        assert parts.feedback is not None
        t0 = time.time()
        r = self.round_index
        encoder_losses = {}
        if parts.encoder is not None:
            steps = cfg.encoder.n_init_steps if r == 0 else cfg.encoder.n_emb_steps
            with self.cost.section("rounds.encoder"):
                encoder_losses = parts.encoder.train(self.buffer, steps)
        reward_stats = {}
        if parts.reward is not None and (parts.reward.trains_every_round or self.budget_spent):
            with self.cost.section("rounds.reward"):
                pairs = parts.feedback.training_pairs(self.buffer.queries, self.buffer.label)
                reward_stats = parts.reward.train(*pairs)
            with self.cost.section("rounds.diagnostics"):
                self.quality = reward_quality(parts.reward, self.scripted_teacher, *self._heldout())
        quality = self.quality or {"pair_accuracy": None, "return_spearman": None}
        diagnostics = {}
        if parts.encoder is not None:
            with self.cost.section("rounds.diagnostics"):
                diagnostics = self._embedding_diagnostics(parts.encoder.embed)
        round_labels = self.buffer.label[self.buffer.round == r]
        record = self.dir.log(
            "round",
            round=r,
            labels_total=len(self.buffer),
            batch_clarity_ratio=float(is_answered(round_labels).mean()),
            clarity_ratio=self.buffer.counts()["clarity_ratio"],
            **reward_stats,
            **{f"heldout_{k}": v for k, v in quality.items()},
            **{f"encoder_{k}": v for k, v in encoder_losses.items()},
            **parts.feedback.round_metrics(),
            **diagnostics,
            seconds=time.time() - t0,
        )
        for key in ("batch_clarity_ratio", "reward_loss", "heldout_pair_accuracy", "heldout_return_spearman"):
            self._scalar(f"feedback/{key}", record.get(key), len(self.buffer))
        self.closed_rounds = r + 1
        self.round_index = r + 1
        self._rounds_closed_here += 1
        self._save_models()
        self._save_progress()
        if self._bar is not None:
            self._bar.update(1)
            self._bar.set_postfix(clear=f"{record['batch_clarity_ratio']:.2f}", acc=quality["pair_accuracy"])

    def _heldout(self) -> tuple[np.ndarray, np.ndarray]:
        """Held-out pairs the teacher would not skip and held-out segments (for pair accuracy, return Spearman)."""
        if self._heldout_cache is None:
            cfg = self.config
            rng = self.seeds.rng("heldout")
            pairs, segments = heldout_queries(
                self.segments, self.scripted_teacher, rng, cfg.heldout_pairs, cfg.heldout_segments
            )
            # Uniform pairs, clear or not, for the embedding diagnostics (drawn after the others).
            self._heldout_cache = (pairs, segments, sample_queries(self.segments, rng, cfg.heldout_pairs))
        return self._heldout_cache[:2]

    def _embedding_diagnostics(self, embed) -> dict:
        """Issue 13.1: does embedding distance still predict clarity? (evaluation: true return gaps)."""
        self._heldout()
        assert self._heldout_cache is not None
        uniform = self._heldout_cache[2]
        returns = self.scripted_teacher.segment_returns(uniform.ravel()).reshape(-1, 2)
        return round_diagnostics(
            embed,
            uniform,
            np.abs(returns[:, 0] - returns[:, 1]),
            self.scripted_teacher.skip_threshold,
            self.buffer.queries,
            self.buffer.label,
            self.config.selection,
        )

    def learn_reward(self) -> dict:
        """Label rounds with this run's teacher until the budget is spent; returns the held-out reward metrics."""
        parts = self.parts
        no_reward = {"pair_accuracy": None, "return_spearman": None}
        if parts.feedback is None:
            return no_reward
        from tqdm.auto import tqdm

        n_rounds = -(-self.budget // self.config.query_batch)
        self._bar = tqdm(
            total=n_rounds, initial=self.closed_rounds, desc=f"{self.config.method} rounds", disable=not self.progress
        )
        try:
            while (queries := self.pending()) is not None:
                with self.cost.section("rounds.teacher"):
                    labels = self.teacher.label(queries)
                self.answer(labels)
        finally:
            self._bar.close()
            self._bar = None
        if parts.encoder is not None:
            with self.cost.section("rounds.checkpoints"):
                save_torch(self.dir.checkpoints / "encoder.pt", parts.encoder.state_dict())
        if parts.reward is None:  # the method learns its policy from the labels (OPPO)
            return no_reward
        with self.cost.section("rounds.checkpoints"):
            save_torch(self.dir.checkpoints / "reward.pt", parts.reward.state_dict())
        if self.quality is None:  # resumed with every round already closed
            with self.cost.section("rounds.diagnostics"):
                self.quality = reward_quality(parts.reward, self.scripted_teacher, *self._heldout())
        return self.quality

    # -- phase 2: policy -----------------------------------------------------------------------
    def learn_policy(self) -> dict:
        cfg, spec, parts, cost = self.config, self.spec, self.parts, self.cost
        with cost.section("relabel"):  # the learner's input: the relabelled reward (IQL) or the labels (OPPO)
            data = parts.policy_inputs(LabelRounds(parts.reward, LabelledPairs(self.buffer.queries, self.buffer.label)))
        resume = self.dir.load_checkpoint(POLICY_CHECKPOINT)
        resumed_step = int(resume["step"]) if resume else 0
        self._resumed = self._resumed or resume is not None
        self.dir.drop_metrics(lambda r: r.get("event") == "eval" and r.get("step", 0) > resumed_step)

        def on_checkpoint(state: dict) -> None:
            with cost.section("policy.checkpoints"):
                self.dir.save_checkpoint(POLICY_CHECKPOINT, state)

        def on_eval(step: int, score: float, losses: dict) -> None:
            with cost.section("policy.evaluation"):
                self.dir.log("eval", step=step, score=score, **{f"policy_{k}": v for k, v in losses.items()})
                self._scalar(f"policy/{spec.metric}", score, step)

        # Every evaluation plays the same seeded episodes; a Metaworld episode may stop at its
        # first success (the success rate is unchanged).
        with cost.section("policy.evaluation"):  # building the environments
            evaluator = PolicyEvaluator(
                spec, cfg.iql.eval_episodes, seed=self.seeds.int("evaluation"), stop_on_success=True
            )

        def evaluate(policy: Any) -> float:
            with cost.section("policy.evaluation"):
                return evaluator(policy)

        with evaluator, cost.section("policy.updates"):  # all of learn() that no inner section claims
            result = parts.policy.learn(
                data,
                evaluate,
                on_eval,
                resume=resume,
                on_checkpoint=on_checkpoint,
                progress=self.progress,
            )
        cost.move("policy.updates", "policy.compile", result.compile_s)
        with cost.section("policy.checkpoints"):
            save_torch(self.dir.checkpoints / "policy.pt", result.policy.state_dict())
        curve = [[int(s), float(v)] for s, v in result.curve]
        last5 = [v for _, v in curve[-5:]]
        return {"metric": spec.metric, "last5_mean": float(np.mean(last5)) if last5 else None, "curve": curve}

    # -- the whole run -------------------------------------------------------------------------
    def open(self) -> None:
        """Create the run directory (or check it holds this run) and restore its checkpoints.

        The caller holds ``self.dir.lock()``; ``execute`` does all of this itself, a labelling
        server calls it once and then drives ``pending()`` / ``answer()``.
        """
        self.dir.create()
        self.dir.check_or_write_config(self._payload, defaults=setting_defaults())
        from torch.utils.tensorboard import SummaryWriter

        self._writer = SummaryWriter(str(self.dir.tensorboard))
        self._restore()

    def execute(self) -> dict:
        """Run to completion (or resume) and return the summary."""
        self.dir.check_writable()
        with self.dir.lock():
            if self.dir.is_finished(self._payload, defaults=setting_defaults()):
                return self.dir.read_summary()
            start = time.time()
            self.open()
            try:
                reward_metrics = self.learn_reward()
                policy = self.learn_policy()
            finally:
                self._writer.close()
            summary = {
                "task": self.spec.name,
                "method": self.config.method,
                "seed": self.config.seed,
                "skip_rate": self.config.teacher.skip_rate,
                "profile": self.profile,
                "labels": self.buffer.counts(),
                "reward": reward_metrics,
                "policy": policy,
                "precision": self._precision(),
                "wall_time_s": round(time.time() - start, 1),
                "cost": self.cost_breakdown(),
            }
            save_npz(self.dir.labels, **self.buffer.state_dict())
            self.dir.write_summary(summary)
            self.dir.log("finished", wall_time_s=summary["wall_time_s"])
            return summary

    def cost_breakdown(self) -> dict:
        """Seconds of this process's work by section (``COST_SECTIONS``), from ``Run(...)`` to now.

        ``total_s`` also holds the run's start (lock, config check, writers) and any time no section
        claims (``other_s``); ``resumed`` says earlier processes did part of the run, whose time is not
        counted here.
        """

        def seconds(fields: dict) -> dict:
            return {k: seconds(v) if isinstance(v, dict) else round(self.cost[v], 6) for k, v in fields.items()}

        total = time.perf_counter() - self._started
        counted = sum(self.cost.seconds.values())
        breakdown = seconds(COST_SECTIONS)
        breakdown["rounds"]["closed"] = self._rounds_closed_here
        return {**breakdown, "other_s": round(max(total - counted, 0.0), 6), "total_s": round(total, 6),
                "resumed": self._resumed}

    def _precision(self) -> dict:
        """What each model computed in (the paper profile is fp32 everywhere)."""
        encoder = self.parts.encoder
        return {
            "policy_matmul": getattr(self.parts.policy, "matmul_dtype", None),
            "encoder_matmul": None if encoder is None else ("bfloat16" if encoder.use_bf16 else "float32"),
        }
