import json

import mujoco
import numpy as np
import pytest

from clarify.cli import main
from clarify.errors import ClarifyError
from clarify.tasks import TASKS, get_task
from clarify.tasks.envs import make_env

PAPER_QUALITY = {  # the paper's Table 7 (CLARIFY column)
    "box-close": 9.0, "dial-turn": 3.5, "drawer-open": 1.0, "hammer": 5.0, "handle-pull-side": 2.5,
    "peg-insert-side": 5.0, "sweep-into": 1.5, "cheetah-run": 6.0, "walker-walk": 1.0,
}


def test_registry_matches_paper_tables():
    assert set(TASKS) == set(PAPER_QUALITY)
    for name, spec in TASKS.items():
        assert spec.paper_quality == PAPER_QUALITY[name]
        assert spec.paper_feedback == {"cheetah-run": 500, "walker-walk": 200}.get(name, 1000)
        assert spec.metric == ("return" if spec.suite == "dmc" else "success_rate")
    assert get_task("dial-turn-v3") is TASKS["dial-turn"]
    with pytest.raises(ClarifyError, match="unknown task"):
        get_task("reach")


def test_tasks_json(capsys):
    assert main(["tasks", "--json"]) == 0
    payload = json.loads(capsys.readouterr().out)
    rows = {r["name"]: r for r in payload["tasks"]}
    assert rows["walker-walk"]["obs_dim"] == 24 and rows["walker-walk"]["horizon"] == 1000
    assert set(rows["dial-turn"]) >= {"name", "suite", "env_id", "obs_dim", "act_dim", "horizon", "metric",
                                      "paper_quality", "paper_feedback"}


@pytest.mark.parametrize("name", list(TASKS))
def test_env_dims_and_seeding(name):
    spec = get_task(name)
    env = make_env(name, seed=3)
    try:
        obs, _ = env.reset(seed=11)
        assert obs.shape == (spec.obs_dim,) and obs.dtype == np.float32
        again, _ = env.reset(seed=11)
        np.testing.assert_array_equal(obs, again)
        action = np.full(spec.act_dim, 0.3, np.float32)
        next_obs, reward, terminated, truncated, info = env.step(action)
        assert np.isfinite(reward) and not terminated and not truncated
        assert ("success" in info) == (spec.suite == "metaworld")
        qpos, qvel = env.physics_state()
        assert (len(qpos), len(qvel)) == (spec.nq, spec.nv)  # the registry's constants, checked at load time
    finally:
        env.close()


@pytest.mark.parametrize("seed", [-1, 2**32, 2**40, 0.5])
def test_seeds_outside_32_bits_are_refused(seed):
    with pytest.raises(ClarifyError, match=r"seed must be an integer in \[0, 2\*\*32\)"):
        make_env("dial-turn", seed=seed)


def test_fresh_metaworld_goals_are_seeded_and_not_the_fixed_variations():
    import pickle

    fresh = make_env("box-close", seed=0, goals="fresh")  # box-close resamples invalid goals: must terminate
    fixed = make_env("box-close", seed=0, goals="fixed")
    try:
        variations = np.array([pickle.loads(task.data)["rand_vec"] for task in fresh._variations])
        goals = np.array([fresh.reset(seed=s)[1]["goal"] for s in range(20)])
        again = np.array([fresh.reset(seed=s)[1]["goal"] for s in range(20)])
        np.testing.assert_array_equal(goals, again)  # a function of the reset seed
        assert len(np.unique(goals, axis=0)) == 20
        distance_to_fixed = np.abs(goals[:, None] - variations[None]).sum(-1).min(1)
        assert (distance_to_fixed > 1e-6).all()
        obs, info = fresh.reset(seed=3)
        np.testing.assert_allclose(obs[-3:], info["goal"][-3:], atol=1e-6)  # the goal is what the policy sees
        fixed_goals = np.array([fixed.reset(seed=s)[1]["goal"] for s in range(20)])
        assert (np.abs(fixed_goals[:, None] - variations[None]).sum(-1).min(1) == 0).all()
        # an explicit variation still works in the fresh setting
        _, info = fresh.reset(options={"variation": 7})
        assert info["variation"] == 7 and np.array_equal(info["goal"], variations[7])
    finally:
        fresh.close()
        fixed.close()


def test_metaworld_goal_observable_and_variations_differ():
    env = make_env("dial-turn", seed=0)
    goals = {tuple(env.reset(options={"variation": k})[0][-3:].round(4)) for k in range(5)}
    env.close()
    assert len(goals) > 1  # the goal is in the observation and differs across variations


def _expected_row(model, data, camera, body_name, size):
    """Where a body should appear (row) in an upright image: world-up must point image-up."""
    body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, body_name)
    point = data.xpos[body]
    rot = data.cam_xmat[camera].reshape(3, 3)
    local = rot.T @ (point - data.cam_xpos[camera])
    focal = (size / 2) / np.tan(np.deg2rad(model.cam_fovy[camera]) / 2)
    row = size / 2 - focal * local[1] / -local[2]
    camera_up_points_down = rot[2, 1] < 0  # camera y axis in world z
    return (size - row if camera_up_points_down else row), body


def test_a_rendering_metaworld_env_draws_its_shadows_at_1024_px_as_the_model_does_at_4096():
    from clarify.tasks.envs import SHADOW_MAP_SIZE

    frames = {}
    for shadow in (None, 4096):
        env = make_env("hammer", seed=0, render_size=160)
        try:
            model, _, _ = env.mujoco()
            if shadow is not None:  # the model's own map size, before the first render makes the GL context
                model.vis.quality.shadowsize = shadow
            frames[shadow] = (model.vis.quality.shadowsize, env.reset(seed=0) and env.render().astype(int))
        finally:
            env.close()
    assert frames[None][0] == SHADOW_MAP_SIZE == 1024 and frames[4096][0] == 4096
    difference = np.abs(frames[None][1] - frames[4096][1])
    assert 0 < difference.mean() < 0.5  # a different shadow map, the same picture


@pytest.mark.parametrize("name,body", [("dial-turn", "right_l4"), ("hammer", "right_l4"), ("walker-walk", "torso")])
def test_rendered_frame_is_not_blank_and_upright(name, body):
    size = 96
    env = make_env(name, seed=0, render_size=size)
    try:
        env.reset(seed=0)
        frame = env.render()
        assert frame.shape == (size, size, 3) and frame.dtype == np.uint8
        assert frame.std() > 10  # not blank
        model, data, camera = env.mujoco()
        expected, body_id = _expected_row(model, data, camera, body, size)
        geoms = np.flatnonzero(model.geom_bodyid == body_id)
        model.geom_rgba[geoms] = [0.0, 1.0, 0.0, 1.0]
        model.geom_matid[geoms] = -1  # a material would override the colour
        marked = env.render().astype(int)
    finally:
        env.close()
    green = (marked[..., 1] > 120) & (marked[..., 0] < 90) & (marked[..., 2] < 90)
    assert green.sum() > 5, "marked body not visible"
    observed = np.argwhere(green)[:, 0].mean()
    assert abs(observed - expected) < size / 5, (observed, expected)
    assert abs(observed - (size - expected)) > abs(observed - expected)


def test_feedback_zero_is_the_papers_budget_of_the_task():
    from clarify.errors import ClarifyError
    from clarify.tasks import feedback_budget, get_task

    assert feedback_budget("hammer", 0) == get_task("hammer").paper_feedback
    assert feedback_budget("hammer", 70) == 70
    with pytest.raises(ClarifyError, match="unknown task 'reach'"):
        feedback_budget("reach", 0)
