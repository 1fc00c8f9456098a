"""What the schemes send and answer, in one process or over a wire: the full query, a receiver's reply, an
add-query's result, candidate selection's parameters, and the transport interface (:mod:`place_recognition.schemes`
runs the querying side, :mod:`place_recognition.services` the receiving side)."""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from place_recognition.bow import BowVector
from place_recognition.index import Exclusion
from place_recognition.verification import FrameFeatures

#: the centralized scheme's server as a destination (and a wire sender id)
SERVER = 0xFFF0
#: request kinds of the transport
PQ, LQ, VQ = "pq", "lq", "vq"
NO_CANDIDATE = "no candidate"


@dataclass
class Selection:
    """Candidate selection at the receiver of a full query (see :mod:`place_recognition.candidates`)."""

    alpha: float = 0.3
    min_score: float = 0.0
    island_gap_s: float = 1.0
    max_candidates: int = 1
    rank: str = "max"
    # a robot's own keyframes are candidates too (its own loops), except those within this many seconds of
    # the query (the paper's Fig. 4 scores all frames outside a radius of 50 keyframes)
    intra_robot: bool = False
    intra_exclusion_s: float = 20.0
    # only frames before the query in the fleet's add-query order (Exclusion.ordered): a runner that starts
    # the next add-query while full queries are out (mrslam.fleet.scheduler) keeps the one-at-a-time results
    ordered: bool = False

    def exclusion(self, robot: int, t: float) -> Exclusion:
        if self.intra_robot:  # (at least the query frame itself: it is in its robot's index when it verifies)
            return Exclusion(robot=robot, t=t, radius_s=max(self.intra_exclusion_s, 1e-9), ordered=self.ordered)
        return Exclusion(robot=robot, t=t, same_robot=True, ordered=self.ordered)


@dataclass
class FullQuery:
    """The verification query: the querying keyframe's features as the receiver sees them."""

    robot: int
    frame: int
    t: float
    ref_score: float
    features: FrameFeatures
    bow: BowVector | None = None  # known in process; a receiver over the wire derives it from the descriptors
    # a subset of the keyframe's features (mrslam's lean payload): its BoW vector is the subset's, and so is
    # the reference score the querier sends with it (scores at the receiver are the subset's too)
    lean: bool = False
    # the querier's complete query (every feature), for what it verifies itself: its own frames
    complete: FullQuery | None = None
    # the progressive query's second round, when it is not the complete query (a larger lean subset)
    second: FullQuery | None = None


@dataclass
class VerificationReply:
    """A receiver's answer to a full query: its best candidate's verification, or no candidate."""

    cand_robot: int
    cand_kf: int
    accepted: bool
    T_ab: np.ndarray  # maps the query keyframe's camera into the candidate's
    inliers: int = 0
    matches: int = 0
    information: np.ndarray | None = None
    reason: str = NO_CANDIDATE
    t_cs: float = 0.0
    t_gv: float = 0.0

    @property
    def candidate(self) -> bool:
        return self.reason != NO_CANDIDATE

    def to_dict(self) -> dict:
        return {"cand_robot": self.cand_robot, "cand_kf": self.cand_kf, "accepted": self.accepted,
                "T_ab": np.asarray(self.T_ab).tolist(), "inliers": self.inliers, "matches": self.matches,
                "reason": self.reason, "t_rcs": self.t_cs, "t_rgv": self.t_gv,
                "information": None if self.information is None else np.asarray(self.information).tolist()}


@dataclass
class QueryResult:
    """One add-query: what was sent (bytes and messages by type), who answered, what was verified."""

    robot: int
    frame: int
    t: float
    best: tuple[int, int, float] | None = None
    bytes: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    messages: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    contacted: list[int] = field(default_factory=list)  # destinations of the full query
    verifications: list[VerificationReply] = field(default_factory=list)  # replies that had a candidate
    timeouts: list[int] = field(default_factory=list)  # robots that did not answer (after retries)
    errors: list[str] = field(default_factory=list)  # requests a receiver failed on (its reason)
    unreachable: list[int] = field(default_factory=list)  # robots known gone, not queried
    retries: int = 0
    times: dict[str, float] = field(default_factory=dict)
    second_round: list[int] = field(default_factory=list)  # robots asked again after a lean query (the second round)

    @property
    def total_bytes(self) -> int:
        return int(sum(self.bytes.values()))

    @property
    def matches(self) -> list[tuple[int, int]]:
        """Verified (robot, frame) matches."""
        return [(v.cand_robot, v.cand_kf) for v in self.verifications if v.accepted]

    def count(self, kind: str, nbytes: int) -> None:
        self.bytes[kind] += int(nbytes)
        self.messages[kind] += 1

    def to_dict(self) -> dict:
        return {"robot": self.robot, "kf": self.frame, "best": list(self.best) if self.best else None,
                "verifications": [v.to_dict() for v in self.verifications], "timeouts": self.timeouts,
                "errors": self.errors, "unreachable": self.unreachable, "retries": self.retries,
                "bytes": dict(self.bytes), "messages": dict(self.messages), "times": self.times,
                "second_round": self.second_round}


class Transport(Protocol):
    """How an engine reaches the other robots. ``request_many(kind, [(dest, payload)], res)`` sends every
    request at once and returns, per destination, its reply or None (no answer, or an error the transport
    recorded in ``res.errors``); it adds the bytes of both directions to ``res``.

    kinds: ``pq`` (:class:`PartialQuery` -> :class:`PartialResponse`, an add-query of the receiver's shard),
    ``lq`` (whole-vector :class:`PartialQuery` on the receiver's own frames -> its top-1
    :class:`PartialResponse`), ``vq`` (:class:`FullQuery` -> :class:`VerificationReply`; dest may be
    :data:`SERVER`)."""

    def request_many(self, kind: str, targets: list[tuple[int, object]], res: QueryResult) -> list[object | None]:
        ...
