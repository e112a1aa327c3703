"""LiRE's listwise feedback (Choi et al., ICML 2024): ranked lists of segments built by binary insertion.

A ranked list (LiRE's RLT) is a sequence of *groups* ordered from least to most preferred; the
segments in one group are tied. A list starts with one comparison of two fresh segments; each
further segment is placed by a binary search over the groups, comparing it with a uniformly random
member of the middle group (BASELINES.md 3.2). Every answered comparison is one label of the budget.

Differences from LiRE's code, on purpose:

- **Q is never crossed and no answer is wasted.** LiRE checks the list's budget Q only before
  sampling a segment and discards an insertion whose search crossed Q (its answers are lost). Here a
  new insertion starts only if its worst case fits: a search over ``g`` groups needs at most
  ``g.bit_length()`` comparisons, so when ``used + g.bit_length() > Q`` the list is closed and a
  new one starts. A list therefore uses at most Q comparisons and may close up to
  ``g.bit_length() - 1`` comparisons early; those comparisons go to the next list, not lost.
- **An insertion cut by the end of a round or of the budget still counts.** Its answers so far
  bound the segment between two groups; by transitivity it is better than every group below the
  search window and worse than every group above it, and those pairs train the reward model.
- **A segment is never inserted twice into one list** (LiRE samples with replacement).
- **The teacher's no_cop (and equal) answer is a tie**: the segment joins that group. Pairs inside a
  group are not preference pairs by default (the CLARIFY paper's protocol: no_cop is excluded from
  reward learning); ``use_equal_pairs`` restores LiRE's own training on them as 0.5/0.5 targets.

Training pairs are all pairs across groups of one list, oriented (worse, better) with label
SECOND, never pairs across lists. The orientation is fixed, not randomised: the Bradley-Terry and
linear-BT losses are symmetric under swapping a pair and its label, so orientation cannot bias them.
"""

from __future__ import annotations

import copy

import numpy as np

from clarify.configs import ListwiseConfig
from clarify.data.segments import SegmentIndex
from clarify.errors import ClarifyError
from clarify.feedback.labels import Label
from clarify.feedback.queries import sample_queries


class ListwiseFeedback:
    """LiRE's ranked-list feedback as a ``FeedbackProtocol``: one comparison per ``propose``."""

    name = "listwise"

    def __init__(self, config: ListwiseConfig | None = None):
        self.config = config or ListwiseConfig()
        self.lists: list[list[list[int]]] = []
        """Every ranked list: groups from least to most preferred, each a list of segment starts."""
        self.list_comparisons: list[int] = []
        """Answered comparisons charged to each list."""
        self._pending: dict | None = None
        """The list start or insertion in progress: ``kind``, ``query`` (``None`` between comparisons),
        and for an insertion ``segment`` and the search window ``low``/``high`` over group indices."""

    @property
    def comparisons(self) -> int:
        """Answered comparisons so far (every one charged to the budget)."""
        return sum(self.list_comparisons)

    # -- asking ----------------------------------------------------------------------------------
    def propose(self, context, rng: np.random.Generator, remaining: int, first_round: bool) -> np.ndarray:
        """The next comparison, ``(1, 2)``: each depends on the last answer, so never more than one."""
        if remaining < 1:
            raise ClarifyError(f"no label left to ask for (remaining = {remaining})")
        if self._pending is None:
            self._pending = self._begin(context.segments, rng)
        pending = self._pending
        if pending["query"] is None:
            groups = self.lists[-1]
            middle = groups[(pending["low"] + pending["high"]) // 2]
            pending["query"] = [pending["segment"], int(middle[rng.integers(len(middle))])]
        return np.array([pending["query"]], np.int64)

    def _begin(self, segments: SegmentIndex, rng: np.random.Generator) -> dict:
        """Start an insertion into the current list if its worst case fits in Q, else start a new list."""
        if self.lists:
            groups = self.lists[-1]
            members = {start for group in groups for start in group}
            worst_case = len(groups).bit_length()
            fits = self.list_comparisons[-1] + worst_case <= self.config.comparisons_per_list
            if fits and len(members) < len(segments):
                segment = int(segments.sample(rng, 1)[0])
                while segment in members:
                    segment = int(segments.sample(rng, 1)[0])
                return {"kind": "insert", "segment": segment, "low": 0, "high": len(groups), "query": None}
        first, second = sample_queries(segments, rng, 1)[0]
        return {"kind": "start", "query": [int(first), int(second)]}

    def receive(self, queries: np.ndarray, labels: np.ndarray) -> None:
        """Place the answer to the last proposed comparison; charge it to the current list."""
        queries = np.asarray(queries).reshape(-1, 2)
        labels = np.asarray(labels).reshape(-1)
        pending = self._pending
        if pending is None or pending["query"] is None:
            raise ClarifyError("listwise feedback received an answer it did not ask for")
        if len(queries) != 1 or len(labels) != 1 or queries[0].tolist() != pending["query"]:
            raise ClarifyError(f"listwise feedback expected the answer to {pending['query']}, got {queries.tolist()}")
        try:
            label = Label(int(labels[0]))
        except ValueError:
            raise ClarifyError(f"unknown label {labels[0]}") from None
        tie = label in (Label.NO_COP, Label.EQUAL)
        first, second = pending["query"]
        if pending["kind"] == "start":
            if tie:
                groups = [[first, second]]
            else:
                groups = [[second], [first]] if label == Label.FIRST else [[first], [second]]
            self.lists.append(groups)
            self.list_comparisons.append(1)
            self._pending = None
            return
        self.list_comparisons[-1] += 1
        groups = self.lists[-1]
        middle = (pending["low"] + pending["high"]) // 2
        if tie:
            groups[middle].append(first)
            self._pending = None
            return
        if label == Label.FIRST:  # the new segment is better than the middle group
            pending["low"] = middle + 1
        else:
            pending["high"] = middle
        if pending["low"] == pending["high"]:
            groups.insert(pending["low"], [first])
            self._pending = None
        else:
            pending["query"] = None

    # -- training pairs --------------------------------------------------------------------------
    def training_pairs(self, queries: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """All cross-group pairs within each list as (worse, better) with label SECOND, plus (with
        ``use_equal_pairs``) the pairs inside a group as EQUAL. ``queries``/``labels`` are every asked
        comparison; they must be the ones this protocol proposed (checked by count)."""
        if len(queries) != self.comparisons:
            raise ClarifyError(
                f"listwise feedback answered {self.comparisons} comparisons but was given {len(queries)} labels"
            )
        pairs, pair_labels = [], []
        for groups in self.lists:
            starts = np.array([start for group in groups for start in group], np.int64)
            rank = np.repeat(np.arange(len(groups)), [len(group) for group in groups])
            i, j = np.triu_indices(len(starts), 1)  # flattened worst → best, so rank[i] <= rank[j]
            keep = rank[i] < rank[j]
            if self.config.use_equal_pairs:
                keep |= rank[i] == rank[j]
            pairs.append(np.stack([starts[i[keep]], starts[j[keep]]], axis=1))
            pair_labels.append(np.where(rank[i[keep]] < rank[j[keep]], Label.SECOND, Label.EQUAL))
        if self._pending is not None and self._pending["kind"] == "insert":
            pairs.append(self._pending_pairs())
            pair_labels.append(np.full(len(pairs[-1]), Label.SECOND))
        if not pairs:
            return np.zeros((0, 2), np.int64), np.zeros(0, np.int8)
        return np.concatenate(pairs).astype(np.int64), np.concatenate(pair_labels).astype(np.int8)

    def _pending_pairs(self) -> np.ndarray:
        """What an unfinished search already implies: better than the groups below it, worse than those above."""
        pending = self._pending
        assert pending is not None
        groups = self.lists[-1]
        below = [start for group in groups[: pending["low"]] for start in group]
        above = [start for group in groups[pending["high"] :] for start in group]
        segment = pending["segment"]
        worse_first = [(start, segment) for start in below] + [(segment, start) for start in above]
        return np.array(worse_first, np.int64).reshape(-1, 2)

    def round_metrics(self) -> dict[str, float]:
        """Diagnostics for ``metrics.jsonl``: how many lists, and their mean segments and groups."""
        sizes = [sum(len(group) for group in groups) for groups in self.lists]
        return {
            "listwise_lists": len(self.lists),
            "listwise_mean_segments": float(np.mean(sizes)) if sizes else float("nan"),
            "listwise_mean_groups": float(np.mean([len(groups) for groups in self.lists])) if sizes else float("nan"),
        }

    # -- resume ------------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {
            "lists": copy.deepcopy(self.lists),
            "list_comparisons": list(self.list_comparisons),
            "pending": copy.deepcopy(self._pending),
        }

    def load_state_dict(self, state: dict) -> None:
        self.lists = [[[int(start) for start in group] for group in groups] for groups in state["lists"]]
        self.list_comparisons = [int(n) for n in state["list_comparisons"]]
        self._pending = copy.deepcopy(state["pending"])
