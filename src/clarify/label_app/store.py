"""Every answer a person gives, in SQLite (WAL mode, one fsync per answer), the moment it is given.

Tables: ``batches`` (the pending batches the pipeline proposed, with their round and status),
``queries`` (each batch's pairs in order: the segment starts shown left and right), ``answers``
(one row per answer: the pair, the answer, the time taken, the labeler; an undo marks the row
``undone_at`` instead of deleting it, so the log keeps everything) and ``submissions`` (who sent a
batch). A partial unique index keeps one live answer per query (a run: whoever answers first; a
calibration: one per labeler), so two concurrent answers to one query cannot both be stored,
even from two processes.
"""

from __future__ import annotations

import json
import sqlite3
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager, suppress
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from clarify.errors import ClarifyError, one_line
from clarify.feedback.labels import Label

Mode = Literal["run", "calibrate"]
ANSWERS: dict[str, Label] = {"left": Label.FIRST, "right": Label.SECOND, "cant_tell": Label.NO_COP}
"""What the page may send, and the label each answer stores (left = start0, the first segment)."""
SCHEMA_VERSION = "1"

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS batches (
    id INTEGER PRIMARY KEY,
    round INTEGER NOT NULL,
    created_at REAL NOT NULL,
    status TEXT NOT NULL CHECK (status IN ('open', 'submitted', 'trained'))
);
CREATE TABLE IF NOT EXISTS queries (
    id INTEGER PRIMARY KEY,
    batch INTEGER NOT NULL REFERENCES batches(id),
    position INTEGER NOT NULL,
    start0 INTEGER NOT NULL,
    start1 INTEGER NOT NULL,
    info TEXT,
    UNIQUE (batch, position)
);
CREATE TABLE IF NOT EXISTS answers (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    query INTEGER NOT NULL REFERENCES queries(id),
    start0 INTEGER NOT NULL,
    start1 INTEGER NOT NULL,
    answer TEXT NOT NULL CHECK (answer IN ('left', 'right', 'cant_tell')),
    label INTEGER NOT NULL,
    seconds REAL,
    labeler TEXT NOT NULL,
    answered_at REAL NOT NULL,
    undone_at REAL,
    source TEXT NOT NULL CHECK (source IN ('person', 'repeat'))
);
CREATE TABLE IF NOT EXISTS submissions (
    batch INTEGER NOT NULL REFERENCES batches(id),
    labeler TEXT NOT NULL,
    submitted_at REAL NOT NULL,
    PRIMARY KEY (batch, labeler)
);
"""
_QUOTED_ANSWERS = ", ".join(f"'{a}'" for a in ANSWERS)
_ROW_CHECKS: tuple[tuple[str, str, str, str], ...] = (
    ("meta", "value", "typeof(key) = 'text' AND typeof(value) = 'text'", "text"),
    ("batches", "round", "typeof(round) = 'integer' AND round >= 0", "an integer >= 0"),
    ("batches", "status", "status IN ('open', 'submitted', 'trained')", "open, submitted or trained"),
    ("queries", "batch", "batch IN (SELECT id FROM batches)", "a batch that exists"),
    ("queries", "position", "typeof(position) = 'integer' AND position >= 0", "an integer >= 0"),
    ("queries", "start0", "typeof(start0) = 'integer' AND start0 >= 0", "a segment start (an integer >= 0)"),
    ("queries", "start1", "typeof(start1) = 'integer' AND start1 >= 0", "a segment start (an integer >= 0)"),
    ("answers", "query", "query IN (SELECT id FROM queries)", "a query that exists"),
    ("answers", "start0", "start0 IS (SELECT start0 FROM queries WHERE id = answers.query)", "its query's start0"),
    ("answers", "start1", "start1 IS (SELECT start1 FROM queries WHERE id = answers.query)", "its query's start1"),
    ("answers", "answer", f"answer IN ({_QUOTED_ANSWERS})", ", ".join(ANSWERS)),
    ("answers", "label", "typeof(label) = 'integer' AND label IS CASE answer "
     + " ".join(f"WHEN '{a}' THEN {int(label)}" for a, label in ANSWERS.items()) + " END",
     "the label of its answer (" + ", ".join(f"{a} {int(label)}" for a, label in ANSWERS.items()) + ")"),
    ("answers", "labeler", "typeof(labeler) = 'text'", "text"),
    ("answers", "seconds", "seconds IS NULL OR typeof(seconds) IN ('real', 'integer')", "a number or null"),
    ("answers", "answered_at", "typeof(answered_at) IN ('real', 'integer')", "a number"),
    ("answers", "undone_at", "undone_at IS NULL OR typeof(undone_at) IN ('real', 'integer')", "a number or null"),
    ("answers", "source", "source IN ('person', 'repeat')", "person or repeat"),
    ("submissions", "batch", "batch IN (SELECT id FROM batches)", "a batch that exists"),
    ("submissions", "labeler", "typeof(labeler) = 'text'", "text"),
)
"""What every row of an existing database must hold: (table, column, SQL condition, what it means)."""


def _schema_columns() -> dict[str, tuple[str, ...]]:
    db = sqlite3.connect(":memory:")
    try:
        db.executescript(_SCHEMA)
        tables = [row[0] for row in db.execute("SELECT name FROM sqlite_master WHERE type = 'table' AND "
                                                "name NOT LIKE 'sqlite_%'")]
        return {t: tuple(row[1] for row in db.execute(f"PRAGMA table_info({t})")) for t in tables}
    finally:
        db.close()


_COLUMNS = _schema_columns()
"""Each table of :data:`_SCHEMA` and its columns."""
_LIVE_INDEX = {
    "run": "CREATE UNIQUE INDEX IF NOT EXISTS one_live_answer ON answers(query) WHERE undone_at IS NULL",
    "calibrate": "CREATE UNIQUE INDEX IF NOT EXISTS one_live_answer ON answers(query, labeler) WHERE undone_at IS NULL",
}


class Conflict(Exception):
    """A write refused because the database already holds what it would contradict (an HTTP 409)."""


@dataclass(frozen=True)
class Query:
    id: int
    batch: int
    position: int
    start0: int
    start1: int
    info: dict | None = None


@dataclass(frozen=True)
class Batch:
    id: int
    round: int
    status: str
    queries: tuple[Query, ...]

    @property
    def pairs(self) -> np.ndarray:
        return np.array([[q.start0, q.start1] for q in self.queries], np.int64).reshape(-1, 2)


class LabelStore:
    """The database of one run (``labels.sqlite``) or one calibration; safe to share between threads."""

    FILE = "labels.sqlite"

    def __init__(self, path: str | Path, mode: Mode, identity: dict[str, str] | None = None):
        """Open (or create) the database. ``identity`` (e.g. the dataset's digest) is stored on creation
        and must match on every later open, so a database is never paired with another run's data."""
        self.path = Path(path)
        self.mode = mode
        self._lock = threading.RLock()
        existing = self.path.exists()
        try:
            self._db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None, timeout=30)
            self._db.row_factory = sqlite3.Row
            if existing:  # before anything is written: a file that is not ours is refused, never "repaired"
                self._check_tables()
            mode_row = self._db.execute("PRAGMA journal_mode=WAL").fetchone()
            self._db.execute("PRAGMA synchronous=FULL")  # WAL + FULL: a committed answer survives a power cut
            self._db.execute("PRAGMA foreign_keys=ON")
            with self._write():
                if not existing:
                    for statement in _SCHEMA.split(";"):
                        if statement.strip():
                            self._db.execute(statement)
                self._check_meta({"schema": SCHEMA_VERSION, "mode": mode, **(identity or {})}, existing)
                self._db.execute(_LIVE_INDEX[mode])
            if existing:
                self._check_rows()
        except sqlite3.DatabaseError as error:
            self._close_quietly()
            raise ClarifyError(f"{self.path}: not a usable label database ({one_line(str(error), 120)})") from None
        except ClarifyError:
            self._close_quietly()
            raise
        if mode_row is None or str(mode_row[0]).lower() != "wal":
            raise ClarifyError(f"{self.path}: SQLite refused WAL mode (journal_mode={mode_row and mode_row[0]})")

    def close(self) -> None:
        with self._lock:
            self._db.close()

    @contextmanager
    def _write(self) -> Iterator[sqlite3.Connection]:
        """One transaction, committed (and fsynced) on exit, rolled back on any error."""
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                yield self._db
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
            self._db.execute("COMMIT")

    def _close_quietly(self) -> None:
        db = getattr(self, "_db", None)
        if db is not None:
            with suppress(sqlite3.Error):
                db.close()

    def _check_tables(self) -> None:
        """An existing file holds every table of :data:`_SCHEMA` with its columns (more are allowed)."""
        found = {row[0] for row in self._db.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        for table, columns in _COLUMNS.items():
            if table not in found:
                raise ClarifyError(f"{self.path}: no table {table!r}: not a label database of this project "
                                   "(emptied or written by another program?)")
            have = {row[1] for row in self._db.execute(f"PRAGMA table_info({table})")}
            missing = [c for c in columns if c not in have]
            if missing:
                raise ClarifyError(f"{self.path}: table {table!r} has no column {missing[0]!r}")

    def _check_rows(self) -> None:
        """Every row holds what this module writes (SQLite stores any value in any column: a file edited by
        hand could hold a text label or an answer to no query, which reads would turn into a traceback or
        silently leave out)."""
        for table, column, condition, expected in _ROW_CHECKS:
            row = self._db.execute(f"SELECT rowid, {column} FROM {table} WHERE NOT ({condition}) LIMIT 1").fetchone()
            if row is not None:
                shown = one_line(repr(row[1]), 40)
                raise ClarifyError(f"{self.path}: table {table!r} row {row[0]}: {column} must be {expected}, "
                                   f"got {shown}")

    def _check_meta(self, expected: dict[str, str], existing: bool = False) -> None:
        stored = {row["key"]: row["value"] for row in self._db.execute("SELECT key, value FROM meta")}
        for key, value in expected.items():
            if key not in stored and existing and key in ("schema", "mode"):
                raise ClarifyError(f"{self.path}: no {key!r} record in table 'meta': not a label database of "
                                   "this project")
            if key not in stored:
                self._db.execute("INSERT INTO meta (key, value) VALUES (?, ?)", (key, value))
            elif stored[key] != value:
                raise ClarifyError(f"{self.path}: belongs to another {key} ({stored[key]!r}, expected {value!r})")

    # -- batches -------------------------------------------------------------------------------
    def _batch(self, row: sqlite3.Row) -> Batch:
        queries = tuple(
            Query(q["id"], q["batch"], q["position"], q["start0"], q["start1"],
                  json.loads(q["info"]) if q["info"] else None)
            for q in self._db.execute("SELECT * FROM queries WHERE batch = ? ORDER BY position", (row["id"],))
        )
        return Batch(row["id"], row["round"], row["status"], queries)

    def batches(self) -> list[Batch]:
        with self._lock:
            return [self._batch(row) for row in self._db.execute("SELECT * FROM batches ORDER BY id")]

    def batch(self, batch_id: int) -> Batch | None:
        with self._lock:
            row = self._db.execute("SELECT * FROM batches WHERE id = ?", (batch_id,)).fetchone()
            return None if row is None else self._batch(row)

    def add_batch(self, round_index: int, pairs: np.ndarray, infos: Sequence[dict | None] | None = None) -> Batch:
        pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
        infos = infos if infos is not None else [None] * len(pairs)
        with self._write() as db:
            if db.execute("SELECT 1 FROM batches WHERE status = 'open'").fetchone():
                raise Conflict("a batch is already open")
            cursor = db.execute("INSERT INTO batches (round, created_at, status) VALUES (?, ?, 'open')",
                                (int(round_index), time.time()))
            batch_id = int(cursor.lastrowid or 0)
            db.executemany(
                "INSERT INTO queries (batch, position, start0, start1, info) VALUES (?, ?, ?, ?, ?)",
                [(batch_id, i, int(a), int(b), None if info is None else json.dumps(info))
                 for i, ((a, b), info) in enumerate(zip(pairs.tolist(), infos, strict=True))],
            )
        batch = self.batch(batch_id)
        assert batch is not None
        return batch

    def set_status(self, batch_id: int, status: str, expect: str) -> None:
        with self._write() as db:
            changed = db.execute("UPDATE batches SET status = ? WHERE id = ? AND status = ?",
                                 (status, batch_id, expect))
            if changed.rowcount != 1:
                raise Conflict(f"batch {batch_id} is not {expect}")

    # -- answers -------------------------------------------------------------------------------
    def add_answer(self, query: Query, answer: str, labeler: str, seconds: float | None,
                   source: str = "person") -> int:
        """Store one answer (committed before returning); Conflict when the query already has a live one."""
        label = int(ANSWERS[answer])
        with self._write() as db:
            status = db.execute("SELECT status FROM batches WHERE id = ?", (query.batch,)).fetchone()
            if status is None or status["status"] != "open":
                raise Conflict(f"batch {query.batch} is closed")
            if self.mode == "calibrate" and db.execute(
                    "SELECT 1 FROM submissions WHERE batch = ? AND labeler = ?", (query.batch, labeler)).fetchone():
                raise Conflict(f"{labeler} has already sent batch {query.batch}")
            try:
                cursor = db.execute(
                    "INSERT INTO answers (query, start0, start1, answer, label, seconds, labeler, answered_at, source)"
                    " VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                    (query.id, query.start0, query.start1, answer, label, seconds, labeler, time.time(), source),
                )
            except sqlite3.IntegrityError:
                raise Conflict(f"query {query.id} is already answered") from None
            return int(cursor.lastrowid or 0)

    def undo_last(self, batch_id: int, labeler: str) -> dict | None:
        """Mark ``labeler``'s latest live answer in an open batch undone; returns it, or None when there is none."""
        with self._write() as db:
            row = db.execute(
                "SELECT a.* FROM answers a JOIN queries q ON a.query = q.id JOIN batches b ON q.batch = b.id"
                " WHERE q.batch = ? AND b.status = 'open' AND a.labeler = ? AND a.source = 'person'"
                " AND a.undone_at IS NULL ORDER BY a.id DESC LIMIT 1",
                (batch_id, labeler),
            ).fetchone()
            if row is None:
                return None
            db.execute("UPDATE answers SET undone_at = ? WHERE id = ?", (time.time(), row["id"]))
            return dict(row)

    def live_answers(self, batch_id: int | None = None, labeler: str | None = None) -> list[dict]:
        """Live (not undone) answers in the order of their batches and queries."""
        where: list[str] = ["a.undone_at IS NULL"]
        args: list[Any] = []
        if batch_id is not None:
            where.append("q.batch = ?")
            args.append(batch_id)
        if labeler is not None:
            where.append("a.labeler = ?")
            args.append(labeler)
        with self._lock:
            rows = self._db.execute(
                "SELECT a.*, q.batch AS batch, q.position AS position, b.round AS round, b.status AS batch_status,"
                " q.info AS info FROM answers a JOIN queries q ON a.query = q.id JOIN batches b ON q.batch = b.id"
                f" WHERE {' AND '.join(where)} ORDER BY q.batch, q.position, a.id",
                args,
            ).fetchall()
        return [dict(row) for row in rows]

    def all_answers(self) -> list[dict]:
        """Every answer ever given, undone ones included, in the order given."""
        with self._lock:
            return [dict(row) for row in self._db.execute("SELECT * FROM answers ORDER BY id")]

    def previous_answer(self, start0: int, start1: int, before_batch: int) -> dict | None:
        """A live answer to the same two segments (either order) in an earlier batch."""
        with self._lock:
            row = self._db.execute(
                "SELECT a.* FROM answers a JOIN queries q ON a.query = q.id WHERE q.batch < ? AND a.undone_at IS NULL"
                " AND ((a.start0 = ? AND a.start1 = ?) OR (a.start0 = ? AND a.start1 = ?)) ORDER BY a.id LIMIT 1",
                (before_batch, start0, start1, start1, start0),
            ).fetchone()
        return None if row is None else dict(row)

    def submit(self, batch_id: int, labeler: str) -> None:
        with self._write() as db:
            try:
                db.execute("INSERT INTO submissions (batch, labeler, submitted_at) VALUES (?, ?, ?)",
                           (batch_id, labeler, time.time()))
            except sqlite3.IntegrityError:
                raise Conflict(f"{labeler} has already sent batch {batch_id}") from None

    def submitted(self, batch_id: int, labeler: str) -> bool:
        with self._lock:
            return self._db.execute("SELECT 1 FROM submissions WHERE batch = ? AND labeler = ?",
                                    (batch_id, labeler)).fetchone() is not None

    def segment_starts(self) -> set[int]:
        """Every segment start any query shows (the only videos the app serves)."""
        with self._lock:
            rows = self._db.execute("SELECT start0, start1 FROM queries").fetchall()
        return {int(v) for row in rows for v in row}

    def meta(self) -> dict[str, Any]:
        with self._lock:
            return {row["key"]: row["value"] for row in self._db.execute("SELECT key, value FROM meta")}


def labels_arrays(answers: list[dict]) -> dict[str, np.ndarray]:
    """Live answers as the run contract's ``labels.npz`` arrays (start0, start1, label, round)."""
    return {
        "start0": np.array([a["start0"] for a in answers], np.int64),
        "start1": np.array([a["start1"] for a in answers], np.int64),
        "label": np.array([a["label"] for a in answers], np.int8),
        "round": np.array([a["round"] for a in answers], np.int32),
    }
