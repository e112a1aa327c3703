"""Nothing is written before everything is validated: every bad option exits 2 with one line and leaves no file."""

import dataclasses
import subprocess
import sys
import typing

import pytest

from clarify.cli import cmd_train, main, parse
from clarify.configs import PROFILES, RunConfig, resolve
from clarify.data import save_dataset
from clarify.errors import ClarifyError
from conftest import synthetic_dataset


@pytest.fixture(scope="module")
def dataset_file(tmp_path_factory):
    return save_dataset(synthetic_dataset(episodes=3, length=500, seed=1), tmp_path_factory.mktemp("d") / "d.h5")


# Each bad option and the whole line that refuses it (after "clarify: error: "; {dataset} is the file), so
# an unrelated failure that happens to name the same field cannot pass for it.
BAD_OPTIONS = [
    (["--selection.selector", "bogus"], "invalid choice 'bogus' for argument '--selection.selector'. "
     "Expected one of ('', 'uniform', 'disagreement', 'rejection', 'density')."),
    (["--encoder.activation", "swish"], "invalid choice 'swish' for argument '--encoder.activation'. "
     "Expected one of ('relu', 'gelu')."),
    (["--reward.batch_size", "0"], "reward.batch_size must be >= 1, got 0"),
    (["--reward.lr", "-1"], "reward.lr must be > 0, got -1.0"),
    (["--reward.lr", "fast"], "Error parsing --reward.lr: could not convert string to float: 'fast'"),
    (["--encoder.batch_size", "0"], "encoder.batch_size must be >= 1, got 0"),
    (["--encoder.hidden_dim", "31"], "encoder.hidden_dim 31 is not divisible by encoder.n_heads 2"),
    (["--encoder.dropout", "1.5"], "encoder.dropout must be in [0, 1), got 1.5"),
    (["--encoder.bf16", "maybe"], "invalid choice 'maybe' for argument '--encoder.bf16'. "
     "Expected one of ('off', 'on', 'auto')."),
    (["--iql.batch_size", "0"], "iql.batch_size must be >= 1, got 0"),
    (["--iql.expectile", "1.0"], "iql.expectile must lie in (0, 1), got 1.0"),
    (["--iql.matmul_precision", "float16"], "invalid choice 'float16' for argument '--iql.matmul_precision'. "
     "Expected one of ('auto', 'float32', 'bfloat16')."),
    (["--selection.n_bins", "0"], "selection.n_bins must be >= 1, got 0"),
    (["--selection.candidates_per_query", "0"], "selection.candidates_per_query must be >= 1, got 0"),
    (["--query_batch", "0"], "run.query_batch must be >= 1, got 0"),
    (["--feedback", "-5"], "feedback must be >= 0 (0 = the paper's budget), got -5"),
    (["--feedback", "20"], "feedback budget 20 is smaller than one round of M = 50 queries"),
    (["--seed", "-1"], "seed must be in [0, 2**32), got -1"),
    (["--seed", "4294967296"], "seed must be in [0, 2**32), got 4294967296"),
    (["--skip-rate", "inf"], "teacher.skip_rate must be a finite number >= 0, got inf"),
    (["--skip-rate", "-0.1"], "teacher.skip_rate must be a finite number >= 0, got -0.1"),
    (["--skip-rate=-0.1"], "teacher.skip_rate must be a finite number >= 0, got -0.1"),
    (["--teacher.skip_rate", "nan"], "teacher.skip_rate must be a finite number >= 0, got nan"),
    (["--teacher.mistake_prob", "2"], "teacher.mistake_prob must be in [0, 1], got 2.0"),
    (["--teacher.myopic_discount", "0"], "teacher.myopic_discount must be in (0, 1], got 0.0"),
    (["--device", "tpu"], "invalid choice 'tpu' for argument '--device'. Expected one of ('cpu', 'cuda')."),
    (["--profile", "huge"], "unknown profile 'huge'; known: paper, fast, long, smoke"),
    (["--method", "best"], "unknown method 'best'; available: mr, pt, oprl, lire, oppo, clarify, iql-gt, iql-zero, bc"),
    (["--task", "reach"], "unknown task 'reach'; known tasks: box-close, dial-turn, drawer-open, handle-pull-side, "
     "hammer, peg-insert-side, sweep-into, cheetah-run, walker-walk"),
    (["--task", "hammer"], "{dataset}: dataset is for task 'dial-turn', but the run asks for 'hammer'"),
    (["--method", "mr", "--selection.selector", "rejection"],
     "selector 'rejection' reads embeddings, but method 'mr' trains no encoder"),
    (["--method", "mr", "--selection.selector", "density"],
     "selector 'density' reads embeddings, but method 'mr' trains no encoder"),
    (["--method", "oprl", "--reward.members", "1"], "selector 'disagreement' ranks by ensemble disagreement, "
     "but method 'oprl' has no reward ensemble of 2 or more members"),
    (["--method", "iql-gt", "--selection.selector", "uniform"],
     "method 'iql-gt' does not pick pairs with a selector; --selection.selector does not apply"),
    (["--method", "lire", "--selection.selector", "uniform"],
     "method 'lire' does not pick pairs with a selector; --selection.selector does not apply"),
    (["--method", "pt", "--selection.selector", "disagreement"], "selector 'disagreement' ranks by ensemble "
     "disagreement, but method 'pt' has no reward ensemble of 2 or more members"),
    (["--method", "oppo", "--selection.selector", "rejection"],
     "selector 'rejection' reads embeddings, but method 'oppo' trains no encoder"),
    (["--method", "oprl", "--reward.train_rounds", "last"], "selector 'disagreement' ranks by the disagreement of a "
     "reward model trained every round; reward.train_rounds=last trains it only after the last"),
    (["--reward.train_rounds", "first"],
     "invalid choice 'first' for argument '--reward.train_rounds'. Expected one of ('every', 'last')."),
    (["--reward.activation", "gelu"],
     "invalid choice 'gelu' for argument '--reward.activation'. Expected one of ('relu', 'leaky_relu')."),
    (["--reward.lr_decay", "1.5"], "reward.lr_decay must be in (0, 1], got 1.5"),
    (["--reward.lr_decay_epochs", "0"], "reward.lr_decay_epochs must be >= 1, got 0"),
    (["--pt.embed_dim", "30", "--pt.n_heads", "4"], "pt.embed_dim 30 is not divisible by pt.n_heads 4"),
    (["--listwise.comparisons_per_list", "0"], "comparisons per list must be >= 1, got 0"),
    (["--oppo.alpha", "-1"], "oppo.alpha must be >= 0, got -1.0"),
    (["--no-such-option", "1"], "Unrecognized options: --no-such-option, 1"),
]


def train_argv(dataset_file, out, extra: list[str]) -> list[str]:
    """``clarify train`` on the small dataset with the smoke profile and ``extra`` replacing any of its options."""
    flags = {"--task": "dial-turn", "--method": "clarify", "--profile": "smoke"}
    rest = []
    i = 0
    while i < len(extra):
        if "=" in extra[i] or i + 1 == len(extra):
            rest.append(extra[i])
            i += 1
        else:
            flags[extra[i]] = extra[i + 1]
            i += 2
    return ["train", "--dataset", str(dataset_file), "--out", str(out)] + [x for kv in flags.items() for x in kv] + rest


@pytest.mark.parametrize("extra,message", BAD_OPTIONS, ids=[" ".join(a) for a, _ in BAD_OPTIONS])
def test_bad_option_exits_2_with_one_line_and_writes_nothing(dataset_file, tmp_path, capsys, extra, message):
    out = tmp_path / "run"
    assert main(train_argv(dataset_file, out, extra)) == 2
    assert capsys.readouterr().err == f"clarify: error: {message.format(dataset=dataset_file)}\n"
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def declared_aliases(config_class=RunConfig, prefix=""):
    """(alias, dotted field) of every ``tyro.conf.arg(aliases=...)`` in the config dataclasses."""
    found = []
    hints = typing.get_type_hints(config_class, include_extras=True)
    for f in dataclasses.fields(config_class):
        for marker in getattr(hints[f.name], "__metadata__", ()):
            for alias in getattr(marker, "aliases", None) or ():
                found.append((alias, prefix + f.name))
        if dataclasses.is_dataclass(f.default_factory if f.default_factory is not dataclasses.MISSING else None):
            found += declared_aliases(f.default_factory, f"{prefix}{f.name}.")
    return found


def test_the_readme_aliases_are_declared():
    assert ("skip_rate", "teacher.skip_rate") in [(a.lstrip("-").replace("-", "_"), f) for a, f in declared_aliases()]


@pytest.mark.parametrize("spelling", ["--{}", "--{}="], ids=["separate value", "=value"])
@pytest.mark.parametrize("delimiter", ["-", "_"])
@pytest.mark.parametrize("position", ["first", "middle", "last"])
def test_every_alias_is_accepted_in_every_spelling_and_position(dataset_file, tmp_path, spelling, delimiter, position):
    """`clarify train ... --skip-rate 0.5` (README) reaches the config; parsing only, nothing is trained."""
    for alias, dotted in declared_aliases():
        name = alias.lstrip("-").replace("-", delimiter).replace("_", delimiter)
        option = [spelling.format(name) + "0.25"] if spelling.endswith("=") else [spelling.format(name), "0.25"]
        base = train_argv(dataset_file, tmp_path / "run", [])[1:]
        where = {"first": 0, "middle": 4, "last": len(base)}[position]
        command, args = parse(["train", *base[:where], *option, *base[where:]])
        section, field_name = dotted.split(".")
        assert getattr(getattr(args.config, section), field_name) == 0.25, (alias, position)
    assert not (tmp_path / "run").exists()


# The options README's `clarify train` line names, a value other than their default, and where it lands.
README_TRAIN_OPTIONS = [
    ("--skip-rate", "0.25", lambda a: a.config.teacher.skip_rate, 0.25),
    ("--feedback", "200", lambda a: a.config.feedback, 200),
    ("--seed", "3", lambda a: a.config.seed, 3),
    ("--device", "cuda", lambda a: a.config.device, "cuda"),
    ("--profile", "fast", lambda a: (a.profile, a.config.iql.num_updates), ("fast", resolve("fast").iql.num_updates)),
]


@pytest.mark.parametrize("equals", [False, True], ids=["separate value", "=value"])
@pytest.mark.parametrize("position", ["first", "middle", "last"])
@pytest.mark.parametrize("option,value,read,expected", README_TRAIN_OPTIONS, ids=[o[0] for o in README_TRAIN_OPTIONS])
def test_readme_train_options_work_in_every_position(tmp_path, option, value, read, expected, position, equals):
    base = ["--task", "dial-turn", "--method", "mr", "--dataset", "d.h5", "--out", str(tmp_path / "r")]
    given = [f"{option}={value}"] if equals else [option, value]
    where = {"first": 0, "middle": 4, "last": len(base)}[position]
    command, args = parse(["train", *base[:where], *given, *base[where:]])
    assert read(args) == expected


def test_skip_rate_option_reaches_the_teacher_config(dataset_file, tmp_path):
    """The README's own command line; the profile's other settings stay as they were."""
    argv = ["train", "--task", "dial-turn", "--method", "mr", "--dataset", str(dataset_file),
            "--out", str(tmp_path / "r"), "--profile", "smoke", "--skip-rate", "0.5"]
    for value in ("0.5", "0.75"):
        command, args = parse(argv[:-1] + [value])
        assert command is cmd_train
        assert args.config.teacher.skip_rate == float(value)
        assert args.config.method == "mr" and args.profile == "smoke"
        assert args.config.iql == resolve("smoke").iql


def test_corrected_rerun_after_a_bad_option_runs(dataset_file, tmp_path):
    """The reproduced failure: a refused option must not leave a config.json that blocks the fixed re-run."""
    out = tmp_path / "run"
    common = ["train", "--task", "dial-turn", "--method", "mr", "--dataset", str(dataset_file), "--out", str(out),
              "--profile", "smoke", "--iql.num_updates", "10", "--iql.eval_every", "10", "--feedback", "50"]
    assert main(common + ["--selection.selector", "bogus"]) == 2
    assert main(common) == 0
    assert (out / "summary.json").is_file()


def test_every_profile_resolves_to_a_valid_config():
    for name in PROFILES:
        config = resolve(name)
        assert isinstance(config, RunConfig) and config.encoder.segment_length == config.segment_length


def test_long_profile_is_fast_with_longer_policy_learning():
    fast, long = resolve("fast"), resolve("long")
    assert dataclasses.replace(long, iql=fast.iql) == fast  # the same labels, reward model and encoder
    assert long.iql.num_updates > fast.iql.num_updates and long.iql.eval_episodes > fast.iql.eval_episodes


def test_the_candidate_pool_is_the_authors_in_the_paper_profile_and_the_measured_one_on_cpu():
    # Issue 21.5: the CLARIFY authors draw 10 x M candidates (large_batch = 10); the CPU tables used 20 x M.
    assert resolve("paper").selection.candidates_per_query == 10
    assert resolve("fast").selection.candidates_per_query == resolve("long").selection.candidates_per_query == 20


def test_paper_profile_computes_in_fp32_and_fast_may_use_bf16():
    paper, fast = resolve("paper"), resolve("fast")
    assert paper.iql.matmul_precision == "float32" and paper.encoder.bf16 == "off"
    assert fast.iql.matmul_precision == "auto" and fast.encoder.bf16 == "auto"


def test_overrides_apply_after_the_profile_and_unknown_keys_fail():
    config = resolve("fast", {"reward": {"epochs": 7}, "seed": 3})
    assert (config.reward.epochs, config.seed, config.reward.hidden_dim) == (7, 3, 128)
    with pytest.raises(ClarifyError, match="unknown setting 'nope'"):
        resolve("fast", {"reward": {"nope": 1}})
    with pytest.raises(ClarifyError, match="reward.epochs"):
        resolve("fast", {"reward": {"epochs": -1}})


def test_configs_module_imports_no_torch():
    code = "import sys, clarify.configs, clarify.cli; assert 'torch' not in sys.modules, 'torch imported'"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_one_line_joins_lines_and_cuts_at_the_limit():
    from clarify.errors import one_line

    assert one_line("a\n  b\tc ") == "a b c"
    assert one_line("x" * 10, limit=8) == "xxxxx..." and len(one_line("y " * 400)) == 300
    assert one_line("z" * 500, limit=None) == "z" * 500
