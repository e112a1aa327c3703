"""IQL updates per second: the ``train_iql`` learner (``FastIQL``) against the plain CORL one.

Both learners are built by ``clarify.policy.iql.make_learner`` exactly as ``train_iql`` builds
them and are fed by the same ``TransitionSampler``; the plain one (``ReferenceIQL``: one
``nn.Module`` per network, three Adam optimisers, autograd, eager mode) is the reference. After
a warm-up (which includes the one-off ``torch.compile`` of the loss gradients), timing alternates
between the two in short rounds so both see the same machine load; the reported rates are
medians over rounds and the ratio is the median of per-round ratios. ``--clock cpu`` times with
the process's CPU time (updates per CPU-second), which a busy shared machine disturbs less.

    python benchmarks/iql_throughput.py                  # CPU, 2 threads, Metaworld sizes
    python benchmarks/iql_throughput.py --json           # one JSON line
    python benchmarks/iql_throughput.py --device cuda
    python benchmarks/iql_throughput.py --threads 1 --clock cpu --precision float32
    python benchmarks/iql_throughput.py --clock cpu --against /tmp/iql-base/src/clarify/policy/iql.py
    python benchmarks/iql_throughput.py --compare-learning 2000 [--eval-episodes 20]

``--against IQL_PY`` times this tree's ``FastIQL`` against another version's (an ``iql.py`` file,
say today's from ``git worktree add /tmp/iql-base HEAD``) in one process, alternating rounds.

``--compare-learning N`` builds a real Metaworld dataset (random and noisy scripted-expert
episodes of ``--task``, rewards min-max scaled), trains the reference, the fast path in fp32 and
(where this CPU has native bf16) in bf16 from the same initial weights on the same batches, plus a
second reference run on other batches as the yardstick of run-to-run drift, and prints their loss
curves, their relative deviations from the reference and, optionally, the final policies' scores.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import statistics
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from clarify.policy.iql import (  # noqa: E402
    LOSS_NAMES,
    FastIQL,
    IQLConfig,
    ReferenceIQL,
    TransitionSampler,
    make_learner,
    pack_transitions,
    state_normalizer,
)

CLOCKS = {"wall": time.perf_counter, "cpu": time.process_time}


def synthetic_transitions(n: int, obs_dim: int, act_dim: int, device: torch.device, seed: int = 0) -> torch.Tensor:
    """Normalised-looking random transitions, packed as ``train_iql`` packs them."""
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, obs_dim, generator=g)
    actions = torch.rand(n, act_dim, generator=g) * 2 - 1
    rewards = torch.rand(n, generator=g)
    next_obs = obs + 0.1 * torch.randn(n, obs_dim, generator=g)
    return pack_transitions(obs, actions, rewards, next_obs, torch.zeros(n)).to(device)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _rate(learner, sampler: TransitionSampler, updates: int, device: torch.device, clock=time.perf_counter) -> float:
    _sync(device)
    start = clock()
    for _ in range(updates):
        learner.update(sampler.sample())
    _sync(device)
    return updates / (clock() - start)


def _alternate(learners: dict, samplers: dict, updates: dict, rounds: int, warmup: int, device, clock: str) -> dict:
    """Rates of each learner over ``rounds`` alternating rounds (the order flips every round), after
    ``warmup`` updates each; ``updates[name]`` updates per round."""
    for name, learner in learners.items():
        _rate(learner, samplers[name], warmup, device)
    rates: dict[str, list[float]] = {name: [] for name in learners}
    for round_ in range(rounds):
        for name in list(learners)[:: 1 if round_ % 2 == 0 else -1]:
            rates[name].append(_rate(learners[name], samplers[name], updates[name], device, CLOCKS[clock]))
    return rates


def _summary(rates: list[float], other: list[float]) -> dict:
    ratios = [a / b for a, b in zip(rates, other)]
    return {"ratio": statistics.median(ratios), "ratio_min": min(ratios), "ratio_max": max(ratios)}


def _first_update(learner, sampler: TransitionSampler, device: torch.device) -> float:
    """Seconds of the first update (it includes the one-off torch.compile)."""
    start = time.perf_counter()
    _rate(learner, sampler, 1, device)
    return time.perf_counter() - start


def measure_throughput(
    device: torch.device,
    config: IQLConfig,
    obs_dim: int = 39,
    act_dim: int = 4,
    updates: int = 100,
    rounds: int = 15,
    warmup: int = 30,
    clock: str = "wall",
) -> dict:
    """The fast learner against the plain CORL one."""
    transitions = synthetic_transitions(50_000, obs_dim, act_dim, device)
    learners = {
        name: make_learner(obs_dim, act_dim, config, implementation=name, device=device, seed=0)
        for name in ("fast", "reference")
    }
    samplers = {
        name: TransitionSampler(transitions, config.batch_size, torch.Generator(device=device).manual_seed(1))
        for name in learners
    }
    first_update_s = _first_update(learners["fast"], samplers["fast"], device)
    # The reference is slower: give it fewer updates so a round's halves take similar time.
    per_round = {"fast": updates, "reference": max(updates // 3, 10)}
    rates = _alternate(learners, samplers, per_round, rounds, warmup, device, clock)
    return {
        "updates_per_s": statistics.median(rates["fast"]),
        "reference_updates_per_s": statistics.median(rates["reference"]),
        **_summary(rates["fast"], rates["reference"]),
        "best_updates_per_s": max(rates["fast"]),
        "best_reference_updates_per_s": max(rates["reference"]),
        **_setting(device, config, learners["fast"], clock, obs_dim, act_dim, rounds),
        "first_update_s": first_update_s,
    }


def load_baseline(path: str):
    """Another version of ``clarify/policy/iql.py`` as a module (e.g. today's, from a worktree made
    by ``git worktree add /tmp/iql-base HEAD``); its own imports resolve to this tree's package."""
    spec = importlib.util.spec_from_file_location("iql_baseline", path)
    if spec is None or spec.loader is None:
        raise SystemExit(f"--against: cannot load {path}")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def measure_against(
    baseline,
    device: torch.device,
    config: IQLConfig,
    obs_dim: int = 39,
    act_dim: int = 4,
    updates: int = 100,
    rounds: int = 15,
    warmup: int = 30,
    clock: str = "wall",
) -> dict:
    """This tree's fast learner against ``baseline``'s (``load_baseline``), in one process,
    alternating rounds on the same batches: the comparison a busy machine disturbs least."""
    transitions = synthetic_transitions(50_000, obs_dim, act_dim, device)
    shared = ("batch_size", "hidden_dim", "matmul_precision", "compile")
    baseline_config = baseline.IQLConfig(**{k: getattr(config, k) for k in shared})
    learners = {
        "this": make_learner(obs_dim, act_dim, config, device=device, seed=0),
        "baseline": baseline.make_learner(obs_dim, act_dim, baseline_config, device=device, seed=0),
    }
    samplers = {
        name: TransitionSampler(transitions, config.batch_size, torch.Generator(device=device).manual_seed(1))
        for name in learners
    }
    first = {name: _first_update(learner, samplers[name], device) for name, learner in learners.items()}
    rates = _alternate(learners, samplers, dict.fromkeys(learners, updates), rounds, warmup, device, clock)
    return {
        "updates_per_s": statistics.median(rates["this"]),
        "baseline_updates_per_s": statistics.median(rates["baseline"]),
        **_summary(rates["this"], rates["baseline"]),
        "baseline": baseline.__file__,
        "baseline_matmul_dtype": str(learners["baseline"].matmul_dtype).removeprefix("torch."),
        "baseline_compiled_losses": _compiled(learners["baseline"]),
        **_setting(device, config, learners["this"], clock, obs_dim, act_dim, rounds),
        "first_update_s": first["this"],
        "baseline_first_update_s": first["baseline"],
    }


def _setting(device, config, fast, clock, obs_dim, act_dim, rounds) -> dict:
    return {
        "device": str(device) if device.type != "cuda" else f"cuda ({torch.cuda.get_device_name(device)})",
        "matmul_dtype": str(fast.matmul_dtype).removeprefix("torch."),
        "compiled_losses": _compiled(fast),
        "clock": clock,
        "threads": torch.get_num_threads(),
        "batch_size": config.batch_size,
        "hidden_dim": config.hidden_dim,
        "obs_dim": obs_dim,
        "act_dim": act_dim,
        "rounds": rounds,
    }


def _compiled(fast) -> bool:
    """Whether the fast learner's loss computation runs compiled (this tree's or an older one's)."""
    losses = getattr(fast, "_loss_gradients", None) or getattr(fast, "_head_losses", None)
    return getattr(losses, "compiled", None) is not None


# ---- learning equivalence ------------------------------------------------------------------------


def metaworld_dataset(task: str, episodes: int, seed: int = 0) -> dict[str, np.ndarray]:
    """Half random-action, half noisy scripted-expert episodes, rewards min-max scaled to [0, 1]."""
    from metaworld.policies import ENV_POLICY_MAP

    from clarify.tasks import get_task
    from clarify.tasks.envs import make_env

    spec = get_task(task)
    env = make_env(spec, seed)
    expert = ENV_POLICY_MAP[spec.env_id]()
    rng = np.random.default_rng(seed)
    obs_l, act_l, rew_l, next_l = [], [], [], []
    for episode in range(episodes):
        obs, _ = env.reset(seed=int(rng.integers(2**31)))
        noise = 0.5 if episode % 2 else None
        for _ in range(spec.horizon):
            if noise is None:
                action = rng.uniform(-1, 1, spec.act_dim)
            else:
                action = np.clip(expert.get_action(obs) + noise * rng.normal(size=spec.act_dim), -1, 1)
            next_obs, reward, terminated, truncated, _ = env.step(action)
            obs_l.append(obs), act_l.append(action), rew_l.append(reward), next_l.append(next_obs)
            obs = next_obs
            if terminated or truncated:
                break
    rewards = np.asarray(rew_l, np.float32)
    rewards = (rewards - rewards.min()) / max(rewards.max() - rewards.min(), 1e-8)
    return {
        "observations": np.asarray(obs_l, np.float32),
        "actions": np.asarray(act_l, np.float32),
        "rewards": rewards,
        "next_observations": np.asarray(next_l, np.float32),
        "terminals": np.zeros(len(rew_l), bool),
    }


def compare_learning(
    task: str, updates: int, episodes: int, seed: int = 0, window: int = 100, eval_episodes: int = 0
) -> dict:
    """Loss curves of the reference and the fast path (fp32, and bf16 where native) trained from the
    same initial weights on the same batches; a second reference run on other batches (same init)
    measures how far two equally valid runs drift apart. Optionally evaluates the final policies."""
    import warnings

    from clarify.nets.precision import cpu_bf16_support
    from clarify.policy.evaluate import PolicyEvaluator
    from clarify.policy.iql import IQLPolicy

    warnings.filterwarnings("ignore", message="Constant")
    data = metaworld_dataset(task, episodes, seed)
    mean, std = state_normalizer(data["observations"], 1e-3)
    norm = lambda o: torch.as_tensor((o - mean) / std)  # noqa: E731
    transitions = pack_transitions(
        norm(data["observations"]), torch.as_tensor(data["actions"]), torch.as_tensor(data["rewards"]),
        norm(data["next_observations"]), torch.as_tensor(data["terminals"]),
    )
    config = IQLConfig(num_updates=updates)
    obs_dim, act_dim = data["observations"].shape[1], data["actions"].shape[1]
    reference = ReferenceIQL(obs_dim, act_dim, config, seed=seed)
    other_batches = ReferenceIQL(obs_dim, act_dim, config, seed=seed)  # same init (same seed)
    runs = {"reference": (reference, seed + 1), "reference_other_batches": (other_batches, seed + 2)}
    for precision in ["float32"] + (["bfloat16"] if cpu_bf16_support() else []):
        fast = FastIQL(obs_dim, act_dim, IQLConfig(num_updates=updates, matmul_precision=precision))
        fast.load_reference(reference)
        runs[f"fast_{precision}"] = (fast, seed + 1)
    curves, seconds = {}, {}
    for name, (learner, batch_seed) in runs.items():
        sampler = TransitionSampler(transitions, config.batch_size, torch.Generator().manual_seed(batch_seed))
        start = time.perf_counter()
        losses = torch.stack([learner.update(sampler.sample()) for _ in range(updates)])
        seconds[name] = time.perf_counter() - start
        curves[name] = losses.view(-1, window, 3).mean(1)  # [updates / window, 3]
    report = {"task": task, "transitions": len(transitions), "updates": updates, "window": window, "seconds": seconds}
    report["curves"] = {n: {loss: c[:, i].tolist() for i, loss in enumerate(LOSS_NAMES)} for n, c in curves.items()}
    for name in curves:
        if name == "reference":
            continue
        rel = (curves[name] - curves["reference"]).abs() / curves["reference"].abs().clamp_min(1e-8)
        report[f"{name}_mean_rel_dev"] = dict(zip(LOSS_NAMES, rel.mean(0).tolist()))
        report[f"{name}_max_rel_dev"] = dict(zip(LOSS_NAMES, rel.max(0).values.tolist()))
    if eval_episodes:
        obs_mean, obs_std = torch.as_tensor(mean), torch.as_tensor(std)
        with PolicyEvaluator(task, eval_episodes, seed=seed + 100) as evaluator:
            report["eval"] = {
                name: evaluator.run(IQLPolicy(learner.actor_layers(), obs_mean, obs_std).act)["score"]
                for name, (learner, _) in runs.items()
            }
    return report


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    parser.add_argument("--threads", type=int, default=2, help="CPU threads (torch.set_num_threads)")
    parser.add_argument("--updates", type=int, default=100, help="timed fast updates per round (reference: a third)")
    parser.add_argument("--rounds", type=int, default=15, help="alternating timing rounds (medians are reported)")
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--hidden-dim", type=int, default=256)
    parser.add_argument("--obs-dim", type=int, default=39)
    parser.add_argument("--act-dim", type=int, default=4)
    parser.add_argument("--precision", default="auto", choices=["auto", "float32", "bfloat16"])
    parser.add_argument("--compile", default="auto", choices=["auto", "always", "never"], help="IQLConfig.compile")
    parser.add_argument("--clock", default="wall", choices=list(CLOCKS), help="wall time or the process's CPU time")
    parser.add_argument("--against", metavar="IQL_PY", help="time this tree's FastIQL against another iql.py's")
    parser.add_argument("--json", action="store_true", help="print one JSON line")
    parser.add_argument("--compare-learning", type=int, metavar="N", default=0, help="compare N updates' loss curves")
    parser.add_argument("--task", default="drawer-open", help="Metaworld task of --compare-learning")
    parser.add_argument("--episodes", type=int, default=20, help="dataset episodes of --compare-learning")
    parser.add_argument("--eval-episodes", type=int, default=0, help="evaluate the --compare-learning policies")
    args = parser.parse_args(argv)

    torch.set_num_threads(args.threads)
    if args.compare_learning:
        report = compare_learning(args.task, args.compare_learning, args.episodes, eval_episodes=args.eval_episodes)
        if args.json:
            print(json.dumps(report))
            return 0
        window = report["window"]
        print(f"{report['transitions']} transitions of {args.task}; losses averaged over windows of {window} updates")
        names = list(report["curves"])
        for loss in LOSS_NAMES:
            print(f"\n{loss:>10s} " + " ".join(f"{n:>16s}" for n in names))
            for row in range(len(report["curves"]["reference"][loss])):
                step = (row + 1) * report["window"]
                print(f"{step:>10d} " + " ".join(f"{report['curves'][n][loss][row]:16.5g}" for n in names))
        print("\nrelative deviation from the reference of the windowed losses (mean / max over windows):")
        for name in names[1:]:
            mean_dev, max_dev = report[f"{name}_mean_rel_dev"], report[f"{name}_max_rel_dev"]
            print(f"  {name:>24s}: " + ", ".join(f"{k} {mean_dev[k]:.2%} / {max_dev[k]:.2%}" for k in LOSS_NAMES))
        print("seconds: " + ", ".join(f"{n} {t:.1f}" for n, t in report["seconds"].items()))
        if "eval" in report:
            scores = ", ".join(f"{n} {v:.1f}" for n, v in report["eval"].items())
            print(f"final policy scores ({args.eval_episodes} episodes): {scores}")
        return 0

    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        print("--device cuda: no CUDA device available", file=sys.stderr)
        return 2
    config = IQLConfig(
        batch_size=args.batch_size, hidden_dim=args.hidden_dim, matmul_precision=args.precision, compile=args.compile
    )
    unit = "updates/s" if args.clock == "wall" else "updates/CPU-s"
    header = f"IQL update ({args.obs_dim}+{args.act_dim} dims, 2x{args.hidden_dim} MLPs, batch {args.batch_size})"
    sizes = (args.obs_dim, args.act_dim, args.updates, args.rounds)
    if args.against:
        result = measure_against(load_baseline(args.against), device, config, *sizes, clock=args.clock)
        if args.json:
            print(json.dumps(result))
            return 0
        print(f"{header} on {result['device']}, {result['threads']} threads, {result['matmul_dtype']} hidden matmuls")
        print(f"  this tree's FastIQL:     {result['updates_per_s']:8.1f} {unit}")
        print(f"  baseline's ({args.against}): {result['baseline_updates_per_s']:8.1f} {unit}")
        print(
            f"  this / baseline: {result['ratio']:.3f} (median of {result['rounds']} alternating rounds; "
            f"range {result['ratio_min']:.3f}-{result['ratio_max']:.3f})"
        )
        return 0
    result = measure_throughput(device, config, *sizes, clock=args.clock)
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"{header} on {result['device']}, {result['threads']} threads")
    compiled = "compiled losses" if result["compiled_losses"] else "eager losses"
    fast = f"FastIQL, {result['matmul_dtype']} hidden matmuls, {compiled}"
    print(f"  train_iql ({fast}): {result['updates_per_s']:8.1f} {unit}")
    print(f"  plain PyTorch reference (CORL): {result['reference_updates_per_s']:8.1f} {unit}")
    print(
        f"  speed-up: {result['ratio']:.2f}x (median of {result['rounds']} rounds; "
        f"range {result['ratio_min']:.2f}-{result['ratio_max']:.2f}); first update {result['first_update_s']:.1f} s"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
