"""Entry points for ``clarify label``: serve a human run, export its labels, train its policy, and the
human columns of ``clarify report``.

A human run is an ordinary run directory plus ``labels.sqlite`` (every answer) and ``videos/``
(the segment videos). ``labels.npz`` keeps the run contract; the pipeline rewrites it from its own
buffer after every batch it learns from, and :func:`export` writes it from the database (every
live answer, the open batch's too).
"""

from __future__ import annotations

import ipaddress
import re
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from clarify.configs import METHOD_INFO, RunConfig, from_dict, method_info
from clarify.errors import ClarifyError
from clarify.feedback.labels import Label, is_answered
from clarify.label_app.store import LabelStore, labels_arrays
from clarify.label_app.videos import DEFAULT_SIZE, DatasetRenderer, Renderer, VideoCache
from clarify.runs import RunDir, file_digest, require_directory, save_npz

TOKEN_PATTERN = re.compile(r"[A-Za-z0-9_.~-]{16,256}")
VIDEOS = "videos"


class HumanTeacher:
    """The teacher of a human run inside the pipeline: people answer through the app, never this."""

    def label(self, queries: np.ndarray) -> np.ndarray:
        raise ClarifyError("this run is labelled by people: answer its pending queries with `clarify label serve`")


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def check_bind(host: str, port: int, token: str | None) -> None:
    """A non-loopback bind needs a token; a token must be long and URL-safe."""
    if not 0 < port < 65536:
        raise ClarifyError(f"port must be in [1, 65535], got {port}")
    if token is not None and not TOKEN_PATTERN.fullmatch(token):
        raise ClarifyError("token must be 16-256 characters from A-Z a-z 0-9 _ . ~ - "
                           "(e.g. python -c 'import secrets; print(secrets.token_urlsafe())')")
    if not is_loopback(host) and token is None:
        raise ClarifyError(f"binding to {host} exposes the page beyond this machine: pass a --token "
                           "(e.g. python -c 'import secrets; print(secrets.token_urlsafe())')")


def check_listen(host: str, port: int) -> None:
    """The server could listen on ``host:port`` now (checked before anything is written, not held)."""
    import socket

    family = socket.AF_INET6 if ":" in host else socket.AF_INET  # as uvicorn binds
    with socket.socket(family, socket.SOCK_STREAM) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as uvicorn's own socket
        try:
            probe.bind((host.strip("[]"), port))
        except (OSError, UnicodeError) as error:
            reason = getattr(error, "strerror", None) or error
            raise ClarifyError(f"cannot listen on {host}:{port} ({reason}); pass another --host or --port") from None


def check_video_size(size: int) -> None:
    from clarify.data.render import MAX_SIZE, MIN_SIZE

    if not MIN_SIZE <= size <= MAX_SIZE:
        raise ClarifyError(f"--video-size must be in [{MIN_SIZE}, {MAX_SIZE}] pixels, got {size}")


def check_renderable(dataset: Any, path: str | Path) -> None:
    if dataset.qpos is None:
        raise ClarifyError(f"{path}: has no recorded simulator states, so its segments cannot be shown")


def store_path(run_dir: str | Path) -> Path:
    return Path(run_dir) / LabelStore.FILE


def is_human_run(run_dir: str | Path) -> bool:
    return store_path(run_dir).is_file()


def check_asks_queries(method: str) -> None:
    """A human run's method must ask for labels: one whose feedback protocol is None (iql-gt, iql-zero, bc)
    would never show a query."""
    if not method_info(method).asks_queries:
        asking = [name for name, info in METHOD_INFO.items() if info.asks_queries]
        raise ClarifyError(f"method {method!r} asks no queries, so people would have nothing to label; "
                           f"a human run needs one of {', '.join(asking)}")


def check_resume_options(run_dir: str | Path, given: dict[str, Any]) -> None:
    """On a run that exists, the options given (``{"--task": "hammer", ...}``, None: not given) must be the
    stored run's; one line names each that differs, with both values."""
    from clarify.tasks import feedback_budget

    payload = RunDir(run_dir).read_config()
    stored = {"--task": payload["task"], "--method": payload["method"], "--seed": payload["seed"],
              "--feedback": payload.get("feedback"), "--query-batch": payload.get("query_batch"),
              "--profile": payload.get("profile"), "--dataset": payload.get("dataset")}
    differing = []
    for flag, value in given.items():
        if value is None or flag not in stored:
            continue
        if flag == "--feedback":
            value = feedback_budget(payload["task"], value)  # 0 = the paper's budget, as a new run resolves it
        elif flag == "--dataset":
            value = str(Path(value).resolve())
        if value != stored[flag]:
            differing.append(f"{flag} {stored[flag]} (given {value})")
    if differing:
        raise ClarifyError(f"{run_dir} holds a run with {', '.join(differing)}; leave these options out to resume "
                           "it, or start a new run in another --run folder")


def _open_run(run_dir: Path, config: RunConfig | None, dataset: str | Path | None, profile: str | None,
              progress: bool = False) -> Any:
    from clarify.pipeline import Run

    run_dir = Path(run_dir)
    if (run_dir / "config.json").is_file():
        payload = RunDir(run_dir).read_config()
        stored = from_dict(payload)
        config = config or stored
        dataset = dataset or payload.get("dataset")
        profile = profile or payload.get("profile")
    if config is None or dataset is None:
        raise ClarifyError(f"{run_dir} holds no run yet (no config.json): give the task, method and dataset "
                           "to start one")
    check_asks_queries(config.method)
    return Run(config, dataset, run_dir, teacher=HumanTeacher(), progress=progress, profile=profile)


def _check_labelled_here(run: Any) -> None:
    """A run directory without ``labels.sqlite`` that holds labels or a summary was labelled by the scripted
    teacher: it cannot become a human run (a database beside it would make ``clarify train`` refuse it)."""
    from clarify.pipeline import LOOP_CHECKPOINT

    root = run.dir.root
    if is_human_run(root):
        return
    if run.dir.summary.is_file():
        raise ClarifyError(f"{root} holds a finished run of the scripted teacher (summary.json, no "
                           f"{LabelStore.FILE}); start a human run in a new --run folder")
    progress = run.dir.load_checkpoint(LOOP_CHECKPOINT)
    labels = len(progress["buffer"]["label"]) if isinstance(progress, dict) else 0
    if labels:
        raise ClarifyError(f"{root} holds a run with {labels} labels of the scripted teacher (no "
                           f"{LabelStore.FILE}); start a human run in a new --run folder")


def _url(host: str, port: int, token: str | None) -> str:
    shown = f"[{host}]" if ":" in host else host
    return f"http://{shown}:{port}/" + (f"?token={token}" if token else "")


def _uvicorn(app: Any, host: str, port: int, token: str | None, log_level: str) -> None:
    import uvicorn

    print(f"labelling page: {_url(host, port, token)}", flush=True)
    # No access log: request lines would carry the token.
    uvicorn.run(app, host=host, port=port, log_level=log_level, access_log=False)


@contextmanager
def run_session(
    run_dir: str | Path,
    config: RunConfig | None = None,
    dataset: str | Path | None = None,
    profile: str | None = None,
    video_size: int = DEFAULT_SIZE,
    renderer: Renderer | None = None,
    log: Callable[[str], None] = print,
) -> Iterator[Any]:
    """The started :class:`~clarify.label_app.session.RunSession` of a human run, the run directory locked
    while the ``with`` block runs (a second server, or a ``clarify train`` on it, is refused)."""
    from clarify.label_app.session import RunSession

    check_video_size(video_size)
    run = _open_run(Path(run_dir), config, dataset, profile)
    _check_labelled_here(run)
    if renderer is None:
        check_renderable(run.dataset, run.dataset_path)
    with run.dir.lock():
        _check_labelled_here(run)  # again: a scripted run may have written between the check and the lock
        run.open()  # the first write
        try:
            digest = run.dir.read_config()["dataset_sha256"]
            store = LabelStore(store_path(run.dir.root), "run", {"dataset_sha256": digest})
            videos = VideoCache(run.dir.root / VIDEOS, run.config.segment_length, video_size,
                                renderer or DatasetRenderer(run.dataset, run.config.segment_length, video_size))
            session = RunSession(run, store, videos, log)
            try:
                session.start()
                yield session
            finally:
                session.wait_idle(0)
                session.close()
        finally:
            writer = getattr(run, "_writer", None)
            if writer is not None:
                writer.close()


def serve(
    run_dir: str | Path,
    host: str = "127.0.0.1",
    port: int = 8000,
    token: str | None = None,
    *,
    config: RunConfig | None = None,
    dataset: str | Path | None = None,
    profile: str | None = None,
    video_size: int = DEFAULT_SIZE,
    renderer: Renderer | None = None,
    log_level: str = "warning",
) -> None:
    """Start or resume the human run in ``run_dir`` and serve its labelling page until interrupted.

    A new run needs ``config`` (task, method, budget, M, ...) and ``dataset``; an existing one is
    resumed from its ``config.json`` (given ones must then match it). A non-loopback ``host`` needs
    a ``token``, which every request must then carry.
    """
    from clarify.label_app.app import LOOPBACK_HOSTS, create_app

    check_bind(host, port, token)
    check_listen(host, port)
    with run_session(run_dir, config, dataset, profile, video_size, renderer) as session:
        app = create_app(session, token, LOOPBACK_HOSTS if is_loopback(host) and token is None else None)
        _uvicorn(app, host, port, token, log_level)


def export(run_dir: str | Path) -> Path:
    """Write ``labels.npz`` (the run contract: start0, start1, label, round) from every live answer in the
    run's database; refused while a server holds the run. Returns the path."""
    run = RunDir(require_directory(run_dir))
    if not is_human_run(run.root):
        raise ClarifyError(f"{run.root}: no {LabelStore.FILE} (not a human run)")
    with run.lock():
        store = LabelStore(store_path(run.root), "run")
        try:
            answers = store.live_answers()
        finally:
            store.close()
        return save_npz(run.labels, **labels_arrays(answers))


def train_policy(run_dir: str | Path, progress: bool = True) -> dict:
    """Train and evaluate the policy of a human run whose label budget is spent; returns the summary."""
    run_dir = require_directory(run_dir)
    if not is_human_run(run_dir):
        raise ClarifyError(f"{run_dir}: no {LabelStore.FILE} (not a human run)")
    run = _open_run(run_dir, None, None, None, progress=progress)
    store = LabelStore(store_path(run_dir), "run")
    try:
        learnt = sum(len(b.queries) for b in store.batches() if b.status == "trained")
    finally:
        store.close()
    if learnt < run.budget:
        raise ClarifyError(f"{run_dir}: {learnt} of {run.budget} labels learnt so far; finish labelling with "
                           "`clarify label serve` first")
    return run.execute()


def human_columns(run_dir: str | Path) -> dict | None:
    """The real-human table's columns for a human run (None for any other run).

    ``human_clarity_ratio``: share of the person's answers that are not "can't tell";
    ``human_accuracy``: share of the clear answers that agree with the true-return order (pairs of
    equal return left out), the paper's accuracy; ``scripted_clarity_ratio`` and
    ``agreement_with_scripted``: the run's scripted teacher (its skip rate) on the same pairs, and
    how often its clear answers equal the person's clear ones.
    """
    from clarify.data.io import load_dataset
    from clarify.data.segments import SegmentIndex
    from clarify.feedback.teacher import ScriptedTeacher

    run = RunDir(run_dir)
    if not is_human_run(run.root):
        return None
    payload = run.read_config()
    config = from_dict(payload)
    dataset_path = Path(payload["dataset"])
    if file_digest(dataset_path) != payload.get("dataset_sha256"):
        raise ClarifyError(f"{dataset_path}: not the dataset this run was labelled on (its content changed)")
    store = LabelStore(store_path(run.root), "run")
    try:
        answers = store.live_answers()
    finally:
        store.close()
    arrays = labels_arrays(answers)
    human = arrays["label"]
    out: dict[str, Any] = {"human_labels": len(human), "labelers": sorted({a["labeler"] for a in answers}),
                           "human_clarity_ratio": None, "human_accuracy": None,
                           "scripted_clarity_ratio": None, "agreement_with_scripted": None}
    if not len(human):
        return out
    dataset = load_dataset(dataset_path)
    segments = SegmentIndex.of(dataset, config.segment_length)
    teacher = ScriptedTeacher(dataset, segments, config.teacher, np.random.default_rng(config.seed))
    queries = np.stack([arrays["start0"], arrays["start1"]], axis=1)
    returns = teacher.segment_returns(queries.ravel()).reshape(-1, 2)
    scripted = teacher.label(queries)
    clear = is_answered(human)
    decided = clear & (returns[:, 0] != returns[:, 1])
    truth = np.where(returns[:, 1] > returns[:, 0], Label.SECOND, Label.FIRST)
    both = clear & is_answered(scripted)
    out["human_clarity_ratio"] = float(clear.mean())
    out["human_accuracy"] = float((human[decided] == truth[decided]).mean()) if decided.any() else None
    out["scripted_clarity_ratio"] = float(is_answered(scripted).mean())
    out["agreement_with_scripted"] = float((human[both] == scripted[both]).mean()) if both.any() else None
    return out
