"""Nothing is written before everything is validated: every bad option exits 2 with one line and leaves no file."""

import dataclasses
import subprocess
import sys

import pytest

from clarify.cli import main
from clarify.configs import PROFILES, RunConfig, resolve
from clarify.data import save_dataset
from clarify.errors import ClarifyError
from conftest import synthetic_dataset


@pytest.fixture(scope="module")
def dataset_file(tmp_path_factory):
    return save_dataset(synthetic_dataset(episodes=3, length=500, seed=1), tmp_path_factory.mktemp("d") / "d.h5")


BAD_OPTIONS = [
    (["--selection.selector", "bogus"], "bogus"),
    (["--encoder.activation", "swish"], "swish"),
    (["--reward.batch_size", "0"], "reward.batch_size"),
    (["--reward.lr", "-1"], "reward.lr"),
    (["--reward.lr", "fast"], "--reward.lr"),
    (["--encoder.batch_size", "0"], "encoder.batch_size"),
    (["--encoder.hidden_dim", "31"], "divisible"),
    (["--encoder.dropout", "1.5"], "encoder.dropout"),
    (["--encoder.bf16", "maybe"], "maybe"),
    (["--iql.batch_size", "0"], "iql.batch_size"),
    (["--iql.expectile", "1.0"], "iql.expectile"),
    (["--iql.matmul_precision", "float16"], "float16"),
    (["--selection.n_bins", "0"], "selection.n_bins"),
    (["--selection.candidates_per_query", "0"], "candidates_per_query"),
    (["--query_batch", "0"], "query_batch"),
    (["--feedback", "-5"], "feedback"),
    (["--feedback", "20"], "smaller than one round"),
    (["--seed", "-1"], "seed"),
    (["--seed", "4294967296"], "seed"),
    (["--skip-rate", "inf"], "skip_rate"),
    (["--skip-rate", "-0.1"], "skip_rate"),
    (["--teacher.mistake_prob", "2"], "mistake_prob"),
    (["--teacher.myopic_discount", "0"], "myopic_discount"),
    (["--device", "tpu"], "tpu"),
    (["--profile", "huge"], "huge"),
    (["--method", "best"], "unknown method"),
    (["--task", "reach"], "unknown task"),
    (["--task", "hammer"], "dataset is for task"),
    (["--method", "mr", "--selection.selector", "rejection"], "trains no encoder"),
    (["--method", "mr", "--selection.selector", "density"], "trains no encoder"),
    (["--method", "oprl", "--reward.members", "1"], "disagreement"),
    (["--method", "oprl", "--reward.train_rounds", "last"], "reward.train_rounds=last trains it only after the last"),
    (["--reward.train_rounds", "first"], "first"),
    (["--reward.activation", "gelu"], "gelu"),
    (["--reward.lr_decay", "1.5"], "reward.lr_decay must be in (0, 1]"),
    (["--reward.lr_decay_epochs", "0"], "reward.lr_decay_epochs must be >= 1"),
    (["--method", "iql-gt", "--selection.selector", "uniform"], "does not apply"),
    (["--method", "lire", "--selection.selector", "uniform"], "does not apply"),
    (["--method", "pt", "--selection.selector", "disagreement"], "disagreement"),
    (["--method", "oppo", "--selection.selector", "rejection"], "trains no encoder"),
    (["--pt.embed_dim", "30", "--pt.n_heads", "4"], "divisible"),
    (["--listwise.comparisons_per_list", "0"], "comparisons"),
    (["--oppo.alpha", "-1"], "oppo.alpha"),
    (["--no-such-option", "1"], "no-such-option"),
]


@pytest.mark.parametrize("extra,message", BAD_OPTIONS, ids=[" ".join(a) for a, _ in BAD_OPTIONS])
def test_bad_option_exits_2_with_one_line_and_writes_nothing(dataset_file, tmp_path, capsys, extra, message):
    out = tmp_path / "run"
    base = {"--task": "dial-turn", "--method": "clarify", "--profile": "smoke"}
    flags = dict(base)
    for key, value in zip(extra[::2], extra[1::2]):
        flags[key] = value
    argv = ["train", "--dataset", str(dataset_file), "--out", str(out)] + [x for kv in flags.items() for x in kv]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err, err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == []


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
