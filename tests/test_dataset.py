import json

import h5py
import numpy as np
import pytest

from clarify.cli import main
from clarify.data import SegmentIndex, load_dataset, save_dataset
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
    returns = tiny_dataset.episode_returns()
    assert info["episode_return"]["max"] == pytest.approx(returns.max(), rel=1e-5)


def _corrupt(path, mutate):
    with h5py.File(path, "r+") as f:
        mutate(f)


def _replace(key, value):
    def mutate(f):
        del f[key]
        f[key] = value
    return mutate


N = 2000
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
}


@pytest.mark.parametrize("case", list(CORRUPTIONS))
def test_every_malformed_file_is_one_clear_error(tmp_path, tiny_dataset, case, capsys):
    mutate, message = CORRUPTIONS[case]
    path = save_dataset(tiny_dataset, tmp_path / "d.h5")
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
