"""Algorithm 1 for one run: label rounds → reward model (→ encoder) → relabel → IQL → evaluate.

Writes the run directory of DESIGN.md. After every round the preference buffer, the models and
every RNG state are checkpointed, so re-running on the same directory resumes from the last
finished round; a finished run (``summary.json`` present) is left alone.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch
from scipy.stats import spearmanr

from clarify.data.dataset import OfflineDataset
from clarify.data.io import load_dataset
from clarify.data.segments import SegmentIndex
from clarify.errors import ClarifyError
from clarify.feedback.buffer import PreferenceBuffer
from clarify.feedback.queries import NO_COP, sample_queries
from clarify.feedback.teacher import ScriptedTeacher, Teacher
from clarify.methods import Method, get_method
from clarify.policy.evaluate import PolicyEvaluator
from clarify.policy.iql import train_iql
from clarify.reward.ensemble import RewardTrainer
from clarify.runs import RunDir, write_json
from clarify.selection.base import SelectionContext, make_selector
from clarify.settings import RunConfig, as_dict
from clarify.tasks import get_task

LOOP_CHECKPOINT = "loop.pt"


def validate(config: RunConfig, dataset: OfflineDataset | None = None) -> Method:
    """Check a config (and its dataset) before any work; every problem is a ClarifyError."""
    method = get_method(config.method)
    spec = get_task(config.task)
    if config.query_batch < 1:
        raise ClarifyError(f"query batch M must be >= 1, got {config.query_batch}")
    budget = config.feedback or spec.paper_feedback
    if method.selector is not None and budget < config.query_batch:
        raise ClarifyError(
            f"feedback budget {budget} is smaller than one round of M = {config.query_batch} queries"
        )
    if config.device.startswith("cuda") and not torch.cuda.is_available():
        raise ClarifyError(f"device {config.device!r} requested but CUDA is not available here")
    if dataset is not None and dataset.task != spec.name:
        raise ClarifyError(f"dataset is for task {dataset.task!r}, but the run asks for {spec.name!r}")
    config.teacher.validate()
    return method


def _rng_streams(seed: int) -> dict[str, np.random.Generator]:
    names = ["selection", "teacher"]
    return {n: np.random.default_rng(s) for n, s in zip(names, np.random.SeedSequence(seed).spawn(len(names)))}


def _heldout(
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


def reward_quality(
    trainer: RewardTrainer, teacher: ScriptedTeacher, pairs: np.ndarray, segments: np.ndarray
) -> dict:
    """pair_accuracy and return_spearman on held-out data (evaluation: may read true returns)."""
    out = {"pair_accuracy": None, "return_spearman": None}
    if len(pairs):
        predicted = trainer.predict_segment_returns(pairs.ravel()).reshape(-1, 2)
        true = teacher.segment_returns(pairs.ravel()).reshape(-1, 2)
        out["pair_accuracy"] = float(((predicted[:, 1] > predicted[:, 0]) == (true[:, 1] > true[:, 0])).mean())
    if len(segments) > 1:
        rho = spearmanr(trainer.predict_segment_returns(segments), teacher.segment_returns(segments)).statistic
        out["return_spearman"] = None if np.isnan(rho) else float(rho)
    return out


def _minmax(x: np.ndarray) -> np.ndarray:
    lo, hi = float(x.min()), float(x.max())
    return ((x - lo) / (hi - lo) if hi > lo else np.zeros_like(x)).astype(np.float32)


class Run:
    """One run of Algorithm 1 on one dataset, resumable at round granularity."""

    def __init__(
        self,
        config: RunConfig,
        dataset_path: str | Path,
        out_dir: str | Path,
        teacher: Teacher | None = None,
        progress: bool = True,
        profile: str | None = None,
    ):
        self.dataset = load_dataset(dataset_path)
        self.method = validate(config, self.dataset)
        self.config = config
        self.profile = profile
        self.dataset_path = Path(dataset_path)
        self.dir = RunDir(out_dir)
        self.progress = progress
        self.spec = get_task(config.task)
        self.budget = config.feedback or self.spec.paper_feedback
        self.view = self.dataset.view()
        self.segments = SegmentIndex.of(self.view, config.segment_length)
        self.rngs = _rng_streams(config.seed)
        self.scripted_teacher = ScriptedTeacher(self.dataset, self.segments, config.teacher, self.rngs["teacher"])
        self.teacher = teacher or self.scripted_teacher
        self.buffer = PreferenceBuffer()
        self.reward: RewardTrainer | None = None
        self.encoder = None
        self._writer = None

    # -- bookkeeping ---------------------------------------------------------------------------
    def _config_payload(self) -> dict:
        payload = as_dict(self.config)
        payload["feedback"] = self.budget
        payload["profile"] = self.profile
        payload["dataset"] = str(self.dataset_path.resolve())
        return payload

    def _check_or_write_config(self) -> None:
        payload = self._config_payload()
        if self.dir.config.is_file():
            stored = self.dir.read_config()
            mine = {k: v for k, v in json.loads(json.dumps(payload)).items() if k not in ("profile", "device")}
            theirs = {k: v for k, v in stored.items() if k not in ("profile", "device")}
            if mine != theirs:
                changed = sorted(k for k in set(mine) | set(theirs) if mine.get(k) != theirs.get(k))
                raise ClarifyError(
                    f"{self.dir.root} holds a run with a different config (differs in: {', '.join(changed)}); "
                    "use another --out or the same options"
                )
        else:
            write_json(self.dir.config, payload)

    def _scalar(self, tag: str, value, step: int) -> None:
        if self._writer is not None and value is not None:
            self._writer.add_scalar(tag, float(value), step)

    def _save_loop(self, round_index: int) -> None:
        state = {
            "round": round_index,
            "buffer": {k: getattr(self.buffer, k) for k in ("start0", "start1", "label", "round")},
            "rngs": {k: g.bit_generator.state for k, g in self.rngs.items()},
            "reward": self.reward.state_dict() if self.reward else None,
            "encoder": self.encoder.state_dict() if self.encoder else None,
        }
        path = self.dir.checkpoints / LOOP_CHECKPOINT
        tmp = path.with_name(path.name + ".tmp")
        torch.save(state, tmp)
        tmp.replace(path)
        # The checkpoint holds the buffer too, so labels.npz can always be rewritten from it.
        self.buffer.save(self.dir.labels)

    def _load_loop(self) -> int:
        """Restore the last finished round; returns the number of finished rounds."""
        path = self.dir.checkpoints / LOOP_CHECKPOINT
        if not path.is_file():
            return 0
        state = torch.load(path, weights_only=False)
        for key, value in state["buffer"].items():
            setattr(self.buffer, key, value)
        for key, value in state["rngs"].items():
            self.rngs[key].bit_generator.state = value
        if state["reward"] is not None:
            self.reward.load_state_dict(state["reward"])
        if state["encoder"] is not None and self.encoder is not None:
            self.encoder.load_state_dict(state["encoder"])
        self.buffer.save(self.dir.labels)
        return state["round"] + 1

    # -- the loop ------------------------------------------------------------------------------
    def _make_models(self) -> None:
        cfg = self.config
        seeds = np.random.SeedSequence(cfg.seed).spawn(5)[3:]
        self.reward = RewardTrainer(
            self.view, self.segments, cfg.reward, cfg.device, seed=int(seeds[0].generate_state(1)[0])
        )
        if self.method.uses_encoder:
            from clarify.embedding.trainer import EncoderTrainer

            self.encoder = EncoderTrainer(
                self.view, self.segments, cfg.encoder, device=cfg.device, seed=int(seeds[1].generate_state(1)[0])
            )

    def _selector_name(self) -> str:
        chosen = self.config.selection.selector
        return chosen or self.method.selector

    def learn_reward(self) -> dict:
        """Rounds of Algorithm 1 until the budget is spent; returns the held-out reward metrics."""
        cfg = self.config
        self._make_models()
        finished_rounds = self._load_loop()
        if finished_rounds:
            self.dir.log("resume", finished_rounds=finished_rounds, labels=len(self.buffer))
        selector = make_selector(self._selector_name(), cfg.selection)
        uniform = make_selector("uniform", cfg.selection)
        heldout_pairs, heldout_segments = _heldout(
            self.segments, self.scripted_teacher, np.random.default_rng([cfg.seed, 1]),
            cfg.heldout_pairs, cfg.heldout_segments,
        )
        n_rounds = -(-self.budget // cfg.query_batch)
        from tqdm.auto import tqdm

        quality = None
        bar = tqdm(total=n_rounds, initial=finished_rounds, desc=f"{cfg.method} rounds", disable=not self.progress)
        for round_index in range(finished_rounds, n_rounds):
            t0 = time.time()
            m = min(cfg.query_batch, self.budget - len(self.buffer))
            context = SelectionContext(
                self.segments,
                self.buffer,
                disagreement=self.reward.preference_disagreement,
                embed=self.encoder.embed if self.encoder else None,
            )
            chooser = uniform if round_index == 0 else selector
            result = chooser.select(context, self.rngs["selection"], m)
            labels = np.asarray(self.teacher.label(result.queries), np.int8)
            self.buffer.add(result.queries, labels, round_index)

            encoder_losses = {}
            if self.encoder is not None:
                steps = cfg.encoder.n_init_steps if round_index == 0 else cfg.encoder.n_emb_steps
                encoder_losses = self.encoder.train(self.buffer, steps)
            reward_stats = self.reward.train(self.buffer)
            quality = reward_quality(self.reward, self.scripted_teacher, heldout_pairs, heldout_segments)
            batch_clear = float((labels != NO_COP).mean())
            record = self.dir.log(
                "round",
                round=round_index,
                selector=chooser.name,
                labels_total=len(self.buffer),
                batch_clarity_ratio=batch_clear,
                clarity_ratio=self.buffer.counts()["clarity_ratio"],
                **reward_stats,
                **{f"heldout_{k}": v for k, v in quality.items()},
                **{f"encoder_{k}": v for k, v in encoder_losses.items()},
                selection=result.metrics,
                seconds=time.time() - t0,
            )
            for key in ("batch_clarity_ratio", "reward_loss", "heldout_pair_accuracy", "heldout_return_spearman"):
                self._scalar(f"feedback/{key}", record.get(key), len(self.buffer))
            self._save_loop(round_index)
            bar.update(1)
            bar.set_postfix(clear=f"{batch_clear:.2f}", acc=quality["pair_accuracy"])
        bar.close()
        torch.save(self.reward.state_dict(), self.dir.checkpoints / "reward.pt")
        if self.encoder is not None:
            torch.save(self.encoder.state_dict(), self.dir.checkpoints / "encoder.pt")
        # The last round already measured the final model; only a resume with no round left must measure.
        return quality or reward_quality(self.reward, self.scripted_teacher, heldout_pairs, heldout_segments)

    def learn_policy(self, rewards: np.ndarray) -> dict:
        cfg, spec = self.config, self.spec

        def on_eval(step, score, losses):
            self.dir.log("eval", step=step, score=score, **{f"iql_{k}": v for k, v in losses.items()})
            self._scalar(f"policy/{spec.metric}", score, step)

        # Every evaluation plays the same seeded episodes; a Metaworld episode may stop at its
        # first success (the success rate is unchanged).
        with PolicyEvaluator(spec, cfg.iql.eval_episodes, seed=cfg.seed + 10_000, stop_on_success=True) as evaluate:
            result = train_iql(
                self.view.observations,
                self.view.actions,
                rewards,
                self.view.next_observations,
                self.view.terminals,
                cfg.iql,
                device=cfg.device,
                seed=cfg.seed,
                evaluate=evaluate,
                on_eval=on_eval,
                progress=self.progress,
            )
        torch.save(result.policy.state_dict(), self.dir.checkpoints / "policy.pt")
        curve = [[int(s), float(v)] for s, v in result.curve]
        last5 = [v for _, v in curve[-5:]]
        return {"metric": spec.metric, "last5_mean": float(np.mean(last5)) if last5 else None, "curve": curve}

    def execute(self) -> dict:
        """Run to completion (or resume) and return the summary."""
        if self.dir.is_finished():
            return self.dir.read_summary()
        start = time.time()
        self.dir.create()
        self._check_or_write_config()
        from torch.utils.tensorboard import SummaryWriter

        self._writer = SummaryWriter(str(self.dir.tensorboard))
        try:
            if self.method.ground_truth_reward:
                reward_metrics = {"pair_accuracy": None, "return_spearman": None}
                # Only this method hands true rewards to the learner: it is the upper bound by definition.
                rewards = _minmax(self.dataset.rewards)
            else:
                reward_metrics = self.learn_reward()
                rewards = _minmax(self.reward.relabel(self.view.observations, self.view.actions))
            policy = self.learn_policy(rewards)
        finally:
            self._writer.close()
        counts = self.buffer.counts()
        summary = {
            "task": self.spec.name,
            "method": self.config.method,
            "seed": self.config.seed,
            "skip_rate": self.config.teacher.skip_rate,
            "profile": self.profile,
            "labels": counts,
            "reward": reward_metrics,
            "policy": policy,
            "wall_time_s": round(time.time() - start, 1),
        }
        self.buffer.save(self.dir.labels)
        write_json(self.dir.summary, summary)
        self.dir.log("finished", wall_time_s=summary["wall_time_s"])
        try:
            from clarify.report import plot_run

            plot_run(self.dir.root)
        except Exception as exc:  # a figure must never cost a finished run
            self.dir.log("figure_error", error=str(exc))
        return summary


def train(config: RunConfig, dataset: str | Path, out_dir: str | Path, progress: bool = True, profile=None) -> dict:
    return Run(config, dataset, out_dir, progress=progress, profile=profile).execute()
