"""Algorithm 1 for one run of any method: label rounds → reward model (→ encoder) → relabel → policy → evaluate.

``Run(config, dataset, out)`` loads the dataset and builds every part of the method (``methods``)
before anything is written, so a config or dataset a user got wrong fails with one line and
leaves no file. ``Run.execute()`` then locks the run directory and runs or resumes it:

- after every round the preference buffer, the models, the feedback protocol and every RNG state
  are checkpointed (``checkpoints/loop.pt``), and ``labels.npz`` is rewritten;
- the policy learner checkpoints at every evaluation (``checkpoints/policy_state.pt``);
- re-running resumes from the last checkpoint; records logged after it are dropped from
  ``metrics.jsonl`` so each round and evaluation appears once; a finished run answers with its
  summary, but only for the same config and dataset content.

The pipeline knows no method by name: the method's parts decide what happens in each phase.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
from scipy.stats import spearmanr

from clarify.configs import RunConfig, as_dict
from clarify.data.io import load_dataset
from clarify.data.segments import SegmentIndex
from clarify.errors import ClarifyError
from clarify.feedback.buffer import PreferenceBuffer
from clarify.feedback.labels import is_answered
from clarify.feedback.queries import sample_queries
from clarify.feedback.teacher import ScriptedTeacher, Teacher
from clarify.methods import Ingredients, Parts, build_parts, get_method
from clarify.policy.evaluate import PolicyEvaluator
from clarify.reward.base import RewardModel
from clarify.runs import RunDir, file_digest, save_npz, save_torch
from clarify.seeds import Seeds
from clarify.selection.types import SelectionContext
from clarify.tasks import get_task

LOOP_CHECKPOINT = "loop.pt"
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


def minmax(x: np.ndarray) -> np.ndarray:
    lo, hi = float(x.min()), float(x.max())
    return ((x - lo) / (hi - lo) if hi > lo else np.zeros_like(x)).astype(np.float32)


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
        # Everything a user can get wrong is checked here, before anything is written.
        self.config, self.profile, self.progress = config, profile, progress
        self.spec = get_task(config.task)
        self.method = get_method(config.method)
        self.dataset_path = Path(dataset_path)
        self.dataset = load_dataset(self.dataset_path)
        if self.dataset.task != self.spec.name:
            raise ClarifyError(f"{self.dataset_path}: dataset is for task {self.dataset.task!r}, "
                               f"but the run asks for {self.spec.name!r}")
        self.dir = RunDir(out_dir)
        self.budget = config.feedback or self.spec.paper_feedback
        self.seeds = Seeds(config.seed)
        self.view = self.dataset.view()
        self.segments = SegmentIndex.of(self.view, config.segment_length)
        self.rngs = {"selection": self.seeds.rng("selection"), "teacher": self.seeds.rng("teacher")}
        self.scripted_teacher = ScriptedTeacher(self.dataset, self.segments, config.teacher, self.rngs["teacher"])
        self.teacher = teacher or self.scripted_teacher
        self.parts: Parts = build_parts(
            self.method, Ingredients(config, self.view, self.segments, self.scripted_teacher, self.seeds), self.budget
        )
        self.buffer = PreferenceBuffer()
        self._payload = self._config_payload()
        self._writer: Any = None

    # -- bookkeeping ---------------------------------------------------------------------------
    def _config_payload(self) -> dict:
        payload = as_dict(self.config)
        payload["feedback"] = self.budget
        payload["profile"] = self.profile
        payload["dataset"] = str(self.dataset_path.resolve())
        payload["dataset_sha256"] = file_digest(self.dataset_path)
        return payload

    def _scalar(self, tag: str, value: Any, step: int) -> None:
        if self._writer is not None and value is not None:
            self._writer.add_scalar(tag, float(value), step)

    def _save_loop(self, round_index: int) -> None:
        parts = self.parts
        state = {
            "round": round_index,
            "buffer": {k: np.asarray(v).tolist() for k, v in self.buffer.state_dict().items()},
            "rngs": {k: g.bit_generator.state for k, g in self.rngs.items()},
            "reward": parts.reward.state_dict() if parts.reward else None,
            "encoder": parts.encoder.state_dict() if parts.encoder else None,
            "feedback": parts.feedback.state_dict() if parts.feedback else None,
        }
        self.dir.save_checkpoint(LOOP_CHECKPOINT, state)
        # The checkpoint holds the buffer too, so labels.npz can always be rewritten from it.
        save_npz(self.dir.labels, **self.buffer.state_dict())

    def _load_loop(self) -> int:
        """Restore the last finished round; returns the number of finished rounds."""
        state = self.dir.load_checkpoint(LOOP_CHECKPOINT)
        if state is None:
            return 0
        parts = self.parts
        self.buffer.load_state_dict({k: np.asarray(v) for k, v in state["buffer"].items()})
        for key, value in state["rngs"].items():
            self.rngs[key].bit_generator.state = value
        for part, saved in ((parts.reward, state["reward"]), (parts.encoder, state["encoder"]),
                            (parts.feedback, state["feedback"])):
            if part is not None and saved is not None:
                part.load_state_dict(saved)
        save_npz(self.dir.labels, **self.buffer.state_dict())
        return int(state["round"]) + 1

    # -- phase 1: label rounds -----------------------------------------------------------------
    def learn_reward(self) -> dict:
        """Rounds of Algorithm 1 until the budget is spent; returns the held-out reward metrics."""
        cfg, parts = self.config, self.parts
        quality: dict = {"pair_accuracy": None, "return_spearman": None}
        if parts.feedback is None or parts.reward is None:
            return quality
        finished_rounds = self._load_loop()
        dropped = self.dir.drop_metrics(lambda r: r.get("event") == "round" and r.get("round", -1) >= finished_rounds)
        if finished_rounds:
            self.dir.log("resume", finished_rounds=finished_rounds, labels=len(self.buffer), dropped_records=dropped)
        heldout_pairs, heldout_segments = heldout_queries(
            self.segments, self.scripted_teacher, self.seeds.rng("heldout"), cfg.heldout_pairs, cfg.heldout_segments
        )
        n_rounds = -(-self.budget // cfg.query_batch)
        from tqdm.auto import tqdm

        bar = tqdm(total=n_rounds, initial=finished_rounds, desc=f"{cfg.method} rounds", disable=not self.progress)
        measured = False
        for round_index in range(finished_rounds, n_rounds):
            t0 = time.time()
            labels = self._ask_round(round_index, min(cfg.query_batch, self.budget - len(self.buffer)))
            encoder_losses = {}
            if parts.encoder is not None:
                steps = cfg.encoder.n_init_steps if round_index == 0 else cfg.encoder.n_emb_steps
                encoder_losses = parts.encoder.train(self.buffer, steps)
            reward_stats = parts.reward.train(*parts.feedback.training_pairs(self.buffer.queries, self.buffer.label))
            quality = reward_quality(parts.reward, self.scripted_teacher, heldout_pairs, heldout_segments)
            measured = True
            batch_clear = float(is_answered(labels).mean())
            record = self.dir.log(
                "round",
                round=round_index,
                labels_total=len(self.buffer),
                batch_clarity_ratio=batch_clear,
                clarity_ratio=self.buffer.counts()["clarity_ratio"],
                **reward_stats,
                **{f"heldout_{k}": v for k, v in quality.items()},
                **{f"encoder_{k}": v for k, v in encoder_losses.items()},
                **parts.feedback.round_metrics(),
                seconds=time.time() - t0,
            )
            for key in ("batch_clarity_ratio", "reward_loss", "heldout_pair_accuracy", "heldout_return_spearman"):
                self._scalar(f"feedback/{key}", record.get(key), len(self.buffer))
            self._save_loop(round_index)
            bar.update(1)
            bar.set_postfix(clear=f"{batch_clear:.2f}", acc=quality["pair_accuracy"])
        bar.close()
        save_torch(self.dir.checkpoints / "reward.pt", parts.reward.state_dict())
        if parts.encoder is not None:
            save_torch(self.dir.checkpoints / "encoder.pt", parts.encoder.state_dict())
        # The last round already measured the final model; only a resume with no round left must measure.
        if not measured:
            quality = reward_quality(parts.reward, self.scripted_teacher, heldout_pairs, heldout_segments)
        return quality

    def _ask_round(self, round_index: int, m: int) -> np.ndarray:
        """Ask the round's ``m`` queries (the protocol proposes them all at once or one by one)."""
        parts = self.parts
        assert parts.feedback is not None and parts.reward is not None
        context = SelectionContext(
            self.segments,
            self.buffer,
            disagreement=parts.reward.disagreement,
            embed=parts.encoder.embed if parts.encoder else None,
        )
        answers = []
        while m > 0:
            queries = parts.feedback.propose(context, self.rngs["selection"], m, first_round=round_index == 0)
            labels = np.asarray(self.teacher.label(queries), np.int8)
            parts.feedback.receive(queries, labels)
            self.buffer.add(queries, labels, round_index)
            answers.append(labels)
            m -= len(labels)
        return np.concatenate(answers)

    # -- phase 2: policy -----------------------------------------------------------------------
    def learn_policy(self) -> dict:
        cfg, spec, parts = self.config, self.spec, self.parts
        rewards = minmax(parts.reward.relabel()) if parts.reward is not None else None
        resume = self.dir.load_checkpoint(POLICY_CHECKPOINT)
        resumed_step = int(resume["step"]) if resume else 0
        self.dir.drop_metrics(lambda r: r.get("event") == "eval" and r.get("step", 0) > resumed_step)

        def on_eval(step: int, score: float, losses: dict) -> None:
            self.dir.log("eval", step=step, score=score, **{f"policy_{k}": v for k, v in losses.items()})
            self._scalar(f"policy/{spec.metric}", score, step)

        # Every evaluation plays the same seeded episodes; a Metaworld episode may stop at its
        # first success (the success rate is unchanged).
        with PolicyEvaluator(spec, cfg.iql.eval_episodes, seed=self.seeds.int("evaluation"),
                             stop_on_success=True) as evaluate:
            result = parts.policy.learn(
                rewards, self.buffer.queries, self.buffer.label, evaluate, on_eval,
                resume=resume, on_checkpoint=lambda state: self.dir.save_checkpoint(POLICY_CHECKPOINT, state),
                progress=self.progress,
            )
        save_torch(self.dir.checkpoints / "policy.pt", result.policy.state_dict())
        curve = [[int(s), float(v)] for s, v in result.curve]
        last5 = [v for _, v in curve[-5:]]
        return {"metric": spec.metric, "last5_mean": float(np.mean(last5)) if last5 else None, "curve": curve}

    # -- the whole run -------------------------------------------------------------------------
    def execute(self) -> dict:
        """Run to completion (or resume) and return the summary."""
        self.dir.check_writable()
        with self.dir.lock():
            if self.dir.is_finished(self._payload):
                return self.dir.read_summary()
            start = time.time()
            self.dir.create()
            self.dir.check_or_write_config(self._payload)
            from torch.utils.tensorboard import SummaryWriter

            self._writer = SummaryWriter(str(self.dir.tensorboard))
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
            }
            save_npz(self.dir.labels, **self.buffer.state_dict())
            self.dir.write_summary(summary)
            self.dir.log("finished", wall_time_s=summary["wall_time_s"])
            return summary

    def _precision(self) -> dict:
        """What each model computed in (the paper profile is fp32 everywhere)."""
        encoder = self.parts.encoder
        return {
            "policy_matmul": getattr(self.parts.policy, "matmul_dtype", None),
            "encoder_matmul": None if encoder is None else ("bfloat16" if encoder.use_bf16 else "float32"),
        }
