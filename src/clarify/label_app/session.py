"""What the labelling page talks to: the open batch, its answers, and the work done in the background.

A :class:`RunSession` drives a pipeline :class:`~clarify.pipeline.Run` through its round protocol:
``run.pending()`` proposes a batch (persisted by the run, so a restart shows the same batch), the
batch's videos render in the background, people answer (each answer is committed to SQLite before
the page hears back), and once someone sends the complete batch ``run.answer(labels)`` trains the
models in the background while the page says so; then the next batch is proposed. A
:class:`CalibrationSession` serves one fixed set of pairs that every labeler answers once.

The database is the record of truth. On start the session checks it against the run's restored
checkpoints: batches the run has learnt from are marked trained, a batch that was sent but not yet
learnt from is sent again, and an open batch must be exactly the run's pending one; anything else
is a one-line ClarifyError rather than labels bound to the wrong pairs.

Every method a request reaches validates before it writes and raises :class:`RequestError`
(an HTTP status and a one-line message) when it refuses.
"""

from __future__ import annotations

import threading
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from clarify.errors import ClarifyError
from clarify.feedback.labels import Label
from clarify.label_app.prompts import prompt_for
from clarify.label_app.store import ANSWERS, Batch, Conflict, LabelStore, Query
from clarify.label_app.videos import VideoCache

if TYPE_CHECKING:
    from clarify.pipeline import Run

FLIPPED = {"left": "right", "right": "left", "cant_tell": "cant_tell"}


class RequestError(Exception):
    """A refused request: ``status`` (4xx) and a one-line message; nothing was written."""

    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status
        self.message = message


class LabelSession:
    """The parts common to a run and a calibration: the open batch, answers, undo, videos, the worker."""

    mode = "run"

    def __init__(self, store: LabelStore, videos: VideoCache, task: str, log: Callable[[str], None] = print):
        self.store = store
        self.videos = videos
        self.task = task
        self.instructions = prompt_for(task)
        self.log = log
        self._lock = threading.RLock()
        self.phase = "starting"
        self.message = "Starting"
        self._open: Batch | None = None
        self._worker: threading.Thread | None = None
        self._rendering: tuple[int, int] = (0, 0)
        """(videos ready, videos needed) for the open batch."""

    # -- background work -------------------------------------------------------------------
    def _set_phase(self, phase: str, message: str) -> None:
        with self._lock:
            self.phase, self.message = phase, message

    def _in_background(self, job: Callable[[], None]) -> None:
        def work() -> None:
            try:
                job()
            except ClarifyError as error:
                self._set_phase("error", str(error))
                self.log(f"label app: {error}")
            except Exception as error:  # noqa: BLE001 - shown on the page and logged, the server stays up
                self._set_phase("error", f"{type(error).__name__}: {error}")
                self.log(traceback.format_exc())

        self._worker = threading.Thread(target=work, name="label-app-worker", daemon=True)
        self._worker.start()

    def wait_idle(self, timeout: float | None = None) -> None:
        """Block until the background job finishes (tests, shutdown)."""
        if self._worker is not None:
            self._worker.join(timeout)

    def _render(self, batch: Batch) -> None:
        starts = list(dict.fromkeys(s for q in batch.queries for s in (q.start0, q.start1)))
        done = sum(self.videos.ready(s) for s in starts)
        self._rendering = (done, len(starts))

        def progress(_: int) -> None:
            self._rendering = (sum(self.videos.ready(s) for s in starts), len(starts))

        self.videos.ensure(starts, progress)

    # -- what a labeler sees -----------------------------------------------------------------
    def _answered_ids(self, batch: Batch, labeler: str) -> set[int]:
        """Queries of ``batch`` that need no answer from ``labeler`` (a run: anyone's answer counts)."""
        who = labeler if self.mode == "calibrate" else None
        return {a["query"] for a in self.store.live_answers(batch.id, who)}

    def _query_json(self, query: Query, token_suffix: str) -> dict:
        return {
            "id": query.id, "position": query.position, "start0": query.start0, "start1": query.start1,
            "left": f"/videos/{query.start0}.mp4{token_suffix}", "right": f"/videos/{query.start1}.mp4{token_suffix}",
        }

    def progress(self) -> dict:
        """Labels the run has and needs (a calibration: overridden per labeler)."""
        raise NotImplementedError

    def state(self, labeler: str, token_suffix: str = "") -> dict:
        with self._lock:
            phase, message, batch = self.phase, self.message, self._open
            out: dict[str, Any] = {
                "mode": self.mode, "task": self.task, "labeler": labeler, "phase": phase, "message": message,
                "instructions": self.instructions, "batch": None, "query": None, "can_undo": False,
                "can_submit": False, "rendering": {"ready": self._rendering[0], "total": self._rendering[1]},
                **self.progress_for(labeler),
            }
            if self.phase == "labelling" and batch is not None:
                if self._finished_for(labeler, batch):
                    out.update(phase="finished", **self._finished_state(labeler))
                    return out
                answered = self._answered_ids(batch, labeler)
                mine = self.store.live_answers(batch.id, labeler)
                out["batch"] = {"id": batch.id, "round": batch.round, "size": len(batch.queries),
                                "answered": len(answered)}
                out["can_undo"] = any(a["source"] == "person" for a in mine)
                waiting = [q for q in batch.queries if q.id not in answered]
                if not waiting:
                    out["can_submit"] = True
                    out["message"] = "Batch complete: send it (Enter), or undo your last answer."
                elif self.videos.ready(waiting[0].start0) and self.videos.ready(waiting[0].start1):
                    out["query"] = self._query_json(waiting[0], token_suffix)
                    out["message"] = "Which segment does the task better?"
                else:
                    ready, total = self._rendering
                    out["message"] = f"Rendering videos ({ready} of {total} ready)"
            elif phase == "finished":
                out.update(self._finished_state(labeler))
            return out

    def _finished_for(self, labeler: str, batch: Batch) -> bool:
        return False

    def _finished_state(self, labeler: str) -> dict:
        return {}

    def progress_for(self, labeler: str) -> dict:
        return self.progress()

    # -- what a labeler does ------------------------------------------------------------------
    def _require_open(self, batch_id: int, labeler: str) -> Batch:
        batch = self._open
        if self.phase != "labelling" or batch is None:
            raise RequestError(409, f"batch {batch_id} is not open: the app is {self.phase} ({self.message})")
        if batch_id != batch.id:
            raise RequestError(409, f"batch {batch_id} is stale: the open batch is {batch.id}; reload the page")
        if self._finished_for(labeler, batch):
            raise RequestError(409, f"{labeler} has already sent batch {batch.id}")
        return batch

    def answer(self, labeler: str, batch_id: int, query_id: int, start0: int, start1: int, answer: str,
               seconds: float | None = None) -> dict:
        """Store one answer to the pair the page showed; returns {"answer_id": ...}."""
        if answer not in ANSWERS:
            raise RequestError(422, f"answer must be one of {', '.join(ANSWERS)}, got {answer!r}")
        with self._lock:
            batch = self._require_open(batch_id, labeler)
            query = next((q for q in batch.queries if q.id == query_id), None)
            if query is None:
                raise RequestError(404, f"unknown query {query_id} in batch {batch.id}")
            answered = self._answered_ids(batch, labeler)
            on_screen = next((q for q in batch.queries if q.id not in answered), None)
            if query.id not in answered and on_screen is not None and query.id != on_screen.id:
                raise RequestError(409, f"query {query_id} is not the one on screen: batch {batch.id} shows query "
                                        f"{on_screen.id} now; reload the page")
            if (start0, start1) != (query.start0, query.start1):
                raise RequestError(409, f"query {query_id} shows segments ({query.start0}, {query.start1}), "
                                        f"not ({start0}, {start1})")
            if not (self.videos.ready(query.start0) and self.videos.ready(query.start1)):
                raise RequestError(409, f"query {query_id} has not been shown yet (its videos are rendering)")
            try:
                answer_id = self.store.add_answer(query, answer, labeler, seconds)
            except Conflict as error:
                raise RequestError(409, str(error)) from None
        return {"answer_id": answer_id}

    def undo(self, labeler: str, batch_id: int) -> dict:
        """Withdraw ``labeler``'s last answer in the open batch (that query is shown again)."""
        with self._lock:
            batch = self._require_open(batch_id, labeler)
            undone = self.store.undo_last(batch.id, labeler)
            if undone is None:
                raise RequestError(409, f"{labeler} has no answer to undo in batch {batch.id}")
        return {"undone": undone["id"], "query": undone["query"]}

    def submit(self, labeler: str, batch_id: int) -> dict:
        raise NotImplementedError

    def video(self, start: int) -> Path:
        """The cached video of segment ``start``; only segments some query shows are served."""
        if start not in self.store.segment_starts():
            raise RequestError(404, f"segment {start} is in no query")
        path = self.videos.path(start)
        if not path.is_file():
            raise RequestError(404, f"the video of segment {start} is still rendering")
        return path

    def close(self) -> None:
        self.store.close()
        self.videos.close()


class RunSession(LabelSession):
    """A pipeline run whose teacher is a person (or several: each query takes the first answer)."""

    mode = "run"

    def __init__(self, run: Run, store: LabelStore, videos: VideoCache, log: Callable[[str], None] = print):
        super().__init__(store, videos, run.spec.name, log)
        self.run = run

    def progress(self) -> dict:
        labelled = len(self.store.live_answers())
        return {"progress": {"labels": labelled, "budget": int(self.run.budget)}}

    def start(self) -> None:
        """Check the database against the run's restored state, then continue in the background."""
        run, store = self.run, self.store
        buffer = run.buffer
        learnt = 0
        resend: Batch | None = None
        sent = [b for b in store.batches() if b.status in ("submitted", "trained")]
        for i, batch in enumerate(sent):
            labels = np.array([a["label"] for a in store.live_answers(batch.id)], np.int8)
            n = len(batch.queries)
            if learnt + n <= len(buffer):
                stored = buffer.queries[learnt:learnt + n], buffer.label[learnt:learnt + n]
                if not (np.array_equal(stored[0], batch.pairs) and np.array_equal(stored[1], labels)):
                    raise ClarifyError(f"{store.path}: batch {batch.id} differs from the labels the run learnt from")
                if batch.status == "submitted":
                    store.set_status(batch.id, "trained", "submitted")
                learnt += n
            elif i == len(sent) - 1 and batch.status == "submitted" and learnt == len(buffer):
                resend = batch
            else:
                raise ClarifyError(f"{store.path}: batch {batch.id} is missing from the run's checkpoint")
        if learnt != len(buffer):
            raise ClarifyError(f"{run.dir.root}: the run holds {len(buffer)} labels but {store.path} only {learnt}; "
                               "was it labelled by another teacher?")
        open_batches = [b for b in store.batches() if b.status == "open"]
        waiting = resend or (open_batches[0] if open_batches else None)
        if waiting is not None:
            pending = run.pending()
            if pending is None or not np.array_equal(pending, waiting.pairs):
                raise ClarifyError(f"{store.path}: batch {waiting.id} is not the run's pending batch")
        if resend is not None:
            self.log(f"label app: batch {resend.id} was sent but not learnt from; learning from it now")
            self._set_phase("training", self._training_message(len(resend.queries)))
            self._in_background(lambda: self._learn(resend))
        elif waiting is not None:
            self._open = waiting
            self._set_phase("labelling", "")
            self._in_background(lambda: self._render(waiting))
        else:
            self._set_phase("proposing", "Choosing the next queries")
            self._in_background(self._propose)

    def _closes_round(self, k: int) -> bool:
        run = self.run
        before = int((run.buffer.round < run.round_index).sum())
        target = min(run.config.query_batch, run.budget - before)
        return int((run.buffer.round == run.round_index).sum()) + k >= target

    def _training_message(self, k: int) -> str:
        if self._closes_round(k):
            return "Retraining the model on the new answers; the next batch follows"
        return "Choosing the next query"

    def _propose(self) -> None:
        self._set_phase("proposing", "Choosing the next queries")
        pairs = self.run.pending()
        if pairs is None:
            self._set_phase("finished", "All labels are in")
            return
        batch = self.store.add_batch(self.run.round_index, pairs)
        for query in batch.queries:  # a pair answered before is answered again from the database, not re-shown
            previous = self.store.previous_answer(query.start0, query.start1, batch.id)
            if previous is not None:
                same_order = (previous["start0"], previous["start1"]) == (query.start0, query.start1)
                answer = previous["answer"] if same_order else FLIPPED[previous["answer"]]
                self.store.add_answer(query, answer, previous["labeler"], None, source="repeat")
        self.log(f"label app: batch {batch.id} (round {batch.round}) with {len(batch.queries)} queries")
        with self._lock:
            self._open = batch
            self._set_phase("labelling", "")
        self._render(batch)

    def _learn(self, batch: Batch) -> None:
        answers = self.store.live_answers(batch.id)
        labels = np.array([a["label"] for a in answers], np.int8)
        if [a["position"] for a in answers] != list(range(len(batch.queries))):
            raise ClarifyError(f"{self.store.path}: batch {batch.id} does not have one answer per query")
        closed = self.run.answer(labels)
        self.store.set_status(batch.id, "trained", "submitted")
        self.log(f"label app: batch {batch.id} learnt" + (" (round closed, models retrained)" if closed else ""))
        self._propose()

    def submit(self, labeler: str, batch_id: int) -> dict:
        with self._lock:
            batch = self._require_open(batch_id, labeler)
            missing = len(batch.queries) - len(self._answered_ids(batch, labeler))
            if missing:
                raise RequestError(409, f"batch {batch.id} still has {missing} unanswered "
                                        f"quer{'y' if missing == 1 else 'ies'}")
            try:
                self.store.set_status(batch.id, "submitted", "open")
            except Conflict as error:
                raise RequestError(409, str(error)) from None
            self.store.submit(batch.id, labeler)
            self._open = None
            self._set_phase("training", self._training_message(len(batch.queries)))
        self._in_background(lambda: self._learn(batch))
        return {"submitted": batch.id}

    def _finished_state(self, labeler: str) -> dict:
        labels = [a["label"] for a in self.store.live_answers()]
        unclear = sum(label == Label.NO_COP for label in labels)
        return {"message": f"All {len(labels)} labels are in: {len(labels) - unclear} clear, {unclear} can't tell.",
                "next_step": f"clarify label train {self.run.dir.root}"}


class CalibrationSession(LabelSession):
    """One fixed, shuffled set of pairs at controlled return differences; every labeler answers each once."""

    mode = "calibrate"

    def __init__(self, store: LabelStore, videos: VideoCache, task: str,
                 finish: Callable[[str], dict], log: Callable[[str], None] = print):
        super().__init__(store, videos, task, log)
        self._finish = finish
        """``finish(labeler)`` computes and writes that labeler's results and returns them."""
        self._results: dict[str, dict] = {}

    def results(self, labeler: str) -> dict:
        with self._lock:
            if labeler not in self._results:
                self._results[labeler] = self._finish(labeler)
            return self._results[labeler]

    def start(self) -> None:
        batches = self.store.batches()
        if len(batches) != 1:
            raise ClarifyError(f"{self.store.path}: a calibration holds one batch of pairs, found {len(batches)}")
        batch = batches[0]
        self._open = batch
        self._set_phase("labelling", "")
        self._in_background(lambda: self._render(batch))

    def progress(self) -> dict:
        return {}

    def progress_for(self, labeler: str) -> dict:
        total = len(self._open.queries) if self._open else 0
        mine = len(self.store.live_answers(self._open.id, labeler)) if self._open else 0
        return {"progress": {"labels": mine, "budget": total}}

    def _finished_for(self, labeler: str, batch: Batch) -> bool:
        return self.store.submitted(batch.id, labeler)

    def _finished_state(self, labeler: str) -> dict:
        return {"message": "Thank you: all pairs answered.", "results": self.results(labeler)}

    def submit(self, labeler: str, batch_id: int) -> dict:
        with self._lock:
            batch = self._require_open(batch_id, labeler)
            missing = len(batch.queries) - len(self._answered_ids(batch, labeler))
            if missing:
                raise RequestError(409, f"{missing} of {len(batch.queries)} pairs are unanswered")
            try:
                self.store.submit(batch.id, labeler)
            except Conflict as error:
                raise RequestError(409, str(error)) from None
        return {"submitted": batch.id, "results": self.results(labeler)}
