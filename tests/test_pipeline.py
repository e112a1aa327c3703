"""End to end: the run-directory contract, resume, and bad inputs (smoke profile)."""

import json

import numpy as np
import pytest

from clarify.cli import main
from clarify.configs import TeacherConfig, resolve
from clarify.data import SegmentIndex, save_dataset
from clarify.feedback import ScriptedTeacher
from clarify.pipeline import Run
from clarify.runs import RunDir
from conftest import synthetic_dataset

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def dataset_path(tmp_path_factory):
    ds = synthetic_dataset(episodes=6, length=500, seed=4)
    return save_dataset(ds, tmp_path_factory.mktemp("data") / "dial.h5"), ds


def _train(args, capsys=None):
    return main(["train", "--profile", "smoke", *args])


def test_run_contract_and_rerun_does_nothing(dataset_path, tmp_path, capsys):
    path, ds = dataset_path
    out = tmp_path / "run"
    assert _train(["--task", "dial-turn", "--method", "oprl", "--dataset", str(path), "--out", str(out)]) == 0
    run = RunDir(out)
    for f in (run.config, run.metrics, run.labels, run.summary):
        assert f.is_file(), f
    assert run.checkpoints.is_dir() and run.figures.is_dir()
    assert list(run.tensorboard.glob("events.*"))
    summary = run.read_summary()
    assert summary["labels"]["total"] == 100 == summary["labels"]["clear"] + summary["labels"]["no_cop"]
    assert summary["policy"]["metric"] == "success_rate" and len(summary["policy"]["curve"]) == 2
    assert 0 <= summary["reward"]["pair_accuracy"] <= 1
    with np.load(run.labels) as f:
        labels = {k: f[k] for k in f.files}
    assert labels["start0"].dtype == np.int64 and labels["label"].dtype == np.int8
    assert set(np.unique(labels["round"])) == {0, 1}
    # The stored labels are the scripted teacher's answers on those segments.
    index = SegmentIndex.of(ds, 50)
    teacher = ScriptedTeacher(ds, index, TeacherConfig(skip_rate=0.5))
    queries = np.stack([labels["start0"], labels["start1"]], 1)
    np.testing.assert_array_equal(teacher.label(queries), labels["label"])
    assert json.loads(run.config.read_text())["teacher"]["skip_rate"] == 0.5

    before = (run.summary.stat().st_mtime_ns, run.metrics.read_text())
    capsys.readouterr()
    assert _train(["--task", "dial-turn", "--method", "oprl", "--dataset", str(path), "--out", str(out)]) == 0
    assert "already finished" in capsys.readouterr().out
    assert (run.summary.stat().st_mtime_ns, run.metrics.read_text()) == before


def test_a_run_written_before_a_setting_existed_is_still_finished(dataset_path, tmp_path, capsys):
    """config.json without a setting added since (oppo.pooling) is the same run while that setting holds its
    default: the rerun says "already finished"; with another value for it, the run is refused."""
    path, _ = dataset_path
    out = tmp_path / "run"
    args = ["--task", "dial-turn", "--method", "mr", "--dataset", str(path), "--out", str(out)]
    assert _train(args) == 0
    stored = json.loads((out / "config.json").read_text())
    del stored["oppo"]["pooling"]
    (out / "config.json").write_text(json.dumps(stored))
    capsys.readouterr()
    assert _train(args) == 0
    assert "already finished" in capsys.readouterr().out
    assert _train([*args, "--oppo.pooling", "sum"]) == 2
    assert "(differs in: oppo.pooling)" in capsys.readouterr().err


def test_resume_after_interruption_loses_no_label(dataset_path, tmp_path, monkeypatch):
    path, _ = dataset_path
    config = resolve("smoke", {"task": "dial-turn", "method": "mr", "feedback": 150})
    reference = Run(config, path, tmp_path / "ref", progress=False).execute()

    from clarify.reward.ensemble import RewardTrainer

    original = RewardTrainer.train
    calls = {"n": 0}

    def interrupted(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return original(self, *args, **kwargs)

    monkeypatch.setattr(RewardTrainer, "train", interrupted)
    with pytest.raises(KeyboardInterrupt):
        Run(config, path, tmp_path / "cut", progress=False).execute()
    with np.load(tmp_path / "cut" / "labels.npz") as f:
        assert len(f["label"]) == 100  # two finished rounds were kept
    monkeypatch.setattr(RewardTrainer, "train", original)
    resumed = Run(config, path, tmp_path / "cut", progress=False).execute()
    with np.load(tmp_path / "ref" / "labels.npz") as a, np.load(tmp_path / "cut" / "labels.npz") as b:
        for key in ("start0", "start1", "label", "round"):
            np.testing.assert_array_equal(a[key], b[key])
    assert resumed["labels"] == reference["labels"]
    assert any(e["event"] == "resume" for e in RunDir(tmp_path / "cut").read_metrics())


def test_a_kill_before_the_first_answer_resumes_the_pending_batch(dataset_path, tmp_path, monkeypatch):
    path, _ = dataset_path
    config = resolve("smoke", {"task": "dial-turn", "method": "mr", "feedback": 100})
    Run(config, path, tmp_path / "ref", progress=False).execute()
    original = ScriptedTeacher.label

    def killed(self, queries):
        raise KeyboardInterrupt

    monkeypatch.setattr(ScriptedTeacher, "label", killed)
    with pytest.raises(KeyboardInterrupt):
        Run(config, path, tmp_path / "cut", progress=False).execute()
    assert (tmp_path / "cut" / "checkpoints" / "loop.pt").is_file()  # the first batch was proposed
    monkeypatch.setattr(ScriptedTeacher, "label", original)
    Run(config, path, tmp_path / "cut", progress=False).execute()
    resume = [e for e in RunDir(tmp_path / "cut").read_metrics() if e["event"] == "resume"]
    assert len(resume) == 1 and resume[0]["labels"] == 0 and resume[0]["pending"] > 0
    with np.load(tmp_path / "ref" / "labels.npz") as a, np.load(tmp_path / "cut" / "labels.npz") as b:
        for key in ("start0", "start1", "label", "round"):
            np.testing.assert_array_equal(a[key], b[key])


def test_iql_gt_needs_no_labels(dataset_path, tmp_path):
    path, _ = dataset_path
    summary = Run(resolve("smoke", {"task": "dial-turn", "method": "iql-gt"}), path, tmp_path / "gt",
                  progress=False).execute()
    assert summary["labels"]["total"] == 0 and summary["reward"]["pair_accuracy"] is None
    assert summary["policy"]["last5_mean"] is not None


def test_lire_reward_trained_once_after_the_last_round(dataset_path, tmp_path):
    """reward.train_rounds=last (LiRE's code): no reward training until the last round closes, then one
    training of reward.epochs passes over every pair of the lists."""
    path, _ = dataset_path
    overrides = {"task": "dial-turn", "method": "lire", "feedback": 150, "iql": {"num_updates": 10, "eval_every": 10},
                 "reward": {"train_rounds": "last", "epochs": 3, "batch_size": 64}}
    summary = Run(resolve("smoke", overrides), path, tmp_path / "lire", progress=False).execute()
    rounds = [e for e in RunDir(tmp_path / "lire").read_metrics() if e["event"] == "round"]
    assert [e["round"] for e in rounds] == [0, 1, 2]
    assert all("reward_steps" not in e and e["heldout_pair_accuracy"] is None for e in rounds[:2])
    last = rounds[-1]
    assert last["reward_epochs"] == 3 and last["reward_steps"] == 3 * -(-last["reward_labels_used"] // 64)
    assert summary["reward"]["pair_accuracy"] == last["heldout_pair_accuracy"] is not None


@pytest.mark.parametrize(
    "args,message",
    [
        (["--method", "best"], "unknown method"),
        (["--task", "reach"], "unknown task"),
        (["--feedback", "20"], "smaller than one round"),
        (["--dataset", "MISSING"], "no such dataset file"),
        (["--dataset", "CORRUPT"], "not a readable HDF5"),
        (["--task", "hammer"], "dataset is for task"),
        (["--reward.lr", "fast"], "--reward.lr"),
        (["--profile", "huge"], "unknown profile"),
    ],
)
def test_bad_inputs_exit_2_with_one_line(dataset_path, tmp_path, capsys, args, message):
    path, _ = dataset_path
    corrupt = tmp_path / "corrupt.h5"
    corrupt.write_bytes(b"not hdf5")
    base = {"--task": "dial-turn", "--method": "oprl", "--dataset": str(path), "--out": str(tmp_path / "r")}
    flags = dict(zip(args[::2], args[1::2]))
    flags = {k: {"MISSING": str(tmp_path / "none.h5"), "CORRUPT": str(corrupt)}.get(v, v) for k, v in flags.items()}
    merged = base | flags
    argv = ["train"] + [x for kv in merged.items() for x in kv]
    if "--profile" not in merged:
        argv += ["--profile", "smoke"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
    assert not (tmp_path / "r" / "summary.json").exists()


def test_train_help_lists_every_knob(capsys):
    with pytest.raises(SystemExit):
        main(["train", "--help"])
    text = capsys.readouterr().out
    for flag in ("--skip_rate", "--feedback", "--reward.lr", "--iql.num_updates", "--encoder.", "--selection.n_bins",
                 "--teacher.mistake_prob", "--encoder.n_init_steps"):
        assert flag in text, flag
    assert "default: 0.0003" in text


def test_clarify_method_runs_and_plots(dataset_path, tmp_path, capsys, monkeypatch):
    from sklearn.manifold import TSNE

    path, _ = dataset_path
    out = tmp_path / "clarify"
    assert _train(["--task", "dial-turn", "--method", "clarify", "--dataset", str(path), "--out", str(out),
                   "--encoder.n_init_steps", "20"]) == 0
    run = RunDir(out)
    rounds = [e for e in run.read_metrics() if e["event"] == "round"]
    assert [r["selector"] for r in rounds] == ["uniform", "rejection"]
    selection = rounds[1]["selection"]
    assert 0 <= selection["accepted_share"] <= 1 and len(selection["density"]["rho"]) == 32
    assert "encoder_loss" in rounds[0] and (run.checkpoints / "encoder.pt").is_file()
    for name in ("feedback.png", "distance_histograms.png", "policy_curve.png", "embedding_tsne.png"):
        (run.figures / name).unlink()
    capsys.readouterr()
    embedded = []
    fit_transform = TSNE.fit_transform
    monkeypatch.setattr(TSNE, "fit_transform", lambda self, z: embedded.append(len(z)) or fit_transform(self, z))
    assert main(["plot", str(out)]) == 0
    for name in ("feedback.png", "distance_histograms.png", "policy_curve.png", "embedding_tsne.png"):
        assert (run.figures / name).is_file(), name
    assert embedded == [RunDir(out).read_config()["heldout_segments"]]  # the t-SNE embeds the held-out count


@pytest.mark.parametrize("method", ["mr", "oppo"])  # IQL's learner and OPPO's own: both checkpoint their policy
def test_a_kill_during_policy_learning_resumes_to_the_uninterrupted_curve(dataset_path, tmp_path, monkeypatch, method):
    path, _ = dataset_path
    # OPPO's smoke update costs ~0.3 s on a busy CPU: 20 updates, evaluated twice, are enough here.
    shorter = {"oppo": {"num_updates": 20, "eval_every": 10}} if method == "oppo" else {}
    config = resolve("smoke", {"task": "dial-turn", "method": method, "feedback": 50, **shorter})
    reference = Run(config, path, tmp_path / "ref", progress=False).execute()
    assert len(reference["policy"]["curve"]) >= 2

    from clarify.policy.evaluate import PolicyEvaluator

    original = PolicyEvaluator.__call__
    calls = {"n": 0}

    def killed_at_the_second_evaluation(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return original(self, *args, **kwargs)

    monkeypatch.setattr(PolicyEvaluator, "__call__", killed_at_the_second_evaluation)
    with pytest.raises(KeyboardInterrupt):
        Run(config, path, tmp_path / "cut", progress=False).execute()
    assert (tmp_path / "cut" / "checkpoints" / "policy_state.pt").is_file()
    played = []

    def counted(self, *args, **kwargs):
        played.append(1)
        return original(self, *args, **kwargs)

    monkeypatch.setattr(PolicyEvaluator, "__call__", counted)
    resumed = Run(config, path, tmp_path / "cut", progress=False).execute()
    assert len(played) == len(reference["policy"]["curve"]) - 1  # it continued after the first evaluation
    assert resumed["policy"]["curve"] == reference["policy"]["curve"]
    assert resumed["labels"] == reference["labels"]
    evals = [e["step"] for e in RunDir(tmp_path / "cut").read_metrics() if e["event"] == "eval"]
    assert evals == [step for step, _ in reference["policy"]["curve"]]  # each evaluation logged once
    assert resumed["cost"]["resumed"] and not reference["cost"]["resumed"]  # the cost covers this process only


def test_stopwatch_counts_a_nested_section_once(monkeypatch):
    import time

    from clarify.pipeline import Stopwatch

    clock = iter([0.0, 1.0, 4.0, 10.0])  # outer opens, inner opens, inner closes, outer closes
    monkeypatch.setattr(time, "perf_counter", lambda: next(clock))
    watch = Stopwatch()
    with watch.section("outer"), watch.section("inner"):
        pass
    assert watch.seconds == {"inner": 3.0, "outer": 7.0}
    watch.move("outer", "compile", 10.0)  # never more than the source holds
    assert watch.seconds == {"inner": 3.0, "outer": 0.0, "compile": 7.0}


def _cost_parts(cost: dict) -> dict[str, float]:
    """Every seconds field of summary.json["cost"], flattened (``rounds.encoder_s``, ...)."""
    parts = {}
    for key, value in cost.items():
        if isinstance(value, dict):
            parts |= {f"{key}.{k}": v for k, v in value.items() if k.endswith("_s")}
        elif key.endswith("_s") and key != "total_s":
            parts[key] = value
    return parts


@pytest.mark.parametrize("method", ["mr", "clarify"])
def test_summary_says_where_the_time_went(dataset_path, tmp_path, method):
    path, _ = dataset_path
    config = resolve("smoke", {"task": "dial-turn", "method": method})
    summary = Run(config, path, tmp_path / method, progress=False).execute()
    RunDir(tmp_path / method).read_summary()  # the schema check accepts it
    cost = summary["cost"]
    parts = _cost_parts(cost)
    assert set(parts) == {"load_s", "relabel_s", "other_s", "rounds.selection_s", "rounds.teacher_s",
                          "rounds.encoder_s", "rounds.reward_s", "rounds.diagnostics_s", "rounds.checkpoints_s",
                          "policy.compile_s", "policy.updates_s", "policy.evaluation_s", "policy.checkpoints_s"}
    assert all(v >= 0 for v in parts.values()), parts
    # Every second counted once: what ran inside execute() fits in wall_time_s (rounded to 0.1 s), all of it in total_s.
    inside = sum(v for k, v in parts.items() if k not in ("load_s", "other_s"))
    assert inside <= summary["wall_time_s"] + 0.1
    assert sum(parts.values()) <= cost["total_s"] + 0.01
    assert cost["rounds"]["closed"] == 2 and not cost["resumed"]
    for section in ("load_s", "rounds.selection_s", "rounds.teacher_s", "rounds.reward_s", "relabel_s",
                    "policy.updates_s", "policy.evaluation_s"):
        assert parts[section] > 0, section
    assert parts["policy.compile_s"] == 0.0  # the smoke profile's 200 updates are not compiled (compile auto)
    assert (parts["rounds.encoder_s"] > 0) == (method == "clarify")  # mr has no encoder
