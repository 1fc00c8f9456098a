"""The four query schemes, written once: a querier's engine over a small transport interface.

A :class:`SchemeEngine` runs robot r's add-queries; a :class:`RobotServices` (or :class:`CentralServices`)
answers them at the receiving robot (or the centralized server). The engine never touches a network: it
hands each request to a :class:`Transport`, which the zenoh node implements over the wire and
:class:`LoopbackTransport` implements in one process (the replay behind the protocol and ``mrslam eval``).
Both count every message at its wire size, so the same engine gives the same closures and the same bytes.

* ``dii``: partial queries by word owner -> minimal partial responses -> eq. 7 -> full query to one
  robot -> candidate selection + verification there.
* ``centralized``: the full query goes to one server that holds every frame (it derives v_q from the
  descriptors: the fleet shares the vocabulary).
* ``query_all``: the full query to all n-1 other robots; each selects and verifies.
* ``query_all_gv1``: the whole v_q to all n-1 robots (each scores its own frames and answers top-1),
  then the full query to the best robot.

Only inter-robot matches are sought (a robot's own frames are excluded).

The records they exchange live in :mod:`place_recognition.queries`, the receiving side in
:mod:`place_recognition.services`; both are re-exported here.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import ClassVar

import numpy as np

from place_recognition.bow import BowVector, sum_score
from place_recognition.dii import (
    SCHEMES,
    Owner,
    PartialQuery,
    PartialResponse,
    aggregate,
    owner_mod,
    split_query,
)
from place_recognition.errors import PlaceRecognitionError
from place_recognition.ownership import HRW, Ownership
from place_recognition.queries import (
    LQ,
    NO_CANDIDATE,
    PQ,
    SERVER,
    VQ,
    FullQuery,
    QueryResult,
    Selection,
    Transport,
    VerificationReply,
)
from place_recognition.services import CentralServices, RobotServices, Verify
from place_recognition.verification import FrameFeatures, VerificationResult

__all__ = ["LQ", "NO_CANDIDATE", "PQ", "SCHEMES", "SCHEME_TYPES", "SERVER", "VQ", "Centralized", "CentralServices",
           "Dii", "FullQuery", "InProcessFleet", "LoopbackTransport", "MessageSizes", "QueryAll", "QueryAllGv1",
           "QueryResult", "RobotServices", "Scheme", "SchemeEngine", "Selection", "Transport", "VerificationReply",
           "Verify", "scheme_of", "second_round_due"]


def second_round_due(accepted: bool, inliers: int, min_inliers: int) -> bool:
    """Whether a verification of a lean full query calls for a larger one (the progressive full query's second
    round): rejected, yet with at least ``min_inliers`` inliers (0: never)."""
    return bool(min_inliers) and not accepted and inliers >= min_inliers


# ----------------------------------------------------------------------------- the querying side
class SchemeEngine:
    """Robot ``robot``'s add-queries under one scheme, through ``transport``; ``own`` is its own services
    (its shard answers its own partial query locally, its index of own frames gets each new keyframe)."""

    def __init__(self, robot: int, n: int, scheme: str | Scheme, transport: Transport, own: RobotServices,
                 owner: Owner = owner_mod, top_k: int = 1, owners: Callable[[np.ndarray], np.ndarray] | None = None,
                 second_round_min_inliers: int = 0, byte_budget: int = 0):
        self.strategy = scheme_of(scheme)
        if n < 1:
            raise PlaceRecognitionError("a fleet needs at least one robot")
        self.robot, self.n, self.scheme, self.transport, self.own = robot, n, self.strategy.name, transport, own
        self.owner, self.top_k = owner, top_k
        # replicated DII: ``owners(words)`` -> (W, R) live owners of each word, primary first (else ``owner``)
        self.owners = owners
        self.prev_bow: BowVector | None = None
        self.gone: set[int] = set()  # robots whose liveliness vanished: not queried any more
        # a lean full query the receiver rejected with at least this many inliers goes again to the same
        # robot, larger (``FullQuery.second``, else the complete query): a progressive full query (0: never)
        self.second_round_min_inliers = second_round_min_inliers
        # a byte budget: the mean bytes per add-query (all its messages) its full queries are sized to, a
        # token bucket: each add-query earns ``byte_budget``, spends what it sent; what no full query used is
        # saved up to one budget, an overspend (a second round) is paid back by the next ones (0: no budget)
        if byte_budget < 0:
            raise PlaceRecognitionError(f"a byte budget cannot be negative, got {byte_budget}")
        self.byte_budget, self.credit = int(byte_budget), 0.0

    def _partial_round(self, kind: str, targets: list[tuple[int, PartialQuery]], responses: list, res: QueryResult):
        t = time.perf_counter()
        got = self.transport.request_many(kind, targets, res)
        res.times["t_rd"] = time.perf_counter() - t
        for (dest, _pq), g in zip(targets, got, strict=True):
            if g is None:
                res.timeouts.append(dest)
            else:
                responses.append(g)
        # the best candidate whose robot is still up: a dead robot's keyframes (their postings live on in
        # replicas) cannot be verified, so its full query goes to the next candidate
        agg = [c for c in aggregate(responses) if c[0] not in self.gone]
        return agg[0] if agg else None

    def live_others(self, res: QueryResult) -> list[int]:
        """The other robots still up (the gone ones recorded as unreachable in ``res``)."""
        others = [r for r in range(self.n) if r != self.robot]
        res.unreachable += [r for r in others if r in self.gone]
        return [r for r in others if r not in self.gone]

    def partial_round(self, kind: str, targets: list[tuple[int, PartialQuery]], responses: list,
                      res: QueryResult) -> list[int]:
        """Partial queries of ``kind`` to ``targets`` (``responses``: those answered locally); the best
        candidate (eq. 7) is ``res.best``, its robot the full query's one destination."""
        res.best = self._partial_round(kind, targets, responses, res)
        return [res.best[0]] if res.best else []

    def _replicate(self, frame: int, t: float, bow: BowVector, O: np.ndarray, counts, norm: float,
                   res: QueryResult) -> None:
        """A replicated DII: the copies of this keyframe's postings for its words' other owners (insert only,
        nothing scored; their bytes are counted apart, as ``replication``)."""
        if O.shape[1] < 2:
            return
        targets = []
        for r in np.unique(O[:, 1:]).tolist():
            if r < 0:  # (no holder: transitional_owners)
                continue
            m = np.any(O[:, 1:] == r, axis=1)
            pq = PartialQuery(self.robot, frame, t, r, bow.words[m], bow.weights[m], True, 0.0,
                              None if counts is None else np.asarray(counts)[m], norm, top_k=0)
            if r == self.robot:
                self.own.on_partial(pq)
            elif r not in self.gone:
                targets.append((r, pq))
        kinds = ("partial_query", "partial_response")
        before = {k: (res.bytes[k], res.messages[k]) for k in kinds}
        got = self.transport.request_many(PQ, targets, res)
        res.timeouts += [d for (d, _pq), g in zip(targets, got, strict=True) if g is None]
        for k, (b, n) in before.items():  # moved from the partial messages to their own line
            res.bytes["replication"] += res.bytes[k] - b
            res.messages["replication"] += res.messages[k] - n
            res.bytes[k], res.messages[k] = b, n

    def add_query(self, frame: int, t: float, bow: BowVector,
                  full_query: Callable[[float, float | None], FullQuery],
                  counts: np.ndarray | None = None, norm: float = 0.0,
                  on_lookup: Callable[[list[int]], None] | None = None) -> QueryResult:
        """Add-query keyframe ``frame`` (time ``t``, vector ``bow``; word occurrence ``counts`` aligned with
        ``bow.words`` and the vector's ``norm`` for the wire's exact encoding); ``full_query(ref_score, room)``
        builds the verification query when one is sent, ``room`` the bytes the byte budget leaves for each
        destination's full query and its reply (None: no budget, or no remote destination). The keyframe joins
        this robot's own index once the lookup (the partial queries, or the whole-vector ones) is done, before
        the full queries. ``on_lookup(robots)``: called then with the robots the full queries go to, when what
        is left reads no index but theirs (not in a centralized scheme, whose server indexes what it
        verifies): a runner may start the fleet's next add-query then (:mod:`mrslam.fleet.scheduler`)."""
        t_start = time.perf_counter()
        ref = sum_score(bow, self.prev_bow) if self.prev_bow is not None else 0.0
        res = QueryResult(self.robot, frame, t)
        dests = self.strategy.destinations(self, frame, t, bow, ref, counts, norm, res)
        self.own.add_own(frame, t, bow)
        if on_lookup is not None and not self.strategy.central:
            on_lookup([int(d) for d in dests or () if d != self.robot])
        if dests:
            res.contacted = [d for d in dests if d != self.robot]
            fq = self._subset_ref(full_query(ref, self._room(res)))
            t_full = time.perf_counter()
            remote = self.transport.request_many(VQ, [(d, fq) for d in res.contacted], res)
            res.times["t_full"] = time.perf_counter() - t_full
            it = iter(remote)  # its own keyframes (intra-robot candidates) it verifies itself: nothing sent
            mine = fq.complete if fq.complete is not None else fq
            got = [self.own.on_full(mine) if d == self.robot else next(it) for d in dests]
            got = self._second_round(fq, dests, got, res)
            for d, v in zip(dests, got, strict=True):
                if v is None:
                    res.timeouts.append(int(d))
                    continue
                res.times["t_rcs"] = res.times.get("t_rcs", 0.0) + v.t_cs
                if v.candidate:
                    res.times["t_rgv"] = res.times.get("t_rgv", 0.0) + v.t_gv
                    res.verifications.append(v)
        self.prev_bow = bow
        if self.byte_budget:
            spent = float(res.total_bytes)
            self.credit = min(float(self.byte_budget), self.credit + self.byte_budget - spent)
        res.times["t_total"] = time.perf_counter() - t_start
        return res

    def _room(self, res: QueryResult) -> float | None:
        """What the byte budget leaves of this add-query for each remote full query and its reply: the saved
        credit plus this add-query's budget, less what its partial messages already sent (may be negative)."""
        if not self.byte_budget or not res.contacted:
            return None
        left = self.credit + self.byte_budget - float(res.total_bytes)
        return left / len(res.contacted)

    def _subset_ref(self, fq: FullQuery) -> FullQuery:
        """A lean query's reference score is its own subset's vector against the previous keyframe's."""
        if fq.lean and fq.bow is not None and self.prev_bow is not None:
            return dataclasses.replace(fq, ref_score=sum_score(fq.bow, self.prev_bow))
        return fq

    def _second_round(self, fq: FullQuery, dests: list[int], got: list, res: QueryResult) -> list:
        """The progressive full query: the lean query's remote rejections with at least
        ``second_round_min_inliers`` inliers (a place seen, too few of its features sent) are asked again with
        ``fq.second`` (a larger subset; else the complete query); its reply replaces the first (its bytes
        count as full-query bytes too)."""
        m = self.second_round_min_inliers
        if not m or not fq.lean or fq.complete is None:
            return got
        again = [i for i, (d, v) in enumerate(zip(dests, got, strict=True))
                 if d != self.robot and v is not None and v.candidate and second_round_due(v.accepted, v.inliers, m)]
        if not again:
            return got
        q2 = self._subset_ref(fq.second if fq.second is not None else fq.complete)
        if len(q2.features.keypoints) <= len(fq.features.keypoints):  # (the budget sent as many already)
            return got
        t0 = time.perf_counter()
        replies = self.transport.request_many(VQ, [(dests[i], q2) for i in again], res)
        res.times["t_full"] = res.times.get("t_full", 0.0) + time.perf_counter() - t0
        res.second_round = [int(dests[i]) for i in again]
        out = list(got)
        for i, v in zip(again, replies, strict=True):
            if v is not None:  # (the time of both rounds)
                out[i] = dataclasses.replace(v, t_cs=v.t_cs + got[i].t_cs, t_gv=v.t_gv + got[i].t_gv)
        return out


# ----------------------------------------------------------------------------- the four schemes
class Scheme:
    """What differs between the schemes, chosen once by name (:func:`scheme_of`): where an add-query's full
    query goes (``destinations``, after whatever partial round the scheme makes), whether a server holds every
    frame (``central``) and which index is a robot's memory."""

    name: ClassVar[str]
    central: ClassVar[bool] = False  # the full query goes to the server (:data:`SERVER`), which indexes all
    # its bytes depend on what the receivers answer (a replay that only measures bytes must verify)
    bytes_follow_verification: ClassVar[bool] = True
    standalone: ClassVar[bool] = False  # its robots need no runner nor server (``mrslam robot``)

    def destinations(self, e: SchemeEngine, frame: int, t: float, bow: BowVector, ref: float, counts,
                     norm: float, res: QueryResult) -> list[int]:
        """Robot ``e.robot``'s add-query of keyframe ``frame`` up to its full query: the destinations."""
        raise NotImplementedError

    def memory_per_robot(self, services: dict[int, RobotServices], n: int) -> list[int]:
        """Bytes of index state per robot (its index of its own frames)."""
        return [services[r].local.memory_bytes() for r in range(n)]

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


class Dii(Scheme):
    """Partial queries by word owner, minimal partial responses, eq. 7, the full query to one robot."""

    name = "dii"
    standalone = True

    def destinations(self, e, frame, t, bow, ref, counts, norm, res):
        e.live_others(res)
        responses, targets = [], []
        own_of = e.owner
        if e.owners is not None:
            O = e.owners(bow.words) if len(bow.words) else np.zeros((0, 1), np.int64)
            own_of = (lambda _w, _n, O=O: O[:, 0])  # noqa: E731 - the primaries of this query's words
            e._replicate(frame, t, bow, O, counts, norm, res)
        for pq in split_query(bow, e.robot, frame, t, e.n, own_of, ref, counts, norm):
            if pq.target == e.robot:
                t_ld = time.perf_counter()
                responses.append(e.own.on_partial(pq))
                res.times["t_ld"] = time.perf_counter() - t_ld
            elif pq.target not in e.gone:
                targets.append((pq.target, pq))
        return e.partial_round(PQ, targets, responses, res)

    def memory_per_robot(self, services, n):
        """Bytes of each robot's DII shard."""
        return [services[r].shard.memory_bytes() for r in range(n)]


class Centralized(Scheme):
    """Every full query to the server, which selects among all frames and verifies."""

    name = "centralized"
    central = True

    def destinations(self, e, frame, t, bow, ref, counts, norm, res):
        return [SERVER]

    def memory_per_robot(self, services, n):
        """The server's index (one entry)."""
        return [services[SERVER].memory_bytes()]


class QueryAll(Scheme):
    """The full query to all n-1 live robots (and the querier itself with intra-robot candidates)."""

    name = "query_all"
    bytes_follow_verification = False  # (the full query goes to every robot whatever they answer)

    def destinations(self, e, frame, t, bow, ref, counts, norm, res):
        return e.live_others(res) + ([e.robot] if e.own.selection.intra_robot else [])


class QueryAllGv1(Scheme):
    """The whole v_q to all n-1 live robots (each answers its top-1), the full query to the best one."""

    name = "query_all_gv1"

    def destinations(self, e, frame, t, bow, ref, counts, norm, res):
        live = e.live_others(res)
        targets = [(r, PartialQuery(e.robot, frame, t, r, bow.words, bow.weights, False, ref, counts, norm))
                   for r in live]
        own = [e.own.on_local(PartialQuery(e.robot, frame, t, e.robot, bow.words, bow.weights, False, ref))] \
            if e.own.selection.intra_robot else []
        return e.partial_round(LQ, targets, own, res)


#: every scheme by name, in :data:`place_recognition.dii.SCHEMES`' order
SCHEME_TYPES: dict[str, type[Scheme]] = {c.name: c for c in (Dii, Centralized, QueryAll, QueryAllGv1)}


def scheme_of(scheme: str | Scheme) -> Scheme:
    """The strategy of a scheme name (a :class:`Scheme` is returned as it is)."""
    if isinstance(scheme, Scheme):
        return scheme
    cls = SCHEME_TYPES.get(scheme)
    if cls is None:
        raise PlaceRecognitionError(f"unknown scheme {scheme!r} (one of {', '.join(SCHEMES)})")
    return cls()


# ----------------------------------------------------------------------------- in one process
class MessageSizes:
    """Bytes of each request and reply in :class:`LoopbackTransport` (default: the dii module's own encoding
    for partial messages, the paper's 104 kB full query of 2000 features). mrslam's wire sizes override it."""

    def partial_query(self, pq: PartialQuery) -> int:
        return pq.nbytes

    def partial_response(self, resp: PartialResponse) -> int:
        return resp.nbytes

    def full_query(self, fq: FullQuery) -> int:
        return 52 * len(fq.features.keypoints)

    def verification_response(self, reply: VerificationReply) -> int:
        return 64


class LoopbackTransport:
    """Every robot's services in one process: a request is a call, its size the wire's (``sizes``)."""

    def __init__(self, services: dict[int, RobotServices], sizes: MessageSizes | None = None):
        self.services, self.sizes = services, sizes or MessageSizes()

    def request_many(self, kind: str, targets: list[tuple[int, object]], res: QueryResult) -> list[object | None]:
        out = []
        for dest, payload in targets:
            srv = self.services.get(dest)
            if srv is None:  # an unknown destination: no answer
                out.append(None)
                continue
            if kind == VQ:
                res.count("verification_query", self.sizes.full_query(payload))
                reply = srv.on_full(payload)
                res.count("verification_response", self.sizes.verification_response(reply))
            else:
                res.count("partial_query", self.sizes.partial_query(payload))
                reply = srv.on_partial(payload) if kind == PQ else srv.on_local(payload)
                res.count("partial_response", self.sizes.partial_response(reply))
            out.append(reply)
        return out


#: a handed-off posting on the wire: robot u2, frame u4, time f8, word u4, weight f4
POSTING_BYTES = 22


class InProcessFleet:
    """n robots (and, for ``centralized``, the server) in one process, one engine each, on the loopback.

    ``add_keyframe(robot, frame, t, bow, features)``: ``features`` are the keyframe's features as its full
    query carries them; ``verify(cand, query)`` the geometric verification (default: accept every
    candidate, for tests of the schemes' logic)."""

    def __init__(self, n: int, scheme: str = "dii", top_k: int = 1, owner: Owner = owner_mod,
                 verify: Verify | None = None, selection: Selection | None = None, sizes: MessageSizes | None = None,
                 lookup: Callable[[int, int], FrameFeatures] | None = None, replicas: int | None = None):
        self.strategy = scheme_of(scheme)
        if n < 1:
            raise PlaceRecognitionError("a fleet needs at least one robot")
        self.n, self.scheme = n, self.strategy.name
        self.features: dict[tuple[int, int], FrameFeatures] = {}
        verify = verify or (lambda a, b: VerificationResult(True, "accepted"))
        look = lookup or (lambda r, f: self.features[(r, f)])
        # replicas: a replicated DII over rendezvous hashing of the live members (kill() removes one)
        self.ownership = None if replicas is None else Ownership(range(n), replicas, HRW)
        dyn = self.ownership is not None
        self.services: dict[int, RobotServices] = {
            r: RobotServices(r, n, (lambda f, r=r: look(r, f)), verify, owner=owner, top_k=top_k, selection=selection,
                             check_owner=not dyn)
            for r in range(n)}
        if self.strategy.central:
            self.services[SERVER] = CentralServices(verify, selection=selection)
        self.transport = LoopbackTransport(self.services, sizes)
        owners = (lambda w: self.ownership.owners(w)) if dyn else None
        self.engines = [SchemeEngine(r, n, self.strategy, self.transport, self.services[r], owner, top_k, owners)
                        for r in range(n)]
        self.results: list[QueryResult] = []
        self.handoff_bytes = 0

    def kill(self, robot: int) -> int:
        """Robot ``robot`` dies (its shard is gone); with replicas, the survivors hand its words' postings on
        to their new owners. Returns the postings handed off."""
        self.services.pop(robot, None)
        for e in self.engines:
            e.gone.add(robot)
        for sv in self.services.values():
            if getattr(sv, "shard", None) is not None:
                sv.shard.gone.add(robot)
        if self.ownership is None:
            return 0
        old = self.ownership
        self.ownership = old.with_members([r for r in old.members.tolist() if r != robot])
        moved = 0
        for r in self.ownership.members.tolist():
            for dest, postings in self.services[r].handoff(old, self.ownership).items():
                moved += self.services[dest].on_postings(postings)
                self.handoff_bytes += POSTING_BYTES * len(postings[0])
        return moved

    def add_keyframe(self, robot: int, frame: int, t: float, bow: BowVector, features: FrameFeatures,
                     counts: np.ndarray | None = None, norm: float = 0.0) -> QueryResult:
        if not 0 <= robot < self.n:
            raise PlaceRecognitionError(f"robot {robot} outside 0..{self.n - 1}")
        self.features[(robot, frame)] = features
        res = self.engines[robot].add_query(
            frame, t, bow, lambda ref, _room: FullQuery(robot, frame, t, ref, features, bow), counts, norm)
        self.results.append(res)
        return res

    def memory_per_robot(self) -> list[int]:
        """Bytes of index state per robot (DII shard, the server's index, or local index for the others)."""
        return self.strategy.memory_per_robot(self.services, self.n)

    @property
    def timers(self) -> dict[str, float]:
        """Seconds summed over queries: DII lookups (t_ld_ms) and candidate selection (t_rcs_ms)."""
        return {"t_ld_ms": sum(sum(s.t_ld) for s in self.services.values()),
                "t_rcs_ms": sum(r.times.get("t_rcs", 0.0) for r in self.results)}
