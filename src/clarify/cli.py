"""The ``clarify`` command: parse, call, print. Errors a user can cause exit 2 with one line.

Every command is parsed by tyro from the dataclass of its options below (a field's doc is its
``--help`` line); ``clarify train``'s settings are the config dataclasses of ``clarify.configs``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import re
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal, Union

import tyro

from clarify.configs import PROFILES, ProfileName, RunConfig, ScriptedSource, resolve, with_segment_length
from clarify.errors import ClarifyError, one_line

if TYPE_CHECKING:
    from clarify.data.dataset import OfflineDataset

Device = Literal["cpu", "cuda"]


def _named(metavar: str | None, hint: str | None = None) -> Any:
    """An option's placeholder in ``--help`` (None: its type's) and, for an option whose default is None,
    what None means."""
    return tyro.conf.arg(metavar=metavar, help_behavior_hint=hint)


def _print_json(payload: dict) -> None:
    from clarify.runs import jsonable

    print(json.dumps(jsonable(payload), indent=None, default=str, allow_nan=False))


# -- tasks -------------------------------------------------------------------------------------
@dataclass
class TasksArgs:
    """List the tasks, their dims and the paper's dataset quality and budget."""

    json: bool = False
    """Print one JSON object."""


def cmd_tasks(args: TasksArgs) -> int:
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


@tyro.conf.configure(tyro.conf.DisallowNone)  # None: not given
@dataclass
class DataGenerateArgs:
    """Generate an offline dataset (HDF5): a noisy scripted expert, or SAC's replay buffer (LiRE's recipe)."""

    task: Annotated[str, tyro.conf.Positional, _named("TASK")]
    """The task (`clarify tasks` lists them)."""
    out: Annotated[str, _named("FILE")]
    """Output .h5 file."""
    source: Literal[ScriptedSource, "sac"] = "scripted"
    """scripted: the expert spoiled by zero-mean noise; coherent: acting on a wrong belief; subskill: coherent, every
    failure stopping after a sub-skill; wrong-goal: subskill aiming beside a fixed goal (docs/datasets.md); sac:
    LiRE's SAC replay buffers."""
    quality: Annotated[float | None, _named("Q", "(default: the paper's for the task)")] = None
    """LiRE-style quality q."""
    episodes: Annotated[int | None, _named("N", "(default: the quality's full size)")] = None
    """scripted: draw N episodes with the same mix instead of the full size."""
    steps: Annotated[int | None, _named("N", "(default: quality x 100,000)")] = None
    """sac: env steps per SAC seed (e.g. 20000 for a small run)."""
    device: Device = "cpu"
    """sac: device of the SAC updates."""
    prefix_of: Annotated[str | None, _named("SAC_FILE")] = None
    """sac: cut SAC_FILE's runs to the first --quality x 100,000 (or --steps) steps each instead of training:
    the file a generation with those steps makes on SAC_FILE's machine (docs/datasets.md)."""
    seed: Annotated[int, _named("S")] = 0
    """Seed."""
    workers: Annotated[int, _named("N")] = 2
    """Parallel worker processes."""
    overwrite: bool = False
    """Replace an existing --out file (without it, an existing file is an error and stays as it was)."""
    json: bool = False
    """Print the dataset summary as one JSON object."""


def _cut_sac_file(prefix_of: str, task: str, out: Path, quality: float | None, steps: int | None) -> OfflineDataset:
    """``--prefix_of``: each run of the SAC file ``prefix_of`` cut to the steps of ``quality``/``steps``."""
    from clarify.data.io import check_writable, load_dataset, save_dataset
    from clarify.data.sac import prefix_of_runs, resolve_steps
    from clarify.tasks import get_task

    if Path(prefix_of).resolve() == out.resolve():
        raise ClarifyError(f"--out {out} is the --prefix_of file itself; write the cut to another file")
    out = check_writable(out)
    source = load_dataset(prefix_of)
    if source.task != task:
        raise ClarifyError(f"--prefix_of {prefix_of} holds task {source.task!r}, not {task!r}")
    cut_steps = resolve_steps(get_task(task), quality, steps)
    try:
        dataset = prefix_of_runs(source, cut_steps)
    except ClarifyError as error:
        raise ClarifyError(f"--prefix_of {prefix_of}: {error}") from None
    save_dataset(dataset, out)
    return dataset


def cmd_data_generate(args: DataGenerateArgs) -> int:
    from clarify.feedback.stats import no_cop_share
    from clarify.tasks import get_task

    spec = get_task(args.task)
    out = Path(args.out)
    if args.episodes is not None and args.episodes < 1:
        raise ClarifyError(f"--episodes must be >= 1, got {args.episodes}")
    if args.steps is not None and args.source != "sac":
        raise ClarifyError(f"--steps sets SAC's env steps and needs --source sac; --source {args.source} takes "
                           "--episodes")
    if args.episodes is not None and args.source == "sac":
        raise ClarifyError("--episodes draws a scripted source's episodes; --source sac takes --steps")
    if out.is_file() and not args.overwrite:
        raise ClarifyError(f"--out {out} already exists; pass --overwrite to replace it, or choose another file")
    if args.prefix_of is not None:
        if args.source != "sac":
            raise ClarifyError(f"--prefix_of cuts a SAC file's runs; it needs --source sac, got --source {args.source}")
        dataset = _cut_sac_file(args.prefix_of, spec.name, out, args.quality, args.steps)
    elif args.source == "sac":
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


@tyro.conf.configure(tyro.conf.DisallowNone)  # None: not given
@dataclass
class DataImportLireArgs:
    """Convert LiRE's pickled SAC replay buffers into the project format."""

    directory: Annotated[str, tyro.conf.Positional, _named("DIR")]
    """Folder holding saved_replay_buffer_1000000_seed{0,1,2}.pkl."""
    task: Annotated[str, _named("TASK")]
    """Task the buffers belong to."""
    out: Annotated[str, _named("FILE")]
    """Output .h5 file."""
    quality: Annotated[float | None, _named("Q", "(default: the paper's for the task)")] = None
    """Keep quality x 100,000 steps per seed."""
    json: bool = False
    """Print the dataset summary as one JSON object."""


def cmd_data_import_lire(args: DataImportLireArgs) -> int:
    from clarify.data.io import check_writable, save_dataset
    from clarify.data.lire import import_lire

    out = Path(args.out)
    check_writable(out)
    dataset = import_lire(args.directory, args.task, quality=args.quality)
    save_dataset(dataset, out)
    info = dataset.info() | {"path": str(out)}
    return _report(info, out, args.json)


@dataclass
class DataInfoArgs:
    """Summarise a dataset file (validates it)."""

    file: Annotated[str, tyro.conf.Positional, _named("FILE")]
    """Dataset file (.h5)."""
    json: bool = False
    """Print one JSON object."""


def cmd_data_info(args: DataInfoArgs) -> int:
    from clarify.data.io import load_dataset
    from clarify.feedback.stats import no_cop_share

    path = Path(args.file)
    dataset = load_dataset(path)
    info = dataset.info() | {"no_cop_share": no_cop_share(dataset), "path": str(path)}
    return _report(info, path, args.json)


@tyro.conf.configure(tyro.conf.DisallowNone)  # None: not given
@dataclass
class DataProbeArgs:
    """How much the file's reward matters: policy success with the true reward, a constant reward and behaviour
    cloning (the dataset's headroom, docs/datasets.md)."""

    file: Annotated[str, tyro.conf.Positional, _named("FILE")]
    """Dataset file (.h5)."""
    profile: ProfileName = "long"
    """Run profile of each training."""
    seeds: Annotated[str, _named("S1,S2")] = "0"
    """Comma-separated seeds."""
    rows: Annotated[str, _named("ROWS")] = "true,zero,bc"
    """Which trainings, comma-separated: true, zero, bc, and mr (labels at the task's budget, eps 0.5)."""
    workers: Annotated[int, _named("N")] = 1
    """Trainings run in parallel, one thread each."""
    device: Device = "cpu"
    """Device of the trainings."""
    out: Annotated[str | None, _named("DIR", "(default: FILE.probe/)")] = None
    """Directory of the probe's runs and probe.json."""
    json: bool = False
    """Print the figures as one JSON object."""


def cmd_data_probe(args: DataProbeArgs) -> int:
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


@dataclass
class DataRenderArgs:
    """Render a stored segment to a PNG strip or a video (MP4/GIF)."""

    file: Annotated[str, tyro.conf.Positional, _named("FILE")]
    """Dataset file (.h5)."""
    start: Annotated[int, _named("T")]
    """First transition of the segment."""
    out: Annotated[str, _named("FILE")]
    """Output file: .png, .mp4 or .gif."""
    length: Annotated[int, _named("N")] = 50
    """Steps."""
    size: Annotated[int, _named("PIXELS")] = 128
    """Frame size in pixels."""
    tiles: Annotated[int, _named("N")] = 8
    """Frames in a PNG strip."""
    fps: Annotated[int, _named("N")] = 33
    """Video frame rate (33: 1.5 s per 50 steps)."""


def cmd_data_render(args: DataRenderArgs) -> int:
    from clarify.data.io import load_dataset
    from clarify.data.render import write_render

    dataset = load_dataset(args.file)
    out = Path(args.out)
    frames = write_render(dataset, args.start, args.length, out, size=args.size, tiles=args.tiles, fps=args.fps)
    print(f"wrote {frames} frames of segment [{args.start}, {args.start + args.length}) to {out}")
    return 0


DataCommand = Union[
    Annotated[DataGenerateArgs, tyro.conf.subcommand("generate")],
    Annotated[DataImportLireArgs, tyro.conf.subcommand("import-lire")],
    Annotated[DataInfoArgs, tyro.conf.subcommand("info")],
    Annotated[DataProbeArgs, tyro.conf.subcommand("probe")],
    Annotated[DataRenderArgs, tyro.conf.subcommand("render")],
]


@dataclass
class DataArgs:
    """Generate, import and inspect offline datasets."""

    command: Annotated[DataCommand, tyro.conf.arg(name="")]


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


@dataclass
class PlotArgs:
    """Redraw a run directory's figures."""

    run_dir: Annotated[str, tyro.conf.Positional, _named("RUN_DIR")]
    """Run directory."""


def cmd_plot(args: PlotArgs) -> int:
    from clarify.report import plot_run

    for path in plot_run(args.run_dir):
        print(f"wrote {path}")
    return 0


@tyro.conf.configure(tyro.conf.DisallowNone)  # None: not given
@dataclass
class DemoArgs:
    """The embedded default end to end (or `demo quad`: the paper's intuitive example)."""

    which: Annotated[Literal["main", "quad"], tyro.conf.Positional] = "main"
    """main: datasets, trainings and a report; quad: the paper's intuitive example."""
    out: Annotated[str | None, _named("DIR", "(default: runs/demo or runs/quad-example)")] = None
    """Output folder."""
    seeds: Annotated[int, _named("N")] = 1
    """Seeds per method."""
    tasks: Annotated[str, _named("T1,T2")] = "dial-turn"
    """Comma-separated tasks."""
    methods: Annotated[str, _named("M1,M2")] = "mr,oprl,clarify"
    """Comma-separated methods."""
    profile: ProfileName = "fast"
    """Profile of every run."""
    skip_rate: Annotated[float, _named("EPS")] = 0.5
    """Teacher skip rate epsilon."""
    workers: Annotated[int, _named("N")] = 2
    """Runs trained at the same time."""


def cmd_demo(args: DemoArgs) -> int:
    if args.which == "quad":
        from clarify.embedding.quad_example import run_quad_example

        out = Path(args.out or "runs/quad-example")
        summary = run_quad_example(out)
        print(json.dumps(summary, indent=2, default=str))
        print(f"figure and quad_example.json written to {out}")
        return 0
    from clarify.demo import run_demo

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
@tyro.conf.configure(tyro.conf.DisallowNone)  # None: not given
@dataclass
class ServerOptions:
    host: Annotated[str, _named("ADDR")] = "127.0.0.1"
    """Bind address (others than localhost need --token)."""
    port: Annotated[int, _named("PORT")] = 8000
    """Port."""
    token: Annotated[str | None, _named("TOKEN", "(required off localhost)")] = None
    """Secret every request must carry."""
    video_size: Annotated[int, _named("PIXELS")] = 256
    """Video frame size in pixels."""


@tyro.conf.configure(tyro.conf.DisallowNone)  # None: not given
@dataclass
class LabelServeArgs:
    """Start (or resume) a run whose teacher is a person, and serve its page."""

    run: Annotated[str, _named("RUN_DIR")]
    """Run directory (new or existing)."""
    # No defaults here: on an existing run an option given must equal the stored run's (None: not given).
    task: Annotated[str | None, _named("TASK", "(new runs)")] = None
    """The task."""
    method: Annotated[str | None, _named("METHOD", "(new runs)")] = None
    """The method choosing the queries (e.g. clarify, oprl, mr)."""
    dataset: Annotated[str | None, _named("FILE", "(new runs)")] = None
    """The dataset .h5 file."""
    profile: Annotated[ProfileName | None, _named(None, "(new runs; default: fast)")] = None
    """Profile."""
    feedback: Annotated[int | None, _named("N", "(new runs; default: 100, the paper's)")] = None
    """Labels in all."""
    query_batch: Annotated[int | None, _named("M", "(new runs; default: 20)")] = None
    """Labels per batch M."""
    seed: Annotated[int | None, _named("S", "(new runs; default: 0)")] = None
    """Seed."""
    server: Annotated[ServerOptions, tyro.conf.arg(name="")] = field(default_factory=ServerOptions)


def cmd_label_serve(args: LabelServeArgs) -> int:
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
        host=args.server.host,
        port=args.server.port,
        token=args.server.token,
        config=config,
        dataset=args.dataset,
        profile=(args.profile or "fast") if config is not None else None,
        video_size=args.server.video_size,
    )
    return 0


@dataclass
class LabelExportArgs:
    """Write labels.npz (the run contract) from a human run's answer database."""

    run_dir: Annotated[str, tyro.conf.Positional, _named("RUN_DIR")]
    """A human run's directory."""


def cmd_label_export(args: LabelExportArgs) -> int:
    from clarify.label_app import export

    print(f"wrote {export(args.run_dir)}")
    return 0


@dataclass
class LabelTrainArgs:
    """Train and evaluate the policy of a fully labelled human run."""

    run_dir: Annotated[str, tyro.conf.Positional, _named("RUN_DIR")]
    """A human run's directory."""


def cmd_label_train(args: LabelTrainArgs) -> int:
    from clarify.label_app import train_policy
    from clarify.report import format_summary

    summary = train_policy(args.run_dir, progress=True)
    print(format_summary(summary, args.run_dir))
    return 0


@dataclass
class LabelCalibrateArgs:
    """Fit the scripted teacher's skip rate to a person's answers."""

    task: Annotated[str, _named("TASK")]
    """The task."""
    dataset: Annotated[str, _named("FILE")]
    """The dataset .h5 file."""
    out: Annotated[str, _named("DIR")]
    """Folder for calibration-<labeler>.json and the figure."""
    segment_length: Annotated[int, _named("H")] = 50
    """Steps per segment."""
    pairs_per_rd: Annotated[int, _named("N")] = 20
    """Pairs per return difference."""
    seed: Annotated[int, _named("S")] = 0
    """Seed of the pair draw."""
    server: Annotated[ServerOptions, tyro.conf.arg(name="")] = field(default_factory=ServerOptions)


def cmd_label_calibrate(args: LabelCalibrateArgs) -> int:
    from clarify.label_app import calibrate

    calibrate(
        args.task,
        args.dataset,
        args.out,
        host=args.server.host,
        port=args.server.port,
        token=args.server.token,
        segment_length=args.segment_length,
        pairs_per_rd=args.pairs_per_rd,
        seed=args.seed,
        video_size=args.server.video_size,
    )
    return 0


LabelCommand = Union[
    Annotated[LabelServeArgs, tyro.conf.subcommand("serve")],
    Annotated[LabelExportArgs, tyro.conf.subcommand("export")],
    Annotated[LabelTrainArgs, tyro.conf.subcommand("train")],
    Annotated[LabelCalibrateArgs, tyro.conf.subcommand("calibrate")],
]


@dataclass
class LabelArgs:
    """Real human feedback: the labelling web app, export, calibration."""

    command: Annotated[LabelCommand, tyro.conf.arg(name="")]


# -- sweep and report -------------------------------------------------------------------------
@tyro.conf.configure(tyro.conf.DisallowNone)  # None: not given
@dataclass
class SweepArgs:
    """A grid of runs: tasks x methods x seeds x skip rates x settings, local or Ray. Re-running the same
    command resumes it."""

    out: Annotated[str, _named("SWEEP_DIR")]
    """Sweep directory (re-run the same command to resume)."""
    tasks: Annotated[str | None, _named("T1,T2", "(required without --preset)")] = None
    """Comma-separated tasks."""
    methods: Annotated[str | None, _named("M1,M2", "(required without --preset)")] = None
    """Comma-separated methods."""
    seeds: Annotated[str | None, _named("S1,S2|LOW-HIGH", "(required without --preset)")] = None
    """Comma-separated seeds, or a range such as 0-5."""
    skip_rates: Annotated[str | None, _named("EPS1,EPS2", "(required without --preset)")] = None
    """Comma-separated teacher skip rates epsilon."""
    feedback: Annotated[str | None, _named("N1,N2", "(default: the paper's per task)")] = None
    """Comma-separated budgets N_total."""
    profile: Annotated[str | None, _named("P1,P2", "(default: paper)")] = None
    """Profile(s) of every run, comma-separated."""
    # The same dotted names and value types as `clarify train --section.name VALUE`, several values an axis.
    set: Annotated[tuple[str, ...], tyro.conf.UseAppendAction, _named("SECTION.NAME=V1[,V2...]")] = ()
    """A setting for every run, or an axis with several values."""
    preset: Annotated[Literal["table1", "table2", "table3", "ablations"] | None, _named(None, "")] = None
    """The paper's grid for that table; the options above replace its axes."""
    source: Annotated[Literal["auto", ScriptedSource, "sac"] | None, _named(None, "(default: auto)")] = None
    """Dataset source (auto: scripted for Metaworld, sac for DMControl; coherent, subskill, wrong-goal:
    docs/datasets.md)."""
    quality: Annotated[float | None, _named("Q", "(default: the paper's per task)")] = None
    """Dataset quality."""
    episodes: Annotated[int | None, _named("N", "(default: the quality's full size)")] = None
    """Episodes per scripted dataset."""
    steps: Annotated[int | None, _named("N", "(default: quality x 100,000)")] = None
    """Transitions per SAC run for SAC datasets."""
    data_seed: Annotated[int | None, _named("S", "(default: 0; one dataset per task)")] = None
    """Seed of the datasets."""
    backend: Literal["local", "ray"] = "local"
    """Where cells run."""
    workers: Annotated[int | None, _named("N", "(default: one per core)")] = None
    """Cells at the same time."""
    ray_address: Annotated[str | None, _named("ADDR", "(default: start a local one)")] = None
    """Join this Ray cluster."""
    ray_temp_dir: Annotated[str | None, _named("DIR", "(default: Ray's)")] = None
    """Temp dir of a local Ray instance."""
    cpus_per_cell: Annotated[float, _named("N")] = 1.0
    """CPUs a Ray cell asks for."""
    gpus_per_cell: Annotated[float, _named("N")] = 1.0
    """GPUs a Ray cell on cuda asks for; a fraction shares a GPU."""
    extend: bool = False
    """Add this grid's cells to the sweep in --out (its cells keep their directories; finished ones do not re-run)."""
    dry_run: bool = False
    """List the cells after every check a real run makes (--out's sweep included) and exit; nothing is written.
    A Ray cluster is not contacted: a --ray-address nobody answers fails when the real run joins it."""


def _set_option(text: str) -> str:
    """``--set`` spells a setting's name as ``train`` does: ``-`` and ``_`` are one (``iql.num-updates=...``)."""
    name, equals, values = text.partition("=")
    return name.replace("-", "_") + equals + values


def cmd_sweep(args: SweepArgs) -> int:
    from clarify.sweep import build_grid, check_sweep_dir, run_sweep
    from clarify.sweep.run import prior_state

    grid = build_grid(
        tasks=args.tasks,
        methods=args.methods,
        seeds=args.seeds,
        skip_rates=args.skip_rates,
        feedback=args.feedback,
        profile=args.profile,
        sets=[_set_option(text) for text in args.set],
        preset=args.preset,
        source=args.source,
        quality=args.quality,
        episodes=args.episodes,
        steps=args.steps,
        data_seed=args.data_seed,
    )
    if args.dry_run:
        root = Path(args.out).resolve()
        grid = check_sweep_dir(root, grid, args.extend, backend=args.backend, workers=args.workers,
                               cpus_per_cell=args.cpus_per_cell, gpus_per_cell=args.gpus_per_cell)
        # What a real call would skip (e.g. cells copied back from results/ onto a new machine) or record as
        # failed without running (a folder holding another run).
        states = {c.path: prior_state(root, c) if root.is_dir() else (False, None) for c in grid.cells}
        print("\n".join([*(f"note: {n}" for n in grid.notes),
                         *(f"{path} (finished)" if done else f"{path} (fails: {problem})" if problem else path
                           for path, (done, problem) in states.items())]))
        finished = sum(done for done, _ in states.values())
        print(f"{len(grid.cells)} cells ({finished} finished, {len(grid.cells) - finished} to run); nothing written")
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


@tyro.conf.configure(tyro.conf.DisallowNone)  # None: not given
@dataclass
class ReportArgs:
    """The paper's tables (Markdown, CSV), a claims table (CLARIFY against MR and the best baseline, with the
    seeds' 95 % Welch interval), answered labels and reward accuracy per method, and figures from a sweep or
    run directories."""

    sweep_dir: Annotated[str, tyro.conf.Positional, _named("DIR")]
    """A sweep directory or any folder holding run directories."""
    paper: bool = False
    """Show the paper's numbers beside each cell."""
    out: Annotated[str | None, _named("DIR", "(default: DIR/report)")] = None
    """Output folder."""


def cmd_report(args: ReportArgs) -> int:
    from clarify.report import write_report

    report = write_report(args.sweep_dir, out=args.out, paper=args.paper)
    print(report.markdown)
    for path in report.files:
        print(f"wrote {path}")
    for warning in report.warnings:
        print(f"clarify: warning: {warning}", file=sys.stderr)
    return 0


# -- the front door ----------------------------------------------------------------------------
HANDLERS: dict[type, Callable[[Any], int]] = {
    TasksArgs: cmd_tasks,
    DataGenerateArgs: cmd_data_generate,
    DataImportLireArgs: cmd_data_import_lire,
    DataInfoArgs: cmd_data_info,
    DataProbeArgs: cmd_data_probe,
    DataRenderArgs: cmd_data_render,
    TrainArgs: cmd_train,
    PlotArgs: cmd_plot,
    DemoArgs: cmd_demo,
    LabelServeArgs: cmd_label_serve,
    LabelExportArgs: cmd_label_export,
    LabelTrainArgs: cmd_label_train,
    LabelCalibrateArgs: cmd_label_calibrate,
    SweepArgs: cmd_sweep,
    ReportArgs: cmd_report,
}
"""The function that runs each command's parsed options."""

DESCRIPTION = "Offline preference-based RL with ambiguous feedback (CLARIFY, ICML 2025) and its baselines."


def command_type(train_default: TrainArgs) -> Any:
    """Every command as one tyro union of subcommands; ``train``'s defaults are its profile's."""
    return Union[
        Annotated[TasksArgs, tyro.conf.subcommand("tasks")],
        Annotated[DataArgs, tyro.conf.subcommand("data")],
        Annotated[
            TrainArgs,
            tyro.conf.subcommand(
                "train",
                default=train_default,
                description="Run Algorithm 1 (label rounds, reward model, policy, evaluation) into a run directory.",
            ),
        ],
        Annotated[PlotArgs, tyro.conf.subcommand("plot")],
        Annotated[DemoArgs, tyro.conf.subcommand("demo")],
        Annotated[LabelArgs, tyro.conf.subcommand("label")],
        Annotated[SweepArgs, tyro.conf.subcommand("sweep")],
        Annotated[ReportArgs, tyro.conf.subcommand("report")],
    ]


def _train_default(argv: list[str]) -> TrainArgs:
    """``train``'s defaults: the paper's config with the --profile given in ``argv`` applied (so --help shows
    the values a run would use); task, method, dataset and out have none."""
    profile = _profile_in(argv) if argv[:1] == ["train"] else "paper"
    if profile not in PROFILES:
        raise ClarifyError(f"unknown profile {profile!r}; known: {', '.join(PROFILES)}")
    return TrainArgs(
        dataset=tyro.MISSING,
        out=tyro.MISSING,
        profile=profile,  # type: ignore[arg-type]
        config=dataclasses.replace(resolve(profile), task=tyro.MISSING, method=tyro.MISSING),  # type: ignore[arg-type]
    )


_SELF_EXPLAINED = ("value error", "missing argument", "invalid choice")
"""Box titles that the message under them already says."""


def _error_parts(text: str) -> tuple[str, list[list[str]]]:
    """The title of tyro's error box and its parts (the rows between its inner rules), the indentation
    inside kept. Written to a UTF-8 stdout the box is drawn; otherwise the title is underlined with dashes
    and the rows are indented by two spaces."""
    lines = [line.rstrip() for line in text.splitlines()]
    while lines and not lines[0].strip():
        lines.pop(0)
    if not lines:
        return "invalid options", []
    drawn = lines[0].lstrip().startswith("\u256d")
    title = re.sub("[\u2500-\u257f]", " ", lines[0]).strip()
    rows = [line.strip()[1:-1] if drawn else line for line in lines[1 if drawn else 2:]]
    parts: list[list[str]] = [[]]
    for row in rows:
        row = row[1 if drawn else 2:].rstrip()
        if row and not row.strip("\u2500-"):
            parts.append([])
        elif row:
            parts[-1].append(row)
    return title, [part for part in parts if part]


def parse_error_line(text: str) -> str:
    """tyro's error message as one line: the box's title and its first part, without the hints tyro adds
    under it (similar options, the argument's help, where the full help is); the options a command misses,
    or does not know, by name."""
    title, parts = _error_parts(text)
    message, *hints = parts or [[title]]
    subcommands = [" ".join(hint) for hint in hints if hint[0].startswith("Available subcommands")]
    unknown = [m.group(1) for row in message if (m := re.fullmatch(r"\s*(\S+) \(applied to .*\)", row))]
    missing: dict[str, list[str]] = {}
    for row in message:
        if row.startswith("Missing from "):
            missing[row.rstrip(":")] = []
        elif missing and re.match(r"    \S", row):  # an option's name and metavar; its help is indented deeper
            missing[list(missing)[-1]].append(row.split()[0])
    if unknown:  # tyro >= 1.0.16 writes one token a row, each "(applied to clarify CMD)"
        line = "Unrecognized options: " + ", ".join(unknown)
    elif missing:
        line = "; ".join(f"{where.removeprefix('Missing from ')} needs {', '.join(names)}"
                         for where, names in missing.items())
    else:
        line = " ".join(row.strip() for row in message)
        # tyro < 1.0.16 writes an option's names as a tuple: '('--skip_rate', '--teacher.skip_rate')'
        line = re.sub(r"'\(((?:'[^']*',? ?)+)\)'", lambda m: "'" + "/".join(re.findall(r"'([^']*)'", m[1])) + "'", line)
        if title.lower() not in _SELF_EXPLAINED and not line.lower().startswith(title.lower()):
            line = f"{title}: {line}"
    return one_line("; ".join([line, *(s[0].lower() + s[1:] for s in subcommands)]), limit=None)


def _word_rule(info: tyro.constructors.PrimitiveTypeInfo) -> tyro.constructors.PrimitiveConstructorSpec | None:
    """`train`'s settings read true/false and none/null in any case, as `sweep --set` and config.json do
    (tyro alone reads True, False and None); the CLI's own flags (--json) stay flags."""
    if tyro.conf.FlagConversionOff not in info.markers or info.type not in (bool, type(None)):
        return None
    words = {bool: ("true", "false"), type(None): ("none", "null")}[info.type]

    def from_text(args: list[str]) -> bool | None:
        if args[0].lower() not in words:
            raise ValueError(f"expected {' or '.join(words)}, got {args[0]!r}")
        return args[0].lower() == "true" if info.type is bool else None

    return tyro.constructors.PrimitiveConstructorSpec(
        nargs=1,
        metavar="{" + ",".join(words) + "}",
        instance_from_str=from_text,
        is_instance=lambda value: isinstance(value, info.type),
        str_from_instance=lambda value: [str(value).lower()],
    )


REGISTRY = tyro.constructors.ConstructorRegistry()
REGISTRY.primitive_rule(_word_rule)


def parse(argv: list[str]) -> tuple[Callable[[Any], int], Any]:
    """The command ``argv`` names and its parsed options, nothing run yet. A bad option raises ClarifyError
    with one line; --help prints the help and exits 0."""
    errors = io.StringIO()
    try:
        with contextlib.redirect_stderr(errors):
            args = tyro.cli(
                command_type(_train_default(argv)),
                args=argv,
                prog="clarify",
                description=DESCRIPTION,
                # Names as in config.json (`--iql.num_updates`); `-` and `_` are one when parsing.
                use_underscores=True,
                # A subcommand's options are written without its name (`--json`, not `--command.json`);
                # a flag is a flag (`--json`, no `--no-json`).
                config=(tyro.conf.OmitSubcommandPrefixes, tyro.conf.FlagCreatePairsOff),
                registry=REGISTRY,
            )
    except SystemExit as exc:
        if exc.code:
            raise ClarifyError(parse_error_line(errors.getvalue())) from None
        raise
    while isinstance(args, (DataArgs, LabelArgs)):
        args = args.command
    if isinstance(args, TrainArgs):
        args = dataclasses.replace(args, config=with_segment_length(args.config))
    return HANDLERS[type(args)], args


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
