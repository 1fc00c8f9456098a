"""The receiving side of the schemes: what robot r answers (:class:`RobotServices`: partial queries on its DII
shard, whole-vector and full queries on its own frames) and the centralized server (:class:`CentralServices`)."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import numpy as np

from place_recognition.bow import BowVector
from place_recognition.candidates import Candidate, select_candidates
from place_recognition.dii import Owner, PartialQuery, PartialResponse, Shard, owner_mod
from place_recognition.errors import PlaceRecognitionError
from place_recognition.index import InvertedIndex
from place_recognition.queries import LQ, PQ, SERVER, VQ, FullQuery, Selection, VerificationReply
from place_recognition.verification import FrameFeatures, VerificationResult

Verify = Callable[[FrameFeatures, FrameFeatures], VerificationResult]  # (candidate's, query's) -> result


def _pose_information(info) -> np.ndarray | None:
    """A verification's information as the reply's 6x6 (rotation, translation): a Sim(3) result's 7x7 (a
    monocular side: its log-scale last) marginalised over the scale (the Schur complement), its translation
    in the candidate map's unit; None when there is none or it is singular in the scale."""
    if info is None:
        return None
    a = np.asarray(info, np.float64)
    if a.shape == (6, 6):
        return a
    if a.shape != (7, 7) or not np.all(np.isfinite(a)) or a[6, 6] <= 0:
        return None
    out = a[:6, :6] - np.outer(a[:6, 6], a[6, :6]) / a[6, 6]
    return 0.5 * (out + out.T)


def _reply(c: Candidate | None, res: VerificationResult | None, t_cs: float, t_gv: float) -> VerificationReply:
    if c is None or res is None:
        return VerificationReply(0, 0, False, np.eye(4), t_cs=t_cs)
    info = _pose_information(res.information)
    return VerificationReply(c.robot, c.frame, bool(res.accepted), np.asarray(res.T_ab, np.float64), int(res.inliers),
                             int(res.matches), info, res.reason or "accepted", t_cs, t_gv)


class RobotServices:
    """What robot r answers: partial queries on its shard, whole-vector queries and full queries on its own
    frames (candidate selection, then geometric verification of the best candidate).

    ``lookup(frame)``: the features of one of its own keyframes; ``verify(cand, query)``: the geometric
    verification; ``bow_of(descriptors)``: v_q of a full query that arrives without it."""

    def __init__(self, robot: int, n: int, lookup: Callable[[int], FrameFeatures], verify: Verify,
                 bow_of: Callable[[np.ndarray], BowVector] | None = None, owner: Owner = owner_mod, top_k: int = 1,
                 selection: Selection | None = None, check_owner: bool = True):
        self.robot, self.n, self.top_k = robot, n, top_k
        self.lookup, self.verify, self.bow_of = lookup, verify, bow_of
        self.selection = selection or Selection()
        self.shard = Shard(robot, n, owner, check_owner)
        self.local = InvertedIndex()  # this robot's own keyframes, whole vectors
        self.lock = threading.Lock()
        self.served = {PQ: 0, LQ: 0, VQ: 0}
        self.t_ld: list[float] = []  # DII lookup times on this shard

    def add_own(self, frame: int, t: float, bow: BowVector) -> None:
        with self.lock:
            if self.local.slot(self.robot, frame) is None:
                self.local.add(self.robot, frame, t, bow.words, bow.weights.astype(np.float32))

    def handoff(self, old, new) -> dict[int, tuple]:
        """Membership changed from ``old`` to ``new`` (:class:`place_recognition.ownership.Ownership`): the
        postings this shard must send, per new owner. For each word it holds, the word's new owners that were
        not its owners before get its postings from the first of its old owners still alive (one sender)."""
        with self.lock:
            words = self.shard.index.words()
            if not len(words):
                return {}
            Oo, On = old.owners(words), new.owners(words)
            alive = np.isin(Oo, new.members)
            first = np.where(alive.any(1), Oo[np.arange(len(words)), np.argmax(alive, 1)], -1)
            mine = first == self.robot
            out = {}
            for r in np.unique(On[mine]).tolist():
                if r == self.robot:
                    continue
                m = mine & np.any(On == r, 1) & ~np.any(Oo == r, 1)
                if m.any():
                    out[r] = self.shard.index.postings(words[m])
            return out

    def on_postings(self, postings: tuple) -> int:
        """A hand-off's postings (robots, frames, times, words, weights): merged, none twice."""
        with self.lock:
            return self.shard.index.merge(*postings)

    def on_partial(self, pq: PartialQuery) -> PartialResponse:
        self.served[PQ] += 1
        t = time.perf_counter()
        with self.lock:
            r = self.shard.respond(pq, self.top_k, self.selection.exclusion(pq.robot, pq.t))
        self.t_ld.append(time.perf_counter() - t)
        return r

    def on_local(self, pq: PartialQuery) -> PartialResponse:
        self.served[LQ] += 1
        with self.lock:
            top = self.local.query(pq.words, pq.weights, 1, self.selection.exclusion(pq.robot, pq.t))
        return PartialResponse(self.robot, pq.robot, pq.frame, np.array([x[0] for x in top], np.int64),
                               np.array([x[1] for x in top], np.int64), np.array([x[2] for x in top], np.float64))

    def _bow(self, fq: FullQuery) -> BowVector:
        if fq.bow is not None:
            return fq.bow
        if self.bow_of is None:
            raise PlaceRecognitionError("a full query without its BoW vector, and no vocabulary to derive it")
        return self.bow_of(fq.features.descriptors)

    def _select(self, index: InvertedIndex, fq: FullQuery) -> tuple[list, float]:
        """(the candidates of a full query in ``index``, the selection's time)."""
        t0 = time.perf_counter()
        s = self.selection
        cands = select_candidates(index, self._bow(fq), fq.ref_score, s.exclusion(fq.robot, fq.t),
                                  alpha=s.alpha, min_score=s.min_score, island_gap_s=s.island_gap_s,
                                  max_candidates=s.max_candidates, rank=s.rank)
        return cands, time.perf_counter() - t0

    def _verify_best(self, cands: list, t_cs: float, fq: FullQuery, lookup) -> VerificationReply:
        if not cands:
            return _reply(None, None, t_cs, 0.0)
        t1 = time.perf_counter()
        res = self.verify(lookup(cands[0]), fq.features)
        return _reply(cands[0], res, t_cs, time.perf_counter() - t1)

    def _select_and_verify(self, index: InvertedIndex, fq: FullQuery, lookup) -> VerificationReply:
        return self._verify_best(*self._select(index, fq), fq, lookup)

    def on_full(self, fq: FullQuery) -> VerificationReply:
        """Candidate selection among this robot's own keyframes (under the lock: the index may be growing),
        then the verification of the best one outside it (partial queries on the shard are not held up)."""
        self.served[VQ] += 1
        with self.lock:
            cands, t_cs = self._select(self.local, fq)
        return self._verify_best(cands, t_cs, fq, lambda c: self.lookup(c.frame))

    def memory_bytes(self) -> int:
        return int(self.shard.memory_bytes())


class CentralServices(RobotServices):
    """The centralized scheme's server: every robot's full queries, one index over all frames, the features
    as it received them."""

    def __init__(self, verify: Verify, bow_of: Callable[[np.ndarray], BowVector] | None = None,
                 selection: Selection | None = None):
        super().__init__(SERVER, 1, lambda f: None, verify, bow_of, selection=selection)
        self.index = InvertedIndex()
        self.store: dict[tuple[int, int], FrameFeatures] = {}

    def on_full(self, fq: FullQuery) -> VerificationReply:
        self.served[VQ] += 1
        bow = self._bow(fq)
        fq = FullQuery(fq.robot, fq.frame, fq.t, fq.ref_score, fq.features, bow, fq.lean)
        with self.lock:
            out = self._select_and_verify(self.index, fq, lambda c: self.store[(c.robot, c.frame)])
            if self.index.slot(fq.robot, fq.frame) is None:
                self.index.add(fq.robot, fq.frame, fq.t, bow.words, bow.weights.astype(np.float32))
            self.store[(fq.robot, fq.frame)] = fq.features
        return out

    def memory_bytes(self) -> int:
        return int(self.index.memory_bytes())
