"""Distributed inverted index (Cieslewski & Scaramuzza 2017, Sec. III-IV).

Word w is owned by robot ``owner(w, n)`` (default ``w mod n``). Robot r
stores the postings of its words for every robot's frames. An add-query of
keyframe q splits v_q by owner into partial queries (eq. 4); each robot scores
its shard, answers with a minimal partial response (its top-1 candidate, or
top-k), and inserts the partial vector. The querier sums, per candidate, the
partial scores it received (eq. 7) and sends the full query to the robot that
owns the best candidate.

The same objects express the baselines: *centralized* is n = 1 (a server owns
all words), *query_all_gv1* sends the whole v_q to every robot, which scores
its own frames; *query_all* sends no partial query at all, only full
verification queries. Message sizes are the exact sizes of ``to_bytes()``.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from place_recognition.bow import BowVector
from place_recognition.errors import PlaceRecognitionError
from place_recognition.index import Exclusion, InvertedIndex

Owner = Callable[[np.ndarray, int], np.ndarray]


def owner_mod(words: np.ndarray, n: int) -> np.ndarray:
    """The paper's assignment: h(w) = w mod n."""
    return np.asarray(words, dtype=np.int64) % n


def owner_hash(words: np.ndarray, n: int) -> np.ndarray:
    """An alternative assignment: multiplicative hash (spreads structured word ids)."""
    w = np.asarray(words, dtype=np.uint64)
    return ((w * np.uint64(0x9E3779B97F4A7C15)) >> np.uint64(40)).astype(np.int64) % n


_PQ_HEAD = struct.Struct("<2sBBHHIdfI")  # magic, version, flags, robot, target, frame, t, ref, n
_PR_HEAD = struct.Struct("<2sBBHHII")  # magic, version, flags, responder, query robot, query frame, n
_PR_ITEM = np.dtype([("robot", "<u2"), ("frame", "<u4"), ("score", "<f8")])
VERSION = 1
MAX_WORDS = 1 << 20


@dataclass
class PartialQuery:
    """v_q restricted to one robot's words: (word id u32, weight f32) pairs."""

    robot: int  # querying robot
    frame: int  # querying keyframe
    t: float
    target: int  # robot the partial query is for
    words: np.ndarray  # (m,) int64 sorted
    weights: np.ndarray  # (m,) float32
    insert: bool = True  # add-query: insert after scoring
    ref_score: float = 0.0  # querier's score against its own previous keyframe
    counts: np.ndarray | None = None  # occurrences of each word in the image (a wire's exact encoding), optional
    norm: float = 0.0  # with counts: the whole vector's sum of count * idf (weight = count * idf / norm)
    top_k: int | None = None  # candidates wanted back (None: the receiver's own); 0 = a replica's insert only

    def __post_init__(self) -> None:
        self.words = np.asarray(self.words, dtype=np.int64)
        self.weights = np.asarray(self.weights, dtype=np.float32)
        if self.counts is not None:
            self.counts = np.asarray(self.counts, dtype=np.int64)
            if self.counts.shape != self.words.shape:
                raise PlaceRecognitionError("partial query: counts and words differ in length")

    @property
    def nbytes(self) -> int:
        return _PQ_HEAD.size + 8 * len(self.words)

    def to_bytes(self) -> bytes:
        head = _PQ_HEAD.pack(b"PQ", VERSION, int(self.insert), self.robot, self.target, self.frame, self.t,
                             self.ref_score, len(self.words))
        return head + self.words.astype("<u4").tobytes() + self.weights.astype("<f4").tobytes()

    @classmethod
    def from_bytes(cls, data: bytes) -> PartialQuery:
        if len(data) < _PQ_HEAD.size:
            raise PlaceRecognitionError(f"partial query: {len(data)} bytes, shorter than its header")
        magic, ver, flags, robot, target, frame, t, ref, n = _PQ_HEAD.unpack_from(data)
        if magic != b"PQ" or ver != VERSION:
            raise PlaceRecognitionError(f"partial query: bad magic {magic!r} or version {ver}")
        if n > MAX_WORDS or len(data) != _PQ_HEAD.size + 8 * n:
            raise PlaceRecognitionError(f"partial query: {n} words do not fit {len(data)} bytes")
        o = _PQ_HEAD.size
        words = np.frombuffer(data, "<u4", n, o).astype(np.int64)
        weights = np.frombuffer(data, "<f4", n, o + 4 * n).astype(np.float32)
        if n > 1 and np.any(np.diff(words) <= 0):
            raise PlaceRecognitionError("partial query: word ids not sorted and unique")
        if not np.all(np.isfinite(weights)):
            raise PlaceRecognitionError("partial query: non-finite weight")
        return cls(robot, frame, t, target, words, weights, bool(flags & 1), ref)


@dataclass
class PartialResponse:
    """A robot's best (robot, frame, partial score) entries for one partial query."""

    responder: int
    query_robot: int
    query_kf: int
    robots: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    frames: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    scores: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def nbytes(self) -> int:
        return _PR_HEAD.size + _PR_ITEM.itemsize * len(self.robots)

    def to_bytes(self) -> bytes:
        items = np.zeros(len(self.robots), _PR_ITEM)
        items["robot"], items["frame"], items["score"] = self.robots, self.frames, self.scores
        return _PR_HEAD.pack(b"PR", VERSION, 0, self.responder, self.query_robot, self.query_kf,
                             len(items)) + items.tobytes()

    @classmethod
    def from_bytes(cls, data: bytes) -> PartialResponse:
        if len(data) < _PR_HEAD.size:
            raise PlaceRecognitionError(f"partial response: {len(data)} bytes, shorter than its header")
        magic, ver, _f, resp, qr, qf, n = _PR_HEAD.unpack_from(data)
        if magic != b"PR" or ver != VERSION:
            raise PlaceRecognitionError(f"partial response: bad magic {magic!r} or version {ver}")
        if n > MAX_WORDS or len(data) != _PR_HEAD.size + _PR_ITEM.itemsize * n:
            raise PlaceRecognitionError(f"partial response: {n} entries do not fit {len(data)} bytes")
        items = np.frombuffer(data, _PR_ITEM, n, _PR_HEAD.size)
        if not np.all(np.isfinite(items["score"])):
            raise PlaceRecognitionError("partial response: non-finite score")
        return cls(resp, qr, qf, items["robot"].astype(np.int64), items["frame"].astype(np.int64),
                   items["score"].astype(np.float64))


def split_query(bow: BowVector, robot: int, frame: int, t: float, n: int, owner: Owner = owner_mod,
                ref_score: float = 0.0, counts: np.ndarray | None = None, norm: float = 0.0) -> list[PartialQuery]:
    """One partial query per robot 0..n-1 (eq. 4); robots owning none of the words get an empty one.
    ``counts`` (optional, aligned with ``bow.words``) travel with their words."""
    own = owner(bow.words, n)
    out = []
    for r in range(n):
        m = own == r
        out.append(PartialQuery(robot, frame, t, r, bow.words[m], bow.weights[m], True, ref_score,
                                None if counts is None else np.asarray(counts)[m], norm))
    return out


class Shard:
    """One robot's part of the distributed inverted index (postings of its words, all robots' frames)."""

    def __init__(self, robot: int, n: int, owner: Owner = owner_mod, check_owner: bool = True):
        self.robot, self.n, self.owner, self.check_owner = robot, n, owner, check_owner
        self.index = InvertedIndex()
        # robots known dead: their frames (kept by replicas) are not candidates any more, so a minimal
        # response names the best frame of a robot that can still answer a verification
        self.gone: set[int] = set()

    def _check(self, pq: PartialQuery) -> None:
        if pq.target != self.robot:
            raise PlaceRecognitionError(f"shard {self.robot}: partial query addressed to robot {pq.target}")
        # (a fleet whose membership changes has no fixed owner to check against: the querier's view decides)
        if self.check_owner and len(pq.words) and np.any(self.owner(pq.words, self.n) != self.robot):
            raise PlaceRecognitionError(f"shard {self.robot}: partial query holds words owned by other robots")

    def partial_scores(self, pq: PartialQuery) -> np.ndarray:
        """s_r(i, q) for every frame slot in the shard (eq. 4)."""
        self._check(pq)
        return self.index.scores(pq.words, pq.weights)

    def respond(self, pq: PartialQuery, top_k: int = 1, exclusion: Exclusion | None = None) -> PartialResponse:
        """Score, keep the top-k (minimal partial response), then insert if it is an add-query (once: a
        repeated add-query, e.g. re-sent after a lost response, is answered the same and inserts nothing)."""
        top_k = top_k if pq.top_k is None else pq.top_k
        if top_k > 0:
            s = self.partial_scores(pq)
            if len(s):
                s[~self.index.mask(exclusion)] = -np.inf
                if self.gone:
                    s[np.isin(self.index.robots[: len(s)], list(self.gone))] = -np.inf
            top = self.index.top(s, top_k)
        else:  # a replica's copy: insert only
            self._check(pq)
            top = []
        if pq.insert:
            if self.index.slot(pq.robot, pq.frame) is None:
                self.index.add(pq.robot, pq.frame, pq.t, pq.words, pq.weights)
            elif not self.check_owner:  # the frame's slot exists from a hand-off: add what it lacks
                m = len(pq.words)
                self.index.merge(np.full(m, pq.robot), np.full(m, pq.frame), np.full(m, pq.t), pq.words,
                                 pq.weights)
        return PartialResponse(self.robot, pq.robot, pq.frame, np.array([x[0] for x in top], np.int64),
                               np.array([x[1] for x in top], np.int64), np.array([x[2] for x in top]))

    def full_response(self, pq: PartialQuery, exclusion: Exclusion | None = None) -> PartialResponse:
        """Every frame's partial score (not minimal; for tests and analysis)."""
        s = self.partial_scores(pq)
        ok = self.index.mask(exclusion) & (s > 0)
        idx = np.flatnonzero(ok)
        return PartialResponse(self.robot, pq.robot, pq.frame, self.index.robots[idx].copy(),
                               self.index.frames[idx].copy(), s[idx])

    def memory_bytes(self) -> int:
        return self.index.memory_bytes()


def aggregate(responses: list[PartialResponse]) -> list[tuple[int, int, float]]:
    """Eq. 7: per candidate (robot, frame), the sum of the partial scores received; best first."""
    acc: dict[tuple[int, int], float] = {}
    for r in responses:
        for rb, fr, sc in zip(r.robots.tolist(), r.frames.tolist(), r.scores.tolist(), strict=True):
            acc[(rb, fr)] = acc.get((rb, fr), 0.0) + sc
    return sorted(((k[0], k[1], v) for k, v in acc.items()), key=lambda x: (-x[2], x[0], x[1]))


SCHEMES = ("dii", "centralized", "query_all", "query_all_gv1")
