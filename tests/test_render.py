import numpy as np
import pytest

from clarify.data.render import render_segment
from clarify.data.scripted import generate_scripted
from clarify.errors import ClarifyError
from clarify.tasks.envs import make_env

from conftest import synthetic_dataset


def test_render_segment_replays_recorded_states():
    dataset = generate_scripted("dial-turn", episodes=1, seed=5, workers=1, progress=False)
    frames = render_segment(dataset, start=300, length=4, size=64)
    assert frames.shape == (4, 64, 64, 3) and frames.dtype == np.uint8
    assert frames.std() > 10
    # Replaying the state stored at step t redraws what a live env shows at step t.
    env = make_env("dial-turn", seed=dataset.seed, render_size=64)
    env.reset(options={"variation": int(dataset.variation[0])})
    for action in dataset.actions[:300]:
        env.step(action)
    live = env.render()
    env.close()
    assert np.abs(live.astype(int) - frames[0].astype(int)).mean() < 2.0


def test_render_needs_recorded_states():
    with pytest.raises(ClarifyError, match="cannot be rendered"):
        render_segment(synthetic_dataset(), 0, 10)
