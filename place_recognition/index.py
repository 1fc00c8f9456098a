"""Inverted index: word -> postings (frame slot, weight), scored with numpy.

Postings are kept in a few sorted runs (a log-structured merge: a new
keyframe's postings form a small run; runs of similar size are merged), so an
insert costs amortised O(log N) per posting and a query touches only the
postings of its words, gathered with ``searchsorted`` and scored with
``bincount``. Frames are identified by a global key ``(robot, frame)`` with a
timestamp; scores are returned per slot, in insertion order.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from place_recognition.errors import PlaceRecognitionError


@dataclass(frozen=True)
class Exclusion:
    """Which frames a query may not return.

    ``robot``/``t``: the querying frame; frames of the same robot within
    ``radius_s`` seconds are excluded; ``same_robot=True`` excludes all of the
    querying robot's frames (inter-robot only).
    """

    robot: int = -1
    t: float = 0.0
    radius_s: float = 0.0
    same_robot: bool = False
    # only frames before (t, robot) in a fleet's add-query order (time below t, or equal and a lower robot id):
    # what a runner's one-at-a-time order has indexed when a query arrives, however many are under way
    ordered: bool = False


#: runs with at least this many postings get a dense word -> offset table
DENSE_RUN = 1 << 16
_INT32_MAX = np.iinfo(np.int32).max


class _Run:
    """Postings sorted by word. Large runs carry a dense offset table (CSR)."""

    __slots__ = ("words", "slots", "weights", "offsets")

    def __init__(self, words: np.ndarray, slots: np.ndarray, weights: np.ndarray):
        order = np.argsort(words, kind="stable")
        self.words = words[order].astype(np.int32)
        self.slots = slots[order].astype(np.int32)
        self.weights = weights[order].astype(np.float32)
        self.offsets = None
        if len(self.words) >= DENSE_RUN:
            counts = np.bincount(self.words, minlength=int(self.words[-1]) + 2)
            self.offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)

    def __len__(self) -> int:
        return len(self.words)

    def nbytes(self) -> int:
        extra = 0 if self.offsets is None else self.offsets.nbytes
        return self.words.nbytes + self.slots.nbytes + self.weights.nbytes + extra

    def ranges(self, qwords: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.offsets is not None:
            q = np.minimum(qwords, len(self.offsets) - 2)
            lo, hi = self.offsets[q], self.offsets[q + 1]
            beyond = qwords > len(self.offsets) - 2
            if beyond.any():
                hi = np.where(beyond, lo, hi)
            return lo, hi
        # (qwords int32 like the run's words: a mixed-dtype search would convert the whole run every call)
        return np.searchsorted(self.words, qwords, "left"), np.searchsorted(self.words, qwords, "right")


def _gather(run: _Run, qwords: np.ndarray, qweights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = run.ranges(qwords)
    lengths = hi - lo
    total = int(lengths.sum())
    if total == 0:
        return np.zeros(0, np.int64), np.zeros(0)
    nz = lengths > 0
    lo, lengths, qw = lo[nz], lengths[nz], qweights[nz]
    starts = np.repeat(lo - np.concatenate([[0], np.cumsum(lengths)[:-1]]), lengths)
    idx = starts + np.arange(total)
    return run.slots[idx], np.minimum(run.weights[idx].astype(np.float64), np.repeat(qw, lengths))


class InvertedIndex:
    """An inverted index over BoW vectors (or parts of them)."""

    def __init__(self) -> None:
        self._runs: list[_Run] = []
        self.robots = np.zeros(0, np.int64)
        self.frames = np.zeros(0, np.int64)
        self.times = np.zeros(0, np.float64)
        self._n = 0
        self._slot_of: dict[tuple[int, int], int] = {}

    # ---------------------------------------------------------------- frames
    def __len__(self) -> int:
        return self._n

    @property
    def n_postings(self) -> int:
        return sum(len(r) for r in self._runs)

    def slot(self, robot: int, frame: int) -> int | None:
        return self._slot_of.get((int(robot), int(frame)))

    def key(self, slot: int) -> tuple[int, int]:
        return int(self.robots[slot]), int(self.frames[slot])

    def _new_slot(self, robot: int, frame: int, t: float) -> int:
        key = (int(robot), int(frame))
        if key in self._slot_of:
            raise PlaceRecognitionError(f"inverted index: frame {key} already added")
        s = self._n
        if s == len(self.robots):
            cap = max(64, 2 * s)
            self.robots = np.resize(self.robots, cap)
            self.frames = np.resize(self.frames, cap)
            self.times = np.resize(self.times, cap)
        self.robots[s], self.frames[s], self.times[s] = robot, frame, t
        self._slot_of[key] = s
        self._n += 1
        return s

    # ---------------------------------------------------------------- add
    def add(self, robot: int, frame: int, t: float, words: np.ndarray, weights: np.ndarray) -> int:
        """Insert one frame's (partial) BoW vector; returns its slot."""
        words = np.asarray(words, dtype=np.int64)
        weights = np.asarray(weights, dtype=np.float64)
        if words.shape != weights.shape:
            raise PlaceRecognitionError("inverted index: words and weights differ in shape")
        s = self._new_slot(robot, frame, t)
        if len(words):
            self._runs.append(_Run(words, np.full(len(words), s, np.int64), weights))
            self._compact()
        return s

    def merge(self, robots, frames, times, words, weights) -> int:
        """Insert postings (one row each: a frame's key and time, a word, its weight), creating the frames'
        slots where needed and skipping every (frame, word) posting already present: a re-sent add-query
        or a hand-off of postings a shard partly holds adds nothing twice. Returns the postings added."""
        robots, frames = np.asarray(robots, np.int64), np.asarray(frames, np.int64)
        times, words = np.asarray(times, np.float64), np.asarray(words, np.int64)
        weights = np.asarray(weights, np.float64)
        if not (robots.shape == frames.shape == times.shape == words.shape == weights.shape):
            raise PlaceRecognitionError("inverted index: postings' arrays differ in shape")
        if not len(words):
            return 0
        # one slot lookup per distinct frame (a hand-off carries many postings of each)
        uk, first, inv = np.unique(robots * (1 << 32) + frames, return_index=True, return_inverse=True)
        us = np.empty(len(uk), np.int64)
        for j, i in enumerate(first.tolist()):
            s = self._slot_of.get((int(robots[i]), int(frames[i])))
            us[j] = self._new_slot(int(robots[i]), int(frames[i]), float(times[i])) if s is None else s
        slots = us[inv.reshape(-1)]
        new = np.ones(len(words), bool)
        key = slots * (1 << 32) + words
        for run in self._runs:  # postings already there (one pass over the runs, only for these slots)
            m = np.isin(run.slots, slots)
            if m.any():
                new &= ~np.isin(key, run.slots[m].astype(np.int64) * (1 << 32) + run.words[m].astype(np.int64))
        _u, first = np.unique(key, return_index=True)  # and duplicates within this batch
        keep = np.zeros(len(words), bool)
        keep[first] = True
        new &= keep
        if new.any():
            self._runs.append(_Run(words[new], slots[new], weights[new]))
            self._compact()
        return int(new.sum())

    def postings(self, words) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Every posting of ``words``: (robots, frames, times, words, weights), for a hand-off."""
        w = np.asarray(words, np.int64)
        parts = [(run.words[m], run.slots[m], run.weights[m]) for run in self._runs
                 if (m := np.isin(run.words, w)).any()]
        if not parts:
            z = np.zeros(0, np.int64)
            return z, z, np.zeros(0), z, np.zeros(0)
        ww, sl, wt = (np.concatenate(x) for x in zip(*parts, strict=True))
        return (self.robots[sl].copy(), self.frames[sl].copy(), self.times[sl].copy(), ww.astype(np.int64),
                wt.astype(np.float64))

    def words(self) -> np.ndarray:
        """The distinct words this index holds postings of."""
        return np.unique(np.concatenate([r.words for r in self._runs])) if self._runs else np.zeros(0, np.int64)

    def _compact(self) -> None:
        # merge while the newest run is at least 1/8 of the one before it: few runs to search
        # per query (the per-run numpy overhead dominates small shards), amortised O(log N) inserts
        while len(self._runs) > 1 and 8 * len(self._runs[-1]) >= len(self._runs[-2]):
            b, a = self._runs.pop(), self._runs.pop()
            self._runs.append(_Run(np.concatenate([a.words, b.words]), np.concatenate([a.slots, b.slots]),
                                   np.concatenate([a.weights, b.weights])))

    # ---------------------------------------------------------------- score
    def scores(self, words: np.ndarray, weights: np.ndarray) -> np.ndarray:
        """Score of every slot: sum over common words of min(v_iw, v_qw) (eq. 3 / eq. 4)."""
        qw = np.asarray(words, dtype=np.int64)
        qv = np.asarray(weights, dtype=np.float32).astype(np.float64)
        if len(qw) and (qw.min() < 0 or qw.max() >= _INT32_MAX):  # (no run holds such a word: runs are int32)
            keep = (qw >= 0) & (qw < _INT32_MAX)
            qw, qv = qw[keep], qv[keep]
        qw = qw.astype(np.int32)
        slots, contribs = [], []
        for run in self._runs:
            sl, c = _gather(run, qw, qv)
            if len(sl):
                slots.append(sl)
                contribs.append(c)
        if not slots:
            return np.zeros(self._n)
        if len(slots) == 1:
            return np.bincount(slots[0], weights=contribs[0], minlength=self._n)
        return np.bincount(np.concatenate(slots), weights=np.concatenate(contribs), minlength=self._n)

    def mask(self, excl: Exclusion | None) -> np.ndarray:
        """Boolean mask of slots allowed under the exclusion."""
        ok = np.ones(self._n, bool)
        if excl is None:
            return ok
        same = self.robots[: self._n] == excl.robot
        if excl.same_robot:
            ok &= ~same
        elif excl.radius_s > 0:
            ok &= ~(same & (np.abs(self.times[: self._n] - excl.t) < excl.radius_s))
        if excl.ordered:
            t = self.times[: self._n]
            ok &= (t < excl.t) | ((t == excl.t) & (self.robots[: self._n] < excl.robot))
        return ok

    def query(self, words: np.ndarray, weights: np.ndarray, top_k: int = 1,
              exclusion: Exclusion | None = None, min_score: float = 0.0) -> list[tuple[int, int, float]]:
        """Top-k ``(robot, frame, score)`` with score > min_score, best first."""
        s = self.scores(words, weights)
        s[~self.mask(exclusion)] = -np.inf
        return self.top(s, top_k, min_score)

    def top(self, s: np.ndarray, top_k: int, min_score: float = 0.0) -> list[tuple[int, int, float]]:
        if len(s) == 0 or top_k <= 0:
            return []
        k = min(top_k, len(s))
        if k == 1:  # argmax returns the first maximum: ties by slot, as below
            i = int(np.argmax(s))
            return [(int(self.robots[i]), int(self.frames[i]), float(s[i]))] if s[i] > min_score else []
        if k < len(s):
            kth = s[np.argpartition(-s, k - 1)[k - 1]]
            idx = np.flatnonzero(s >= kth)  # every tie at the boundary, resolved below
        else:
            idx = np.arange(len(s))
        idx = idx[np.lexsort((idx, -s[idx]))][:k]  # best first, ties by slot (insertion order)
        return [(int(self.robots[i]), int(self.frames[i]), float(s[i])) for i in idx if s[i] > min_score]

    def add_query(self, robot: int, frame: int, t: float, words: np.ndarray, weights: np.ndarray,
                  top_k: int = 1, exclusion: Exclusion | None = None) -> list[tuple[int, int, float]]:
        """Query, then insert (the paper's add-query)."""
        res = self.query(words, weights, top_k, exclusion)
        self.add(robot, frame, t, words, weights)
        return res

    def memory_bytes(self) -> int:
        """Bytes held by postings and the frame registry (the DII memory figure)."""
        post = sum(r.nbytes() for r in self._runs)
        return int(post + self._n * (8 + 8 + 8))
