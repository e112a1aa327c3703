"""One front door: every `clarify` command is parsed by tyro from its options dataclass, in the README's
spellings and positions; a bad command line is one exact line and exit 2; `sweep --set` reads values
as `train --section.name` does."""

import dataclasses
import json
import typing

import pytest
import tyro

from clarify import cli
from clarify.configs import DERIVED_SETTINGS, RunConfig
from clarify.data import load_dataset
from clarify.sweep import OWN_OPTIONS, parse_set

# (argv, the function it runs, {dotted attribute of the parsed options: value}); options spelt as the README
# prints them, positional arguments before, between and after the options.
COMMANDS = [
    (["tasks", "--json"], cli.cmd_tasks, {"json": True}),
    (["data", "generate", "dial-turn", "--source", "coherent", "--quality", "1.0", "--episodes", "6", "--seed", "1",
      "--out", "f.h5"], cli.cmd_data_generate,
     {"task": "dial-turn", "source": "coherent", "quality": 1.0, "episodes": 6, "seed": 1, "out": "f.h5"}),
    (["data", "generate", "--source", "sac", "--steps", "20000", "--device", "cuda", "--out", "f.h5", "walker-walk"],
     cli.cmd_data_generate, {"task": "walker-walk", "source": "sac", "steps": 20000, "device": "cuda"}),
    (["data", "generate", "sweep-into", "--source", "sac", "--quality", "1.0", "--prefix-of", "big.h5",
      "--out", "f.h5"],
     cli.cmd_data_generate, {"task": "sweep-into", "source": "sac", "quality": 1.0, "prefix_of": "big.h5"}),
    (["data", "import-lire", "buffers", "--task", "dial-turn", "--quality", "0.01", "--out", "f.h5"],
     cli.cmd_data_import_lire, {"directory": "buffers", "task": "dial-turn", "quality": 0.01, "out": "f.h5"}),
    (["data", "info", "--json", "f.h5"], cli.cmd_data_info, {"file": "f.h5", "json": True}),
    (["data", "probe", "f.h5", "--profile", "smoke", "--seeds", "0,1", "--workers", "2", "--out", "p", "--json"],
     cli.cmd_data_probe, {"file": "f.h5", "profile": "smoke", "seeds": "0,1", "workers": 2, "out": "p", "json": True}),
    (["data", "render", "--start", "500", "f.h5", "--length", "20", "--size", "64", "--out", "strip.png"],
     cli.cmd_data_render, {"file": "f.h5", "start": 500, "length": 20, "size": 64, "out": "strip.png"}),
    (["train", "--task", "dial-turn", "--method", "mr", "--dataset", "f.h5", "--out", "r", "--skip-rate", "0.25"],
     cli.cmd_train, {"config.task": "dial-turn", "config.teacher.skip_rate": 0.25, "out": cli.Path("r")}),
    (["plot", "r"], cli.cmd_plot, {"run_dir": "r"}),
    (["demo"], cli.cmd_demo, {"which": "main", "out": None, "seeds": 1}),
    (["demo", "--seeds", "2", "quad", "--out", "q"], cli.cmd_demo, {"which": "quad", "seeds": 2, "out": "q"}),
    (["demo", "--tasks", "dial-turn", "--methods", "mr", "--skip-rate", "0.7", "--workers", "1"], cli.cmd_demo,
     {"tasks": "dial-turn", "methods": "mr", "skip_rate": 0.7, "workers": 1}),
    (["label", "serve", "--run", "r", "--task", "walker-walk", "--method", "clarify", "--dataset", "f.h5",
      "--feedback", "100", "--query-batch", "20", "--host", "0.0.0.0", "--port", "8001", "--token", "t",
      "--video-size", "128"], cli.cmd_label_serve,
     {"run": "r", "task": "walker-walk", "feedback": 100, "query_batch": 20, "profile": None, "seed": None,
      "server.host": "0.0.0.0", "server.port": 8001, "server.token": "t", "server.video_size": 128}),
    (["label", "export", "r"], cli.cmd_label_export, {"run_dir": "r"}),
    (["label", "train", "r"], cli.cmd_label_train, {"run_dir": "r"}),
    (["label", "calibrate", "--task", "dial-turn", "--dataset", "f.h5", "--out", "c", "--segment-length", "10",
      "--pairs-per-rd", "5", "--port", "8002"], cli.cmd_label_calibrate,
     {"task": "dial-turn", "segment_length": 10, "pairs_per_rd": 5, "server.port": 8002, "server.video_size": 256}),
    (["sweep", "--tasks", "dial-turn,hammer", "--methods", "mr", "--seeds", "0-2", "--skip-rates", "0.5,0.7",
      "--set", "reward.epochs=1,2", "--feedback", "0", "--profile", "smoke", "--set", "iql.beta=3",
      "--source", "coherent", "--episodes", "300", "--data-seed", "1", "--backend", "ray", "--ray-address", "a:1",
      "--cpus-per-cell", "2", "--extend", "--dry-run", "--out", "s"], cli.cmd_sweep,
     {"seeds": "0-2", "skip_rates": "0.5,0.7", "set": ("reward.epochs=1,2", "iql.beta=3"), "source": "coherent",
      "episodes": 300, "data_seed": 1, "backend": "ray", "ray_address": "a:1", "cpus_per_cell": 2.0,
      "extend": True, "dry_run": True, "preset": None}),
    (["sweep", "--preset", "table3", "--out", "s"], cli.cmd_sweep, {"preset": "table3", "tasks": None, "set": ()}),
    (["report", "--paper", "runs"], cli.cmd_report, {"sweep_dir": "runs", "paper": True, "out": None}),
    (["report", "runs", "--out", "tables"], cli.cmd_report, {"sweep_dir": "runs", "paper": False, "out": "tables"}),
]


def spelt(argv: list[str], delimiter: str) -> list[str]:
    """``argv`` with every option name's words joined by ``delimiter`` (values untouched)."""
    out = []
    for word in argv:
        if word.startswith("--"):
            name, equals, value = word.partition("=")
            word = "--" + name[2:].replace("-", delimiter).replace("_", delimiter) + equals + value
        out.append(word)
    return out


def read(args, dotted: str):
    for name in dotted.split("."):
        args = getattr(args, name)
    return args


@pytest.mark.parametrize("delimiter", ["-", "_"])
@pytest.mark.parametrize("argv,handler,expected", COMMANDS, ids=[" ".join(c[0][:2]) for c in COMMANDS])
def test_every_command_parses_in_either_spelling(argv, handler, expected, delimiter):
    command, args = cli.parse(spelt(argv, delimiter))
    assert command is handler
    assert {key: read(args, key) for key in expected} == expected


def test_every_command_is_covered():
    assert {handler for _, handler, _ in COMMANDS} == set(cli.HANDLERS.values())


@pytest.mark.parametrize(
    "argv,message",
    [
        ([], "Missing subcommand: Expected one of {tasks, data, train, plot, demo, label, sweep, report}."),
        (["bogus"], "Unrecognized options: bogus; available subcommands: tasks, data, train, plot, demo, label, "
         "sweep, report"),
        (["data"], "Missing subcommand: Expected one of {generate, import-lire, info, probe, render}."),
        (["data", "info"], "clarify data info needs FILE"),
        (["report", "--paper"], "clarify report needs DIR"),
        (["sweep", "--tasks", "dial-turn"], "clarify sweep needs --out"),
        (["train", "--task", "dial-turn", "--dataset", "d.h5"], "clarify train needs --out, --method"),
        (["sweep", "--out", "s", "--nope", "1"], "Unrecognized options: --nope, 1"),
        (["data", "info", "f.h5", "--paper"], "Unrecognized options: --paper"),
        (["demo", "--profile", "huge"],
         "invalid choice 'huge' for argument '--profile'. Expected one of ('paper', 'fast', 'long', 'smoke')."),
        (["data", "generate", "dial-turn", "--out", "f.h5", "--source", "lire"],
         "invalid choice 'lire' for argument '--source'. "
         "Expected one of ('scripted', 'coherent', 'subskill', 'wrong-goal', 'sac')."),
        (["data", "generate", "sweep-into", "--prefix-of", "big.h5", "--out", "f.h5"],
         "--prefix_of cuts a SAC file's runs; it needs --source sac, got --source scripted"),
        (["label", "serve", "--run", "r", "--port", "x"],
         "Error parsing --port: invalid literal for int() with base 10: 'x'"),
        (["data", "probe", "f.h5", "--workers", "two"],
         "Error parsing --workers: invalid literal for int() with base 10: 'two'"),
        (["sweep", "--out", "s", "--ray-address"], "Missing value for argument '--ray_address'. Expected 1 values."),
        (["data", "generate", "dial-turn", "--steps", "1000", "--episodes", "2", "--out", "f.h5"],
         "--steps sets SAC's env steps and needs --source sac; --source scripted takes --episodes"),
        (["data", "generate", "sweep-into", "--source", "sac", "--episodes", "3", "--out", "f.h5"],
         "--episodes draws a scripted source's episodes; --source sac takes --steps"),
        (["demo", "--workers", "0"], "--workers must be >= 1, got 0"),
        (["plot", "nothere"], "nothere: no such run directory"),
        (["label", "export", "nothere"], "nothere: no such run directory"),
        (["label", "train", "nothere"], "nothere: no such run directory"),
    ],
)
def test_a_bad_command_line_is_one_exact_line_and_exit_2(tmp_path, monkeypatch, capsys, argv, message):
    monkeypatch.chdir(tmp_path)
    assert cli.main(argv) == 2
    assert capsys.readouterr() == ("", f"clarify: error: {message}\n")
    assert list(tmp_path.iterdir()) == []


HELP_PAGES = [
    ((), ["tasks", "data", "train", "plot", "demo", "label", "sweep", "report"]),
    (("data",), ["generate", "import-lire", "info", "probe", "render"]),
    (("label",), ["serve", "export", "train", "calibrate"]),
]


def option_names(options) -> list[str]:
    """What ``--help`` must show for each field of an options dataclass: ``--name``, or a positional
    argument's metavar (nested dataclasses flattened)."""
    names = []
    hints = typing.get_type_hints(options, include_extras=True)
    for f in dataclasses.fields(options):
        markers = getattr(hints[f.name], "__metadata__", ())
        if f.name == "config":  # train's settings: tests/test_pipeline.py::test_train_help_lists_every_knob
            continue
        if f.default_factory is not dataclasses.MISSING and dataclasses.is_dataclass(f.default_factory):
            names += option_names(f.default_factory)
        elif any(m is tyro.conf.Positional for m in markers):
            metavars = [m.metavar for m in markers if getattr(m, "metavar", None)]
            choices = typing.get_args(typing.get_args(hints[f.name])[0])  # Annotated[Literal[...], ...]
            names.append(metavars[0] if metavars else "{" + ",".join(choices) + "}")
        else:
            names.append(f"--{f.name}")
    return names


OPTIONS_OF = {handler: options for options, handler in cli.HANDLERS.items()}
PAGES = {tuple(argv[: 2 if argv[0] in ("data", "label") else 1]): handler for argv, handler, _ in COMMANDS}


@pytest.mark.parametrize("command", [*PAGES, *(page for page, _ in HELP_PAGES)], ids=lambda c: " ".join(c) or "clarify")
def test_help_of_every_command_exits_0_and_shows_its_options(command, capsys):
    with pytest.raises(SystemExit) as exit_:
        cli.main([*command, "--help"])
    assert exit_.value.code in (0, None)
    out = capsys.readouterr().out
    assert out.startswith(f"usage: {' '.join(['clarify', *command])} ")
    subcommands = dict(HELP_PAGES).get(command)
    expected = [f"• {n}" for n in subcommands] if subcommands else option_names(OPTIONS_OF[PAGES[command]])
    assert [name for name in expected if name not in out] == [], out


def leaf_settings(config=RunConfig(), prefix=""):
    """(dotted name, value) of every setting of a run config, sections flattened."""
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if dataclasses.is_dataclass(value):
            yield from leaf_settings(value, f"{prefix}{f.name}.")
        else:
            yield prefix + f.name, value


def other_value(value, kind) -> str:
    """A valid value of the setting other than its default, as text."""
    choices = [c for c in typing.get_args(kind) if isinstance(c, str)]
    if typing.get_origin(kind) is typing.Literal:
        return [c for c in choices if c != value][-1]
    if isinstance(value, bool):
        return str(not value).lower()
    if value is None:
        return "2.5"
    if isinstance(value, int):
        return str(value * 2 if value else 1)
    if isinstance(value, float):
        return repr(value / 2 if value else 0.25)
    return "x" + str(value)


SETTINGS = [(dotted, value) for dotted, value in leaf_settings()
            if dotted not in OWN_OPTIONS and dotted not in DERIVED_SETTINGS]


@pytest.mark.parametrize("dotted,default", SETTINGS, ids=[d for d, _ in SETTINGS])
def test_a_set_value_is_the_value_train_parses_from_the_same_text(dotted, default):
    """`sweep --set iql.beta=3` and `train --iql.beta 3` read one grammar: the same text, the same value."""
    section, _, name = dotted.rpartition(".")
    owner = RunConfig() if not section else read(RunConfig(), section)
    kind = typing.get_type_hints(type(owner))[name]
    text = other_value(default, kind)
    base = ["train", "--task", "dial-turn", "--method", "mr", "--dataset", "d.h5", "--out", "r"]
    _, args = cli.parse([*base, f"--{dotted}", text])
    parsed = read(args.config, dotted)
    assert parsed != default and parse_set(f"{dotted}={text}") == (dotted, [parsed])


@pytest.mark.parametrize("dotted,texts,value", [
    ("encoder.use_quad_loss", ("false", "False", "FALSE"), False),
    ("encoder.use_quad_loss", ("true", "True"), True),
    ("teacher.rationality", ("none", "None", "null"), None),
])
def test_true_false_and_none_read_alike_in_any_case(dotted, texts, value):
    """The README's `--encoder.use_quad_loss false` (tyro alone reads only True/False)."""
    base = ["train", "--task", "dial-turn", "--method", "mr", "--dataset", "d.h5", "--out", "r"]
    if value is None:
        base += ["--teacher.rationality", "2.0"]  # the last value given counts: None must come from the text
    for text in texts:
        _, args = cli.parse([*base, f"--{dotted}", text])
        assert read(args.config, dotted) is value and parse_set(f"{dotted}={text}") == (dotted, [value]), text


def test_set_names_are_spelt_as_train_options(tmp_path, capsys):
    """`--set iql.num-updates=...` is `--set iql.num_updates=...`, as `--iql.num-updates` is for train."""
    outputs = []
    for name in ("iql.num-updates", "iql.num_updates"):
        argv = ["sweep", "--tasks", "dial-turn", "--methods", "mr", "--seeds", "0", "--skip-rates", "0.5",
                "--profile", "smoke", "--set", f"{name}=5,10", "--out", str(tmp_path / "s"), "--dry-run"]
        assert cli.main(argv) == 0
        outputs.append(capsys.readouterr().out)
    assert outputs[0] == outputs[1] == ("dial-turn/mr/eps0.5_num_updates=5/seed0\n"
                                        "dial-turn/mr/eps0.5_num_updates=10/seed0\n"
                                        "2 cells (0 finished, 2 to run); nothing written\n")
    assert not (tmp_path / "s").exists()


def test_generate_refuses_an_existing_out_file_and_leaves_it_as_it_was(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "keep.h5").write_text("somebody's file")
    assert cli.main(["data", "generate", "dial-turn", "--episodes", "2", "--workers", "1", "--out", "keep.h5"]) == 2
    assert capsys.readouterr().err == ("clarify: error: --out keep.h5 already exists; pass --overwrite to replace it, "
                                       "or choose another file\n")
    assert (tmp_path / "keep.h5").read_text() == "somebody's file"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.h5"]


def test_generate_with_overwrite_replaces_the_file(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "f.h5").write_text("old")
    argv = ["data", "generate", "dial-turn", "--episodes", "2", "--workers", "1", "--out", "f.h5", "--json"]
    assert cli.main([*argv, "--overwrite"]) == 0
    assert json.loads(capsys.readouterr().out)["episodes"] == 2
    assert load_dataset(tmp_path / "f.h5").task == "dial-turn"


def test_plot_and_label_export_say_a_file_is_not_a_run_directory(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "afile").write_text("x")
    for argv in (["plot", "afile"], ["label", "export", "afile"]):
        assert cli.main(argv) == 2
        assert capsys.readouterr().err == "clarify: error: afile: a file, not a run directory\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile"]


def test_data_info_on_a_directory_says_it_is_one(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "adir").mkdir()
    assert cli.main(["data", "info", "adir"]) == 2
    assert capsys.readouterr().err == "clarify: error: adir: a directory, not a dataset file\n"
