"""End to end in headless Chromium: a person labels a CLARIFY run through the real page (issue 12).

The server runs as its own process on loopback over a small scripted dial-turn dataset with
recorded simulator states, so the videos are real H.264 renders that Chromium must decode. The test
answers a full batch with keys and clicks (and one undo), sees the model retrain and the next batch
arrive, kills the server with SIGKILL mid-batch, restarts it, finishes the run, and then finds
every answer in the database and in the exported labels.npz bound to the pair that was on screen.
It saves the README's screenshots (docs/images/label-*.png) at each state.
"""

import json
import os
import re
import signal
import socket
import sqlite3
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from clarify.data import save_dataset
from clarify.data.scripted import generate_scripted
from clarify.label_app import export
from clarify.label_app.store import LabelStore

pytestmark = pytest.mark.slow

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]
IMAGES = Path(__file__).resolve().parents[1] / "docs" / "images"
# Six 6-step segments per batch of three: each video renders in seconds on a CPU. The page shows its
# "retraining" state as soon as a batch is sent (the server sets it before it starts to train), so the
# encoder needs only a few hundred steps for the state to be on screen when the screenshot is taken.
RUN = {"task": "dial-turn", "method": "clarify", "feedback": 6, "query_batch": 3, "segment_length": 6,
       "heldout_pairs": 50, "heldout_segments": 50,
       "encoder": {"n_init_steps": 300, "n_emb_steps": 100}}
SERVER = """
import sys, json
from clarify.configs import resolve
from clarify.label_app import serve
run, dataset, port = sys.argv[1], sys.argv[2], int(sys.argv[3])
serve(run, "127.0.0.1", port, config=resolve("smoke", json.loads(sys.argv[4])), dataset=dataset,
      profile="smoke", video_size=192)
"""


@pytest.fixture(scope="module")
def playwright_api():
    sync_api = pytest.importorskip("playwright.sync_api", reason="pip install playwright (the test extra)")
    if not Path(CHROMIUM).exists():
        pytest.skip("Debian's chromium is not installed (make test installs it)")
    return sync_api


@pytest.fixture(scope="module")
def recorded_dataset(tmp_path_factory):
    ds = generate_scripted("dial-turn", episodes=2, seed=7, workers=1, progress=False)
    return save_dataset(ds, tmp_path_factory.mktemp("data") / "dial-turn.h5")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    def __init__(self, run_dir: Path, dataset: Path, port: int, log: Path):
        self.args = [sys.executable, "-c", SERVER, str(run_dir), str(dataset), str(port), json.dumps(RUN)]
        self.port, self.log = port, log
        self.process: subprocess.Popen | None = None

    def start(self) -> None:
        env = {**os.environ, "MUJOCO_GL": "egl", "OMP_NUM_THREADS": "1"}
        with open(self.log, "a") as log:
            self.process = subprocess.Popen(self.args, stdout=log, stderr=subprocess.STDOUT, env=env)
        deadline = time.time() + 180
        while time.time() < deadline:
            assert self.process.poll() is None, self.log.read_text()
            try:
                urllib.request.urlopen(f"http://127.0.0.1:{self.port}/api/state?labeler=probe", timeout=2).read()
                return
            except OSError:
                time.sleep(0.3)
        raise AssertionError("the server did not come up:\n" + self.log.read_text())

    def kill(self) -> None:
        assert self.process is not None
        self.process.send_signal(signal.SIGKILL)
        self.process.wait(30)

    def stop(self) -> None:
        if self.process is not None and self.process.poll() is None:
            self.process.send_signal(signal.SIGINT)
            try:
                self.process.wait(30)
            except subprocess.TimeoutExpired:
                self.kill()


def shown_pair(page) -> tuple[int, int, int]:
    """(query id, left start, right start) of the videos on screen, read from the page itself."""
    query = int(page.get_attribute("body", "data-shown-query"))
    left = int(re.search(r"/videos/(\d+)\.mp4", page.get_attribute("#left", "src")).group(1))
    right = int(re.search(r"/videos/(\d+)\.mp4", page.get_attribute("#right", "src")).group(1))
    return query, left, right


def wait_for_query(page, not_query: int | None = None, timeout: float = 240_000) -> tuple[int, int, int]:
    """Wait until both videos of a query (other than ``not_query``) have loaded and can play."""
    page.wait_for_function(
        """(previous) => {
            const id = document.body.dataset.shownQuery;
            return id && id !== String(previous);
        }""", arg=-1 if not_query is None else not_query, timeout=timeout)
    return shown_pair(page)


def test_a_person_labels_a_run_in_chromium_across_a_server_kill(playwright_api, recorded_dataset, tmp_path):
    run_dir = tmp_path / "run"
    server = Server(run_dir, recorded_dataset, free_port(), tmp_path / "server.log")
    IMAGES.mkdir(parents=True, exist_ok=True)
    answered: list[tuple[int, int, int, str]] = []  # (query, left start, right start, answer) as displayed
    server.start()
    try:
        with playwright_api.sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            page = browser.new_page(viewport={"width": 1180, "height": 860})
            page.goto(f"http://127.0.0.1:{server.port}/?labeler=ann")

            # Batch 1: a key, an undo, a key, a click, the space bar; then Enter sends it.
            first = wait_for_query(page)
            decoded = page.evaluate("[...document.querySelectorAll('video')].map(v => [v.readyState, v.videoWidth])")
            assert all(state >= 2 and width > 0 for state, width in decoded), decoded  # Chromium decoded the H.264
            page.screenshot(path=str(IMAGES / "label-first-query.png"))
            page.keyboard.press("ArrowRight")
            second = wait_for_query(page, first[0])
            page.keyboard.press("Backspace")  # undo: the first query comes back
            assert wait_for_query(page, second[0]) == first
            page.keyboard.press("1")
            answered.append((*first, "left"))
            assert wait_for_query(page, first[0]) == second
            page.screenshot(path=str(IMAGES / "label-mid-batch.png"))
            page.click("#btn-right")
            answered.append((*second, "right"))
            third = wait_for_query(page, second[0])
            page.keyboard.press(" ")
            answered.append((*third, "cant_tell"))
            page.wait_for_selector("#btn-submit:not([hidden])")
            batch1 = page.get_attribute("body", "data-batch")
            page.keyboard.press("Enter")
            page.wait_for_selector('body[data-phase="training"]', timeout=60_000)
            page.screenshot(path=str(IMAGES / "label-retraining.png"))

            # The next batch arrives once the model has retrained and its videos are rendered.
            fourth = wait_for_query(page, third[0])
            batch2 = page.get_attribute("body", "data-batch")
            assert batch2 != batch1
            page.keyboard.press("2")
            answered.append((*fourth, "right"))
            fifth = wait_for_query(page, fourth[0])

            # Killed mid-batch, restarted: the same batch, without the query already answered.
            server.kill()
            server.start()
            page.reload()
            assert wait_for_query(page) == fifth and page.get_attribute("body", "data-batch") == batch2
            page.keyboard.press("3")
            answered.append((*fifth, "cant_tell"))
            sixth = wait_for_query(page, fifth[0])
            page.click("#btn-left")
            answered.append((*sixth, "left"))
            page.click("#btn-submit")
            page.wait_for_selector('body[data-phase="finished"]', timeout=240_000)
            assert "clarify label train" in page.inner_text("#done")
            page.screenshot(path=str(IMAGES / "label-finished.png"))
            browser.close()
    finally:
        server.stop()

    # Every answer is in the database, for the pair that was on screen, and the undone one is kept as undone.
    db = sqlite3.connect(run_dir / LabelStore.FILE)
    rows = db.execute("SELECT query, start0, start1, answer, labeler, seconds, undone_at FROM answers ORDER BY id")
    rows = rows.fetchall()
    db.close()
    live = [r[:4] for r in rows if r[6] is None]
    assert live == answered
    assert [r[:4] for r in rows if r[6] is not None] == [(*first, "right")]
    assert all(r[4] == "ann" and r[5] is not None and r[5] >= 0 for r in rows)
    # And in the exported labels.npz (the run contract), in order, with the rounds of their batches.
    with np.load(export(run_dir)) as f:
        np.testing.assert_array_equal(np.stack([f["start0"], f["start1"]], 1), [a[1:3] for a in answered])
        np.testing.assert_array_equal(f["label"], [{"left": 0, "right": 1, "cant_tell": 2}[a[3]] for a in answered])
        np.testing.assert_array_equal(f["round"], [0, 0, 0, 1, 1, 1])
    # The run itself learnt exactly those labels, and its videos are cached by segment start.
    with np.load(run_dir / "labels.npz") as f:
        assert f["label"].tolist() == [0, 1, 2, 1, 2, 0]
    cached = {int(p.stem) for p in (run_dir / "videos").glob("*/*.mp4")}
    assert {s for a in answered for s in a[1:3]} <= cached
