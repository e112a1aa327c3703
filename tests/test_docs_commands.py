"""The README is executable: every `clarify ...` line in a code block of README.md and docs/*.md runs.

Each command line is looked up in ``CASES``, a reviewed table that says how it is checked and why:

- ``run``: run as printed, after the substitutions listed (small files, tmp paths, ``--profile smoke``
  where it trains); it must exit 0 and print ``expect``.
- ``dry-run``: a sweep, run with ``--dry-run`` appended (the grid is built and checked against the
  directory, nothing is trained); it must exit 0 and print ``expect``.
- ``parse``: too long or interactive to run (SAC generation, a web server waiting for a person); its
  options are parsed by the real parser (``clarify.cli.parse``), so an option that does not exist, or
  a value of the wrong type, fails.
- ``skip``: not a command (a diagram).

Substitutions are exact text replacements in the command line (whitespace normalised, comments
dropped); brackets of optional parts are then removed, so the optional options run too. Every
command runs in one scratch folder holding a copy of ``results/`` under the names the README's
sweeps use (``sweeps/table-cpu``), so relative output paths land there. A command line the table
does not cover, or a table entry no document prints any more, fails.
"""

from __future__ import annotations

import re
import shlex
import shutil
from dataclasses import dataclass
from pathlib import Path

import pytest

from clarify.cli import main, parse
from clarify.errors import ClarifyError
from test_lire import write_lire_dir

REPO = Path(__file__).resolve().parents[1]
DOCUMENTS = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]

# A scripted dial-turn dataset of this many episodes stands in for every dataset a command names.
EPISODES = 6


@dataclass(frozen=True)
class Case:
    how: str
    """run, dry-run, parse or skip (see the module doc)."""
    why: str
    """Why this check, and why each substitution."""
    subs: tuple[tuple[str, str], ...] = ()
    """(text in the command line, its replacement); {data} is the small dataset, {lire} a folder of small
    LiRE buffers."""
    expect: str | tuple[str, ...] = ()
    """Pieces of stdout a run must print."""
    slow: bool = False
    """It simulates or trains (seconds, not milliseconds)."""


SMALL_DATA = ("FILE", "{data}")


def readme_table_rows(results: str = "table-cpu", end_marker: str = "![") -> tuple[str, ...]:
    """The rows of the tables the README says `clarify report results/RESULTS --paper` rebuilds (up to the
    first ``end_marker`` after that sentence)."""
    text = (REPO / "README.md").read_text()
    start = text.index(f"`clarify report results/{results} --paper`")
    end = text.index(end_marker, start)
    rows = [line for line in text[start:end].splitlines() if line.startswith("| ") and not line.startswith("| Skip")]
    return tuple(rows)


REGIME_RESULTS = ("regime-sweep-into", "regime-dial-turn", "regime-hammer")
"""The regime grids whose committed cells the README's tables are rendered from."""


def sac_regime_cases(task: str, training: str) -> dict[str, Case]:
    """The README's block for a task whose regime file is SAC's at quality 1.0: the SAC file, its cut,
    the probe and the grid with its extension (into a new folder; no cell is copied there)."""
    grid = "--skip-rates 0.5 --profile long --feedback 1000 --source sac --quality 1.0"
    return {
        f"clarify data generate {task} --source sac --workers 1 --out {task}-sac.h5": Case(
            "parse", f"trains SAC for {training}; the SAC synopsis above parses too"
        ),
        f"clarify data generate {task} --source sac --quality 1.0 --prefix_of {task}-sac.h5 "
        f"--out {task}-sac-q1.h5": Case(
            "parse", "needs the SAC file above; the cut is tests/test_sac.py's "
            "test_a_cut_of_a_longer_file_is_the_generation_with_fewer_steps"
        ),
        f"clarify data probe {task}-sac-q1.h5 --profile long --seeds 0 --rows true,zero,bc,mr "
        f"--out {task}-sac-q1.probe": Case("parse", "four long trainings; the probe synopsis above runs"),
        f"clarify sweep --tasks {task} --methods iql-gt,mr,oprl,clarify,pt,oppo,lire --seeds 0-2 {grid} "
        f"--out sweeps/regime-{task}": Case(
            "dry-run", "hours; the grid is built and listed (no cell of it is copied there)",
            expect="21 cells (0 finished, 21 to run)",
        ),
        f"clarify sweep --tasks {task} --methods mr,oprl,lire,clarify --seeds 3-4 {grid} "
        f"--extend --out sweeps/regime-{task}": Case(
            "dry-run", "hours; the extension is built and listed", expect="8 cells (0 finished, 8 to run)",
        ),
    }

CASES: dict[str, Case] = {
    # -- README: Commands --------------------------------------------------------------------------
    "clarify tasks [--json]": Case("run", "instant", expect='"name": "dial-turn"'),
    "clarify data generate TASK --source scripted|coherent|subskill|wrong-goal [--quality Q] [--episodes N] [--seed S] "
    "--out FILE": Case(
        "run",
        f"{EPISODES} episodes instead of the full size (300 a quality unit), at quality 1.0; the newer source",
        (("TASK", "dial-turn"), ("scripted|coherent|subskill|wrong-goal", "subskill"), ("Q", "1.0"),
         ("N", str(EPISODES)), ("S", "1"), ("FILE", "synopsis.h5")),
        expect=f"transitions   3,000 in {EPISODES} episodes",
        slow=True,
    ),
    "clarify data generate TASK --source sac [--quality Q] [--steps N] [--seed S] [--device cpu|cuda] --out FILE": (
        Case(
            "parse",
            "trains SAC for quality x 100,000 steps, three times (hours on a CPU)",
            (("TASK", "walker-walk"), ("Q", "0.2"), ("N", "20000"), ("S", "0"), ("cpu|cuda", "cpu"),
             ("FILE", "sac.h5")),
        )
    ),
    "clarify data generate TASK --source sac [--quality Q] [--steps N] --prefix_of SAC_FILE --out FILE": Case(
        "parse",
        "needs a SAC file (an hour of training); the cut itself is tests/test_sac.py's "
        "test_a_cut_of_a_longer_file_is_the_generation_with_fewer_steps",
        (("TASK", "sweep-into"), ("Q", "1.0"), ("N", "100000"), ("SAC_FILE", "sweep-into-sac.h5"), ("FILE", "q1.h5")),
    ),
    "clarify data import-lire DIR --task TASK [--quality Q] --out FILE": Case(
        "run",
        "three small fake LiRE buffers of 1,500 transitions; quality 0.01 keeps 1,000 of each",
        (("DIR", "{lire}"), ("TASK", "dial-turn"), ("Q", "0.01"), ("FILE", "lire.h5")),
        expect="transitions   3,000 in 6 episodes",
    ),
    "clarify data probe FILE [--profile long] [--seeds 0,1] [--workers N] [--out DIR] [--json]": Case(
        "run",
        "the small dataset; three smoke trainings (one seed, one worker) instead of long ones",
        (SMALL_DATA, ("long", "smoke"), ("0,1", "0"), ("N", "1"), ("DIR", "probe-out")),
        expect='"headroom"',
        slow=True,
    ),
    "clarify data probe dial-turn.h5 --profile long --seeds 0 --out dial-turn.probe": Case(
        "parse", "three long-profile trainings (about 15 CPU-minutes); the synopsis case runs the command"
    ),
    "clarify data probe dial-turn.h5 --profile long --seeds 0 --rows true,zero,bc,mr --out dial-turn.probe": Case(
        "parse",
        "four long-profile trainings, mr's with 1,000 labels (an hour of CPU); tests/test_probe.py checks the mr row",
    ),
    "clarify data info FILE [--json]": Case(
        "run", "the small dataset", (SMALL_DATA,), expect=f'"episodes": {EPISODES}', slow=True
    ),
    "clarify data render FILE --start T [--length 50] [--size 128] --out clip.mp4|strip.png|clip.gif": Case(
        "run",
        "the small dataset; a PNG strip (the cheapest of the three formats)",
        (SMALL_DATA, ("T", "500"), ("clip.mp4|strip.png|clip.gif", "strip.png")),
        expect="of segment [500, 550) to strip.png",
        slow=True,
    ),
    "clarify train --task TASK --method METHOD --dataset FILE --out RUN_DIR [--skip-rate EPS] [--feedback N] "
    "[--seed S] [--profile paper|fast|long|smoke] [--device cpu|cuda] [--section.name VALUE ...]": Case(
        "run",
        "the small dataset, profile smoke; one evaluation episode for --section.name VALUE",
        (("TASK", "dial-turn"), ("METHOD", "mr"), SMALL_DATA, ("RUN_DIR", "readme-run"), ("EPS", "0.5"),
         ("N", "100"), ("S", "1"), ("paper|fast|long|smoke", "smoke"), ("cpu|cuda", "cpu"),
         ("--section.name VALUE ...", "--iql.eval_episodes 1")),
        expect="labels     100 (",
        slow=True,
    ),
    "clarify plot RUN_DIR": Case(
        "run", "a committed run directory (copied)", (("RUN_DIR", "baselines/dial-turn/mr/eps0.5/seed0"),),
        expect="wrote baselines/dial-turn/mr/eps0.5/seed0/figures/",
    ),
    "clarify sweep --tasks T1,T2 --methods M1,M2 --seeds 0,1,2 --skip-rates 0.5,0.7 [--profile P] "
    "[--set section.name=v1,v2] [--preset table1|table2|table3|ablations] [--backend local|ray] "
    "[--ray-address ADDR] --out SWEEP_DIR": Case(
        "dry-run",
        "a sweep trains for hours; the grid is built and listed",
        (("T1,T2", "dial-turn,hammer"), ("M1,M2", "mr,clarify"), ("P", "smoke"),
         ("section.name=v1,v2", "reward.epochs=1,2"), ("table1|table2|table3|ablations", "table3"),
         ("local|ray", "ray"), ("ADDR", "127.0.0.1:6379"), ("SWEEP_DIR", "synopsis-sweep")),
        expect="48 cells (",  # 2 tasks x 2 methods x 3 seeds x 2 skip rates x 2 epochs
    ),
    "clarify report DIR [--paper] [--out DIR]": Case(
        "run",
        "the committed baselines sweep (copied)",
        (("report DIR", "report baselines"), ("--out DIR", "--out report-synopsis")),
        expect="wrote report-synopsis/report.md",
    ),
    "clarify label serve --run RUN_DIR [--task T --method M --dataset F] [--host 127.0.0.1] [--port 8000] "
    "[--token T]": Case(
        "parse",
        "serves the labelling page until stopped (tests/test_label_app.py drives it)",
        (("RUN_DIR", "human-run"), ("--task T", "--task dial-turn"), ("M", "clarify"), ("F", "{data}"),
         ("--token T", "--token secret")),
    ),
    "clarify label export RUN_DIR": Case(
        "parse", "needs a human run's answer database (tests/test_label_app.py)", (("RUN_DIR", "human-run"),)
    ),
    "clarify label train RUN_DIR": Case(
        "parse", "needs a fully labelled human run (tests/test_label_app.py)", (("RUN_DIR", "human-run"),)
    ),
    "clarify label calibrate --task TASK --dataset FILE --out DIR": Case(
        "parse", "serves pairs to a person and waits for the answers", (("TASK", "dial-turn"), SMALL_DATA,
                                                                        ("DIR", "calibration"))
    ),
    "clarify demo [quad] [--tasks ...] [--methods ...] [--seeds N] [--out DIR]": Case(
        "parse",
        "generates full-size datasets and trains with the fast profile (minutes); quad is parsed with the rest",
        (("--tasks ...", "--tasks dial-turn"), ("--methods ...", "--methods mr"), ("N", "1"), ("DIR", "demo")),
    ),
    # -- README: the paper's tables on a cluster -----------------------------------------------------
    "clarify sweep --preset table3 --profile paper --backend ray --ray-address ADDR --out sweeps/table3": Case(
        "dry-run", "needs a Ray cluster and GPU-days; the grid is built and listed", (("ADDR", "127.0.0.1:6379"),),
        expect="to run); nothing written",
    ),
    "clarify sweep --preset table1 --profile paper --backend ray --ray-address ADDR --out sweeps/table1": Case(
        "dry-run", "needs a Ray cluster and GPU-days; the grid is built and listed", (("ADDR", "127.0.0.1:6379"),),
        expect="to run); nothing written",
    ),
    "clarify report sweeps/table1 --paper": Case(
        "run",
        "no Table 1 sweep is committed; the committed baselines sweep (copied) stands in",
        (("sweeps/table1", "baselines"),),
        expect="Table 1: policy performance",
    ),
    # -- README: Table 1 on regime data (issue 18; hammer's cells being measured)
    "clarify data generate hammer --source subskill --episodes 300 --out hammer-subskill-300.h5": Case(
        "parse", "300 episodes are minutes; the synopsis above runs the subskill source on 6"
    ),
    "clarify data probe hammer-subskill-300.h5 --profile long --seeds 0 --rows true,zero,bc,mr "
    "--out hammer-subskill.probe": Case("parse", "four long trainings (an hour); the probe synopsis above runs"),
    "clarify sweep --tasks hammer --methods mr,clarify,oprl,lire,iql-gt,oppo,pt --seeds 0-2 --skip-rates 0.5 "
    "--profile long --feedback 1000 --source subskill --episodes 300 --out sweeps/regime-hammer/grid": Case(
        "dry-run", "about 6 CPU-hours; into a new folder: the committed one may have been extended since",
        (("sweeps/regime-hammer/grid", "sweeps/new/regime-hammer"),), expect="21 cells (0 finished, 21 to run)",
    ),
    "clarify sweep --tasks hammer --methods mr,oprl,lire,clarify --seeds 3-4 --skip-rates 0.5 "
    "--profile long --feedback 1000 --source subskill --episodes 300 --extend --out sweeps/regime-hammer/grid": Case(
        "dry-run", "hours; against the committed cells (copied): the grid and its extension, the finished ones skipped",
        expect=("29 cells (", "hammer/mr/eps0.5/seed0 (finished)"),
    ),
    "clarify sweep --tasks hammer --methods clarify --seeds 0-4 --skip-rates 0.5 --profile long --feedback 1000 "
    "--source subskill --episodes 300 --set selection.candidates_per_query=10 "
    "--set selection.after_accept=disagreement --out sweeps/regime-hammer/selection-authors": Case(
        "dry-run", "about 2 CPU-hours; the grid is built and listed", expect="5 cells (",
    ),
    "clarify sweep --tasks hammer --methods clarify --seeds 0-4 --skip-rates 0.5 --profile long --feedback 1000 "
    "--source subskill --episodes 300 --set selection.after_accept=weighted "
    "--out sweeps/regime-hammer/selection-weighted": Case(
        "dry-run", "about 2 CPU-hours; the grid is built and listed", expect="5 cells (",
    ),
    "clarify sweep --tasks hammer --methods clarify --seeds 0-4 --skip-rates 0.5 --profile long --feedback 1000 "
    "--source subskill --episodes 300 --set iql.matmul_precision=bfloat16 --set encoder.bf16=on "
    "--out sweeps/regime-hammer/clarify-bf16": Case(
        "dry-run", "about 35 CPU-minutes on a CPU with native bf16; the grid is built and listed", expect="5 cells (",
    ),
    **sac_regime_cases("sweep-into", "450,000 env steps (1.5-9.5 CPU-hours)"),
    **sac_regime_cases("dial-turn", "1,050,000 env steps (3.5-22 CPU-hours)"),
    **{f"clarify report results/{regime} --paper": Case(
        "run", f"the committed cells; it must print every row of the README's {regime} tables",
        expect=readme_table_rows(regime, f"<!-- end of {regime} tables -->"),
    ) for regime in REGIME_RESULTS},
    # -- README: the measured CPU table (its small files are results/table-cpu, copied to sweeps/table-cpu)
    "clarify sweep --tasks dial-turn --methods mr,oprl,clarify,iql-gt --seeds 0,1,2 --skip-rates 0.5 --profile long "
    "--episodes 300 --out sweeps/table-cpu/dial-turn": Case(
        "dry-run",
        "29 minutes; dry-run against the committed sweep: it must be this grid (else 'holds another sweep')",
        expect="12 cells (12 finished, 0 to run)",  # 4 methods x 3 seeds, all committed
    ),
    "clarify sweep --tasks sweep-into,hammer --methods mr,oprl,clarify,iql-gt --seeds 0,1,2 --skip-rates 0.5 "
    "--profile long --episodes 300 --out sweeps/table-cpu/sweep-into-hammer": Case(
        "dry-run",
        "74 minutes; into a new folder: the committed one was extended since by the command after the next",
        (("sweeps/table-cpu/sweep-into-hammer", "sweeps/new/sweep-into-hammer"),),
        expect="24 cells (0 finished, 24 to run)",  # 2 tasks x 4 methods x 3 seeds
    ),
    "clarify sweep --tasks dial-turn --methods pt,lire,oppo --seeds 0,1,2 --skip-rates 0.5 --profile long "
    "--episodes 300 --workers 1 --out sweeps/table-cpu/dial-turn-baselines": Case(
        "dry-run",
        "74 minutes; dry-run against the committed sweep: it must be this grid",
        expect="9 cells (6 finished, 3 to run)",  # 3 methods x 3 seeds; OPPO's re-run lies in oppo-rerun/
    ),
    "clarify sweep --tasks sweep-into,hammer --methods pt,lire,oppo --seeds 0,1,2 --skip-rates 0.5 --profile long "
    "--episodes 300 --extend --out sweeps/table-cpu/sweep-into-hammer": Case(
        "dry-run",
        "hours; dry-run against the committed (extended) sweep: the grid plus its extension",
        # the 24 and these 18; OPPO's 6 lie in oppo-rerun/, hammer's lire seed 2 never finished
        expect="42 cells (35 finished, 7 to run)",
    ),
    "clarify report sweeps/table-cpu --paper": Case(
        "run",
        "the committed small files (copied); it must print every row of the README's tables",
        expect=readme_table_rows(),
    ),
    # -- docs/architecture.md ------------------------------------------------------------------------
    "clarify train ─► configs.resolve(profile), tyro's options over it ─► pipeline.Run(config, dataset, out)": Case(
        "skip", "the first line of a diagram, not a command"
    ),
    # -- docs/datasets.md ----------------------------------------------------------------------------
    "clarify data import-lire DIR --task dial-turn --out dial-turn.h5": Case(
        "parse",
        "the paper's quality keeps 350,000 transitions of each of LiRE's 1M-step buffers (the synopsis above "
        "runs on small buffers)",
        (("DIR", "{lire}"),),
    ),
    "clarify data generate dial-turn --source scripted --episodes 300 --out dial-turn.h5": Case(
        "run", f"{EPISODES} episodes instead of 300", (("--episodes 300", f"--episodes {EPISODES}"),),
        expect="dial-turn.h5\n  task          dial-turn  (source scripted",
        slow=True,
    ),
    # -- docs/performance.md -------------------------------------------------------------------------
    "clarify train --task dial-turn --method mr --dataset dial-turn.h5 --profile long --out runs/dial-turn-mr": Case(
        "run",
        "the small dataset, profile smoke (long trains for minutes)",
        (("dial-turn.h5", "{data}"), ("long", "smoke")),
        expect="labels     100 (",
        slow=True,
    ),
    "clarify report runs": Case(
        "run",
        "the committed baselines sweep (copied) stands in for runs/, which holds a run only after the case "
        "above; its summaries predate the breakdown, so the cost table shows n/a",
        (("runs", "baselines"),),
        expect="### Cost per run (seconds)",
    ),
    # -- docs/labelling.md ---------------------------------------------------------------------------
    "clarify label serve --run runs/human-walker --task walker-walk --method clarify --dataset data/walker-walk.h5 "
    "--feedback 100 --query-batch 20": Case("parse", "serves the labelling page until stopped"),
    "clarify label calibrate --task dial-turn --dataset data/dial-turn.h5 --out runs/calibration-dial": Case(
        "parse", "serves pairs to a person and waits for the answers"
    ),
}


# -- extraction ----------------------------------------------------------------------------------------
def normalised(line: str) -> str:
    """A command line without its comment, its words joined by single spaces."""
    try:
        return " ".join(shlex.split(line, comments=True))
    except ValueError:  # an unbalanced quote: not shell (a diagram); keep the text
        return " ".join(line.split())


def code_lines(text: str) -> list[tuple[int, str]]:
    """(line number, line) of every line inside a fenced or an indented code block."""
    found = []
    fence = None
    previous_blank_or_code = True
    for number, line in enumerate(text.splitlines(), 1):
        stripped = line.lstrip()
        if fence is not None:
            if stripped.startswith(fence):
                fence = None
            else:
                found.append((number, line))
            continue
        if stripped.startswith(("```", "~~~")):
            fence = stripped[:3]
            continue
        indented = line.startswith(("    ", "\t")) and stripped != ""
        if indented and previous_blank_or_code and not re.match(r"\s*([-*+]|\d+\.)\s", line):
            found.append((number, line))
            previous_blank_or_code = True
        else:
            previous_blank_or_code = stripped == ""
    return found


def doc_commands() -> list[tuple[str, str]]:
    """(where, command line) of every `clarify ...` line in a code block of the documents; a line ending
    in a backslash continues on the next, and so does an indented line of a synopsis ([options] or --x)."""
    commands = []
    for document in DOCUMENTS:
        lines = code_lines(document.read_text())
        i = 0
        while i < len(lines):
            number, line = lines[i]
            text = line.strip()
            while i + 1 < len(lines) and lines[i + 1][0] == lines[i][0] + 1:
                following = lines[i + 1][1]
                if text.endswith("\\"):
                    text = text[:-1].rstrip() + " " + following.strip()
                elif following[:1].isspace() and following.strip().startswith(("[", "--")):
                    text += " " + following.strip()
                else:
                    break
                i += 1
            i += 1
            if text.startswith("clarify "):
                commands.append((f"{document.relative_to(REPO)}:{number}", normalised(text)))
    return commands


COMMANDS = doc_commands()


def test_every_command_in_the_docs_has_a_case_and_every_case_a_command():
    printed = {command for _, command in COMMANDS}
    uncovered = [f"{where}: {command}" for where, command in COMMANDS if command not in CASES]
    assert not uncovered, "add these to CASES (with how and why):\n" + "\n".join(uncovered)
    assert not sorted(set(CASES) - printed), "no document prints these any more; drop them from CASES"
    assert all(case.how in ("run", "dry-run", "parse", "skip") and case.why for case in CASES.values())
    assert len(COMMANDS) >= 20, COMMANDS  # the extraction itself still finds the README's commands
    assert len(readme_table_rows()) >= 13  # the README's Table 1 (seven methods) and Table 3 (six)


# -- running -------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    """The folder every command runs in: the committed sweeps under the names the README gives them."""
    root = tmp_path_factory.mktemp("docs")
    shutil.copytree(REPO / "results" / "table-cpu", root / "sweeps" / "table-cpu")
    shutil.copytree(REPO / "results" / "regime-hammer", root / "sweeps" / "regime-hammer")
    for regime in REGIME_RESULTS:
        shutil.copytree(REPO / "results" / regime, root / "results" / regime)
    shutil.copytree(REPO / "results" / "baselines", root / "baselines")
    write_lire_dir(root / "lire", "dial-turn", n=1_500)
    return root


@pytest.fixture(scope="module")
def small_dataset(workspace):
    path = workspace / "small.h5"
    argv = ["data", "generate", "dial-turn", "--source", "scripted", "--episodes", str(EPISODES), "--out", str(path)]
    assert main(argv) == 0
    return path


def argv_of(command: str, case: Case, data: Path, lire: Path) -> list[str]:
    for old, new in case.subs:
        word = rf"(?<![\w/.-]){re.escape(old)}(?![\w/.-])"  # TASK, not the T in it
        command, count = re.subn(word, new, command)
        assert count, f"substitution {old!r} no longer matches {command!r}"
    command = command.replace("{data}", str(data)).replace("{lire}", str(lire))
    words = shlex.split(command.replace("[", "").replace("]", ""))
    left = [w for w in words if "|" in w or "..." in w or re.fullmatch(r"[A-Z][A-Z0-9_,]*", w)]
    assert not left, f"CASES leaves placeholders in {command!r}: {left}"
    assert words[0] == "clarify"
    return words[1:]


def params():
    for where, command in COMMANDS:
        case = CASES.get(command)
        if case is None or case.how == "skip":
            continue
        marks = [pytest.mark.slow] if case.slow else []
        yield pytest.param(command, case, id=f"{where} {case.how}", marks=marks)


@pytest.mark.parametrize("command,case", list(params()))
def test_doc_command(command, case, workspace, request, monkeypatch, capsys):
    needs_data = case.how != "parse" and any("{data}" in new for _, new in case.subs)
    data = request.getfixturevalue("small_dataset") if needs_data else workspace / "small.h5"
    argv = argv_of(command, case, data, workspace / "lire")
    monkeypatch.chdir(workspace)
    if case.how == "parse":
        try:
            parse(argv)
        except ClarifyError as exc:  # the parser refused an option, or a value of the wrong type
            pytest.fail(f"clarify {' '.join(argv)}: {exc}")
        return
    if case.how == "dry-run":
        argv = [*argv, "--dry-run"]
    status = main(argv)
    out, err = capsys.readouterr()
    assert status == 0, f"clarify {' '.join(argv)} exited {status}: {err}"
    expected = (case.expect,) if isinstance(case.expect, str) else case.expect
    assert [piece for piece in expected if piece not in out] == [], out
