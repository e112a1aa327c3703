"""SAC throughput and learning: the data generator's batched SAC against Stable-Baselines3's SAC.

Both get the same network sizes (``--hidden`` x ``--depth`` ReLU MLPs for the actor and each of
the twin critics), batch size, learning rate, discount, tau, warm-up and target-update interval.

1. **Updates per second.** Each implementation's replay buffer is filled with random transitions
   of ``--task``'s dimensions, then timing alternates between them in short rounds (so both see
   the same machine load): ours with one run (``BatchedSAC``, n_runs=1) and with three runs
   stacked (what ``generate_sac`` does; reported per run-update), and SB3's ``SAC.train``.
   Medians over rounds; ``--clock cpu`` times process CPU time, which a busy machine disturbs less.
2. **Learning** (``--learn-steps N``, 0 to skip): ``--seeds`` runs of each on ``--task`` for N env
   steps with one update per step after ``--warmup`` random steps: ours through ``generate_sac``
   (its seeds stacked), SB3 through ``SAC.learn`` (one seed after another). Reported: the mean
   training-episode return over the last ``--last-episodes`` episodes of each seed, and wall time.

    python benchmarks/sac_throughput.py                        # cheetah-run, 3 x 256, batch 512
    python benchmarks/sac_throughput.py --learn-steps 20000 --seeds 2 --json
    python benchmarks/sac_throughput.py --bpref-sizes          # the task's B-Pref sizes (2 x 1024 for DMControl)

Requires ``stable-baselines3`` (``pip install -e '.[bench]'``).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from dataclasses import replace

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from clarify.data.sac import BatchedSAC, generate_sac, sac_settings  # noqa: E402
from clarify.tasks import get_task  # noqa: E402
from clarify.tasks.envs import make_env  # noqa: E402

CLOCKS = {"wall": time.perf_counter, "cpu": time.process_time}


def make_sb3(task: str, settings, seed: int, device: str, warmup: int):
    from stable_baselines3 import SAC

    net = [settings.hidden_dim] * settings.hidden_depth
    return SAC(
        "MlpPolicy",
        make_env(task, seed),
        learning_rate=settings.critic_lr,
        buffer_size=1_000_000,
        learning_starts=warmup,
        batch_size=settings.batch_size,
        tau=settings.tau,
        gamma=settings.discount,
        train_freq=1,
        gradient_steps=1,
        ent_coef=f"auto_{settings.init_temperature}",
        target_update_interval=settings.target_update_every,
        policy_kwargs={"net_arch": {"pi": net, "qf": net}},
        seed=seed,
        device=device,
        verbose=0,
    )


def sb3_updater(task: str, settings, device: str, n_fill: int):
    """A function n -> None running n SB3 updates on a buffer of random transitions."""
    from stable_baselines3.common.logger import configure

    spec = get_task(task)
    model = make_sb3(task, settings, 0, device, warmup=0)
    model.set_logger(configure(None, []))
    rng = np.random.default_rng(0)
    for _ in range(n_fill):
        obs = rng.normal(size=(1, spec.obs_dim)).astype(np.float32)
        model.replay_buffer.add(
            obs, obs + 0.1, rng.uniform(-1, 1, (1, spec.act_dim)).astype(np.float32), rng.random(1), np.zeros(1), [{}]
        )
    return lambda n: model.train(gradient_steps=n, batch_size=settings.batch_size)


def ours_updater(task: str, settings, device: str, n_runs: int, n_fill: int):
    """A function n -> None running n updates of ``n_runs`` stacked agents on random transitions."""
    spec = get_task(task)
    D, A = spec.obs_dim, spec.act_dim
    g = torch.Generator(device=device).manual_seed(0)
    agent = BatchedSAC(D, A, settings, n_runs=n_runs, device=device, generator=g)
    obs = torch.randn(n_runs, n_fill, D, generator=g, device=device)
    actions = torch.rand(n_runs, n_fill, A, generator=g, device=device) * 2 - 1
    rewards = torch.rand(n_runs, n_fill, 1, generator=g, device=device)
    ones = torch.ones(n_runs, n_fill, 1, device=device)
    rows = torch.cat([obs, actions, rewards, obs + 0.1, ones], -1)
    run_index = torch.arange(n_runs, device=device).unsqueeze(1)

    def run(n: int) -> None:
        for _ in range(n):
            idx = torch.randint(n_fill, (n_runs, settings.batch_size), generator=g, device=device)
            agent.update(rows[run_index, idx], g)
        if torch.device(device).type == "cuda":
            torch.cuda.synchronize()

    return run


def measure_updates(task, settings, device, rounds, per_round, clock_name):
    clock = CLOCKS[clock_name]
    runners = {
        "ours_1run": (ours_updater(task, settings, device, 1, 10_000), 1),
        "ours_3runs": (ours_updater(task, settings, device, 3, 10_000), 3),
        "sb3": (sb3_updater(task, settings, device, 10_000), 1),
    }
    rates: dict[str, list[float]] = {k: [] for k in runners}
    for run, _ in runners.values():
        run(3)  # warm-up: allocations, first kernels
    for _ in range(rounds):
        for name, (run, runs) in runners.items():
            start = clock()
            run(per_round)
            rates[name].append(runs * per_round / (clock() - start))
    result = {name: statistics.median(values) for name, values in rates.items()}
    result["speedup_1run"] = statistics.median(a / b for a, b in zip(rates["ours_1run"], rates["sb3"]))
    result["speedup_3runs"] = statistics.median(a / b for a, b in zip(rates["ours_3runs"], rates["sb3"]))
    return result


def learn_ours(task, settings, steps, seeds, last_episodes, device):
    start = time.perf_counter()
    ds = generate_sac(task, steps=steps, seed=0, device=device, progress=False, settings=settings, n_runs=seeds)
    wall = time.perf_counter() - start
    full = ds.episode_lengths == get_task(task).horizon  # a run cut mid-episode ends with a partial one
    returns = ds.episode_returns()[full].reshape(seeds, -1)
    return {
        "last_returns": returns[:, -last_episodes:].mean(1).tolist(),
        "wall_s": wall,
        "env_steps_per_s": seeds * steps / wall,
    }


def learn_sb3(task, settings, steps, seeds, last_episodes, device):
    returns, wall = [], 0.0
    for seed in range(seeds):
        model = make_sb3(task, settings, seed, device, warmup=settings.warmup_steps)
        start = time.perf_counter()
        model.learn(total_timesteps=steps)
        wall += time.perf_counter() - start
        episodes = [info["r"] for info in model.ep_info_buffer]  # the last (up to 100) training episodes
        returns.append(float(np.mean(episodes[-last_episodes:])))
    return {"last_returns": returns, "wall_s": wall, "env_steps_per_s": seeds * steps / wall}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", default="cheetah-run")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--hidden", type=int, default=256)
    parser.add_argument("--depth", type=int, default=3)
    parser.add_argument("--batch", type=int, default=512)
    parser.add_argument("--lr", type=float, default=3e-4)
    parser.add_argument("--bpref-sizes", action="store_true", help="use the task's B-Pref settings as they are")
    parser.add_argument(
        "--precision",
        choices=["auto", "float32", "bfloat16"],
        default="float32",
        help="our hidden-layer matmul dtype (SB3 is fp32; default float32 for a like-for-like rate)",
    )
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--per-round", type=int, default=20)
    parser.add_argument("--clock", choices=list(CLOCKS), default="wall")
    parser.add_argument("--learn-steps", type=int, default=0, help="env steps per seed of the learning comparison")
    parser.add_argument("--warmup", type=int, default=5000)
    parser.add_argument("--seeds", type=int, default=1)
    parser.add_argument("--last-episodes", type=int, default=2)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)

    settings = sac_settings(args.task)
    if not args.bpref_sizes:
        settings = replace(
            settings,
            hidden_dim=args.hidden,
            hidden_depth=args.depth,
            batch_size=args.batch,
            actor_lr=args.lr,
            critic_lr=args.lr,
            alpha_lr=args.lr,
        )
    settings = replace(settings, warmup_steps=args.warmup, matmul_precision=args.precision)
    report = {
        "task": args.task,
        "device": args.device,
        "threads": args.threads,
        "clock": args.clock,
        "sizes": {"hidden": settings.hidden_dim, "depth": settings.hidden_depth, "batch": settings.batch_size},
        "precision": args.precision,
        "updates_per_s": measure_updates(args.task, settings, args.device, args.rounds, args.per_round, args.clock),
    }
    if args.learn_steps:
        report["learning"] = {
            "steps": args.learn_steps,
            "seeds": args.seeds,
            "last_episodes": args.last_episodes,
            "ours": learn_ours(args.task, settings, args.learn_steps, args.seeds, args.last_episodes, args.device),
            "sb3": learn_sb3(args.task, settings, args.learn_steps, args.seeds, args.last_episodes, args.device),
        }
    if args.json:
        print(json.dumps(report))
        return 0
    u = report["updates_per_s"]
    s = report["sizes"]
    print(
        f"{args.task}, {s['depth']} x {s['hidden']}, batch {s['batch']}, {args.threads} thread(s), "
        f"{args.device}, our precision {args.precision}, {args.clock} clock"
    )
    print(
        f"  updates/s   ours (1 run) {u['ours_1run']:.1f}   ours (3 runs stacked, per run) {u['ours_3runs']:.1f}   "
        f"SB3 {u['sb3']:.1f}   speedup {u['speedup_1run']:.2f}x / {u['speedup_3runs']:.2f}x"
    )
    if "learning" in report:
        learning = report["learning"]
        print(
            f"  learning: {learning['steps']} env steps x {learning['seeds']} seed(s), "
            f"mean return of the last {learning['last_episodes']} training episodes"
        )
        for name in ("ours", "sb3"):
            r = learning[name]
            print(
                f"    {name:4s} returns {', '.join(f'{x:.1f}' for x in r['last_returns'])}   "
                f"wall {r['wall_s']:.0f} s   {r['env_steps_per_s']:.1f} env steps/s"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
