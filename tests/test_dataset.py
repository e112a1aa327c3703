import json

import h5py
import numpy as np
import pytest

from clarify.cli import main
from clarify.data import OfflineDataset, SegmentIndex, load_dataset, save_dataset
from clarify.errors import ClarifyError
from conftest import synthetic_dataset


def test_round_trip(tmp_path, tiny_dataset):
    path = save_dataset(tiny_dataset, tmp_path / "d.h5")
    back = load_dataset(path)
    for key in ("observations", "actions", "rewards", "terminals", "timeouts", "success"):
        np.testing.assert_array_equal(getattr(back, key), getattr(tiny_dataset, key))
    assert back.task == "dial-turn" and back.source == "synthetic" and back.seed == 0
    assert back.n_episodes == 4 and list(back.episode_lengths) == [500] * 4
    with h5py.File(path) as f:
        assert f["observations"].dtype == np.float32 and f["timeouts"].dtype == bool
        assert set(f.attrs) >= {"task", "source", "quality", "seed", "format_version"}


def test_info_cli_json(tmp_path, tiny_dataset, capsys):
    path = save_dataset(tiny_dataset, tmp_path / "d.h5")
    assert main(["data", "info", str(path), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["transitions"] == 2000 and info["episodes"] == 4
    assert info["obs_dim"] == 39 and info["act_dim"] == 4
    assert info["r_avg"] == pytest.approx(float(tiny_dataset.rewards.mean()), rel=1e-6)
    assert info["episode_success_rate"] == pytest.approx(0.25)
    assert info["has_true_next_observations"] is False and info["has_physics_state"] is False
    returns = tiny_dataset.episode_returns()
    assert info["episode_return"]["max"] == pytest.approx(returns.max(), rel=1e-5)


def test_return_trend_reads_each_run_in_step_order():
    # 12 episodes = three runs of 4; episode k returns 10 * (k mod 4) + 100 * run: each run learns.
    episode_returns = np.array([10.0 * (k % 4) + 100.0 * (k // 4) for k in range(12)])
    rewards = np.repeat(episode_returns / 10, 10)
    data = synthetic_dataset(episodes=12, length=10, rewards=rewards)
    trend = data.return_trend()
    assert trend == {"runs": 3, "first_quarter": pytest.approx(100.0), "last_quarter": pytest.approx(130.0)}
    # 10 episodes do not divide into three runs: one run, its first and last two episodes
    one = synthetic_dataset(episodes=10, length=10, rewards=np.repeat(np.arange(10.0), 10)).return_trend()
    assert one == {"runs": 1, "first_quarter": pytest.approx(5.0), "last_quarter": pytest.approx(85.0)}


def _corrupt(path, mutate):
    with h5py.File(path, "r+") as f:
        mutate(f)


def _replace(key, value):
    def mutate(f):
        del f[key]
        f[key] = value
    return mutate


N = 2000
BIG = np.full((N, 4), 1000.0, np.float32)
CORRUPTIONS = {
    "missing key": (lambda f: f.__delitem__("actions"), "'actions': missing"),
    "wrong dtype": (_replace("rewards", np.zeros(N, np.float64)), "'rewards': dtype float64"),
    "wrong shape": (_replace("observations", np.zeros((N, 12), np.float32)), "needs \\(N, 39\\)"),
    "wrong rows": (_replace("rewards", np.zeros(N - 1, np.float32)), "has 1999 rows"),
    "nan": (_replace("observations", np.full((N, 39), np.nan, np.float32)), "non-finite"),
    "inf reward": (_replace("rewards", np.r_[np.zeros(N - 1), np.inf].astype(np.float32)), "first at row 1999"),
    "last step open": (_replace("timeouts", np.zeros(N, bool)), "does not end an episode"),
    "episode too long": (_replace("timeouts", np.r_[np.zeros(N - 1, bool), True]), "more than the horizon 500"),
    "unknown task": (lambda f: f.attrs.__setitem__("task", "reach"), "unknown task 'reach'"),
    "missing attribute": (lambda f: f.attrs.__delitem__("seed"), "attribute 'seed': missing"),
    "terminals on metaworld": (_replace("terminals", np.ones(N, bool)), "truncation only"),
    "next obs width": (_replace("next_observations", np.zeros((N, 38), np.float32)), "'next_observations'.*needs"),
    "next obs rows": (_replace("next_observations", np.zeros((N - 1, 39), np.float32)), "has 1999 rows"),
    "next obs nan": (_replace("next_observations", np.full((N, 39), np.nan, np.float32)),
                     "'next_observations'.*non-finite"),
    "next obs dtype": (_replace("next_observations", np.zeros((N, 39), np.float64)), "dtype float64"),
    "actions x1000": (_replace("actions", BIG), "'actions'.*outside the action space.*first at row 0"),
    "action just outside": (_replace("actions", np.r_[np.zeros((N - 1, 4)), [[0, 0, 1.001, 0]]].astype(np.float32)),
                            "'actions'.*1 value.*row 1999"),
    "negative action": (_replace("actions", np.full((N, 4), -1.01, np.float32)), "'actions'.*outside"),
    "qpos width": (_replace("infos/qpos", np.zeros((N, 9))), "'infos/qpos'.*nq for dial-turn needs \\(N, 10\\)"),
    "qvel width": (_replace("infos/qvel", np.zeros((N, 11))), "'infos/qvel'.*nv for dial-turn needs \\(N, 10\\)"),
    "qvel missing": (lambda f: f.__delitem__("infos/qvel"), "'infos/qvel': missing, but 'infos/qpos'"),
    "qpos nan": (_replace("infos/qpos", np.full((N, 10), np.nan)), "'infos/qpos'.*non-finite"),
    "variation 50": (_replace("infos/variation", np.full(N, 50, np.int16)), "'infos/variation'.*outside 0..49.*: 50"),
    "variation -1": (_replace("infos/variation", np.r_[np.zeros(N - 1), -1].astype(np.int16)), "row 1999: -1"),
    "seed too large": (lambda f: f.attrs.__setitem__("seed", 2**32), "attribute 'seed'"),
}


def physical_dataset(**overrides):
    """The tiny dataset with true next observations and (fake) simulator states of dial-turn's widths."""
    ds = synthetic_dataset()
    rng = np.random.default_rng(1)
    fields = dict(
        task=ds.task, observations=ds.observations, actions=ds.actions, rewards=ds.rewards, terminals=ds.terminals,
        timeouts=ds.timeouts, success=ds.success, source="synthetic", quality=1.0, seed=0,
        next_observations=rng.normal(size=ds.observations.shape).astype(np.float32),
        qpos=rng.normal(size=(N, 10)), qvel=rng.normal(size=(N, 10)), variation=np.full(N, 3, np.int16),
    )
    return OfflineDataset(**(fields | overrides))


@pytest.mark.parametrize("case", list(CORRUPTIONS))
def test_every_malformed_file_is_one_clear_error(tmp_path, case, capsys):
    mutate, message = CORRUPTIONS[case]
    path = save_dataset(physical_dataset(), tmp_path / "d.h5")
    load_dataset(path)  # valid before the corruption
    _corrupt(path, mutate)
    with pytest.raises(ClarifyError, match=message) as err:
        load_dataset(path)
    assert str(path) in str(err.value)
    assert main(["data", "info", str(path)]) == 2
    stderr = capsys.readouterr().err
    assert stderr.count("\n") == 1 and "Traceback" not in stderr


def test_truncated_and_missing_files_exit_2(tmp_path, tiny_dataset, capsys):
    path = save_dataset(tiny_dataset, tmp_path / "d.h5")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    assert main(["data", "info", str(path)]) == 2
    assert main(["data", "info", str(tmp_path / "nope.h5")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all(line.startswith("clarify: error:") for line in err)


def test_reward_free_view_has_no_rewards(tiny_dataset):
    view = tiny_dataset.view()
    assert not hasattr(view, "rewards") and not hasattr(view, "success")
    np.testing.assert_array_equal(view.next_observations[:-1][~tiny_dataset.timeouts[:-1]],
                                  tiny_dataset.observations[1:][~tiny_dataset.timeouts[:-1]])
    assert view.timesteps[499] == 499 and view.timesteps[500] == 0


def test_segments_stay_inside_episodes():
    ds = synthetic_dataset(episodes=3, length=60)
    index = SegmentIndex.of(ds, 50)
    assert len(index) == 3 * 11
    episode_of_start = index.starts // 60
    episode_of_end = (index.starts + 49) // 60
    np.testing.assert_array_equal(episode_of_start, episode_of_end)
    rng = np.random.default_rng(0)
    starts = index.sample(rng, 100)
    assert set(starts) <= set(index.starts)
    np.testing.assert_allclose(index.segment_sums(ds.rewards, starts),
                               ds.rewards[index.steps(starts)].sum(1), rtol=1e-5)
    with pytest.raises(ClarifyError, match="long enough"):
        SegmentIndex.of(ds, 61)


def test_candidate_pools_are_reproducible():
    from clarify.feedback import sample_queries

    index = SegmentIndex.of(synthetic_dataset(), 50)
    a = sample_queries(index, np.random.default_rng(5), 200)
    b = sample_queries(index, np.random.default_rng(5), 200)
    np.testing.assert_array_equal(a, b)
    assert a.shape == (200, 2) and (a[:, 0] != a[:, 1]).all()


def test_a_query_needs_two_segments():
    from clarify.feedback import sample_queries

    index = SegmentIndex.of(synthetic_dataset(episodes=1, length=50), 50)
    with pytest.raises(ClarifyError, match="at least 2 distinct segments"):
        sample_queries(index, np.random.default_rng(0), 3)


def test_true_next_observations_round_trip_and_reach_the_view(tmp_path):
    dataset = physical_dataset()
    assert dataset.next_observations_recorded
    loaded = load_dataset(save_dataset(dataset, tmp_path / "d.h5"))
    assert loaded.next_observations_recorded
    np.testing.assert_array_equal(loaded.next_observations, dataset.next_observations)
    for key in ("qpos", "qvel", "variation"):
        np.testing.assert_array_equal(getattr(loaded, key), getattr(dataset, key))
    view = loaded.view()
    ends = loaded.episode_starts + loaded.episode_lengths - 1
    # At an episode's last step s' is the stored one, not a repeat of s_T nor the next episode's s_0.
    np.testing.assert_array_equal(view.next_observations[ends], dataset.next_observations[ends])
    assert not np.array_equal(view.next_observations[ends], loaded.observations[ends])


def test_file_without_next_observations_loads_with_one_warning_line(tmp_path, tiny_dataset, caplog):
    assert not tiny_dataset.next_observations_recorded
    path = save_dataset(tiny_dataset, tmp_path / "old.h5")
    with h5py.File(path) as f:
        assert "next_observations" not in f  # a fallback is never written as if it were the env's s'
    with caplog.at_level("WARNING"):
        loaded = load_dataset(path)
    assert len(caplog.records) == 1
    message = caplog.records[0].getMessage()
    assert "\n" not in message and str(path) in message and "next_observations" in message
    view = loaded.view()
    ends = loaded.episode_starts + loaded.episode_lengths - 1
    np.testing.assert_array_equal(view.next_observations[ends], loaded.observations[ends])
    inner = np.setdiff1d(np.arange(len(loaded)), ends)
    np.testing.assert_array_equal(view.next_observations[inner], loaded.observations[inner + 1])


def test_actions_within_the_tolerance_are_accepted(tmp_path):
    actions = np.clip(synthetic_dataset().actions * 2, -1, 1)
    actions[0] = [1 + 5e-5, -1 - 5e-5, 1, -1]
    loaded = load_dataset(save_dataset(physical_dataset(actions=actions.astype(np.float32)), tmp_path / "d.h5"))
    assert loaded.actions[0, 0] > 1


def test_variation_on_a_dmc_task_is_refused(tmp_path):
    ds = synthetic_dataset(task="walker-walk", episodes=2, length=1000, obs_dim=24, act_dim=6)
    ds.variation = np.zeros(len(ds), np.int16)
    path = save_dataset(ds, tmp_path / "w.h5")
    with pytest.raises(ClarifyError, match="'infos/variation': present, but walker-walk has no task variations"):
        load_dataset(path)


def _leftovers(directory):
    return sorted(p.name for p in directory.iterdir() if p.name != "keep.h5")


@pytest.mark.parametrize("stage", ["hdf5 build", "disk write"])
def test_a_failed_save_leaves_no_temp_file_and_the_old_file_intact(tmp_path, tiny_dataset, monkeypatch, stage):
    import errno
    import os

    path = save_dataset(tiny_dataset, tmp_path / "keep.h5")
    before = path.read_bytes()

    def no_space(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    if stage == "hdf5 build":
        monkeypatch.setattr(h5py.Group, "create_dataset", no_space)
    else:
        monkeypatch.setattr(os, "fsync", no_space)
    with pytest.raises(ClarifyError) as info:
        save_dataset(physical_dataset(), path)
    assert str(path) in str(info.value) and "No space left on device" in str(info.value)
    assert "\n" not in str(info.value)
    assert _leftovers(tmp_path) == []
    assert path.read_bytes() == before


FULL_DISK_SCRIPT = """
import resource, signal, sys
sys.path.insert(0, {tests!r})
from conftest import synthetic_dataset
from clarify.data.io import save_dataset
from clarify.errors import ClarifyError
dataset = synthetic_dataset(episodes=8)
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit then fails with EFBIG, as on a full disk
resource.setrlimit(resource.RLIMIT_FSIZE, (200_000, resource.RLIM_INFINITY))
try:
    save_dataset(dataset, {path!r})
except ClarifyError as exc:
    print("refused:", exc)
"""


def test_a_full_disk_is_one_error_no_crash_no_temp_file(tmp_path):
    """h5py writing straight to a full disk fails inside HDF5's cache and segfaults at exit; the file
    is built in memory instead, so only a plain write can fail."""
    import subprocess
    import sys
    from pathlib import Path

    target = tmp_path / "out" / "d.h5"
    script = FULL_DISK_SCRIPT.format(tests=str(Path(__file__).parent), path=str(target))
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120, check=False)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.startswith(f"refused: {target}: File too large") and done.stdout.count("\n") == 1
    assert "Traceback" not in done.stderr
    assert sorted(p.name for p in target.parent.iterdir()) == []


def test_check_writable_accepts_a_new_path_and_leaves_nothing(tmp_path):
    from clarify.data.io import check_writable

    target = tmp_path / "a" / "b" / "d.h5"
    assert check_writable(target) == target
    assert target.parent.is_dir() and list(target.parent.iterdir()) == []


def _unwritable_cases(tmp_path):
    (tmp_path / "a_dir").mkdir()
    (tmp_path / "a_file").write_text("x")
    return {
        "existing directory": (tmp_path / "a_dir", "is a directory"),
        "parent is a file": (tmp_path / "a_file" / "d.h5", "a_file is not a directory"),
        "grandparent is a file": (tmp_path / "a_file" / "sub" / "d.h5", "a_file is not a directory"),
        "inside /proc": ("/proc/self/d.h5", "inside /proc"),
        "inside /sys": ("/sys/d.h5", "inside /sys"),
    }


@pytest.mark.parametrize("case", ["existing directory", "parent is a file", "grandparent is a file", "inside /proc",
                                  "inside /sys"])
def test_check_writable_refuses_unwritable_places(tmp_path, case):
    from clarify.data.io import check_writable

    target, message = _unwritable_cases(tmp_path)[case]
    with pytest.raises(ClarifyError, match=message) as info:
        check_writable(target)
    assert str(target) in str(info.value) and "\n" not in str(info.value)
    with pytest.raises(ClarifyError, match=message):
        save_dataset(synthetic_dataset(episodes=1), target)


def test_check_writable_refuses_a_directory_without_permission(tmp_path, monkeypatch):
    import os

    from clarify.data.io import check_writable

    locked = tmp_path / "locked"
    locked.mkdir()
    if os.geteuid() == 0:  # root writes anywhere: simulate what the OS says to anyone else
        def denied(*args, **kwargs):
            raise PermissionError(13, "Permission denied")

        monkeypatch.setattr(os, "open", denied)
    else:
        locked.chmod(0o500)
    with pytest.raises(ClarifyError, match="not writable \\(Permission denied\\)"):
        check_writable(locked / "d.h5")
