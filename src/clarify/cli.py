"""The ``clarify`` command: parse, call, print. Errors a user can cause exit 2 with one line."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import json
import re
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import tyro

from clarify.configs import PROFILES, SCRIPTED_SOURCES, ProfileName, RunConfig, resolve, with_segment_length
from clarify.errors import ClarifyError, one_line


def _print_json(payload: dict) -> None:
    from clarify.runs import jsonable

    print(json.dumps(jsonable(payload), indent=None, default=str, allow_nan=False))


# -- tasks -------------------------------------------------------------------------------------
def cmd_tasks(args: argparse.Namespace) -> int:
    from clarify.tasks import TASKS

    rows = [spec.to_dict() for spec in TASKS.values()]
    if args.json:
        _print_json({"tasks": rows})
        return 0
    header = (
        f"{'task':<18}{'suite':<11}{'env id':<22}{'obs':>4}{'act':>4}{'horizon':>8}  "
        f"{'metric':<13}{'quality':>8}{'feedback':>9}"
    )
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
    ret, trend = info["episode_return"], info["return_trend"]
    lines = [
        f"{path}",
        f"  task          {info['task']}  (source {info['source']}, quality {info['quality']}, seed {info['seed']})",
        f"  transitions   {info['transitions']:,} in {info['episodes']:,} episodes "
        f"({info['episode_length']['min']}-{info['episode_length']['max']} steps)",
        f"  obs / act     {info['obs_dim']} / {info['act_dim']}",
        f"  return        mean {ret['mean']:.1f}  min {ret['min']:.1f}  max {ret['max']:.1f}  std {ret['std']:.1f}",
        f"  learning      mean return {trend['first_quarter']:.1f} in the first quarter of each run's episodes, "
        f"{trend['last_quarter']:.1f} in the last ({trend['runs']} run(s))",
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


def cmd_data_generate(args: argparse.Namespace) -> int:
    from clarify.feedback.stats import no_cop_share
    from clarify.tasks import get_task

    spec = get_task(args.task)
    out = Path(args.out)
    if args.episodes is not None and args.episodes < 1:
        raise ClarifyError(f"--episodes must be >= 1, got {args.episodes}")
    if args.source == "sac":
        from clarify.data.sac import generate_sac_file

        dataset = generate_sac_file(
            spec.name,
            out,
            quality=args.quality,
            steps=args.steps,
            seed=args.seed,
            device=args.device,
            progress=not args.json,
        )
    else:
        from clarify.data.scripted import generate_scripted_file

        dataset = generate_scripted_file(
            spec.name,
            out,
            quality=args.quality,
            episodes=args.episodes,
            seed=args.seed,
            workers=args.workers,
            progress=not args.json,
            source=args.source,
        )
    info = dataset.info() | {"no_cop_share": no_cop_share(dataset), "path": str(out)}
    return _report(info, out, args.json)


def cmd_data_import_lire(args: argparse.Namespace) -> int:
    from clarify.data.io import check_writable, save_dataset
    from clarify.data.lire import import_lire

    out = Path(args.out)
    check_writable(out)
    dataset = import_lire(args.directory, args.task, quality=args.quality)
    save_dataset(dataset, out)
    info = dataset.info() | {"path": str(out)}
    return _report(info, out, args.json)


def cmd_data_info(args: argparse.Namespace) -> int:
    from clarify.data.io import load_dataset
    from clarify.feedback.stats import no_cop_share

    path = Path(args.file)
    dataset = load_dataset(path)
    info = dataset.info() | {"no_cop_share": no_cop_share(dataset), "path": str(path)}
    return _report(info, path, args.json)


def cmd_data_probe(args: argparse.Namespace) -> int:
    from clarify.probe import format_probe, probe

    seeds = tuple(_int_list(args.seeds, "--seeds"))
    rows = tuple(r for r in args.rows.split(",") if r)

    def show(result: dict) -> None:
        if not args.json:
            score, where = result["score"], result["run_dir"]
            print(f"  {result['row']:<5} seed {result['seed']}: {score:.1f}  ({where})", flush=True)

    report = probe(args.file, args.out, profile=args.profile, seeds=seeds, rows=rows, workers=args.workers,
                   device=args.device, on_result=show)
    if args.json:
        _print_json(report)
    else:
        print(format_probe(report))
    return 0


def _int_list(text: str, option: str) -> list[int]:
    try:
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ClarifyError(f"{option} takes comma-separated integers, got {text!r}") from None


def cmd_data_render(args: argparse.Namespace) -> int:
    from clarify.data.io import load_dataset
    from clarify.data.render import write_render

    dataset = load_dataset(args.file)
    out = Path(args.out)
    frames = write_render(dataset, args.start, args.length, out, size=args.size, tiles=args.tiles, fps=args.fps)
    print(f"wrote {frames} frames of segment [{args.start}, {args.start + args.length}) to {out}")
    return 0


# -- train -------------------------------------------------------------------------------------
@dataclass
class TrainArgs:
    """Run Algorithm 1 into --out. Re-running on an unfinished run directory resumes it from its last
    checkpoint; a finished one answers with its summary. Every setting's default is the paper's;
    --profile applies its overrides first, the options given here last."""

    dataset: Path
    """Dataset .h5 file for the task."""
    out: Path
    """Run directory."""
    profile: ProfileName = "paper"
    """Named overrides: paper (the appendix values; for GPUs and long runs), fast (minutes on a CPU), smoke (tests)."""
    json: bool = False
    """Print summary.json as one JSON object."""
    # Booleans inside the config take a value (--encoder.use_quad_loss false), as in config.json.
    config: Annotated[RunConfig, tyro.conf.arg(name=""), tyro.conf.FlagConversionOff] = field(default_factory=RunConfig)


def _profile_in(argv: list[str]) -> str:
    """The --profile value in ``argv`` (the profile decides the defaults that --help shows)."""
    for i, arg in enumerate(argv):
        if arg == "--profile" and i + 1 < len(argv):
            return argv[i + 1]
        if arg.startswith("--profile="):
            return arg.split("=", 1)[1]
    return "paper"


def _tyro_message(text: str) -> str:
    """tyro's boxed error message as one line."""
    lines = [re.sub(r"[\u2500-\u257f]", " ", line).strip() for line in text.splitlines()]
    # A box's inner rules (or, written to a stream that is not a terminal, its dashed ones) are no text.
    kept = [line for line in lines if line.strip("-= ") and not line.startswith("For full helptext")]
    if len(kept) > 1 and kept[1].lower().startswith(kept[0].lower()):
        kept = kept[1:]  # the box title repeats the message's first words
    return one_line(" ".join(kept), limit=None)


def parse_train(argv: list[str]) -> TrainArgs:
    """Parse ``clarify train`` options with tyro; a bad option is one ClarifyError line."""
    profile = _profile_in(argv)
    if profile not in PROFILES:
        raise ClarifyError(f"unknown profile {profile!r}; known: {', '.join(PROFILES)}")
    default = TrainArgs(
        dataset=tyro.MISSING,
        out=tyro.MISSING,
        profile=profile,  # type: ignore[arg-type]
        config=dataclasses.replace(resolve(profile), task=tyro.MISSING, method=tyro.MISSING),  # type: ignore[arg-type]
    )
    errors = io.StringIO()
    try:
        with contextlib.redirect_stderr(errors):
            args = tyro.cli(TrainArgs, args=argv, default=default, prog="clarify train", use_underscores=True)
    except SystemExit as exc:
        if exc.code:
            raise ClarifyError(_tyro_message(errors.getvalue()) or "invalid options") from None
        raise
    return dataclasses.replace(args, config=with_segment_length(args.config))


def cmd_train(args: TrainArgs) -> int:
    from clarify.label_app import is_human_run
    from clarify.pipeline import Run
    from clarify.report import format_summary, plot_run

    if is_human_run(args.out):
        raise ClarifyError(
            f"{args.out} is a human-labelled run: continue it with `clarify label serve --run "
            f"{args.out}` and finish it with `clarify label train {args.out}`"
        )
    run = Run(args.config, args.dataset, args.out, progress=not args.json, profile=args.profile)
    finished_before = run.dir.summary.is_file()
    summary = run.execute()
    if not finished_before:
        try:
            plot_run(run.dir.root)
        except Exception as exc:  # a figure must never cost a finished run
            run.dir.log("figure_error", error=str(exc))
    if args.json:
        _print_json(summary)
    else:
        if finished_before:
            print(f"{run.dir.root} is already finished; nothing to do")
        print(format_summary(summary, run.dir.root))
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

    if args.seeds < 1 or args.workers < 1:
        raise ClarifyError("--seeds and --workers must be >= 1")
    run_demo(
        Path(args.out or "runs/demo"),
        tasks=tuple(args.tasks.split(",")),
        methods=tuple(args.methods.split(",")),
        seeds=args.seeds,
        profile=args.profile,
        workers=args.workers,
        skip_rate=args.skip_rate,
    )
    return 0


# -- human labelling ---------------------------------------------------------------------------
def cmd_label_serve(args: argparse.Namespace) -> int:
    from clarify.label_app import serve
    from clarify.label_app.service import check_resume_options

    config = None
    if (Path(args.run) / "config.json").is_file():
        check_resume_options(args.run, {"--task": args.task, "--method": args.method, "--dataset": args.dataset,
                                        "--profile": args.profile, "--feedback": args.feedback,
                                        "--query-batch": args.query_batch, "--seed": args.seed})
    else:
        missing = [
            flag
            for flag, value in (("--task", args.task), ("--method", args.method), ("--dataset", args.dataset))
            if value is None
        ]
        if missing:
            raise ClarifyError(f"{args.run} holds no run yet: a new human run needs {', '.join(missing)}")
        config = resolve(
            args.profile or "fast",
            {
                "task": args.task,
                "method": args.method,
                "seed": 0 if args.seed is None else args.seed,
                "feedback": 100 if args.feedback is None else args.feedback,
                "query_batch": 20 if args.query_batch is None else args.query_batch,
            },
        )
    serve(
        args.run,
        host=args.host,
        port=args.port,
        token=args.token,
        config=config,
        dataset=args.dataset,
        profile=(args.profile or "fast") if config is not None else None,
        video_size=args.video_size,
    )
    return 0


def cmd_label_export(args: argparse.Namespace) -> int:
    from clarify.label_app import export

    print(f"wrote {export(args.run_dir)}")
    return 0


def cmd_label_train(args: argparse.Namespace) -> int:
    from clarify.label_app import train_policy
    from clarify.report import format_summary

    summary = train_policy(args.run_dir, progress=True)
    print(format_summary(summary, args.run_dir))
    return 0


def cmd_label_calibrate(args: argparse.Namespace) -> int:
    from clarify.label_app import calibrate

    calibrate(
        args.task,
        args.dataset,
        args.out,
        host=args.host,
        port=args.port,
        token=args.token,
        segment_length=args.segment_length,
        pairs_per_rd=args.pairs_per_rd,
        seed=args.seed,
        video_size=args.video_size,
    )
    return 0


# -- sweep and report -------------------------------------------------------------------------
def cmd_sweep(args: argparse.Namespace) -> int:
    from clarify.sweep import build_grid, check_sweep_dir, run_sweep

    grid = build_grid(
        tasks=args.tasks,
        methods=args.methods,
        seeds=args.seeds,
        skip_rates=args.skip_rates,
        feedback=args.feedback,
        profile=args.profile,
        sets=args.set,
        preset=args.preset,
        source=args.source,
        quality=args.quality,
        episodes=args.episodes,
        steps=args.steps,
        data_seed=args.data_seed,
    )
    if args.dry_run:
        grid = check_sweep_dir(Path(args.out).resolve(), grid, args.extend, backend=args.backend,
                               workers=args.workers, cpus_per_cell=args.cpus_per_cell,
                               gpus_per_cell=args.gpus_per_cell)
        print("\n".join([*(f"note: {n}" for n in grid.notes), *(c.path for c in grid.cells)]))
        print(f"{len(grid.cells)} cells; nothing written")
        return 0
    result = run_sweep(
        grid,
        args.out,
        backend=args.backend,
        workers=args.workers,
        ray_address=args.ray_address,
        ray_temp_dir=args.ray_temp_dir,
        cpus_per_cell=args.cpus_per_cell,
        gpus_per_cell=args.gpus_per_cell,
        extend=args.extend,
    )
    return 1 if result.failed else 0


def cmd_report(args: argparse.Namespace) -> int:
    from clarify.report import write_report

    report = write_report(args.sweep_dir, out=args.out, paper=args.paper)
    print(report.markdown)
    for path in report.files:
        print(f"wrote {path}")
    for warning in report.warnings:
        print(f"clarify: warning: {warning}", file=sys.stderr)
    return 0


# -- parser ------------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    from clarify.tasks import task_names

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
    p = dsub.add_parser(
        "generate",
        help="generate an offline dataset (HDF5): a noisy scripted expert, or SAC's replay buffer (LiRE's recipe)",
    )
    p.add_argument("task", help=f"one of: {', '.join(task_names())}")
    p.add_argument(
        "--source",
        choices=[*SCRIPTED_SOURCES, "sac"],
        default="scripted",
        help="data source (default: scripted): scripted = the expert spoiled by zero-mean noise; coherent = the "
        "unskilled agent acting on a wrong belief of where the objects are (docs/datasets.md); sac = SAC's buffer",
    )
    p.add_argument(
        "--quality", type=float, default=None, help="LiRE-style quality q (default: the paper's for the task)"
    )
    p.add_argument(
        "--episodes",
        type=int,
        default=None,
        help="scripted: draw N episodes with the same mix instead of the full size",
    )
    p.add_argument(
        "--steps",
        type=int,
        default=None,
        help="sac: env steps per SAC seed instead of quality x 100,000 (e.g. 20000 for a small run)",
    )
    p.add_argument("--device", choices=["cpu", "cuda"], default="cpu", help="sac: device of the SAC updates")
    p.add_argument("--seed", type=int, default=0, help="seed (default: 0)")
    p.add_argument("--workers", type=int, default=2, help="parallel worker processes (default: 2)")
    p.add_argument("--out", required=True, help="output .h5 file")
    p.add_argument("--json", action="store_true", help="print the dataset summary as one JSON object")
    p.set_defaults(func=cmd_data_generate)

    p = dsub.add_parser("import-lire", help="convert LiRE's pickled SAC replay buffers into the project format")
    p.add_argument("directory", help="folder holding saved_replay_buffer_1000000_seed{0,1,2}.pkl")
    p.add_argument("--task", required=True, help="task the buffers belong to")
    p.add_argument(
        "--quality", type=float, default=None, help="keep quality x 100,000 steps per seed (default: paper's)"
    )
    p.add_argument("--out", required=True, help="output .h5 file")
    p.add_argument("--json", action="store_true", help="print the dataset summary as one JSON object")
    p.set_defaults(func=cmd_data_import_lire)

    p = dsub.add_parser("info", help="summarise a dataset file (validates it)")
    p.add_argument("file")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_data_info)

    p = dsub.add_parser(
        "probe",
        help="how much the file's reward matters: policy success with the true reward, a constant reward and "
        "behaviour cloning (the dataset's headroom, docs/datasets.md)",
    )
    p.add_argument("file", help="dataset file (.h5)")
    p.add_argument(
        "--profile", choices=list(PROFILES), default="long", help="run profile of each training (default: long)"
    )
    p.add_argument("--seeds", default="0", help="comma-separated seeds (default: 0)")
    p.add_argument("--rows", default="true,zero,bc", help="which trainings: true, zero, bc (default: all three)")
    p.add_argument("--workers", type=int, default=1, help="trainings run in parallel, one thread each (default: 1)")
    p.add_argument("--device", choices=["cpu", "cuda"], default="cpu", help="device of the trainings")
    p.add_argument("--out", default=None, help="directory of the probe's runs and probe.json (default: FILE.probe/)")
    p.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    p.set_defaults(func=cmd_data_probe)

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
        add_help=False,
        help="run Algorithm 1 (label rounds, reward model, policy, evaluation) into a run directory",
    )
    p.add_argument("train_args", nargs=argparse.REMAINDER, help="see clarify train --help")

    p = sub.add_parser("plot", help="redraw a run directory's figures")
    p.add_argument("run_dir")
    p.set_defaults(func=cmd_plot)

    p = sub.add_parser("demo", help="the embedded default end to end (or 'demo quad': the paper's intuitive example)")
    p.add_argument("which", nargs="?", choices=["main", "quad"], default="main")
    p.add_argument("--out", default=None, help="output folder (default: runs/demo or runs/quad-example)")
    p.add_argument("--seeds", type=int, default=1, help="seeds per method (default: 1)")
    p.add_argument("--tasks", default="dial-turn", help="comma-separated tasks (default: dial-turn)")
    p.add_argument("--methods", default="mr,oprl,clarify", help="comma-separated methods (default: mr,oprl,clarify)")
    p.add_argument("--profile", default="fast", choices=list(PROFILES), help="profile of every run (default: fast)")
    p.add_argument("--skip-rate", type=float, default=0.5, help="teacher skip rate epsilon (default: 0.5)")
    p.add_argument("--workers", type=int, default=2, help="runs trained at the same time (default: 2)")
    p.set_defaults(func=cmd_demo)

    label = sub.add_parser("label", help="real human feedback: the labelling web app, export, calibration")
    lsub = label.add_subparsers(dest="label_command", required=True, metavar="LABEL_COMMAND")

    def add_server_options(q: argparse.ArgumentParser) -> None:
        q.add_argument("--host", default="127.0.0.1", help="bind address (default: 127.0.0.1; others need --token)")
        q.add_argument("--port", type=int, default=8000, help="port (default: 8000)")
        q.add_argument("--token", default=None, help="secret every request must carry (required off localhost)")
        q.add_argument("--video-size", type=int, default=256, help="video frame size in pixels (default: 256)")

    q = lsub.add_parser("serve", help="start (or resume) a run whose teacher is a person, and serve its page")
    q.add_argument("--run", required=True, help="run directory (new or existing)")
    q.add_argument("--task", help="new runs: the task")
    q.add_argument("--method", help="new runs: the method choosing the queries (e.g. clarify, oprl, mr)")
    q.add_argument("--dataset", help="new runs: the dataset .h5 file")
    # No defaults here: on an existing run an option given must equal the stored run's (None: not given).
    q.add_argument("--profile", choices=list(PROFILES), help="new runs: profile (default: fast)")
    q.add_argument("--feedback", type=int, help="new runs: labels in all (default: 100, the paper's)")
    q.add_argument("--query-batch", type=int, help="new runs: labels per batch M (default: 20)")
    q.add_argument("--seed", type=int, help="new runs: seed (default: 0)")
    add_server_options(q)
    q.set_defaults(func=cmd_label_serve)
    q = lsub.add_parser("export", help="write labels.npz (the run contract) from a human run's answer database")
    q.add_argument("run_dir")
    q.set_defaults(func=cmd_label_export)
    q = lsub.add_parser("train", help="train and evaluate the policy of a fully labelled human run")
    q.add_argument("run_dir")
    q.set_defaults(func=cmd_label_train)
    q = lsub.add_parser("calibrate", help="fit the scripted teacher's skip rate to a person's answers")
    q.add_argument("--task", required=True)
    q.add_argument("--dataset", required=True)
    q.add_argument("--out", required=True, help="folder for calibration-<labeler>.json and the figure")
    q.add_argument("--segment-length", type=int, default=50, help="steps per segment (default: 50)")
    q.add_argument("--pairs-per-rd", type=int, default=20, help="pairs per return difference (default: 20)")
    q.add_argument("--seed", type=int, default=0, help="seed of the pair draw (default: 0)")
    add_server_options(q)
    q.set_defaults(func=cmd_label_calibrate)

    p = sub.add_parser("sweep", help="a grid of runs: tasks x methods x seeds x skip rates x settings, local or Ray")
    p.add_argument("--tasks", help="comma-separated tasks")
    p.add_argument("--methods", help="comma-separated methods")
    p.add_argument("--seeds", help="comma-separated seeds, or a range such as 0-5")
    p.add_argument("--skip-rates", help="comma-separated teacher skip rates epsilon")
    p.add_argument("--feedback", help="comma-separated budgets N_total (default: the paper's per task)")
    p.add_argument("--profile", help="profile(s) of every run, comma-separated (default: paper)")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.NAME=V1[,V2...]",
        help="a setting for every run, or an axis with several values (repeatable)",
    )
    p.add_argument(
        "--preset",
        choices=["table1", "table2", "table3", "ablations"],
        help="the paper's grid for that table; the options above replace its axes",
    )
    p.add_argument(
        "--source",
        choices=["auto", *SCRIPTED_SOURCES, "sac"],
        help="dataset source (auto: scripted for Metaworld, sac for DMControl; coherent: docs/datasets.md)",
    )
    p.add_argument("--quality", type=float, help="dataset quality (default: the paper's per task)")
    p.add_argument("--episodes", type=int, help="episodes per scripted dataset (default: the quality's full size)")
    p.add_argument("--steps", type=int, help="transitions per SAC run for SAC datasets (default: quality x 100,000)")
    p.add_argument("--data-seed", type=int, help="seed of the datasets (default: 0; one dataset per task)")
    p.add_argument("--backend", choices=["local", "ray"], default="local", help="where cells run (default: local)")
    p.add_argument("--workers", type=int, help="cells at the same time (default: one per core)")
    p.add_argument("--ray-address", help="join this Ray cluster (default: start a local one)")
    p.add_argument("--ray-temp-dir", help="temp dir of a local Ray instance")
    p.add_argument("--cpus-per-cell", type=float, default=1.0, help="CPUs a Ray cell asks for (default: 1)")
    p.add_argument(
        "--gpus-per-cell",
        type=float,
        default=1.0,
        help="GPUs a Ray cell on cuda asks for; a fraction shares a GPU (default: 1)",
    )
    p.add_argument(
        "--extend",
        action="store_true",
        help="add this grid's cells to the sweep already in --out (its cells keep their directories; "
        "finished ones are not re-run)",
    )
    p.add_argument(
        "--dry-run",
        action="store_true",
        help="list the cells after every check a real run makes (--out's sweep included) and exit; nothing is written",
    )
    p.add_argument("--out", required=True, help="sweep directory (re-run the same command to resume)")
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser("report", help="the paper's tables (Markdown, CSV) and figures from a sweep or run directories")
    p.add_argument("sweep_dir", help="a sweep directory or any folder holding run directories")
    p.add_argument("--paper", action="store_true", help="show the paper's numbers beside each cell")
    p.add_argument("--out", help="output folder (default: SWEEP_DIR/report)")
    p.set_defaults(func=cmd_report)
    return parser


def parse(argv: list[str]) -> tuple[Callable[[Any], int], Any]:
    """The command ``argv`` names and its parsed options, nothing run yet (a bad option raises
    ClarifyError, or exits 2 with argparse's usage)."""
    if argv[:1] == ["train"]:  # tyro parses every option of `train` (argparse would take its --help)
        return cmd_train, parse_train(argv[1:])
    args = build_parser().parse_args(argv)
    return args.func, args


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    try:
        command, args = parse(argv)
        return command(args)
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
