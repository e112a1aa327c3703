"""Training throughput of the transformer baselines: Preference Transformer (PT) and OPPO.

One PT step: ``batch_size`` labelled pairs, both segments of each through the causal transformer
in one pass, the preference-attention scores, soft-target cross-entropy, backward, AdamW
(``PTRewardModel._loss`` + optimizer step: what ``PTRewardModel.train`` runs per batch).

One OPPO step: ``OPPOLearner.update``: ``recon_batch_size`` random K-step segments and
``batch_size`` labelled pairs through the hindsight encoder (one packed pass), the z-conditioned
policy on the random ones, L_rec + alpha L_pref + beta L_norm, backward, two clips, two AdamW
steps, then the z* step (a second encoder pass on the pairs, no gradient).

Sizes: ``paper`` is each config's defaults (the CLARIFY paper's appendix table); ``fast`` and
``smoke`` are the ``pt`` / ``oppo`` overrides of those profiles in ``clarify.configs.PROFILES``.
Both models run on ``clarify.nets.transformer``; ``--bf16 both`` times fp32
and CPU bf16 autocast. Rates are per CPU-second of this process (robust on a shared machine) and
per wall-second, the median of ``--rounds`` rounds of ``--steps`` steps after one warm-up step.

    python benchmarks/baselines_throughput.py --threads 1 --bf16 both
    python benchmarks/baselines_throughput.py --model pt --profile paper --threads 1 --json
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from dataclasses import replace

import numpy as np
import torch

from clarify.configs import PROFILES, OPPOConfig, PTConfig
from clarify.data.dataset import OfflineDataset
from clarify.data.segments import SegmentIndex
from clarify.nets.transformer import cpu_bf16_support
from clarify.policy.oppo import OPPOLearner
from clarify.reward.pt import PTRewardModel


def synthetic_dataset(episodes: int = 20, length: int = 500, obs_dim: int = 39, act_dim: int = 4) -> OfflineDataset:
    """Random dial-turn-shaped data (39-d states, 4-d actions, 500-step episodes)."""
    rng = np.random.default_rng(0)
    n = episodes * length
    timeouts = np.zeros(n, bool)
    timeouts[length - 1 :: length] = True
    return OfflineDataset(
        task="dial-turn",
        observations=rng.normal(size=(n, obs_dim)).astype(np.float32),
        actions=rng.uniform(-1, 1, size=(n, act_dim)).astype(np.float32),
        rewards=np.zeros(n, np.float32),
        terminals=np.zeros(n, bool),
        timeouts=timeouts,
        source="synthetic",
    )


def labelled_queries(segments: SegmentIndex, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    queries = segments.starts[rng.integers(len(segments), size=(n, 2))]
    return queries, rng.integers(0, 2, size=n).astype(np.int8)  # clear labels only


def pt_step_fn(data: OfflineDataset, segments: SegmentIndex, config: PTConfig):
    model = PTRewardModel(data.view(), segments, config)
    queries, labels = labelled_queries(segments, config.batch_size)
    pairs, targets = torch.as_tensor(queries), torch.as_tensor(labels.astype(np.int64))
    model.model.train()

    def step() -> None:
        loss = model._loss(pairs, targets)
        model.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        model.optimizer.step()

    return step, model.use_bf16


def oppo_step_fn(data: OfflineDataset, segments: SegmentIndex, config: OPPOConfig):
    learner = OPPOLearner(data.view(), segments, config)
    preferred, other = learner._triplets(*labelled_queries(segments, 1000))
    return (lambda: learner.update(preferred, other)), learner.use_bf16


def pt_relabel_rate(data: OfflineDataset, segments: SegmentIndex, config: PTConfig) -> float:
    """Transitions relabelled per CPU-second (``PTRewardModel.relabel``: one H-step window per transition, fp32)."""
    model = PTRewardModel(data.view(), segments, config)
    cpu = time.process_time()
    model.relabel()
    return len(data) / (time.process_time() - cpu)


def measure(step, steps: int, rounds: int) -> dict:
    step()  # warm-up (allocations, oneDNN kernel selection)
    cpu_rates, wall_rates = [], []
    for _ in range(rounds):
        cpu, wall = time.process_time(), time.perf_counter()
        for _ in range(steps):
            step()
        cpu_rates.append(steps / (time.process_time() - cpu))
        wall_rates.append(steps / (time.perf_counter() - wall))
    return {"steps_per_cpu_s": statistics.median(cpu_rates), "steps_per_wall_s": statistics.median(wall_rates)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", choices=("pt", "oppo", "all"), default="all")
    parser.add_argument("--profile", choices=("paper", "fast", "smoke", "all"), default="all")
    parser.add_argument("--bf16", choices=("off", "on", "both"), default="both")
    parser.add_argument("--segment-length", type=int, default=50, help="H of the labelled segments (Table 9: 50)")
    parser.add_argument("--steps", type=int, default=0, help="steps per round (0: about 10 s of work per round)")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--relabel", action="store_true", help="also time PT's relabelling of the whole dataset")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    data = synthetic_dataset()
    segments = SegmentIndex.of(data, args.segment_length)
    models = ("pt", "oppo") if args.model == "all" else (args.model,)
    profiles = ("fast", "paper") if args.profile == "all" else (args.profile,)
    precisions = {"off": ("off",), "on": ("on",), "both": ("off", "on")}[args.bf16]
    results = []
    for name in models:
        for profile in profiles:
            for bf16 in precisions:
                overrides = {**PROFILES[profile].get(name, {}), "bf16": bf16}
                if name == "pt":
                    step, used_bf16 = pt_step_fn(data, segments, replace(PTConfig(), **overrides))
                else:
                    step, used_bf16 = oppo_step_fn(data, segments, replace(OPPOConfig(), **overrides))
                steps = args.steps
                if steps == 0:  # calibrate: one timed step, then ~10 s per round
                    tick = time.perf_counter()
                    step()
                    steps = max(2, min(200, int(10.0 / max(time.perf_counter() - tick, 1e-3))))
                rates = measure(step, steps, args.rounds)
                row = {"model": name, "profile": profile, "bf16": used_bf16, "steps": steps, **rates}
                if name == "pt" and args.relabel and bf16 == precisions[0]:
                    config = replace(PTConfig(), **PROFILES[profile].get(name, {}))
                    row["relabel_transitions_per_cpu_s"] = pt_relabel_rate(data, segments, config)
                results.append(row)
                if not args.json:
                    print(
                        f"{name:5s} {profile:6s} {'bf16' if used_bf16 else 'fp32'}  "
                        f"{rates['steps_per_cpu_s']:7.3f} steps/CPU-s  {rates['steps_per_wall_s']:7.3f} steps/wall-s  "
                        f"({steps} steps x {args.rounds} rounds)"
                        + (
                            f"; relabel {row['relabel_transitions_per_cpu_s']:.0f} transitions/CPU-s"
                            if "relabel_transitions_per_cpu_s" in row
                            else ""
                        ),
                        flush=True,
                    )
    if args.json:
        print(json.dumps({"threads": args.threads, "cpu_bf16": cpu_bf16_support(), "results": results}))


if __name__ == "__main__":
    main()
