import os

import numpy as np
import pytest
import torch

os.environ.setdefault("MUJOCO_GL", "egl")
# Test models are tiny: one thread avoids OpenMP spin-waiting, which makes small ops slow on 2 busy cores.
torch.set_num_threads(1)

from clarify.data.dataset import OfflineDataset  # noqa: E402


def synthetic_dataset(task="dial-turn", episodes=4, length=500, seed=0, obs_dim=39, act_dim=4, rewards=None):
    """A small valid dataset with random states and a reward that grows along each episode's index."""
    rng = np.random.default_rng(seed)
    n = episodes * length
    obs = rng.normal(size=(n, obs_dim)).astype(np.float32)
    act = rng.uniform(-1, 1, size=(n, act_dim)).astype(np.float32)
    if rewards is None:
        rewards = (np.repeat(np.arange(episodes), length) + rng.uniform(0, 1, n)).astype(np.float32)
    timeouts = np.zeros(n, bool)
    timeouts[length - 1 :: length] = True
    success = np.zeros(n, bool)
    success[-length // 2 :] = True
    return OfflineDataset(
        task=task, observations=obs, actions=act, rewards=np.asarray(rewards, np.float32),
        terminals=np.zeros(n, bool), timeouts=timeouts, success=success, source="synthetic", quality=1.0, seed=seed,
    )


@pytest.fixture
def tiny_dataset():
    return synthetic_dataset()


def assert_same_state(a, b, where="state"):
    """Nested states equal bit for bit (tensors with torch.equal)."""
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and a.dtype == b.dtype and a.shape == b.shape, where
        assert torch.equal(a, b), f"{where}: differs by {(a - b).abs().max().item():.3g}"
    elif isinstance(a, dict):
        assert set(a) == set(b), where
        for key in a:
            assert_same_state(a[key], b[key], f"{where}.{key}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same_state(x, y, f"{where}[{i}]")
    else:
        assert a == b, where


def random_iql_batch(size: int, obs_dim: int, act_dim: int, seed: int = 0) -> torch.Tensor:
    """Random transitions packed as ``train_iql`` packs them (s' near s; a fifth of them terminal)."""
    from clarify.policy.iql import pack_transitions

    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(size, obs_dim, generator=g)
    actions = torch.rand(size, act_dim, generator=g) * 2 - 1
    rewards = torch.rand(size, generator=g)
    next_obs = obs + 0.1 * torch.randn(size, obs_dim, generator=g)
    terminals = torch.rand(size, generator=g) < 0.2  # exercise the done mask
    return pack_transitions(obs, actions, rewards, next_obs, terminals)
