"""Calibrating the scripted teacher to a person (the paper's return-difference experiment).

``calibrate`` draws pairs at controlled true-return differences (RD; the paper's 300 / 100 / 10 for
Metaworld tasks and 30 / 10 / 1 for DMControl, with 50-step segments; other segment lengths scale
them by H / 50), 20 per RD, shuffled, and serves them. When a person has answered every pair their
results are written to ``calibration-<labeler>.json`` and ``figures/calibration-<labeler>.png``:
clarity ratio and accuracy per RD (the paper's figure), and the scripted teacher that best
reproduces the answers:

- the skip rate epsilon: the threshold epsilon * H * r_avg that best separates the person's "can't
  tell" answers from the others, on the return gap (the paper's rule) or, if that fits better, on
  the larger return (B-Pref's rule);
- for the clear answers, either a mistake probability (the better segment, flipped with
  probability p) or, if its likelihood is higher, B-Pref's Boltzmann rationality beta.

``teacher`` in the results holds those as ``TeacherConfig`` settings, ready for a simulated sweep.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from clarify.data.dataset import OfflineDataset
from clarify.data.segments import SegmentIndex
from clarify.errors import ClarifyError
from clarify.feedback.labels import Label
from clarify.feedback.queries import sample_queries
from clarify.label_app.store import LabelStore
from clarify.label_app.videos import DEFAULT_SIZE, DatasetRenderer, Renderer, VideoCache
from clarify.runs import file_digest, owner_file, write_json
from clarify.tasks import get_task

PAPER_RD = {"metaworld": (300.0, 100.0, 10.0), "dmc": (30.0, 10.0, 1.0)}
"""The paper's return differences for 50-step segments (figure "human_get_confused")."""
PAPER_SEGMENT_LENGTH = 50
PAIRS_PER_RD = 20
RD_TOLERANCE = 0.1
"""A pair counts for an RD when its return gap is within 10% of it; otherwise the closest pairs are used."""


def return_differences(task: str, segment_length: int) -> tuple[float, ...]:
    scale = segment_length / PAPER_SEGMENT_LENGTH
    return tuple(rd * scale for rd in PAPER_RD[get_task(task).suite])


def draw_pairs(
    segments: SegmentIndex, rewards: np.ndarray, rds: tuple[float, ...], per_rd: int, rng: np.random.Generator,
    pool_size: int = 50_000,
) -> tuple[np.ndarray, list[dict]]:
    """``(n, 2)`` distinct pairs, ``per_rd`` for each RD, shuffled; and per pair {"rd", "gap", "returns"}."""
    pool = sample_queries(segments, rng, pool_size)
    pool = np.unique(np.sort(pool, axis=1), axis=0)
    pool = pool[rng.permutation(len(pool))]
    flip = rng.random(len(pool)) < 0.5  # which segment is shown left is random
    pool[flip] = pool[flip, ::-1]
    returns = segments.segment_sums(rewards.astype(np.float64), pool.ravel()).reshape(-1, 2)
    gaps = np.abs(returns[:, 0] - returns[:, 1])
    used = np.zeros(len(pool), bool)
    chosen: list[int] = []
    targets: list[float] = []
    for rd in rds:
        distance = np.where(used, np.inf, np.abs(gaps - rd))
        close = np.flatnonzero(distance <= RD_TOLERANCE * rd)
        picked = close[:per_rd] if len(close) >= per_rd else np.argsort(distance, kind="stable")[:per_rd]
        if np.isinf(distance[picked]).any():
            raise ClarifyError(f"the dataset has too few distinct segment pairs for {per_rd} pairs per RD")
        used[picked] = True
        chosen.extend(picked.tolist())
        targets.extend([rd] * len(picked))
    order = rng.permutation(len(chosen))
    index = np.asarray(chosen)[order]
    infos = [{"rd": float(np.asarray(targets)[i]), "gap": float(gaps[j]), "returns": returns[j].tolist()}
             for i, j in zip(order, index, strict=True)]
    return pool[index], infos


# -- fitting ------------------------------------------------------------------------------------
def fit_threshold(values: np.ndarray, skipped: np.ndarray) -> tuple[float, float]:
    """The threshold t of "skip iff value < t" that agrees with ``skipped`` most often: (t, agreement).

    Among equally good thresholds the middle one is taken.
    """
    values = np.asarray(values, np.float64)
    skipped = np.asarray(skipped, bool)
    ordered = np.unique(values)
    above_all = ordered[-1] + 1e-9 * (1 + abs(ordered[-1]))
    candidates = np.concatenate([[0.0], (ordered[:-1] + ordered[1:]) / 2, [above_all]])
    predicted = values[None, :] < candidates[:, None]  # (T, n)
    agreement = (predicted == skipped[None, :]).mean(axis=1)
    best = np.flatnonzero(agreement == agreement.max())
    return float(candidates[best[len(best) // 2]]), float(agreement.max())


def fit_preferences(diff: np.ndarray, chose_second: np.ndarray) -> dict[str, Any]:
    """Two one-parameter models of the clear answers, by maximum likelihood.

    ``diff`` = R1 - R0 (pairs with diff 0 left out by the caller). Mistake model: the better segment,
    flipped with probability p; Boltzmann model: P(second) = sigmoid(beta * diff) (B-Pref).
    """
    diff = np.asarray(diff, np.float64)
    y = np.asarray(chose_second, bool)
    correct = y == (diff > 0)
    wrong = int((~correct).sum())
    p = min(wrong / len(correct), 0.5)  # the MLE (a person worse than chance is still modelled as chance)
    loglik_mistake = (len(correct) - wrong) * float(np.log1p(-p)) + (wrong * float(np.log(p)) if wrong else 0.0)
    betas = np.geomspace(1e-5, 1e2, 701)
    logits = betas[:, None] * np.where(y, diff, -diff)[None, :]
    loglik = -np.sum(np.logaddexp(0.0, -logits), axis=1)
    best = int(np.argmax(loglik))
    return {"mistake_prob": p, "loglik_mistake": loglik_mistake,
            "rationality": float(betas[best]), "loglik_rationality": float(loglik[best])}


def analyse(answers: list[dict], scale: float) -> dict[str, Any]:
    """Per-RD clarity and accuracy, and the fitted teacher, from one labeler's answers.

    ``scale`` = H * r_avg, the unit of the skip rate (Section 5.1).
    """
    info = [a["info"] for a in answers]
    rd = np.array([i["rd"] for i in info])
    returns = np.array([i["returns"] for i in info], np.float64).reshape(-1, 2)
    label = np.array([a["label"] for a in answers])
    skipped = label == Label.NO_COP
    diff = returns[:, 1] - returns[:, 0]
    decided = ~skipped & (diff != 0)
    correct = (label == Label.SECOND) == (diff > 0)
    per_rd = []
    for value in sorted(set(rd.tolist()), reverse=True):
        mine = rd == value
        clear = mine & decided
        per_rd.append({
            "rd": value, "pairs": int(mine.sum()), "mean_gap": float(np.abs(diff[mine]).mean()),
            "clarity_ratio": float((~skipped[mine]).mean()),
            "accuracy": float(correct[clear].mean()) if clear.any() else None,
        })
    gap_t, gap_agreement = fit_threshold(np.abs(diff), skipped)
    max_t, max_agreement = fit_threshold(returns.max(axis=1), skipped)
    rule, threshold, agreement = ("gap", gap_t, gap_agreement) if gap_agreement >= max_agreement else (
        "bpref", max_t, max_agreement)
    teacher: dict[str, Any] = {"skip_rule": rule, "skip_rate": threshold / scale if scale > 0 else 0.0,
                               "rationality": None, "mistake_prob": 0.0}
    fit: dict[str, Any] = {"skip_agreement": agreement, "skip_agreement_gap_rule": gap_agreement,
                           "skip_agreement_bpref_rule": max_agreement}
    if decided.any():
        preferences = fit_preferences(diff[decided], label[decided] == Label.SECOND)
        fit.update(preferences)
        if preferences["loglik_rationality"] > preferences["loglik_mistake"]:
            teacher["rationality"] = preferences["rationality"]
        else:
            teacher["mistake_prob"] = preferences["mistake_prob"]
    return {"answers": len(answers), "clarity_ratio": float((~skipped).mean()),
            "accuracy": float(correct[decided].mean()) if decided.any() else None,
            "per_rd": per_rd, "fit": fit, "teacher": teacher}


def plot(results: dict, out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from clarify.runs import atomic_write

    rows = results["per_rd"]
    names = [f"RD {r['rd']:g}" for r in rows]
    x = np.arange(len(rows))
    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.bar(x - 0.2, [r["clarity_ratio"] for r in rows], 0.4, label="clarity ratio")
    ax.bar(x + 0.2, [np.nan if r["accuracy"] is None else r["accuracy"] for r in rows], 0.4, label="accuracy")
    ax.set_xticks(x, names)
    ax.set_ylim(0, 1.05)
    ax.set_title(f"{results['task']}: {results['labeler']} (fitted eps = {results['teacher']['skip_rate']:.2f})")
    ax.legend(loc="lower right")
    fig.tight_layout()
    atomic_write(out, lambda tmp: fig.savefig(tmp))
    plt.close(fig)
    return out


# -- the session ----------------------------------------------------------------------------------
def calibrate(
    task: str,
    dataset: str | Path,
    out: str | Path,
    host: str = "127.0.0.1",
    port: int = 8000,
    token: str | None = None,
    *,
    segment_length: int = PAPER_SEGMENT_LENGTH,
    pairs_per_rd: int = PAIRS_PER_RD,
    seed: int = 0,
    video_size: int = DEFAULT_SIZE,
    renderer: Renderer | None = None,
    log_level: str = "warning",
) -> None:
    """Serve a calibration in ``out`` (created, or resumed with the same pairs) until interrupted."""
    from clarify.label_app.app import LOOPBACK_HOSTS, create_app
    from clarify.label_app.service import _uvicorn, check_bind, check_listen, is_loopback

    check_bind(host, port, token)
    check_listen(host, port)
    session, lock = open_calibration(task, dataset, out, segment_length=segment_length, pairs_per_rd=pairs_per_rd,
                                     seed=seed, video_size=video_size, renderer=renderer)
    try:
        session.start()
        app = create_app(session, token, LOOPBACK_HOSTS if is_loopback(host) and token is None else None)
        _uvicorn(app, host, port, token, log_level)
    finally:
        session.close()
        lock.release()


def open_calibration(task: str, dataset: str | Path, out: str | Path, *, segment_length: int = PAPER_SEGMENT_LENGTH,
                     pairs_per_rd: int = PAIRS_PER_RD, seed: int = 0, video_size: int = DEFAULT_SIZE,
                     renderer: Renderer | None = None) -> tuple[Any, Any]:
    """The calibration session in ``out`` (locked: returns the session and the held lock).

    Everything is checked, and a new calibration's pairs drawn, before anything is written.
    """
    from clarify.configs import SEED_LIMIT
    from clarify.data.io import load_dataset
    from clarify.label_app.service import VIDEOS, check_renderable, check_video_size
    from clarify.label_app.session import CalibrationSession
    from clarify.runs import RunLock, check_writable

    spec = get_task(task)
    if pairs_per_rd < 1:
        raise ClarifyError(f"--pairs-per-rd must be >= 1, got {pairs_per_rd}")
    if segment_length < 1:
        raise ClarifyError(f"--segment-length must be >= 1, got {segment_length}")
    if not 0 <= seed < SEED_LIMIT:
        raise ClarifyError(f"--seed must be in [0, 2**32), got {seed}")
    check_video_size(video_size)
    out = Path(out)
    _check_not_a_run(out)
    dataset_path = Path(dataset)
    data: OfflineDataset = load_dataset(dataset_path)
    if data.task != spec.name:
        raise ClarifyError(f"{dataset_path}: dataset is for task {data.task!r}, not {spec.name!r}")
    if renderer is None:
        check_renderable(data, dataset_path)
    segments = SegmentIndex.of(data, segment_length)
    rds = return_differences(spec.name, segment_length)
    identity = {"dataset_sha256": file_digest(dataset_path), "task": spec.name,
                "segment_length": str(segment_length), "pairs_per_rd": str(pairs_per_rd), "seed": str(seed)}

    def draw() -> tuple[np.ndarray, list[dict]]:
        return draw_pairs(segments, data.rewards, rds, pairs_per_rd, np.random.default_rng(seed))

    fresh = None if (out / LabelStore.FILE).exists() else draw()
    out = check_writable(out)
    lock = RunLock(out).acquire()
    try:
        store = LabelStore(out / LabelStore.FILE, "calibrate", identity)
        if not store.batches():
            store.add_batch(0, *(fresh or draw()))
        scale = segment_length * data.r_avg

        def finish(labeler: str) -> dict:
            answers = store.live_answers(labeler=labeler)
            for a in answers:
                a["info"] = json.loads(a["info"])
            results = {"task": spec.name, "labeler": labeler, "dataset": str(dataset_path.resolve()),
                       "segment_length": segment_length, "r_avg": data.r_avg, **analyse(answers, scale)}
            write_json(out / f"calibration-{labeler}.json", results)
            (out / "figures").mkdir(exist_ok=True)
            results["figure"] = str(plot(results, out / "figures" / f"calibration-{labeler}.png"))
            return results

        render = renderer or DatasetRenderer(data, segment_length, video_size)
        videos = VideoCache(out / VIDEOS, segment_length, video_size, render)
        return CalibrationSession(store, videos, spec.name, finish), lock
    except BaseException:
        lock.release()
        raise


def _check_not_a_run(out: Path) -> None:
    """A calibration's database in a run directory would make it a human run (``clarify train`` refuses it)."""
    if name := owner_file(out):
        raise ClarifyError(f"{out} holds a run or a sweep ({name}): a calibration needs a folder of its own")
