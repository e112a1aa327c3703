"""Seed-updates per CPU-second of S IQL seeds: batched in one process against S separate processes.

Three ways to train S seeds of IQL on one dataset and config, each run in its own worker process
(``python benchmarks/iql_seeds.py --worker ...``), timed with that process's CPU time
(``time.process_time``) over its timed updates, after a warm-up:

* ``batched``: one process, ``clarify.policy.iql_seeds.SeedsIQL`` (the S seeds' networks stacked,
  one matmul per hidden and output layer over all seeds);
* ``fast``: S processes one after another (``--parallel`` at a time), each ``FastIQL`` alone (what
  ``train_iql`` runs), built by ``make_learner`` as ``train_iql`` builds it;
* ``reference``: S processes of CORL-style ``ReferenceIQL`` (three modules, three Adam
  optimisers, autograd), which run fewer timed updates (they are slower; the rate is per update).

Every learner samples its own batches from a ``TransitionSampler`` seeded ``seed + 1`` over the
same synthetic transitions (``benchmarks/iql_throughput.py``'s). The figure is seed-updates per
CPU-second: all seeds' timed updates over the CPU-seconds they took (S processes: summed). CPU
time, not wall time, is the clock because the cores are shared with other jobs: a process's CPU
time counts only its own work. Each process also reports its whole CPU time (start-up, imports and
warm-up included), the cost a separate process per seed adds. As a check, the batched worker
hashes each seed's parameters after all its updates and the ``fast`` workers hash theirs: they
must be equal (``same_parameters``), as tests/test_iql_seeds.py asserts bit for bit.

    python benchmarks/iql_seeds.py                       # 6 seeds, Metaworld sizes, fp32, one thread
    python benchmarks/iql_seeds.py --json                # one JSON line
    python benchmarks/iql_seeds.py --seeds 6 --updates 200 --parallel 2
    python benchmarks/iql_seeds.py --compile always      # compiled loss gradients (a long run's default)
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import resource
import subprocess
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402
from iql_throughput import synthetic_transitions  # noqa: E402  (benchmarks/ is the script's own folder)

from clarify.policy.iql import IQLConfig, TransitionSampler, make_learner  # noqa: E402
from clarify.policy.iql_seeds import SeedsIQL  # noqa: E402

WAYS = ("batched", "fast", "reference")


def _digest(params: dict[str, torch.Tensor]) -> str:
    """A hash of a seed's parameters, bit for bit."""
    h = hashlib.sha256()
    for name in sorted(params):
        h.update(name.encode())
        h.update(params[name].detach().contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


def worker(way: str, seeds: list[int], args: argparse.Namespace) -> dict:
    """Warm up, then time ``args.updates`` updates of every seed (one process, its CPU time)."""
    torch.set_num_threads(args.threads)
    config = IQLConfig(
        hidden_dim=args.hidden_dim, batch_size=args.batch_size, matmul_precision="float32", compile=args.compile,
        num_updates=args.warmup + args.updates,
    )
    transitions = synthetic_transitions(50_000, args.obs_dim, args.act_dim, torch.device("cpu"))
    samplers = [
        TransitionSampler(transitions, config.batch_size, torch.Generator().manual_seed(seed + 1)) for seed in seeds
    ]
    updates = args.updates if way != "reference" else max(args.updates // 3, 10)
    if way == "batched":
        batched = SeedsIQL(args.obs_dim, args.act_dim, config, seeds)

        def step() -> None:
            batched.update(torch.stack([sampler.sample() for sampler in samplers]))

        def digests() -> list[str]:
            return [_digest(batched.seed_state_dict(i)["params"]) for i in range(len(seeds))]
    else:
        (seed,) = seeds
        learner = make_learner(args.obs_dim, args.act_dim, config, implementation=way, seed=seed)

        def step() -> None:
            learner.update(samplers[0].sample())

        def digests() -> list[str]:
            state = learner.state_dict()
            return [_digest(state["params"])] if way == "fast" else []

    for _ in range(args.warmup):
        step()
    start = time.process_time()
    for _ in range(updates):
        step()
    cpu_s = time.process_time() - start
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return {
        "way": way, "seeds": seeds, "updates": updates, "cpu_s": cpu_s,
        "process_cpu_s": usage.ru_utime + usage.ru_stime, "digests": digests(),
    }


def _run_workers(jobs: list[tuple[str, list[int]]], args: argparse.Namespace) -> list[dict]:
    """Each job in its own process, ``args.parallel`` at a time; their JSON reports in job order."""
    options = [
        "--threads", str(args.threads), "--updates", str(args.updates), "--warmup", str(args.warmup),
        "--batch-size", str(args.batch_size), "--hidden-dim", str(args.hidden_dim), "--obs-dim", str(args.obs_dim),
        "--act-dim", str(args.act_dim), "--compile", args.compile,
    ]
    reports: list[dict] = []
    for first in range(0, len(jobs), args.parallel):
        running = [
            subprocess.Popen(
                [sys.executable, __file__, "--worker", way, "--seed-list", ",".join(map(str, seeds)), *options],
                stdout=subprocess.PIPE, text=True,
            )
            for way, seeds in jobs[first : first + args.parallel]
        ]
        for process in running:
            out, _ = process.communicate()
            if process.returncode != 0:
                raise SystemExit(f"a worker exited {process.returncode}")
            reports.append(json.loads(out.strip().splitlines()[-1]))
    return reports


def measure(args: argparse.Namespace) -> dict:
    seeds = list(range(args.seeds))
    jobs = [("batched", seeds)] + [(way, [s]) for way in ("fast", "reference") for s in seeds]
    start = time.perf_counter()
    reports = _run_workers(jobs, args)
    wall_s = time.perf_counter() - start
    result: dict = {}
    for way in WAYS:
        mine = [r for r in reports if r["way"] == way]
        seed_updates = sum(r["updates"] * len(r["seeds"]) for r in mine)
        cpu_s = sum(r["cpu_s"] for r in mine)
        result[way] = {
            "processes": len(mine),
            "seed_updates": seed_updates,
            "cpu_s": cpu_s,
            "seed_updates_per_cpu_s": seed_updates / cpu_s,
            "process_cpu_s": sum(r["process_cpu_s"] for r in mine),
        }
    batched_digests = next(r for r in reports if r["way"] == "batched")["digests"]
    fast_digests = [d for r in reports if r["way"] == "fast" for d in r["digests"]]
    rate = {way: result[way]["seed_updates_per_cpu_s"] for way in WAYS}
    return {
        **result,
        "batched_over_fast": rate["batched"] / rate["fast"],
        "batched_over_reference": rate["batched"] / rate["reference"],
        "fast_over_reference": rate["fast"] / rate["reference"],
        "same_parameters": batched_digests == fast_digests,
        "seeds": args.seeds, "threads": args.threads, "parallel": args.parallel, "updates": args.updates,
        "warmup": args.warmup, "batch_size": args.batch_size, "hidden_dim": args.hidden_dim,
        "obs_dim": args.obs_dim, "act_dim": args.act_dim, "compile": args.compile, "precision": "float32",
        "clock": "cpu (time.process_time of each worker's timed updates)", "wall_s": wall_s,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=6, help="seeds S (0 .. S-1)")
    parser.add_argument("--updates", type=int, default=100, help="timed updates of every seed (reference: a third)")
    parser.add_argument("--warmup", type=int, default=10, help="untimed updates first")
    parser.add_argument("--parallel", type=int, default=1, help="worker processes at a time")
    parser.add_argument("--threads", type=int, default=1, help="torch threads of each worker")
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--hidden-dim", type=int, default=256)
    parser.add_argument("--obs-dim", type=int, default=39)
    parser.add_argument("--act-dim", type=int, default=4)
    parser.add_argument("--compile", default="never", choices=["never", "always"], help="IQLConfig.compile")
    parser.add_argument("--json", action="store_true", help="print one JSON line")
    parser.add_argument("--worker", choices=WAYS, help=argparse.SUPPRESS)
    parser.add_argument("--seed-list", default="0", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.seeds < 1 or args.parallel < 1 or args.updates < 1:
        parser.error("--seeds, --parallel and --updates must be >= 1")

    if args.worker:
        print(json.dumps(worker(args.worker, [int(s) for s in args.seed_list.split(",")], args)))
        return 0
    result = measure(args)
    if args.json:
        print(json.dumps(result))
        return 0
    S = args.seeds
    print(
        f"IQL, {S} seeds ({args.obs_dim}+{args.act_dim} dims, 2x{args.hidden_dim} MLPs, batch {args.batch_size}, "
        f"fp32, {args.threads} thread(s) a process, losses {'compiled' if args.compile == 'always' else 'eager'}); "
        "clock: each process's CPU time"
    )
    rows = [
        ("batched", f"{S} seeds in 1 process (SeedsIQL)"),
        ("fast", f"{S} processes of FastIQL"),
        ("reference", f"{S} processes of CORL-style IQL"),
    ]
    print(f"  {'':40s} {'seed-updates/CPU-s':>18s} {'timed CPU-s':>11s} {'process CPU-s':>13s}")
    for way, label in rows:
        r = result[way]
        print(f"  {label:40s} {r['seed_updates_per_cpu_s']:18.1f} {r['cpu_s']:11.2f} {r['process_cpu_s']:13.1f}")
    print(
        f"  batched / separate FastIQL: {result['batched_over_fast']:.2f}x; batched / CORL-style: "
        f"{result['batched_over_reference']:.2f}x; each seed's parameters equal its FastIQL process's: "
        f"{result['same_parameters']}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
