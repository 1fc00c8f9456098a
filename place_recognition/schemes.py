"""The four query schemes run in one process, on the same code, with exact message sizes.

This is the reference the networked runtime must reproduce, the engine behind
offline evaluation (the centralized reference is recomputed from persisted
keyframes), and a way to compare the schemes' costs without processes.

* ``dii``: partial queries by word owner -> minimal partial responses ->
  eq. 7 -> full query to one robot -> candidate selection + verification there.
* ``centralized``: the whole v_q and the full query go to one server that
  holds every frame.
* ``query_all``: the full query to all n-1 other robots; each selects and verifies.
* ``query_all_gv1``: the whole v_q to all n-1 robots (each scores its own
  frames and answers top-1), then the full query to the best robot.

Only inter-robot matches are sought (a robot's own frames are excluded).
"""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from place_recognition.bow import BowVector, sum_score
from place_recognition.candidates import Candidate, select_candidates
from place_recognition.dii import (
    SCHEMES,
    Owner,
    PartialQuery,
    PartialResponse,
    Shard,
    aggregate,
    owner_mod,
    split_query,
)
from place_recognition.errors import PlaceRecognitionError
from place_recognition.index import Exclusion, InvertedIndex

#: verify(query_robot, query_frame, candidate) -> accepted?  (geometric verification hook); it may return an
#: object with ``accepted`` and ``reason`` instead (the reason's length is part of the response's size)
Verifier = Callable[[int, int, Candidate], object]
#: bytes of a verification response in the default size model
VERIFICATION_RESPONSE_BYTES = 64


class MessageSizes:
    """Bytes of each message of the schemes (the default model: the payload of the dii module's own
    encoding). A transport supplies its exact sizes by overriding these."""

    def partial_query(self, pq: PartialQuery) -> int:
        return pq.nbytes

    def partial_response(self, resp: PartialResponse) -> int:
        return resp.nbytes

    def verification_response(self, reason: str) -> int:
        return VERIFICATION_RESPONSE_BYTES

    def centralized_sends_bow(self) -> bool:
        """Whether the centralized scheme sends the BoW vector besides the full query (it does not when the
        server derives it from the descriptors)."""
        return True


@dataclass
class QueryResult:
    robot: int
    frame: int
    t: float
    bytes: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    contacted: list[int] = field(default_factory=list)  # robots that received the full query
    candidates: list[Candidate] = field(default_factory=list)
    matches: list[tuple[int, int]] = field(default_factory=list)  # verified (robot, frame)

    @property
    def total_bytes(self) -> int:
        return int(sum(self.bytes.values()))


class InProcessFleet:
    """n robots' index state and the query logic of one scheme, without networking."""

    def __init__(self, n: int, scheme: str = "dii", top_k: int = 1, owner: Owner = owner_mod,
                 verifier: Verifier | None = None, alpha: float = 0.3, min_score: float = 0.0,
                 island_gap_s: float = 1.0, max_candidates: int = 1, rank: str = "max",
                 sizes: MessageSizes | None = None):
        if scheme not in SCHEMES:
            raise PlaceRecognitionError(f"unknown scheme {scheme!r} (one of {', '.join(SCHEMES)})")
        if n < 1:
            raise PlaceRecognitionError("a fleet needs at least one robot")
        self.n, self.scheme, self.top_k, self.owner = n, scheme, top_k, owner
        self.sizes = sizes or MessageSizes()
        self.timers: dict[str, float] = defaultdict(float)  # seconds summed over queries: t_ld_ms, t_rcs_ms
        self.verifier = verifier or (lambda r, f, c: True)
        self.sel = {"alpha": alpha, "min_score": min_score, "island_gap_s": island_gap_s,
                    "max_candidates": max_candidates, "rank": rank}
        self.local = [InvertedIndex() for _ in range(n)]  # each robot's own frames, whole vectors
        self.server = InvertedIndex()  # centralized only
        self.shards = [Shard(r, n, owner) for r in range(n)] if scheme == "dii" else []
        self.prev: dict[int, BowVector] = {}
        self.results: list[QueryResult] = []

    def _verify(self, res: QueryResult, at: InvertedIndex, bow: BowVector, ref: float, vq_bytes: int,
                robot_at: int | None) -> None:
        excl = Exclusion(robot=res.robot, same_robot=True)
        t_cs = time.perf_counter()
        cands = select_candidates(at, bow, ref, excl, **self.sel)
        self.timers["t_rcs_ms"] += time.perf_counter() - t_cs
        if robot_at is not None:
            res.contacted.append(robot_at)
        res.bytes["verification_query"] += vq_bytes
        res.candidates.extend(cands)
        if not cands:
            res.bytes["verification_response"] += self.sizes.verification_response("no candidate")
        for c in cands:
            out = self.verifier(res.robot, res.frame, c)
            accepted = out if isinstance(out, bool) else bool(out.accepted)
            reason = "accepted" if isinstance(out, bool) else (out.reason or "accepted")
            res.bytes["verification_response"] += self.sizes.verification_response(reason)
            if accepted:
                res.matches.append((c.robot, c.frame))

    def add_keyframe(self, robot: int, frame: int, t: float, bow: BowVector, vq_bytes: int) -> QueryResult:
        """Add-query one keyframe of ``robot``; ``vq_bytes`` is its full (verification) query size."""
        if not 0 <= robot < self.n:
            raise PlaceRecognitionError(f"robot {robot} outside 0..{self.n - 1}")
        res = QueryResult(robot, frame, t)
        prev = self.prev.get(robot)
        ref = sum_score(bow, prev) if prev is not None else 0.0
        excl = Exclusion(robot=robot, same_robot=True)
        if self.scheme == "dii":
            responses: list[PartialResponse] = []
            for pq in split_query(bow, robot, frame, t, self.n, self.owner, ref):
                t_ld = time.perf_counter()
                resp = self.shards[pq.target].respond(pq, self.top_k, excl)
                self.timers["t_ld_ms"] += time.perf_counter() - t_ld
                if pq.target != robot:
                    res.bytes["partial_query"] += self.sizes.partial_query(pq)
                    res.bytes["partial_response"] += self.sizes.partial_response(resp)
                responses.append(resp)
            best = aggregate(responses)
            if best:
                b = best[0][0]
                self._verify(res, self.local[b], bow, ref, vq_bytes, b)
        elif self.scheme == "centralized":
            if self.sizes.centralized_sends_bow():
                res.bytes["partial_query"] += self.sizes.partial_query(
                    PartialQuery(robot, frame, t, 0, bow.words, bow.weights, True, ref))
            self._verify(res, self.server, bow, ref, vq_bytes, None)
            self.server.add(robot, frame, t, bow.words, bow.weights)
        elif self.scheme == "query_all":
            for other in range(self.n):  # every other robot gets the full query, whatever it holds
                if other != robot:
                    self._verify(res, self.local[other], bow, ref, vq_bytes, other)
        else:  # query_all_gv1
            responses = []
            for other in range(self.n):
                if other == robot:
                    continue
                pq = PartialQuery(robot, frame, t, other, bow.words, bow.weights, False, ref)
                top = self.local[other].query(pq.words, pq.weights, 1, excl)
                resp = PartialResponse(other, robot, frame, np.array([x[0] for x in top], np.int64),
                                       np.array([x[1] for x in top], np.int64), np.array([x[2] for x in top]))
                res.bytes["partial_query"] += self.sizes.partial_query(pq)
                res.bytes["partial_response"] += self.sizes.partial_response(resp)
                responses.append(resp)
            best = aggregate(responses)
            if best:
                self._verify(res, self.local[best[0][0]], bow, ref, vq_bytes, best[0][0])
        self.local[robot].add(robot, frame, t, bow.words, bow.weights.astype(np.float32))
        self.prev[robot] = bow
        self.results.append(res)
        return res

    def memory_per_robot(self) -> list[int]:
        """Bytes of index state per robot (DII shard, or local index for the other schemes)."""
        if self.scheme == "dii":
            return [s.memory_bytes() for s in self.shards]
        if self.scheme == "centralized":
            return [self.server.memory_bytes()]
        return [ix.memory_bytes() for ix in self.local]
