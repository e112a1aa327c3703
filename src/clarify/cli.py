"""The ``clarify`` command: parse, call, print. Errors a user can cause exit 2 with one line."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from clarify.errors import ClarifyError

# Options of `clarify train` with their own short names; every other config field is --section.name.
_TRAIN_ALIASES = {
    "feedback": "--feedback",
    "seed": "--seed",
    "device": "--device",
    "teacher.skip_rate": "--skip-rate",
}


def _print_json(payload: dict) -> None:
    print(json.dumps(payload, indent=None, default=str))


# -- tasks -------------------------------------------------------------------------------------
def cmd_tasks(args: argparse.Namespace) -> int:
    from clarify.tasks import TASKS

    rows = [spec.to_dict() for spec in TASKS.values()]
    if args.json:
        _print_json({"tasks": rows})
        return 0
    header = f"{'task':<18}{'suite':<11}{'env id':<22}{'obs':>4}{'act':>4}{'horizon':>8}  {'metric':<13}{'quality':>8}{'feedback':>9}"
    print(header)
    print("-" * len(header))
    for r in rows:
        print(
            f"{r['name']:<18}{r['suite']:<11}{r['env_id']:<22}{r['obs_dim']:>4}{r['act_dim']:>4}{r['horizon']:>8}  "
            f"{r['metric']:<13}{r['paper_quality']:>8}{r['paper_feedback']:>9}"
        )
    return 0


# -- data --------------------------------------------------------------------------------------
def _describe(info: dict, path: Path) -> str:
    ret = info["episode_return"]
    lines = [
        f"{path}",
        f"  task          {info['task']}  (source {info['source']}, quality {info['quality']}, seed {info['seed']})",
        f"  transitions   {info['transitions']:,} in {info['episodes']:,} episodes "
        f"({info['episode_length']['min']}-{info['episode_length']['max']} steps)",
        f"  obs / act     {info['obs_dim']} / {info['act_dim']}",
        f"  return        mean {ret['mean']:.1f}  min {ret['min']:.1f}  max {ret['max']:.1f}  std {ret['std']:.1f}",
        f"  r_avg         {info['r_avg']:.4f}  (skip threshold at eps=0.5, H=50: {0.5 * 50 * info['r_avg']:.2f})",
    ]
    if info["episode_success_rate"] is not None:
        lines.append(f"  success       {100 * info['episode_success_rate']:.1f}% of episodes")
    if "no_cop_share" in info:
        lines.append(f"  no_cop share  {100 * info['no_cop_share']:.1f}% of 2,000 uniform pairs at eps=0.5")
    return "\n".join(lines)


def _report(info: dict, path: Path, as_json: bool) -> int:
    """Print a dataset summary as one JSON object or as text."""
    if as_json:
        _print_json(info)
    else:
        print(_describe(info, path))
    return 0


def _no_cop_share(dataset, skip_rate: float = 0.5, pairs: int = 2000, seed: int = 0) -> float:
    import numpy as np

    from clarify.data.segments import SegmentIndex
    from clarify.feedback import NO_COP, ScriptedTeacher, TeacherConfig, sample_queries

    index = SegmentIndex.of(dataset)
    rng = np.random.default_rng(seed)
    teacher = ScriptedTeacher(dataset, index, TeacherConfig(skip_rate=skip_rate), rng)
    return float((teacher.label(sample_queries(index, rng, pairs)) == NO_COP).mean())


def cmd_data_generate(args: argparse.Namespace) -> int:
    from clarify.data.io import save_dataset
    from clarify.tasks import get_task

    spec = get_task(args.task)
    out = Path(args.out)
    if args.source == "sac":
        raise ClarifyError(
            "the SAC replay-buffer generator is not available yet; for DMControl tasks use "
            "'clarify data import-lire' with LiRE's buffers"
        )
    if args.episodes is not None and args.episodes < 1:
        raise ClarifyError(f"--episodes must be >= 1, got {args.episodes}")
    from clarify.data.scripted import generate_scripted

    dataset = generate_scripted(
        spec.name, quality=args.quality, episodes=args.episodes, seed=args.seed, workers=args.workers,
        progress=not args.json,
    )
    save_dataset(dataset, out)
    info = dataset.info() | {"no_cop_share": _no_cop_share(dataset), "path": str(out)}
    return _report(info, out, args.json)


def cmd_data_import_lire(args: argparse.Namespace) -> int:
    from clarify.data.io import save_dataset
    from clarify.data.lire import import_lire

    dataset = import_lire(args.directory, args.task, quality=args.quality)
    out = Path(args.out)
    save_dataset(dataset, out)
    info = dataset.info() | {"path": str(out)}
    return _report(info, out, args.json)


def cmd_data_info(args: argparse.Namespace) -> int:
    from clarify.data.io import load_dataset

    path = Path(args.file)
    dataset = load_dataset(path)
    info = dataset.info() | {"no_cop_share": _no_cop_share(dataset), "path": str(path)}
    return _report(info, path, args.json)


def cmd_data_render(args: argparse.Namespace) -> int:
    import imageio.v2 as imageio
    import numpy as np

    from clarify.data.io import load_dataset
    from clarify.data.render import render_segment

    dataset = load_dataset(args.file)
    frames = render_segment(dataset, args.start, args.length, size=args.size)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.suffix.lower() == ".png":
        picks = frames[np.linspace(0, len(frames) - 1, min(args.tiles, len(frames))).astype(int)]
        imageio.imwrite(out, np.concatenate(list(picks), axis=1))
    else:
        imageio.mimwrite(out, list(frames), fps=args.fps)
    print(f"wrote {len(frames)} frames of segment [{args.start}, {args.start + args.length}) to {out}")
    return 0


# -- train -------------------------------------------------------------------------------------
def _add_config_options(parser: argparse.ArgumentParser) -> None:
    from clarify.config import flat_fields
    from clarify.settings import RunConfig

    knobs = parser.add_argument_group(
        "every setting (defaults are the paper's; --profile applies its overrides first, these last)"
    )
    for name, default, annotation, doc in flat_fields(RunConfig()):
        if name in ("task", "method"):
            continue
        flag = _TRAIN_ALIASES.get(name, f"--{name}")
        target = knobs if flag.startswith(f"--{name.split('.')[0]}.") else parser
        type_name = getattr(annotation, "__name__", str(annotation).replace("typing.", ""))
        target.add_argument(
            flag,
            dest=f"cfg:{name}",
            default=argparse.SUPPRESS,
            metavar=type_name.upper() if isinstance(type_name, str) and len(type_name) < 8 else "VALUE",
            help=f"{doc} (default: {default})",
        )


def cmd_train(args: argparse.Namespace) -> int:
    from clarify.config import nest
    from clarify.pipeline import Run
    from clarify.runs import RunDir
    from clarify.settings import resolve

    overrides = {k.split(":", 1)[1]: v for k, v in vars(args).items() if k.startswith("cfg:")}
    overrides |= {"task": args.task, "method": args.method}
    config = resolve(args.profile, nest(overrides))
    run_dir = RunDir(args.out)
    if run_dir.is_finished():
        summary = run_dir.read_summary()
        if args.json:
            _print_json(summary)
        else:
            print(f"{run_dir.root} is already finished; nothing to do (summary.json below)")
            print(json.dumps(summary, indent=2))
        return 0
    summary = Run(config, args.dataset, args.out, progress=not args.json, profile=args.profile).execute()
    if args.json:
        _print_json(summary)
    else:
        from clarify.report import format_summary

        print(format_summary(summary, run_dir.root))
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    from clarify.report import plot_run

    for path in plot_run(args.run_dir):
        print(f"wrote {path}")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    if args.which == "quad":
        from clarify.embedding.quad_example import run_quad_example

        out = Path(args.out or "runs/quad-example")
        summary = run_quad_example(out)
        print(json.dumps(summary, indent=2, default=str))
        print(f"figure and quad_example.json written to {out}")
        return 0
    from clarify.demo import run_demo

    run_demo(Path(args.out or "runs/demo"), seeds=args.seeds)
    return 0


# -- parser ------------------------------------------------------------------------------------
def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    from clarify.methods import METHODS
    from clarify.tasks import task_names

    # The full list of training knobs imports torch and every model; build it only for `train`.
    argv = sys.argv[1:] if argv is None else argv
    wants_train = bool(argv) and argv[0] == "train"

    parser = argparse.ArgumentParser(
        prog="clarify",
        description="Offline preference-based RL with ambiguous feedback (CLARIFY, ICML 2025) and its baselines.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("tasks", help="list the tasks, their dims and the paper's dataset quality and budget")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_tasks)

    data = sub.add_parser("data", help="generate, import and inspect offline datasets")
    dsub = data.add_subparsers(dest="data_command", required=True, metavar="DATA_COMMAND")
    p = dsub.add_parser("generate", help="roll out a noisy scripted expert into an offline dataset (HDF5)")
    p.add_argument("task", help=f"one of: {', '.join(task_names())}")
    p.add_argument("--source", choices=["scripted", "sac"], default="scripted", help="data source (default: scripted)")
    p.add_argument("--quality", type=float, default=None, help="LiRE-style quality q (default: the paper's for the task)")
    p.add_argument("--episodes", type=int, default=None, help="draw N episodes with the same mix instead of the full size")
    p.add_argument("--seed", type=int, default=0, help="seed (default: 0)")
    p.add_argument("--workers", type=int, default=2, help="parallel worker processes (default: 2)")
    p.add_argument("--out", required=True, help="output .h5 file")
    p.add_argument("--json", action="store_true", help="print the dataset summary as one JSON object")
    p.set_defaults(func=cmd_data_generate)

    p = dsub.add_parser("import-lire", help="convert LiRE's pickled SAC replay buffers into the project format")
    p.add_argument("directory", help="folder holding saved_replay_buffer_1000000_seed{0,1,2}.pkl")
    p.add_argument("--task", required=True, help="task the buffers belong to")
    p.add_argument("--quality", type=float, default=None, help="keep quality x 100,000 steps per seed (default: paper's)")
    p.add_argument("--out", required=True, help="output .h5 file")
    p.add_argument("--json", action="store_true", help="print the dataset summary as one JSON object")
    p.set_defaults(func=cmd_data_import_lire)

    p = dsub.add_parser("info", help="summarise a dataset file (validates it)")
    p.add_argument("file")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_data_info)

    p = dsub.add_parser("render", help="render a stored segment to a PNG strip or a video (MP4/GIF)")
    p.add_argument("file")
    p.add_argument("--start", type=int, required=True, help="first transition of the segment")
    p.add_argument("--length", type=int, default=50, help="steps (default: 50)")
    p.add_argument("--size", type=int, default=128, help="frame size in pixels (default: 128)")
    p.add_argument("--tiles", type=int, default=8, help="frames in a PNG strip (default: 8)")
    p.add_argument("--fps", type=int, default=33, help="video frame rate (default: 33, i.e. 1.5 s per 50 steps)")
    p.add_argument("--out", required=True, help=".png, .mp4 or .gif")
    p.set_defaults(func=cmd_data_render)

    p = sub.add_parser(
        "train",
        help="run Algorithm 1 (label rounds, reward model, IQL, evaluation) into a run directory",
        description="Run Algorithm 1 into RUN_DIR. Re-running on an unfinished RUN_DIR resumes from its last "
        "finished round; a finished one is left alone.",
    )
    p.add_argument("--task", required=True, help=f"one of: {', '.join(task_names())}")
    p.add_argument("--method", required=True, help=f"one of: {', '.join(METHODS)}")
    p.add_argument("--dataset", required=True, help="dataset .h5 file for the task")
    p.add_argument("--out", required=True, help="run directory")
    p.add_argument("--profile", default="paper", help="one of: paper, fast, smoke (default: paper)")
    p.add_argument("--json", action="store_true", help="print summary.json as one JSON object")
    if wants_train:
        _add_config_options(p)
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("plot", help="redraw a run directory's figures")
    p.add_argument("run_dir")
    p.set_defaults(func=cmd_plot)

    p = sub.add_parser("demo", help="the embedded default end to end (or 'demo quad': the paper's intuitive example)")
    p.add_argument("which", nargs="?", choices=["main", "quad"], default="main")
    p.add_argument("--out", default=None, help="output folder (default: runs/demo or runs/quad-example)")
    p.add_argument("--seeds", type=int, default=1, help="seeds per method (default: 1)")
    p.set_defaults(func=cmd_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except ClarifyError as exc:
        print(f"clarify: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # output piped into e.g. `head`: not an error of ours
        sys.stderr.close()
        return 0
    except KeyboardInterrupt:
        print("clarify: interrupted; re-run the same command to resume", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
