"""Encoder training throughput: ``EncoderTrainer`` vs a conventional implementation of the same model.

One "step" is the full CLARIFY embedding step: sample ``recon_batch_size`` random segments and
``batch_size`` labelled queries, encode all of their segments, decode the random ones, compute
L_recon + L_amb + L_quad + L_norm (Eq. total_loss), backward, clip, AdamW.

The conventional implementation is what one writes first in PyTorch: ``nn.MultiheadAttention``
(default call, explicit attention matrix, averaged weights returned), ``nn.Dropout`` (global RNG,
``bernoulli_`` masks), a float causal mask, a separate encoder pass per group of segments
(random, first segments, second segments), numpy gathers copied to torch every step, the default
(for-loop) AdamW and grad clipping. It has the same parameters, initial weights and maths as
``clarify.embedding.encoder.EncoderDecoder`` (checked before timing: eval-mode embeddings and
action predictions agree to 1e-5), so the two learn the same thing.

    python benchmarks/encoder_throughput.py --profile paper --threads 1 --json
    python benchmarks/encoder_throughput.py --profile fast --threads 1

Rates are measured in interleaved rounds (ours, conventional, ours, ...) on the same synthetic
dataset, and the median round is reported, so a noisy shared machine affects both alike; rates
per CPU-second (process time) are reported too, as they hold up better on a busy machine.

Measured (AMD EPYC, 2 shared cores, avx512_bf16, no AMX; 1 torch thread; steps per CPU-second):

    profile  conventional  ours fp32      ours bf16
    fast     3.8-4.6       4.1-5.0 (1.1x) 7.0-8.3 (1.8x)
    paper    0.15-0.19     0.15-0.17 (~1x) 0.33-0.39 (2.0-2.4x)

On this CPU the step is matmul-bound (~55-65% of the time in mm/addmm/bmm in fp32, near the
core's fp32 peak), so the eager-level savings (packed encoder pass, fused QKV, 16-bit dropout
masks instead of ``bernoulli_``, fused AdamW, foreach clipping) buy ~10% at the fast size and
nothing measurable at paper size; bf16 matmuls are the only large lever, and they leave the loss
curve within 0.03 of fp32's (seed-to-seed spread ~0.5). ``torch.compile`` gave 1.3x after 84 s
of compilation (fast size), too slow to pay off in a fast run.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from dataclasses import replace

import numpy as np
import torch

from clarify.configs import EncoderConfig, resolve
from clarify.data.dataset import OfflineDataset
from clarify.data.segments import SegmentIndex
from clarify.embedding.losses import (
    ambiguity_loss,
    norm_loss,
    ordered_pairs,
    quadrilateral_loss,
    recon_loss,
    total_loss,
)
from clarify.embedding.reference import ConventionalEncoderDecoder, copy_weights
from clarify.embedding.trainer import EncoderTrainer, cpu_bf16_support
from clarify.feedback.buffer import PreferenceBuffer


class ConventionalTrainer:
    """The same training step, written the conventional way."""

    def __init__(self, trainer: EncoderTrainer, view, segments: SegmentIndex, config: EncoderConfig):
        self.config, self.segments = config, segments
        self.states = trainer.normalize_states(view.observations)
        self.actions = np.asarray(view.actions, np.float32)
        self.timesteps = view.timesteps
        self.rng = np.random.default_rng(0)
        self.model = ConventionalEncoderDecoder(view.observations.shape[1], view.actions.shape[1], config)
        copy_weights(trainer.model, self.model)
        self.model.to(trainer.device)
        self.device = trainer.device
        self.optimizer = torch.optim.AdamW(self.model.parameters(), lr=config.lr, weight_decay=config.weight_decay)

    def batch(self, starts):
        rows = self.segments.steps(starts)
        return (
            torch.from_numpy(self.states[rows]).to(self.device),
            torch.from_numpy(self.actions[rows]).to(self.device),
            torch.from_numpy(self.timesteps[rows]).to(self.device),
        )

    def train(self, buffer: PreferenceBuffer, steps: int) -> float:
        config = self.config
        self.model.train()
        for _ in range(steps):
            s_r, a_r, t_r = self.batch(self.segments.sample(self.rng, config.recon_batch_size))
            picked = self.rng.integers(len(buffer), size=config.batch_size)
            labels = torch.from_numpy(buffer.label[picked].astype(np.int64)).to(self.device)
            z_r = self.model.encode(s_r, a_r, t_r)
            z0 = self.model.encode(*self.batch(buffer.start0[picked]))
            z1 = self.model.encode(*self.batch(buffer.start1[picked]))
            recon = recon_loss(self.model.decode(z_r, s_r, t_r), a_r)
            norm = norm_loss(torch.cat([z_r, z0, z1]))
            is_clear = labels != 2
            amb = ambiguity_loss(z0, z1, is_clear)
            second = (labels == 1)[:, None]
            z_plus, z_minus = torch.where(second, z1, z0)[is_clear], torch.where(second, z0, z1)[is_clear]
            i, j = ordered_pairs(len(z_plus), self.device)
            quad = quadrilateral_loss(z_plus[i], z_minus[i], z_plus[j], z_minus[j])
            loss = total_loss(recon, amb, quad, norm, lambda_amb=config.lambda_amb, lambda_quad=config.lambda_quad,
                              lambda_norm=config.lambda_norm)
            self.optimizer.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), config.grad_clip)
            self.optimizer.step()
        return float(loss.detach())


# ----------------------------------------------------------------------------------------------


def synthetic_problem(obs_dim=39, act_dim=4, episodes=40, horizon=500, n_queries=500, seed=0):
    """A Metaworld-shaped random dataset and a labelled buffer (a third of the labels no_cop)."""
    rng = np.random.default_rng(seed)
    n = episodes * horizon
    timeouts = np.zeros(n, bool)
    timeouts[horizon - 1 :: horizon] = True
    dataset = OfflineDataset(
        task="dial-turn",
        observations=rng.normal(size=(n, obs_dim)).astype(np.float32),
        actions=rng.uniform(-1, 1, size=(n, act_dim)).astype(np.float32),
        rewards=np.zeros(n, np.float32),
        terminals=np.zeros(n, bool),
        timeouts=timeouts,
    )
    view = dataset.view()
    segments = SegmentIndex.of(view, 50)
    buffer = PreferenceBuffer()
    buffer.add(segments.sample(rng, 2 * n_queries).reshape(-1, 2), rng.integers(0, 3, size=n_queries), 0)
    return view, segments, buffer


@torch.no_grad()
def check_same_model(ours: EncoderTrainer, theirs: ConventionalTrainer, segments, n=8) -> float:
    """Max abs difference of eval-mode embeddings and decoded actions between the two models."""
    ours.model.eval()
    theirs.model.eval()
    starts = segments.starts[:: max(len(segments) // n, 1)][:n]
    states, actions, timesteps = ours._gather(torch.as_tensor(starts, device=ours.device))
    z_ours = ours.model.encode(states, actions, timesteps)
    z_theirs = theirs.model.encode(states, actions, timesteps)
    a_ours = ours.model.decode(z_ours, states, timesteps)
    a_theirs = theirs.model.decode(z_ours, states, timesteps)
    return max(float((z_ours - z_theirs).abs().max()), float((a_ours - a_theirs).abs().max()))


def measure(profile: str, device: str, rounds: int, steps_per_round: int, bf16_row: bool) -> dict:
    config = replace(resolve(profile).encoder, bf16="off")
    view, segments, buffer = synthetic_problem()
    ours = EncoderTrainer(view, segments, config, device=device, seed=0)
    conventional = ConventionalTrainer(ours, view, segments, config)
    max_diff = check_same_model(ours, conventional, segments)
    if max_diff > 1e-4:
        raise SystemExit(f"the two implementations disagree (max abs diff {max_diff:.2e}); not the same model")
    runners = {"ours": lambda k: ours.train(buffer, k), "conventional": lambda k: conventional.train(buffer, k)}
    if bf16_row:
        ours_bf16 = EncoderTrainer(view, segments, replace(config, bf16="on"), device=device, seed=0)
        runners["ours_bf16"] = lambda k: ours_bf16.train(buffer, k)
    for run in runners.values():  # warm-up (allocator, oneDNN primitive caches)
        run(1)
    rates: dict[str, list[float]] = {name: [] for name in runners}
    cpu_rates: dict[str, list[float]] = {name: [] for name in runners}
    for _ in range(rounds):
        for name, run in runners.items():
            if device == "cuda":
                torch.cuda.synchronize()
            begin, begin_cpu = time.perf_counter(), time.process_time()
            run(steps_per_round)
            if device == "cuda":
                torch.cuda.synchronize()
            rates[name].append(steps_per_round / (time.perf_counter() - begin))
            cpu_rates[name].append(steps_per_round / (time.process_time() - begin_cpu))
    median = {name: statistics.median(r) for name, r in rates.items()}
    median_cpu = {name: statistics.median(r) for name, r in cpu_rates.items()}
    result = {
        "profile": profile,
        "device": device,
        "threads": torch.get_num_threads(),
        "sizes": {
            "hidden_dim": config.hidden_dim,
            "n_layers": config.n_layers,
            "n_heads": config.n_heads,
            "batch_size": config.batch_size,
            "recon_batch_size": config.recon_batch_size,
        },
        "max_abs_diff_eval": max_diff,
        "steps_per_s": median,
        "steps_per_cpu_s": median_cpu,
        "rounds": rates,
        "speedup": median["ours"] / median["conventional"],
        "speedup_cpu_time": median_cpu["ours"] / median_cpu["conventional"],
    }
    if bf16_row:
        result["speedup_bf16"] = median["ours_bf16"] / median["conventional"]
        result["speedup_bf16_cpu_time"] = median_cpu["ours_bf16"] / median_cpu["conventional"]
    return result


def retain_freed_memory() -> bool:
    """Stop glibc from returning big freed blocks to the OS (each new big tensor page-faults)."""
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
        m_trim_threshold, m_mmap_threshold = -1, -3
        return bool(libc.mallopt(m_mmap_threshold, 1 << 30)) and bool(libc.mallopt(m_trim_threshold, (1 << 31) - 1))
    except OSError:
        return False


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--profile", choices=["paper", "fast", "smoke"], default="fast")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--steps", type=int, default=None, help="steps per round (default: by profile)")
    parser.add_argument("--bf16", action="store_true", help="also time ours with bf16 autocast (CPU)")
    parser.add_argument(
        "--retain-freed-memory",
        action="store_true",
        help="glibc mallopt: keep freed memory in the heap (no mmap/page faults per big tensor); both sides",
    )
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.retain_freed_memory:
        retain_freed_memory()
    steps = args.steps or {"paper": 2, "fast": 10, "smoke": 20}[args.profile]
    result = measure(args.profile, args.device, args.rounds, steps, args.bf16 and args.device == "cpu")
    result["cpu_bf16"] = cpu_bf16_support()
    if args.json:
        print(json.dumps(result))
    else:
        print(f"profile {args.profile} on {args.device} ({result['threads']} threads), sizes {result['sizes']}")
        for name, rate in result["steps_per_s"].items():
            print(f"  {name:>13}: {rate:7.3f} steps/s wall, {result['steps_per_cpu_s'][name]:7.3f} per CPU-second")
        print(
            f"  speedup: {result['speedup']:.2f}x wall, {result['speedup_cpu_time']:.2f}x CPU time"
            f"   (eval-mode max abs diff {result['max_abs_diff_eval']:.1e})"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
