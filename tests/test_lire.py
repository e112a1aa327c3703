"""LiRE replay-buffer import: the happy path and every malformed input."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest

from clarify.data import load_dataset, save_dataset
from clarify.data.lire import import_lire, lire_filename
from clarify.errors import ClarifyError
from clarify.tasks import get_task


def make_buffer(rng: np.random.Generator, n: int, obs_dim: int, act_dim: int) -> dict[str, np.ndarray]:
    observations = rng.normal(size=(n + 1, obs_dim)).astype(np.float32)
    return {
        "observations": observations[:-1],
        "actions": rng.uniform(-1, 1, (n, act_dim)).astype(np.float32),
        "next_observations": observations[1:],
        "rewards": rng.uniform(0, 10, (n, 1)).astype(np.float32),
        "dones": np.zeros((n, 1), np.float32),
    }


def write_lire_dir(directory: Path, task: str, n: int, overrides: dict[int, dict] | None = None) -> list[dict]:
    """Write the three seed files of ``task`` with ``n`` transitions each (``overrides[seed]`` replaces
    fields of that seed's buffer); returns the buffers."""
    spec = get_task(task)
    rng = np.random.default_rng(0)
    overrides = overrides or {}
    directory.mkdir(parents=True, exist_ok=True)
    buffers = []
    for lire_seed in range(3):
        buffer = make_buffer(rng, n, spec.obs_dim, spec.act_dim)
        buffer.update(overrides.get(lire_seed, {}))
        with open(directory / lire_filename(lire_seed), "wb") as f:
            pickle.dump(buffer, f)
        buffers.append(buffer)
    return buffers


def test_import_keeps_first_quality_transitions_of_each_seed_in_order(tmp_path):
    buffers = write_lire_dir(tmp_path, "dial-turn", n=1_500)
    dataset = import_lire(tmp_path, "dial-turn", quality=0.01)  # 1,000 per seed = 2 episodes

    assert len(dataset) == 3_000
    assert dataset.n_episodes == 6
    assert (dataset.episode_lengths == 500).all()
    for k, buffer in enumerate(buffers):
        rows = slice(k * 1_000, (k + 1) * 1_000)
        np.testing.assert_array_equal(dataset.observations[rows], buffer["observations"][:1_000])
        np.testing.assert_array_equal(dataset.actions[rows], buffer["actions"][:1_000])
        np.testing.assert_array_equal(dataset.rewards[rows], buffer["rewards"][:1_000, 0])
    assert dataset.observations.dtype == np.float32 and dataset.observations.shape == (3_000, 39)
    assert dataset.actions.dtype == np.float32 and dataset.actions.shape == (3_000, 4)
    assert dataset.rewards.dtype == np.float32 and dataset.rewards.shape == (3_000,)
    assert np.flatnonzero(dataset.timeouts).tolist() == [499, 999, 1499, 1999, 2499, 2999]
    assert not dataset.terminals.any()
    assert dataset.success is None
    assert dataset.source == "lire" and dataset.quality == 0.01 and dataset.task == "dial-turn"


def test_import_round_trips_through_dataset_file(tmp_path):
    write_lire_dir(tmp_path / "lire", "hammer", n=1_000)
    dataset = import_lire(tmp_path / "lire", "hammer-v3", quality=0.01)
    loaded = load_dataset(save_dataset(dataset, tmp_path / "hammer.h5"))
    for key in ("observations", "actions", "rewards", "terminals", "timeouts"):
        np.testing.assert_array_equal(getattr(loaded, key), getattr(dataset, key))
    assert loaded.success is None and loaded.source == "lire" and loaded.quality == 0.01


def test_default_quality_and_dmc_horizon(tmp_path):
    # walker-walk's paper quality 1.0 keeps 100,000 transitions per seed = 100 episodes of 1,000.
    write_lire_dir(tmp_path, "walker-walk", n=100_000)
    dataset = import_lire(tmp_path, "walker-walk")
    assert dataset.quality == get_task("walker-walk").paper_quality
    assert len(dataset) == 300_000 and dataset.observations.shape[1] == 24
    assert (dataset.episode_lengths == 1_000).all()


def test_rewards_and_dones_may_be_flat(tmp_path):
    rng = np.random.default_rng(3)
    flat = {
        k: {"rewards": rng.uniform(size=1_000).astype(np.float32), "dones": np.zeros(1_000, bool)} for k in range(3)
    }
    write_lire_dir(tmp_path, "drawer-open", n=1_000, overrides=flat)
    dataset = import_lire(tmp_path, "drawer-open", quality=0.01)
    np.testing.assert_array_equal(dataset.rewards[:1_000], flat[0]["rewards"])


def assert_error(match_parts: list[str], *args, **kwargs) -> str:
    with pytest.raises(ClarifyError) as info:
        import_lire(*args, **kwargs)
    message = str(info.value)
    assert "\n" not in message
    for part in match_parts:
        assert part in message, f"{part!r} not in {message!r}"
    return message


def test_missing_directory(tmp_path):
    assert_error([str(tmp_path / "nowhere")], tmp_path / "nowhere", "dial-turn", quality=0.01)


def test_missing_seed_file(tmp_path):
    write_lire_dir(tmp_path, "dial-turn", n=1_000)
    (tmp_path / lire_filename(1)).unlink()
    assert_error([lire_filename(1), "missing"], tmp_path, "dial-turn", quality=0.01)


@pytest.mark.parametrize("key", ["observations", "actions", "next_observations", "rewards", "dones"])
def test_missing_key(tmp_path, key):
    write_lire_dir(tmp_path, "dial-turn", n=1_000)
    path = tmp_path / lire_filename(2)
    with open(path, "rb") as f:
        buffer = pickle.load(f)
    del buffer[key]
    with open(path, "wb") as f:
        pickle.dump(buffer, f)
    assert_error([str(path), f"'{key}'", "missing"], tmp_path, "dial-turn", quality=0.01)


@pytest.mark.parametrize(
    "key, bad_shape",
    [
        ("observations", (1_000, 24)),  # a walker buffer handed in as dial-turn
        ("next_observations", (1_000, 40)),
        ("actions", (1_000, 6)),
        ("actions", (1_000,)),
        ("rewards", (1_000, 2)),
        ("observations", (1_000, 39, 1)),
    ],
)
def test_wrong_shape(tmp_path, key, bad_shape):
    write_lire_dir(tmp_path, "dial-turn", n=1_000, overrides={1: {key: np.zeros(bad_shape, np.float32)}})
    assert_error([lire_filename(1), f"'{key}'", "shape"], tmp_path, "dial-turn", quality=0.01)


def test_buffer_shorter_than_quality(tmp_path):
    write_lire_dir(tmp_path, "dial-turn", n=1_000)
    assert_error([lire_filename(0), "'observations'", "1,000", "1,500"], tmp_path, "dial-turn", quality=0.015)


def test_fields_of_different_lengths(tmp_path):
    short = {"rewards": np.zeros((500, 1), np.float32)}
    write_lire_dir(tmp_path, "dial-turn", n=1_000, overrides={0: short})
    assert_error([lire_filename(0), "'rewards'"], tmp_path, "dial-turn", quality=0.01)


@pytest.mark.parametrize("task, quality", [("dial-turn", 0.0123), ("walker-walk", 0.005), ("dial-turn", 0.0)])
def test_quality_not_whole_episodes(tmp_path, task, quality):
    write_lire_dir(tmp_path, task, n=1_000)
    assert_error(["quality"], tmp_path, task, quality=quality)


def test_unreadable_pickle(tmp_path):
    write_lire_dir(tmp_path, "dial-turn", n=1_000)
    (tmp_path / lire_filename(1)).write_bytes(b"\x80\x04 this is not a pickle")
    assert_error([lire_filename(1), "not a readable pickle"], tmp_path, "dial-turn", quality=0.01)


def test_truncated_pickle(tmp_path):
    write_lire_dir(tmp_path, "dial-turn", n=1_000)
    path = tmp_path / lire_filename(0)
    path.write_bytes(path.read_bytes()[:5_000])
    assert_error([lire_filename(0), "not a readable pickle"], tmp_path, "dial-turn", quality=0.01)


def test_pickle_not_a_dict(tmp_path):
    write_lire_dir(tmp_path, "dial-turn", n=1_000)
    with open(tmp_path / lire_filename(2), "wb") as f:
        pickle.dump([np.zeros(3)], f)
    assert_error([lire_filename(2), "dict"], tmp_path, "dial-turn", quality=0.01)


class NotNumpy:
    """Anything beyond numpy arrays in a pickle is refused (unpickling can run code)."""


def test_pickle_with_foreign_objects_is_refused(tmp_path):
    write_lire_dir(tmp_path, "dial-turn", n=1_000, overrides={0: {"extra": NotNumpy()}})
    assert_error([lire_filename(0), "NotNumpy"], tmp_path, "dial-turn", quality=0.01)


def test_non_finite_values(tmp_path):
    observations = np.zeros((1_000, 39), np.float32)
    observations[123, 4] = np.nan
    write_lire_dir(tmp_path, "dial-turn", n=1_000, overrides={1: {"observations": observations}})
    assert_error([lire_filename(1), "'observations'", "row 123"], tmp_path, "dial-turn", quality=0.01)


def test_unknown_task(tmp_path):
    assert_error(["unknown task"], tmp_path, "no-such-task", quality=0.01)


def test_true_next_observations_are_kept(tmp_path):
    buffers = write_lire_dir(tmp_path / "lire", "dial-turn", n=1_000)
    for buffer in buffers:  # make s' at episode ends differ from any observation in the file
        buffer_next = buffer["next_observations"]
        buffer_next[499::500] += 100.0
    for seed, buffer in enumerate(buffers):
        with open(tmp_path / "lire" / lire_filename(seed), "wb") as f:
            pickle.dump(buffer, f)
    dataset = import_lire(tmp_path / "lire", "dial-turn", quality=0.01)
    assert dataset.next_observations_recorded
    expected = np.concatenate([b["next_observations"][:1_000] for b in buffers])
    np.testing.assert_array_equal(dataset.next_observations, expected)
    loaded = load_dataset(save_dataset(dataset, tmp_path / "d.h5"))
    ends = loaded.episode_starts + loaded.episode_lengths - 1
    np.testing.assert_array_equal(loaded.view().next_observations[ends], expected[ends])
    assert (loaded.view().next_observations[ends] > 50).all()


def test_actions_outside_the_action_space_are_refused(tmp_path):
    actions = np.random.default_rng(0).uniform(-1, 1, (1_000, 4)).astype(np.float32) * 1000
    write_lire_dir(tmp_path, "dial-turn", n=1_000, overrides={2: {"actions": actions}})
    assert_error([lire_filename(2), "'actions'", "outside the action space"], tmp_path, "dial-turn", quality=0.01)


class RunsCodeOnLoad:
    """A pickle whose loading calls ``function(*args)``: what a hostile LiRE file would hold."""

    def __init__(self, function, *args):
        self.function, self.args = function, args

    def __reduce__(self):
        return self.function, self.args


def _hostile_functions(marker):
    import os

    from numpy.testing._private.utils import runstring

    return {
        "numpy runstring": (runstring, (f"open({str(marker)!r}, 'w').write('owned')", {}),
                            "numpy.testing._private.utils.runstring"),
        "os.system": (os.system, (f"touch {marker}",), "posix.system"),
        "builtins.eval": (eval, (f"open({str(marker)!r}, 'w')",), "builtins.eval"),
        "numpy.load": (np.load, (str(marker),), "numpy.load"),
    }


@pytest.mark.parametrize("case", ["numpy runstring", "os.system", "builtins.eval", "numpy.load"])
@pytest.mark.parametrize("where", ["top level", "inside the dict"])
def test_a_pickle_that_would_run_code_is_refused_and_runs_nothing(tmp_path, case, where):
    marker = tmp_path / "owned"
    function, args, global_name = _hostile_functions(marker)[case]
    write_lire_dir(tmp_path / "lire", "dial-turn", n=1_000)
    path = tmp_path / "lire" / lire_filename(1)
    with open(path, "rb") as f:
        buffer = pickle.load(f)
    payload = RunsCodeOnLoad(function, *args)
    with open(path, "wb") as f:
        pickle.dump(payload if where == "top level" else buffer | {"extra": payload}, f)
    message = assert_error([str(path), "refusing to load", global_name], tmp_path / "lire", "dial-turn", quality=0.01)
    assert "not a readable pickle" not in message
    assert not marker.exists()


@pytest.mark.parametrize("protocol", [2, 3, 4, 5])
def test_every_pickle_protocol_of_plain_arrays_loads(tmp_path, protocol):
    buffers = write_lire_dir(tmp_path, "dial-turn", n=1_000)
    for seed, buffer in enumerate(buffers):
        with open(tmp_path / lire_filename(seed), "wb") as f:
            pickle.dump(buffer, f, protocol=protocol)
    dataset = import_lire(tmp_path, "dial-turn", quality=0.01)
    np.testing.assert_array_equal(dataset.actions[:1_000], buffers[0]["actions"])


def test_numpy_1_module_names_load(tmp_path):
    """Pickles written by numpy 1 name ``numpy.core.multiarray._reconstruct`` (numpy 2: ``numpy._core``)."""
    buffers = write_lire_dir(tmp_path, "dial-turn", n=1_000)
    for seed, buffer in enumerate(buffers):
        data = pickle.dumps(buffer, protocol=2).replace(b"numpy._core.multiarray", b"numpy.core.multiarray")
        assert b"numpy.core.multiarray\n_reconstruct" in data
        (tmp_path / lire_filename(seed)).write_bytes(data)
    dataset = import_lire(tmp_path, "dial-turn", quality=0.01)
    np.testing.assert_array_equal(dataset.observations[:1_000], buffers[0]["observations"])
