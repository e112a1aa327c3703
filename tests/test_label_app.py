"""The labelling app without a browser: storage, binding of answers to pairs, restarts, rejected input,
the token, concurrent answers, export, the human report columns and the calibration fit (issue 12)."""

import sqlite3
import threading
import time
import warnings
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from clarify.configs import TeacherConfig, resolve
from clarify.data import SegmentIndex, save_dataset
from clarify.errors import ClarifyError
from clarify.feedback import ScriptedTeacher
from clarify.feedback.buffer import PreferenceBuffer
from clarify.label_app import calibration, export, human_columns, train_policy
from clarify.label_app.app import create_app
from clarify.label_app.prompts import GENERIC, PROMPTS, prompt_for
from clarify.label_app.service import check_bind, run_session
from clarify.label_app.session import RunSession
from clarify.label_app.store import LabelStore
from clarify.label_app.videos import VideoCache
from clarify.tasks import task_names
from conftest import synthetic_dataset

with warnings.catch_warnings():
    warnings.simplefilter("ignore")  # starlette's TestClient warns about its own httpx dependency
    from fastapi.testclient import TestClient

M, BUDGET, H = 3, 6, 10


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    ds = synthetic_dataset(episodes=4, length=200, seed=1)
    return save_dataset(ds, tmp_path_factory.mktemp("data") / "dial.h5"), ds


def config(method="mr", **overrides):
    return resolve("smoke", {"task": "dial-turn", "method": method, "feedback": BUDGET, "query_batch": M,
                             "segment_length": H, **overrides})


rendered: list[int] = []


def fake_video(start: int, out: Path) -> None:
    rendered.append(start)
    out.write_bytes(b"mp4 of segment %d" % start)


def open_session(run_dir, dataset, method="mr"):
    return run_session(run_dir, config(method), dataset[0], "smoke", renderer=fake_video, log=lambda line: None)


def wait_state(client, labeler="ann", headers=None):
    """Poll until the app shows a query, waits for a submit, or has finished."""
    for _ in range(1200):
        state = client.get("/api/state", params={"labeler": labeler}, headers=headers or {}).json()
        if state["phase"] in ("finished", "error") or state["query"] or state["can_submit"]:
            return state
        time.sleep(0.05)
    raise AssertionError(f"the app never became ready: {state}")


def answer_body(state, answer="left", labeler="ann", **changes):
    q = state["query"]
    body = {"labeler": labeler, "batch": state["batch"]["id"], "query": q["id"], "start0": q["start0"],
            "start1": q["start1"], "answer": answer, "seconds": 1.25}
    body.update(changes)
    return body


def rows(run_dir):
    """Every answer row, read through a connection of its own (what another process would see)."""
    db = sqlite3.connect(Path(run_dir) / LabelStore.FILE)
    try:
        db.row_factory = sqlite3.Row
        return [dict(r) for r in db.execute("SELECT * FROM answers ORDER BY id")]
    finally:
        db.close()


@pytest.fixture
def served(dataset, tmp_path):
    with open_session(tmp_path / "run", dataset) as session:
        yield TestClient(create_app(session)), session, tmp_path / "run"


# -- storage and binding ------------------------------------------------------------------------
def test_each_answer_is_committed_with_its_pair_time_and_labeler_before_the_reply(served):
    client, session, run_dir = served
    state = wait_state(client)
    assert state["phase"] == "labelling" and state["batch"]["size"] == M and state["progress"] == {"labels": 0,
                                                                                                     "budget": BUDGET}
    query = state["query"]
    assert query["left"] == f"/videos/{query['start0']}.mp4" and query["right"] == f"/videos/{query['start1']}.mp4"
    assert client.post("/api/answer", json=answer_body(state, "right")).status_code == 200
    [row] = rows(run_dir)
    assert (row["start0"], row["start1"], row["answer"], row["label"]) == (query["start0"], query["start1"], "right", 1)
    assert (row["labeler"], row["seconds"], row["source"], row["undone_at"]) == ("ann", 1.25, "person", None)
    db = sqlite3.connect(run_dir / LabelStore.FILE)
    assert db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    db.close()
    # The next query is another one, and the pair on screen is what the next answer names.
    following = wait_state(client)
    assert following["query"]["id"] != query["id"] and following["batch"]["answered"] == 1


def test_the_reference_bug_cannot_bind_an_answer_to_another_pair(served):
    """The reference notebook removed outliers from its candidate list, then looked the selected query
    names up with indices into the unfiltered list: most answers were stored for a pair the person never saw."""
    rng = np.random.default_rng(0)
    candidates = rng.integers(0, 1000, size=(200, 2))
    keep = rng.random(200) > 0.2  # the outlier removal
    selected = np.flatnonzero(keep)[:100]  # the chosen queries, as indices into the full candidate list
    shown = candidates[keep][selected]  # the notebook's lookup: through the mask
    labelled = candidates[selected]
    assert (shown != labelled).any(axis=1).mean() > 0.5  # most answers were stored for a pair nobody saw

    client, session, run_dir = served
    state = wait_state(client)
    q = state["query"]
    # A page that shows another pair than the query it answers is refused, and nothing is stored ...
    wrong = client.post("/api/answer", json=answer_body(state, start0=q["start1"], start1=q["start0"]))
    assert wrong.status_code == 409 and "shows segments" in wrong.json()["error"]
    assert rows(run_dir) == []
    # ... and what the app serves as the pair's videos are the query's own segments, by start.
    assert client.get(q["left"]).content == b"mp4 of segment %d" % q["start0"]
    assert client.get(q["right"]).content == b"mp4 of segment %d" % q["start1"]


def test_undo_withdraws_the_last_answer_and_shows_that_query_again(served):
    client, session, run_dir = served
    first = wait_state(client)
    client.post("/api/answer", json=answer_body(first, "left"))
    second = wait_state(client)
    assert second["can_undo"]
    assert client.post("/api/undo", json={"labeler": "ann", "batch": second["batch"]["id"]}).status_code == 200
    again = wait_state(client)
    assert again["query"]["id"] == first["query"]["id"] and again["batch"]["answered"] == 0 and not again["can_undo"]
    client.post("/api/answer", json=answer_body(again, "cant_tell"))
    log = rows(run_dir)
    assert [r["answer"] for r in log] == ["left", "cant_tell"]
    assert log[0]["undone_at"] is not None and log[1]["undone_at"] is None  # the log keeps the undone answer


def label_all(client, answers, labeler="ann"):
    """Answer queries with ``answers`` in turn, sending each complete batch; returns the answered pairs."""
    pairs = []
    answers = list(answers)
    while answers:
        state = wait_state(client, labeler)
        if state["phase"] != "labelling":
            break
        if state["can_submit"]:
            sent = client.post("/api/submit", json={"labeler": labeler, "batch": state["batch"]["id"]})
            assert sent.status_code == 200
            continue
        pairs.append((state["query"]["start0"], state["query"]["start1"]))
        assert client.post("/api/answer", json=answer_body(state, answers.pop(0), labeler)).status_code == 200
    return pairs


def test_a_full_run_trains_between_batches_and_exports_the_contract(dataset, tmp_path):
    run_dir = tmp_path / "run"
    answers = ["left", "right", "cant_tell", "right", "left", "left"]
    with open_session(run_dir, dataset) as session:
        client = TestClient(create_app(session))
        pairs = label_all(client, answers)
        state = wait_state(client)
        assert client.post("/api/submit", json={"labeler": "ann", "batch": state["batch"]["id"]}).status_code == 200
        done = wait_state(client)
        assert done["phase"] == "finished" and done["progress"]["labels"] == BUDGET
        assert done["next_step"] == f"clarify label train {run_dir}"
        assert session.run.budget_spent and len(session.run.buffer) == BUDGET
    path = export(run_dir)
    with np.load(path) as f:
        labels = {k: f[k] for k in f.files}
    assert sorted(labels) == ["label", "round", "start0", "start1"]
    assert labels["start0"].dtype == np.int64 and labels["label"].dtype == np.int8 and labels["round"].dtype == np.int32
    np.testing.assert_array_equal(np.stack([labels["start0"], labels["start1"]], 1), np.array(pairs))
    np.testing.assert_array_equal(labels["label"], [0, 1, 2, 1, 0, 0])
    np.testing.assert_array_equal(labels["round"], [0, 0, 0, 1, 1, 1])
    # The run's own checkpointed buffer learnt exactly these answers.
    with np.load(run_dir / "labels.npz") as f:
        assert f["label"].tolist() == [0, 1, 2, 1, 0, 0]


# -- restarts ---------------------------------------------------------------------------------
def test_a_restart_mid_batch_shows_the_same_batch_without_the_answered_queries(dataset, tmp_path):
    run_dir = tmp_path / "run"
    with open_session(run_dir, dataset) as session:
        client = TestClient(create_app(session))
        first = wait_state(client)
        batch_pairs = [(q.start0, q.start1) for q in session._open.queries]
        client.post("/api/answer", json=answer_body(first, "right"))
    with open_session(run_dir, dataset) as session:
        client = TestClient(create_app(session))
        state = wait_state(client)
        assert state["batch"]["id"] == first["batch"]["id"] and state["batch"]["answered"] == 1
        assert [(q.start0, q.start1) for q in session._open.queries] == batch_pairs
        assert state["query"]["id"] != first["query"]["id"]  # never shown twice
        assert (state["query"]["start0"], state["query"]["start1"]) == batch_pairs[1]


def test_a_batch_sent_but_not_learnt_before_a_kill_is_learnt_on_restart(dataset, tmp_path):
    run_dir = tmp_path / "run"
    with open_session(run_dir, dataset) as session:
        client = TestClient(create_app(session))
        label_all(client, ["left", "right", "left"])
        batch = session._open
        session.store.set_status(batch.id, "submitted", "open")  # killed right after the send was stored
    with open_session(run_dir, dataset) as session:
        session.wait_idle(60)
        assert len(session.run.buffer) == M and session.run.buffer.label.tolist() == [0, 1, 0]
        assert [b.status for b in session.store.batches()] == ["trained", "open"]


def test_a_kill_after_learning_but_before_the_database_knew_it_is_reconciled(dataset, tmp_path, monkeypatch):
    run_dir = tmp_path / "run"
    with open_session(run_dir, dataset) as session:
        client = TestClient(create_app(session))
        label_all(client, ["left", "right", "left"])
        state = wait_state(client)
        real = session.store.set_status

        def die_before_marking_trained(batch_id, status, expect):
            if status == "trained":
                raise RuntimeError("killed")
            real(batch_id, status, expect)

        monkeypatch.setattr(session.store, "set_status", die_before_marking_trained)
        client.post("/api/submit", json={"labeler": "ann", "batch": state["batch"]["id"]})
        session.wait_idle(60)
        assert session.phase == "error" and len(session.run.buffer) == M
    monkeypatch.undo()
    with open_session(run_dir, dataset) as session:
        client = TestClient(create_app(session))
        state = wait_state(client)
        assert state["batch"]["round"] == 1 and [b.status for b in session.store.batches()] == ["trained", "open"]


def test_a_database_that_disagrees_with_the_run_is_refused(dataset, tmp_path):
    run_dir = tmp_path / "run"
    with open_session(run_dir, dataset) as session:
        client = TestClient(create_app(session))
        label_all(client, ["left"])
    db = sqlite3.connect(run_dir / LabelStore.FILE)
    db.execute("UPDATE queries SET start1 = start1 + 1 WHERE position = 2")
    db.commit()
    db.close()
    with pytest.raises(ClarifyError, match="is not the run's pending batch"):
        with open_session(run_dir, dataset):
            pass


def test_a_second_server_on_the_same_run_is_refused(dataset, tmp_path):
    with open_session(tmp_path / "run", dataset):
        with pytest.raises(ClarifyError, match="in use by"):
            with open_session(tmp_path / "run", dataset):
                pass
        with pytest.raises(ClarifyError, match="in use by"):
            export(tmp_path / "run")


# -- rejected input ---------------------------------------------------------------------------
def _bad_answers(state):
    q = state["query"]
    return {
        "unknown query id": (answer_body(state, query=q["id"] + 1000), 404, "unknown query"),
        "answer outside the three": (answer_body(state, answer="up"), 422, "answer"),
        "answer as a label number": (answer_body(state, answer=0), 422, "answer"),
        "stale batch": (answer_body(state, batch=state["batch"]["id"] + 1), 409, "stale"),
        "another pair than the query's": (answer_body(state, start1=q["start1"] + 1), 409, "shows segments"),
        "a labeler name that is not a name": (answer_body(state, labeler="<script>"), 422, "labeler"),
        "negative time": (answer_body(state, seconds=-1), 422, "seconds"),
        "a string for an id": (answer_body(state, query=str(q["id"])), 422, "query"),
        "missing field": ({k: v for k, v in answer_body(state).items() if k != "start0"}, 422, "start0"),
        "unknown field": ({**answer_body(state), "label": 1}, 422, "label"),
    }


@pytest.mark.parametrize("case", list(_bad_answers({"query": {"id": 1, "start0": 1, "start1": 2}, "batch": {"id": 1}})))
def test_a_bad_answer_is_refused_with_a_clear_4xx_and_nothing_written(served, case):
    client, session, run_dir = served
    state = wait_state(client)
    body, status, message = _bad_answers(state)[case]
    response = client.post("/api/answer", json=body)
    assert response.status_code == status, response.json()
    assert message in response.json()["error"] and "\n" not in response.json()["error"]
    assert rows(run_dir) == []
    assert client.post("/api/answer", json=answer_body(state)).status_code == 200  # the right one still goes in


def test_other_refusals_write_nothing(served):
    client, session, run_dir = served
    state = wait_state(client)
    batch = state["batch"]["id"]
    not_json = client.post("/api/answer", content="answer=left", headers={"Content-Type": "text/plain"})
    assert not_json.status_code == 415
    assert client.post("/api/undo", json={"labeler": "ann", "batch": batch}).status_code == 409  # nothing to undo
    incomplete = client.post("/api/submit", json={"labeler": "ann", "batch": batch})
    assert incomplete.status_code == 409 and "3 unanswered" in incomplete.json()["error"]
    assert client.post("/api/submit", json={"labeler": "ann", "batch": batch + 5}).status_code == 409
    assert client.get("/videos/999999.mp4").status_code == 404  # a segment no query shows
    assert client.get("/videos/..%2Fconfig.json").status_code == 404
    assert client.get("/api/state", params={"labeler": "a b"}).status_code == 422
    assert rows(run_dir) == [] and [b.status for b in session.store.batches()] == ["open"]
    assert client.post("/api/answer", json=answer_body(state)).status_code == 200
    twice = client.post("/api/answer", json=answer_body(state, "right"))
    assert twice.status_code == 409 and "already answered" in twice.json()["error"]
    assert [r["answer"] for r in rows(run_dir)] == ["left"]


def test_a_loopback_server_refuses_other_host_names(served):
    client, session, run_dir = served
    app = create_app(session, allowed_hosts=frozenset({"127.0.0.1", "localhost"}))
    local = TestClient(app, base_url="http://127.0.0.1:8000")
    assert local.get("/api/state", params={"labeler": "ann"}).status_code == 200
    rebound = TestClient(app, base_url="http://evil.example:8000")
    response = rebound.get("/api/state", params={"labeler": "ann"})
    assert response.status_code == 400 and "Host" in response.json()["error"]


# -- the token ------------------------------------------------------------------------------------
def test_with_a_token_every_request_must_carry_it(served):
    client, session, run_dir = served
    token = "s3cret-token-0123456789"
    app = TestClient(create_app(session, token=token))
    state = wait_state(app, headers={"Authorization": f"Bearer {token}"})
    for method, path, kwargs in [("get", "/", {}), ("get", "/app.js", {}), ("get", "/api/state?labeler=ann", {}),
                                 ("post", "/api/answer", {"json": answer_body(state)}),
                                 ("post", "/api/undo", {"json": {"labeler": "ann", "batch": 1}}),
                                 ("get", state["query"]["left"].split("?")[0], {})]:
        for headers in ({}, {"Authorization": "Bearer wrong-token-0123456789"}):
            response = getattr(app, method)(path, headers=headers, **kwargs)
            assert response.status_code == 401, (path, headers)
        assert getattr(app, method)(path + ("&" if "?" in path else "?") + "token=nope", **kwargs).status_code == 401
    assert rows(run_dir) == []
    # The page's video URLs carry the token (a <video> cannot send headers), and it is accepted there.
    assert state["query"]["left"].endswith(f"?token={token}")
    assert app.get(state["query"]["left"]).status_code == 200
    assert f"/app.js?token={token}" in app.get(f"/?token={token}").text
    good = app.post("/api/answer", json=answer_body(state), headers={"Authorization": f"Bearer {token}"})
    assert good.status_code == 200
    assert len(rows(run_dir)) == 1


@pytest.mark.parametrize("host, token, message", [
    ("0.0.0.0", None, "pass a --token"),
    ("192.168.1.5", None, "pass a --token"),
    ("0.0.0.0", "short", "16-256 characters"),
    ("127.0.0.1", "has spaces in it ok?", "16-256 characters"),
])
def test_a_non_local_bind_needs_a_good_token(host, token, message):
    with pytest.raises(ClarifyError, match=message):
        check_bind(host, 8000, token)


def test_loopback_binds_need_no_token():
    for host in ("127.0.0.1", "localhost", "::1", "127.0.0.2"):
        check_bind(host, 8000, None)
    check_bind("0.0.0.0", 8000, "a-long-enough-token-123")


# -- concurrency ------------------------------------------------------------------------------
def test_concurrent_answers_to_one_query_store_exactly_one(served):
    client, session, run_dir = served
    state = wait_state(client)
    labelers = [f"person{i}" for i in range(8)]
    barrier = threading.Barrier(len(labelers))
    codes: dict[str, int] = {}

    def post(name):
        barrier.wait()
        codes[name] = client.post("/api/answer", json=answer_body(state, "right", labeler=name)).status_code

    threads = [threading.Thread(target=post, args=(name,)) for name in labelers]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(codes.values()) == [200] + [409] * (len(labelers) - 1)
    [row] = rows(run_dir)
    assert codes[row["labeler"]] == 200


def test_two_connections_cannot_both_store_a_live_answer(served):
    """The unique index holds even for writers outside this process's session lock."""
    client, session, run_dir = served
    wait_state(client)
    query = session._open.queries[0]
    other = LabelStore(run_dir / LabelStore.FILE, "run")
    other.add_answer(query, "left", "bob", 2.0)
    with pytest.raises(Exception, match="already answered"):
        session.store.add_answer(query, "right", "ann", 1.0)
    other.close()
    assert [r["labeler"] for r in rows(run_dir)] == ["bob"]


# -- batches of any size, repeated pairs -------------------------------------------------------------
class StubRun:
    """A run whose pending batches are scripted (the app must handle any k >= 1)."""

    def __init__(self, batches, root):
        self.batches = [np.asarray(b, np.int64).reshape(-1, 2) for b in batches]
        self.buffer = PreferenceBuffer()
        self.round_index, self.budget = 0, sum(len(b) for b in self.batches)
        self.config = SimpleNamespace(query_batch=self.budget)
        self.spec = SimpleNamespace(name="hammer")
        self.dir = SimpleNamespace(root=root)
        self.received = []

    def pending(self):
        return self.batches[len(self.received)] if len(self.received) < len(self.batches) else None

    def answer(self, labels):
        queries = self.pending()
        self.received.append(np.asarray(labels).tolist())
        self.buffer.add(queries, labels, 0)
        return len(self.received) == len(self.batches)


def stub_session(tmp_path, batches):
    store = LabelStore(tmp_path / LabelStore.FILE, "run")
    session = RunSession(StubRun(batches, tmp_path), store, VideoCache(tmp_path / "videos", H, 64, fake_video),
                         log=lambda line: None)
    session.start()
    return session, TestClient(create_app(session))


def test_batches_of_one_query_and_a_repeated_pair_answered_from_the_database(tmp_path):
    session, client = stub_session(tmp_path, [[[10, 20]], [[30, 40]], [[20, 10], [50, 60]]])
    label_all(client, ["right"])
    assert wait_state(client)["can_submit"]
    label_all(client, ["cant_tell"])  # sends batch 1, answers batch 2
    state = wait_state(client)
    client.post("/api/submit", json={"labeler": "ann", "batch": state["batch"]["id"]})
    third = wait_state(client)
    # (20, 10) is (10, 20) shown the other way round: answered from the database, flipped, never shown again.
    assert third["batch"]["size"] == 2 and third["batch"]["answered"] == 1
    assert (third["query"]["start0"], third["query"]["start1"]) == (50, 60)
    label_all(client, ["left"])
    client.post("/api/submit", json={"labeler": "ann", "batch": third["batch"]["id"]})
    assert wait_state(client)["phase"] == "finished"
    assert session.run.received == [[1], [2], [0, 0]]
    assert [r["source"] for r in rows(tmp_path)] == ["person", "person", "repeat", "person"]
    session.close()


# -- policy, report columns ------------------------------------------------------------------------
def test_a_half_labelled_human_run_is_not_finished_by_the_scripted_teacher(dataset, tmp_path):
    run_dir = tmp_path / "run"
    with open_session(run_dir, dataset) as session:
        label_all(TestClient(create_app(session)), ["left"])
    with pytest.raises(ClarifyError, match="0 of 6 labels learnt"):
        train_policy(run_dir, progress=False)
    assert not (run_dir / "summary.json").exists()


def test_a_fully_labelled_human_run_trains_its_policy_on_the_persons_labels(dataset, tmp_path):
    run_dir = tmp_path / "run"
    with open_session(run_dir, dataset) as session:
        client = TestClient(create_app(session))
        label_all(client, ["left", "right", "cant_tell", "right", "right", "left"])
        client.post("/api/submit", json={"labeler": "ann", "batch": wait_state(client)["batch"]["id"]})
        assert wait_state(client)["phase"] == "finished"
    summary = train_policy(run_dir, progress=False)
    assert summary["labels"] == {"total": 6, "clear": 5, "no_cop": 1, "clarity_ratio": 5 / 6}
    assert len(summary["policy"]["curve"]) == 2 and (run_dir / "summary.json").is_file()
    with np.load(run_dir / "labels.npz") as f:
        assert f["label"].tolist() == [0, 1, 2, 1, 1, 0]


def test_human_columns_compare_the_person_with_the_scripted_teacher(dataset, tmp_path):
    run_dir = tmp_path / "run"
    path, ds = dataset
    answers = ["left", "right", "cant_tell", "left", "right", "right"]
    with open_session(run_dir, dataset) as session:
        pairs = np.array(label_all(TestClient(create_app(session)), answers))
    columns = human_columns(run_dir)
    teacher = ScriptedTeacher(ds, SegmentIndex.of(ds, H), TeacherConfig(skip_rate=0.5))
    returns = teacher.segment_returns(pairs.ravel()).reshape(-1, 2)
    human = np.array([0, 1, 2, 0, 1, 1])
    truth = (returns[:, 1] > returns[:, 0]).astype(int)
    clear = human != 2
    scripted = teacher.label(pairs)
    both = clear & (scripted != 2)
    assert columns["human_labels"] == 6 and columns["labelers"] == ["ann"]
    assert columns["human_clarity_ratio"] == pytest.approx(5 / 6)
    assert columns["human_accuracy"] == pytest.approx((human[clear] == truth[clear]).mean())
    assert columns["scripted_clarity_ratio"] == pytest.approx((scripted != 2).mean())
    expected = (human[both] == scripted[both]).mean() if both.any() else None
    assert columns["agreement_with_scripted"] == (pytest.approx(expected) if expected is not None else None)
    assert human_columns(tmp_path / "not-a-human-run") is None
    # clarify report shows the same columns for the human run.
    from clarify.report import write_report

    human = next(t for t in write_report(tmp_path, out=tmp_path / "report").tables if t.name == "human")
    assert human.rows[0][3:6] == ["6", f"{5 / 6:.3f}", f"{columns['human_accuracy']:.3f}"]


# -- prompts ------------------------------------------------------------------------------------
def test_every_task_has_its_own_instructions():
    assert set(PROMPTS) == set(task_names())
    for task in task_names():
        prompt = prompt_for(task)
        assert prompt["purpose"] != GENERIC.purpose and prompt["steps"] and "←" in prompt["keys"]
    assert "(the reach component)" in prompt_for("dial-turn")["steps"][0]
    assert prompt_for("walker-walk")["steps"][2].endswith("(the upright reward).")


# -- calibration ------------------------------------------------------------------------------------
def test_calibration_pairs_sit_at_the_requested_return_differences():
    ds = synthetic_dataset(episodes=6, length=300, seed=2)
    rewards = np.repeat(np.arange(6), 300).astype(np.float64) * 2 + np.random.default_rng(0).uniform(0, 1, 1800)
    segments = SegmentIndex.of(ds, 10)
    rds = (60.0, 20.0, 2.0)
    pairs, infos = calibration.draw_pairs(segments, rewards, rds, 20, np.random.default_rng(1))
    assert pairs.shape == (60, 2) and len({tuple(sorted(p)) for p in pairs.tolist()}) == 60
    returns = segments.segment_sums(rewards, pairs.ravel()).reshape(-1, 2)
    gaps = np.abs(returns[:, 0] - returns[:, 1])
    targets = np.array([i["rd"] for i in infos])
    assert sorted(set(targets.tolist())) == sorted(rds) and all((targets == rd).sum() == 20 for rd in rds)
    assert np.all(np.abs(gaps - targets) <= 0.1 * targets)
    np.testing.assert_allclose([i["gap"] for i in infos], gaps)
    assert len(set(targets[:20].tolist())) > 1  # shuffled, not grouped by RD


def simulated_answers(rng, gaps_per_rd, threshold, beta=None):
    answers = []
    for rd, n in gaps_per_rd:
        for _ in range(n):
            r0 = rng.uniform(0, 100)
            r1 = r0 + rd * rng.choice([-1, 1]) * rng.uniform(0.9, 1.1)
            gap = abs(r1 - r0)
            if gap < threshold:
                label = 2
            elif beta is None:
                label = int(r1 > r0)
            else:
                label = int(rng.random() < 1 / (1 + np.exp(-beta * (r1 - r0))))
            answers.append({"label": label, "info": {"rd": rd, "gap": gap, "returns": [r0, r1]}})
    return answers


def test_the_fit_recovers_a_persons_skip_rate_and_noise():
    rng = np.random.default_rng(3)
    scale = 10 * 1.0  # H * r_avg
    exact = calibration.analyse(simulated_answers(rng, [(30, 20), (10, 20), (1, 20)], threshold=5.0), scale)
    assert [r["rd"] for r in exact["per_rd"]] == [30, 10, 1]
    assert [r["clarity_ratio"] for r in exact["per_rd"]] == [1.0, 1.0, 0.0]
    assert exact["per_rd"][0]["accuracy"] == 1.0 and exact["per_rd"][2]["accuracy"] is None
    assert 1.1 / scale < exact["teacher"]["skip_rate"] < 9.0 / scale and exact["fit"]["skip_agreement"] == 1.0
    assert exact["teacher"]["rationality"] is None and exact["teacher"]["mistake_prob"] == 0.0
    noisy = calibration.analyse(simulated_answers(rng, [(30, 200), (10, 200), (3, 200)], 2.0, beta=0.2), scale)
    assert noisy["teacher"]["rationality"] == pytest.approx(0.2, rel=0.35)
    assert noisy["per_rd"][0]["accuracy"] > noisy["per_rd"][2]["accuracy"]
    TeacherConfig(**noisy["teacher"])  # ready to use as a scripted teacher


def test_a_calibration_session_serves_every_pair_once_per_labeler_and_writes_results(tmp_path):
    ds = synthetic_dataset(episodes=4, length=200, seed=5)
    n = len(ds)
    ds.qpos, ds.qvel, ds.variation = np.zeros((n, 10)), np.zeros((n, 10)), np.zeros(n, np.int16)
    path = save_dataset(ds, tmp_path / "d.h5")
    session, lock = calibration.open_calibration("dial-turn", path, tmp_path / "cal", segment_length=H,
                                                 pairs_per_rd=2, renderer=fake_video)
    try:
        session.start()
        client = TestClient(create_app(session))
        seen = []
        for labeler in ("ann", "bob"):
            mine = []
            while (state := wait_state(client, labeler))["query"]:
                mine.append(state["query"]["id"])
                client.post("/api/answer", json=answer_body(state, "left", labeler))
            assert state["can_submit"] and state["progress"] == {"labels": 6, "budget": 6}
            result = client.post("/api/submit", json={"labeler": labeler, "batch": state["batch"]["id"]}).json()
            seen.append(mine)
            assert len(result["results"]["per_rd"]) == 3 and result["results"]["answers"] == 6
            assert wait_state(client, labeler)["phase"] == "finished"
            assert client.post("/api/answer", json=answer_body(state | {"query": {"id": mine[0], "start0": 0,
                                                                                   "start1": 0}}, "left", labeler)
                               ).status_code == 409
        assert seen[0] == seen[1] and len(set(seen[0])) == 6  # every pair, once each, for each labeler
        assert (tmp_path / "cal" / "calibration-ann.json").is_file()
        assert (tmp_path / "cal" / "figures" / "calibration-bob.png").stat().st_size > 1000
    finally:
        session.close()
        lock.release()
    # Reopened, it serves the same pairs (restart-safe), and another dataset is refused.
    session, lock = calibration.open_calibration("dial-turn", path, tmp_path / "cal", segment_length=H,
                                                 pairs_per_rd=2, renderer=fake_video)
    assert len(session.store.batches()) == 1 and session.store.submitted(1, "ann")
    session.close()
    lock.release()
    with pytest.raises(ClarifyError, match="belongs to another segment_length"):
        calibration.open_calibration("dial-turn", path, tmp_path / "cal", segment_length=H + 1, pairs_per_rd=2,
                                     renderer=fake_video)


# -- a refused label command leaves nothing behind ----------------------------------------------
def snapshot(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` and its bytes (a folder as None)."""
    return {str(p.relative_to(folder)): None if p.is_dir() else p.read_bytes() for p in sorted(folder.rglob("*"))}


def free_port() -> int:
    import socket

    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@pytest.fixture(scope="module")
def scripted_run(dataset, tmp_path_factory):
    """A finished run of the scripted teacher (``clarify train``)."""
    from clarify.pipeline import Run

    run_dir = tmp_path_factory.mktemp("scripted") / "run"
    Run(config(), dataset[0], run_dir, progress=False, profile="smoke").execute()
    return run_dir


def no_server(monkeypatch):
    """Make starting the web server a test failure (a refused command must never get that far)."""
    from clarify.label_app import service

    def refuse(*args, **kwargs):
        raise AssertionError("the server was started")

    monkeypatch.setattr(service, "_uvicorn", refuse)


def test_label_serve_on_a_scripted_run_is_refused_and_leaves_it_as_it_was(scripted_run, monkeypatch, capsys):
    from clarify.cli import main

    no_server(monkeypatch)
    before = snapshot(scripted_run)
    assert main(["label", "serve", "--run", str(scripted_run), "--port", str(free_port())]) == 2
    error = capsys.readouterr().err
    assert error.strip() == (f"clarify: error: {scripted_run} holds a finished run of the scripted teacher "
                             f"(summary.json, no labels.sqlite); start a human run in a new --run folder")
    assert snapshot(scripted_run) == before  # no labels.sqlite, no tensorboard file, no "resume" record


def test_label_serve_on_a_scripted_run_in_progress_is_refused(dataset, tmp_path, monkeypatch):
    from clarify.pipeline import Run

    run = Run(config(), dataset[0], tmp_path / "run", progress=False, profile="smoke")
    with run.dir.lock():
        run.open()
        run.answer(run.scripted_teacher.label(run.pending()))  # one batch of the scripted teacher, then a kill
        run._writer.close()
    before = snapshot(tmp_path / "run")
    with pytest.raises(ClarifyError, match=r"holds a run with 3 labels of the scripted teacher \(no labels.sqlite\)"):
        with open_session(tmp_path / "run", dataset):
            pass
    assert snapshot(tmp_path / "run") == before


def calibration_dataset(tmp_path):
    ds = synthetic_dataset(episodes=4, length=200, seed=5)
    n = len(ds)
    ds.qpos, ds.qvel, ds.variation = np.zeros((n, 10)), np.zeros((n, 10)), np.zeros(n, np.int16)
    return save_dataset(ds, tmp_path / "d.h5")


def test_label_calibrate_into_a_run_directory_is_refused_before_the_server_starts(scripted_run, tmp_path,
                                                                                 monkeypatch, capsys):
    from clarify.cli import main

    no_server(monkeypatch)
    before = snapshot(scripted_run)
    path = calibration_dataset(tmp_path)
    assert main(["label", "calibrate", "--task", "dial-turn", "--dataset", str(path), "--out", str(scripted_run),
                 "--segment-length", str(H), "--port", str(free_port())]) == 2
    assert capsys.readouterr().err.strip() == (f"clarify: error: {scripted_run} holds a run or a sweep (config.json): "
                                               "a calibration needs a folder of its own")
    assert snapshot(scripted_run) == before


@pytest.mark.parametrize("option, value, message", [
    ("--seed", "-1", "--seed must be in [0, 2**32), got -1"),
    ("--seed", str(2**32), f"--seed must be in [0, 2**32), got {2**32}"),
    ("--video-size", "8", "--video-size must be in [16, 480] pixels, got 8"),
    ("--pairs-per-rd", "0", "--pairs-per-rd must be >= 1, got 0"),
])
def test_a_bad_calibrate_option_is_one_line_and_creates_nothing(tmp_path, monkeypatch, capsys, option, value,
                                                                 message):
    from clarify.cli import main

    no_server(monkeypatch)
    path = calibration_dataset(tmp_path)
    out = tmp_path / "cal"
    argv = ["label", "calibrate", "--task", "dial-turn", "--dataset", str(path), "--out", str(out),
            "--segment-length", str(H), "--port", str(free_port()), option, value]
    assert main(argv) == 2
    assert capsys.readouterr().err == f"clarify: error: {message}\n"
    assert not out.exists()


def test_label_serve_refuses_a_busy_port_and_a_bad_video_size_before_writing(dataset, tmp_path, monkeypatch, capsys):
    import socket

    from clarify.cli import main

    no_server(monkeypatch)
    new_run = ["label", "serve", "--run", str(tmp_path / "run"), "--task", "dial-turn", "--method", "mr",
               "--dataset", str(dataset[0]), "--profile", "smoke"]
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        assert main([*new_run, "--port", str(port)]) == 2
    assert capsys.readouterr().err.startswith(f"clarify: error: cannot listen on 127.0.0.1:{port} (")
    assert main([*new_run, "--port", str(free_port()), "--video-size", "1000"]) == 2
    assert capsys.readouterr().err == "clarify: error: --video-size must be in [16, 480] pixels, got 1000\n"
    assert main([*new_run, "--port", str(free_port())]) == 2  # the synthetic data has no simulator states
    assert capsys.readouterr().err == (f"clarify: error: {dataset[0]}: has no recorded simulator states, "
                                       "so its segments cannot be shown\n")
    assert not (tmp_path / "run").exists()


# -- issue 20 item 7: the server's remaining holes ------------------------------------------------
@pytest.mark.parametrize("name", ["².mp4", "%C2%B2.mp4", "١٢.mp4", "1 .mp4", "+1.mp4", "1.mp4.mp4", ".mp4",
                                  "1" * 19 + ".mp4"])
def test_every_malformed_video_name_is_a_404_not_a_server_error(served, name):
    client, session, run_dir = served
    wait_state(client)
    response = client.get(f"/videos/{name}")
    assert response.status_code == 404 and response.json()["error"].startswith("no video ")


def test_an_answer_to_another_query_than_the_one_on_screen_is_refused(served):
    client, session, run_dir = served
    state = wait_state(client)
    shown, later = session._open.queries[0], session._open.queries[1]
    assert state["query"]["id"] == shown.id
    ahead = answer_body(state, query=later.id, start0=later.start0, start1=later.start1)
    response = client.post("/api/answer", json=ahead)
    assert response.status_code == 409
    assert response.json()["error"] == (f"query {later.id} is not the one on screen: batch {state['batch']['id']} "
                                        f"shows query {shown.id} now; reload the page")
    assert rows(run_dir) == []
    assert client.post("/api/answer", json=answer_body(state)).status_code == 200


@pytest.fixture(scope="module")
def human_run(dataset, tmp_path_factory):
    """A human run started (one batch open, nothing answered) and closed."""
    run_dir = tmp_path_factory.mktemp("human") / "run"
    with open_session(run_dir, dataset) as session:
        wait_state(TestClient(create_app(session)))
    return run_dir


@pytest.mark.parametrize("given, message", [
    (["--task", "hammer"], "--task dial-turn (given hammer)"),
    (["--method", "clarify", "--feedback", "7"], "--method mr (given clarify), --feedback 6 (given 7)"),
    (["--query-batch", "2", "--seed", "5"], "--query-batch 3 (given 2), --seed 0 (given 5)"),
    (["--profile", "fast"], "--profile smoke (given fast)"),
])
def test_label_serve_on_an_existing_run_refuses_options_that_differ_from_it(human_run, dataset, monkeypatch, capsys,
                                                                            given, message):
    from clarify.cli import main

    no_server(monkeypatch)
    before = snapshot(human_run)
    assert main(["label", "serve", "--run", str(human_run), "--port", str(free_port()), *given]) == 2
    assert capsys.readouterr().err == (f"clarify: error: {human_run} holds a run with {message}; leave these "
                                       "options out to resume it, or start a new run in another --run folder\n")
    assert snapshot(human_run) == before
    # The stored values themselves are accepted (the command goes on to the dataset check).
    same = ["--task", "dial-turn", "--method", "mr", "--feedback", str(BUDGET), "--query-batch", str(M),
            "--seed", "0", "--profile", "smoke", "--dataset", str(dataset[0])]
    assert main(["label", "serve", "--run", str(human_run), "--port", str(free_port()), *same]) == 2
    assert capsys.readouterr().err == (f"clarify: error: {dataset[0]}: has no recorded simulator states, "
                                       "so its segments cannot be shown\n")


@pytest.mark.parametrize("method", ["iql-gt", "iql-zero", "bc"])
def test_label_serve_refuses_a_new_run_of_a_method_that_asks_no_queries(dataset, tmp_path, monkeypatch, capsys,
                                                                        method):
    from clarify.cli import main

    no_server(monkeypatch)
    assert main(["label", "serve", "--run", str(tmp_path / "run"), "--task", "dial-turn", "--method", method,
                 "--dataset", str(dataset[0]), "--profile", "smoke", "--port", str(free_port())]) == 2
    assert capsys.readouterr().err == (f"clarify: error: method {method!r} asks no queries, so people would have "
                                       "nothing to label; a human run needs one of mr, pt, oprl, lire, oppo, "
                                       "clarify\n")
    assert not (tmp_path / "run").exists()
