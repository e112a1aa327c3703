"""How close each hot path runs to this CPU's matmul ceiling, and so how far it could beat its peer.

For every hot path and its conventional peer — the encoder step (``EncoderTrainer`` against
``nn.MultiheadAttention``, benchmarks/encoder_throughput.py), the data generator's SAC update
(``BatchedSAC`` against Stable-Baselines3's, benchmarks/sac_throughput.py) and the IQL update
(``FastIQL`` against ``ReferenceIQL``, CORL's, benchmarks/iql_throughput.py) — this script

1. counts the floating-point operations of one step with ``torch.utils.flop_counter.FlopCounterMode``
   (matmuls and attention, forward and backward; elementwise work is not counted),
2. measures steps per CPU-second (process time, one torch thread, interleaved rounds, median), and
3. measures this core's dense-matmul rate at the step's own layer shapes (the *ceiling*: the rate
   the step would reach if it did nothing but its matmuls at the speed of one large ``torch.mm``).

It prints each step's GFLOP, its achieved GFLOP/s, the share of the ceiling it reaches, and the
largest speed-up over the peer that any implementation of the same maths could reach here:
ceiling / peer's achieved rate (the step's non-matmul work, which cannot be zero, only lowers it).

    python benchmarks/roofline.py               # one torch thread; --json for one JSON object
    python benchmarks/roofline.py --skip sac    # without Stable-Baselines3 installed

Precision: the matmul dtype the ``auto`` settings resolve to on this CPU (bf16 only with native
bf16 dot products, ``clarify.nets.precision``); the ceiling is measured in that dtype too.
"""

from __future__ import annotations

import argparse
import functools
import json
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import replace

import torch
from torch.utils.flop_counter import FlopCounterMode

from clarify.configs import IQLConfig, resolve
from clarify.nets.precision import cpu_bf16_support, resolve_matmul_dtype


def count_flops(step: Callable[[], object]) -> int:
    """FLOPs of one call of ``step`` (matmul-family and attention ops, forward and backward)."""
    with FlopCounterMode(display=False) as counter:
        step()
    return int(counter.get_total_flops())


def cpu_rate(step: Callable[[int], object], n: int, rounds: int) -> float:
    """Median calls per CPU-second of ``step(n)`` over ``rounds`` rounds."""
    rates = []
    for _ in range(rounds):
        begin = time.process_time()
        step(n)
        rates.append(n / (time.process_time() - begin))
    return statistics.median(rates)


@functools.cache
def matmul_ceiling(rows: int, inner: int, cols: int, dtype: torch.dtype, seconds: float = 2.0) -> float:
    """GFLOP/s of ``(rows x inner) @ (inner x cols)`` on one core, in CPU time (measured once per shape)."""
    a = torch.randn(rows, inner).to(dtype)
    b = torch.randn(inner, cols).to(dtype)
    for _ in range(5):
        a @ b
    calls, begin = 0, time.process_time()
    while time.process_time() - begin < seconds:
        a @ b
        calls += 1
    return 2 * rows * inner * cols * calls / (time.process_time() - begin) / 1e9


def encoder_rows(rounds: int, profile: str) -> list[dict]:
    from encoder_throughput import ConventionalTrainer, synthetic_problem

    from clarify.embedding.trainer import EncoderTrainer

    config = resolve(profile).encoder
    view, segments, buffer = synthetic_problem()
    ours = EncoderTrainer(view, segments, config, device="cpu", seed=0)
    peer = ConventionalTrainer(ours, view, segments, replace(config, bf16="off"))
    tokens = config.recon_batch_size * segments.length  # one segment batch's tokens through a layer
    ceiling_dtype = torch.bfloat16 if ours.use_bf16 else torch.float32
    ceiling = matmul_ceiling(tokens, config.hidden_dim, config.hidden_dim * 4, ceiling_dtype)
    return [
        _row("encoder", "ours", lambda: ours.train(buffer, 1), lambda k: ours.train(buffer, k), ceiling, rounds, 5),
        _row("encoder", "nn.MultiheadAttention", lambda: peer.train(buffer, 1), lambda k: peer.train(buffer, k),
             matmul_ceiling(tokens, config.hidden_dim, config.hidden_dim * 4, torch.float32), rounds, 5),
    ]


def sac_rows(rounds: int, task: str) -> list[dict]:
    from sac_throughput import ours_updater, sb3_updater

    from clarify.data.sac import sac_settings

    settings = sac_settings(task)
    ours = ours_updater(task, settings, "cpu", 1, 10_000)
    stacked = ours_updater(task, settings, "cpu", 3, 10_000)
    peer = sb3_updater(task, settings, "cpu", 10_000)
    dtype = resolve_matmul_dtype(settings.matmul_precision, "cpu")
    shape = (settings.batch_size, settings.hidden_dim, settings.hidden_dim)
    return [
        _row("sac", "ours, 1 run", lambda: ours(1), ours, matmul_ceiling(*shape, dtype), rounds, 20),
        _row("sac", "ours, 3 runs stacked", lambda: stacked(1), stacked, matmul_ceiling(*shape, dtype), rounds, 20,
             runs=3),
        _row("sac", "Stable-Baselines3", lambda: peer(1), peer, matmul_ceiling(*shape, torch.float32), rounds, 20),
    ]


def iql_rows(rounds: int, obs_dim: int = 39, act_dim: int = 4) -> list[dict]:
    from iql_throughput import synthetic_transitions

    from clarify.policy.iql import TransitionSampler, make_learner

    config = replace(IQLConfig(), matmul_precision="auto")
    device = torch.device("cpu")
    data = synthetic_transitions(100_000, obs_dim, act_dim, device)
    rows = []
    for name, implementation in (("ours (FastIQL)", "fast"), ("CORL (ReferenceIQL)", "reference")):
        learner = make_learner(obs_dim, act_dim, config, implementation=implementation, device=device, seed=0)
        sampler = TransitionSampler(data, config.batch_size, torch.Generator().manual_seed(1))

        def steps(k: int, learner=learner, sampler=sampler) -> None:
            for _ in range(k):
                learner.update(sampler.sample())

        dtype = getattr(learner, "matmul_dtype", torch.float32)
        ceiling = matmul_ceiling(config.batch_size, config.hidden_dim, config.hidden_dim, dtype)
        rows.append(_row("iql", name, lambda: steps(1), steps, ceiling, rounds, 50))
    return rows


def _row(path: str, implementation: str, one: Callable[[], object], many: Callable[[int], object],
         ceiling: float, rounds: int, per_round: int, runs: int = 1) -> dict:
    one()  # warm-up: allocations, oneDNN primitive caches
    flops = count_flops(one)
    rate = cpu_rate(many, per_round, rounds)
    achieved = flops * rate / 1e9
    return {
        "path": path,
        "implementation": implementation,
        "gflop_per_step": flops / 1e9,
        "steps_per_cpu_s": rate,
        "run_steps_per_cpu_s": rate * runs,
        "achieved_gflop_s": achieved,
        "ceiling_gflop_s": ceiling,
        "share_of_ceiling": achieved / ceiling,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--encoder-profile", choices=["fast", "paper"], default="fast")
    parser.add_argument("--sac-task", default="hammer", help="a Metaworld task: B-Pref's 3 x 256 SAC, batch 512")
    parser.add_argument("--skip", action="append", default=[], choices=["encoder", "sac", "iql"])
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    rows: list[dict] = []
    if "encoder" not in args.skip:
        rows += encoder_rows(args.rounds, args.encoder_profile)
    if "sac" not in args.skip:
        rows += sac_rows(args.rounds, args.sac_task)
    if "iql" not in args.skip:
        rows += iql_rows(args.rounds)
    peers = {row["path"]: row for row in rows}  # each path's last row is its conventional peer
    for row in rows:
        peer = peers[row["path"]]
        row["speedup_over_peer"] = row["run_steps_per_cpu_s"] / peer["run_steps_per_cpu_s"]
        row["ceiling_over_peer"] = row["ceiling_gflop_s"] / peer["achieved_gflop_s"]
    cpu = {"bf16": cpu_bf16_support(), "threads": torch.get_num_threads(), "torch": torch.__version__}
    if args.json:
        print(json.dumps({"cpu": cpu, "rows": rows}, indent=2))
        return 0
    print(f"one torch thread, CPU time; native bf16: {cpu['bf16'] or 'none (auto = fp32)'}; torch {cpu['torch']}")
    columns = ["path", "implementation", "GFLOP/step", "steps/CPU-s", "GFLOP/s", "ceiling GFLOP/s", "share",
               "× peer", "ceiling × peer"]
    print("| " + " | ".join(columns) + " |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['path']} | {r['implementation']} | {r['gflop_per_step']:.3f} | {r['run_steps_per_cpu_s']:.1f} | "
              f"{r['achieved_gflop_s']:.1f} | {r['ceiling_gflop_s']:.1f} | {r['share_of_ceiling']:.0%} | "
              f"{r['speedup_over_peer']:.2f} | {r['ceiling_over_peer']:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
