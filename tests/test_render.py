import numpy as np
import pytest

import clarify.data.render as render_module
from clarify.data import OfflineDataset
from clarify.data.render import render_segment, write_render
from clarify.data.scripted import generate_scripted
from clarify.errors import ClarifyError
from clarify.tasks.envs import make_env
from conftest import synthetic_dataset


@pytest.fixture(scope="module")
def recorded():
    return generate_scripted("dial-turn", episodes=1, seed=5, workers=1, progress=False)


def test_render_segment_replays_recorded_states(recorded):
    frames = render_segment(recorded, start=300, length=4, size=64)
    assert frames.shape == (4, 64, 64, 3) and frames.dtype == np.uint8
    assert frames.std() > 10
    # Replaying the state stored at step t redraws what a live env shows at step t.
    env = make_env("dial-turn", seed=recorded.seed, render_size=64)
    env.reset(options={"variation": int(recorded.variation[0])})
    for action in recorded.actions[:300]:
        env.step(action)
    live = env.render()
    env.close()
    assert np.abs(live.astype(int) - frames[0].astype(int)).mean() < 2.0


def test_render_needs_recorded_states(tmp_path):
    with pytest.raises(ClarifyError, match="cannot be rendered"):
        render_segment(synthetic_dataset(), 0, 10)
    with pytest.raises(ClarifyError, match="cannot be rendered"):
        write_render(synthetic_dataset(), 0, 10, tmp_path / "x.png")


def _with_fake_states(episodes=2, length=500) -> OfflineDataset:
    ds = synthetic_dataset(episodes=episodes, length=length)
    n = len(ds)
    ds.qpos, ds.qvel, ds.variation = np.zeros((n, 10)), np.zeros((n, 10)), np.zeros(n, np.int16)
    return ds


BAD_REQUESTS = {
    # name: (start, length, out name, size, tiles, fps, message)
    "start negative": (-1, 10, "x.png", 64, 8, 33, "segment start -1 lies outside the dataset"),
    "start past the end": (1000, 10, "x.png", 64, 8, 33, "segment start 1000 lies outside"),
    "runs past the dataset": (980, 50, "x.png", 64, 8, 33, "crosses the dataset's end at row 1000: at most 20 steps"),
    "crosses an episode end": (480, 50, "x.mp4", 64, 8, 33, "crosses the end of episode 0 at row 500"),
    "length 0": (0, 0, "x.png", 64, 8, 33, "length must be >= 1"),
    "tiles 0": (0, 10, "x.png", 64, 0, 33, "tiles must be >= 1"),
    "size 0": (0, 10, "x.png", 0, 8, 33, "frame size must be in \\[16, 480\\]"),
    "size too large": (0, 10, "x.png", 4096, 8, 33, "frame size must be in"),
    "fps 0": (0, 10, "x.gif", 64, 8, 0, "fps must be >= 1"),
    "unknown extension": (0, 10, "x.avi", 64, 8, 33, "unknown output format '.avi'"),
    "no extension": (0, 10, "x", 64, 8, 33, "unknown output format"),
}


@pytest.mark.parametrize("case", list(BAD_REQUESTS))
def test_bad_render_requests_are_refused_before_rendering(tmp_path, monkeypatch, case):
    start, length, name, size, tiles, fps, message = BAD_REQUESTS[case]

    def must_not_render(*args, **kwargs):
        raise AssertionError("rendered before validating")

    monkeypatch.setattr(render_module, "render_states", must_not_render)
    with pytest.raises(ClarifyError, match=message) as info:
        write_render(_with_fake_states(), start, length, tmp_path / name, size=size, tiles=tiles, fps=fps)
    assert "\n" not in str(info.value)
    assert list(tmp_path.iterdir()) == []


def test_a_segment_ending_exactly_at_an_episode_end_is_fine(tmp_path, monkeypatch):
    rendered = []

    def fake_render(task, qpos, qvel, variation, size, seed):
        rendered.append(len(qpos))
        return np.zeros((len(qpos), size, size, 3), np.uint8)

    monkeypatch.setattr(render_module, "render_states", fake_render)
    assert write_render(_with_fake_states(), 450, 50, tmp_path / "x.png", size=16, tiles=8) == 8
    assert rendered == [8]  # a PNG strip renders only its tiles


def _read_video(path):
    import imageio.v2 as imageio

    reader = imageio.get_reader(path)
    try:
        return reader.get_meta_data(), np.stack(list(iter(reader)))  # list(reader) asks len(): inf frames
    finally:
        reader.close()


@pytest.mark.parametrize("size", [64, 33])
def test_mp4_is_h264_yuv420p_with_every_frame(tmp_path, recorded, size):
    out = tmp_path / "clip.mp4"
    assert write_render(recorded, 100, 5, out, size=size, fps=10) == 5
    meta, frames = _read_video(out)
    assert meta["codec"] == "h264" and meta["pix_fmt"].startswith("yuv420p") and meta["fps"] == 10
    even = size + size % 2
    assert frames.shape == (5, even, even, 3)
    expected = render_segment(recorded, 100, 5, size=size)
    assert np.abs(frames[:, :size, :size].astype(int) - expected.astype(int)).mean() < 8  # lossy, but the same picture
    assert sorted(p.name for p in tmp_path.iterdir()) == ["clip.mp4"]


def test_png_strip_and_gif(tmp_path, recorded):
    import imageio.v2 as imageio

    assert write_render(recorded, 0, 50, tmp_path / "strip.png", size=32, tiles=4) == 4
    strip = imageio.imread(tmp_path / "strip.png")
    assert strip.shape == (32, 4 * 32, 3)
    assert write_render(recorded, 0, 3, tmp_path / "short.png", size=32, tiles=8) == 3  # never more tiles than steps
    assert write_render(recorded, 10, 6, tmp_path / "clip.gif", size=32, fps=20) == 6
    assert len(imageio.mimread(tmp_path / "clip.gif")) == 6
    assert sorted(p.name for p in tmp_path.iterdir()) == ["clip.gif", "short.png", "strip.png"]


def test_a_failed_write_leaves_no_file(tmp_path, recorded, monkeypatch):
    import errno

    import imageio.v2 as imageio

    def no_space(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(imageio, "mimwrite", no_space)
    out = tmp_path / "clip.mp4"
    with pytest.raises(ClarifyError, match="clip.mp4: No space left on device"):
        write_render(recorded, 0, 3, out, size=16)
    assert list(tmp_path.iterdir()) == []


def test_a_dataset_renderer_makes_one_env_on_one_thread_and_draws_what_a_fresh_env_draws(tmp_path, recorded,
                                                                                         monkeypatch):
    import threading

    import clarify.tasks.render as task_render
    from clarify.label_app.videos import DatasetRenderer

    made: list[str] = []

    def counted_make_env(*args, **kwargs):
        made.append(threading.current_thread().name)
        return make_env(*args, **kwargs)

    monkeypatch.setattr(task_render, "make_env", counted_make_env)
    starts = (0, 120, 300)
    renderer = DatasetRenderer(recorded, segment_length=4, size=64)
    callers = [threading.Thread(target=renderer, args=(s, tmp_path / f"{s}.mp4")) for s in starts]
    for caller in callers:  # each video asked for from another thread, as the label app's workers do
        caller.start()
        caller.join()
    renderer.close()
    assert len(made) == 1 and made[0].startswith("clarify-render")
    for s in starts:  # the reused env (reset to each segment's variation) draws what a fresh one draws
        fresh = render_segment(recorded, s, 4, size=64)
        _, decoded = _read_video(tmp_path / f"{s}.mp4")
        assert decoded.shape == fresh.shape
        assert np.abs(decoded.astype(int) - fresh.astype(int)).mean() < 8  # lossy, but the same picture
    assert len(made) == 1 + len(starts)  # render_segment made its own envs


def test_a_renderer_of_another_size_is_refused(tmp_path, recorded):
    from clarify.tasks.render import StateRenderer

    with pytest.raises(ValueError, match="at 64 px, seed 5, cannot render dial-turn at 32 px"):
        write_render(recorded, 0, 4, tmp_path / "x.png", size=32, renderer=StateRenderer("dial-turn", 64, 5))
