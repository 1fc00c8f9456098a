"""One robot of the fleet as a network service: its keyframes, its services, its engine, its graph.

A :class:`RobotNode` holds, for robot r of n:

* :class:`place_recognition.schemes.RobotServices` behind ``robot/<r>/pq``, ``lq`` and ``vq`` (its shard of
  the distributed inverted index, its own keyframes' index, candidate selection and verification);
* a :class:`place_recognition.schemes.SchemeEngine` over :class:`mrslam.net.rpc.WireTransport` for the
  add-queries of its own keyframes (the same engine the in-process replay runs);
* its odometry and the closures it verified, published on ``.../odom`` and ``.../closure`` and served on
  ``.../graph``; a :class:`GraphCollector` on every robot gathers the fleet's and aligns it on demand.

:class:`CentralNode` is the centralized scheme's server on ``server/vq``.
"""

from __future__ import annotations

import threading
from typing import TYPE_CHECKING

import numpy as np

from backend.records import Closure  # (not backend.graph: gtsam loads at the first alignment, not at start-up)
from mrslam.assembly import RobotAssembly
from mrslam.keyframes import is_mono, keyframe_bow
from mrslam.net.codec import Message, MsgType, WireError
from mrslam.net.messages import ALL_CLOSURES, ALL_ODOMETRY, robot_key
from mrslam.net.rpc import serve
from mrslam.net.transport import Endpoint
from mrslam.query import bow_counts
from mrslam.vo.keyframe import Keyframe
from place_recognition.bow import BowVector, bow_from_words
from place_recognition.ownership import HRW, Ownership, transitional_owners
from place_recognition.schemes import VQ, QueryResult

if TYPE_CHECKING:
    from mrslam.alignment import FleetAlignment


def closure_of(r: int, kf: int, v) -> Closure:
    """The closure of an accepted verification of robot r's keyframe kf (the candidate is ``a``)."""
    return Closure(v.cand_robot, v.cand_kf, r, kf, np.asarray(v.T_ab), v.information, inliers=v.inliers)


PAST_MEMBERSHIPS = 8  # hand-offs are accepted from a word's holders under this many past memberships
# a hand-off goes in chunks of at most this many bytes (22 a posting), each acknowledged by the new owner's
# "merged" reply and sent again until it is, at most HANDOFF_RETRIES times (the merge keeps no posting twice,
# so a chunk whose acknowledgement was lost may come again)
HANDOFF_CHUNK_BYTES = 1 << 20
POSTING_BYTES = 22
HANDOFF_RETRIES = 8


def _rigid(T: np.ndarray) -> bool:
    """A transform without scale (the back end's test of an SE(3) pose; the codec admits similarities)."""
    R = np.asarray(T, np.float64)[:3, :3]
    return bool(np.abs(R.T @ R - np.eye(3)).max() <= 1e-6 and np.linalg.det(R) > 0)


class RobotNode:
    """One robot's place-recognition state and handlers (see the module docstring)."""

    def __init__(self, robot: int, n: int, endpoint: Endpoint, voc, parts: RobotAssembly, scheme: str = "dii",
                 replicas: int | None = None):
        self.robot, self.n, self.ep, self.parts = robot, n, endpoint, parts
        self.K, self.fb, self.payload, self.params = parts.K, parts.fb, parts.payload, parts.verification
        self.voc, self.max_retries = voc, parts.retries
        self.keyframes: dict[int, Keyframe] = {}
        self.dts: dict[int, float] = {}
        self.closures: dict[tuple, Closure] = {}  # verified closures this robot found as the querier
        self.lock = threading.Lock()
        # replicas: a replicated DII over rendezvous hashing of the live members (set_members), else w mod n
        self.ownership = None if replicas is None else Ownership(range(n), replicas, HRW)
        self.handoff_bytes = 0
        self.handoff_chunk = (HANDOFF_CHUNK_BYTES - 1024) // POSTING_BYTES  # postings a chunk (header's room)
        self.handoff_lost = 0  # postings of chunks never acknowledged (or refused) after every retry
        self.past: list[Ownership] = []  # the memberships before the current one (the last few): hand-offs
        self.services = parts.services(robot, n, lambda f: parts.own_features(self.keyframes[f], self.keyframes.get),
                                       bow_of=self.bow_of, check_owner=self.ownership is None)
        self.settled = self.ownership  # the membership whose hand-offs are complete (queries go by it)
        owners = None if self.ownership is None else self._owners
        self.engine = parts.engine(robot, n, scheme, parts.wire_transport(endpoint, voc.weights), self.services,
                                   owners=owners)
        self.timeout_s = parts.query_timeout_s
        if self.services.shard is not None:  # its shard names no dead robot's frame as a candidate
            self.services.shard.gone = self.engine.gone
        serve(endpoint, self.services, voc.weights, K=self.K)
        endpoint.serve(robot_key(robot, "graph"), self._on_graph)
        endpoint.serve(robot_key(robot, "ho"), self._on_postings)

    @property
    def gone(self) -> set[int]:
        return self.engine.gone

    # ----------------------------------------------------------------- a replicated DII's membership
    def _owners(self, words) -> np.ndarray:
        own, settled = self.ownership, self.settled
        return own.owners(words) if settled is own else transitional_owners(settled, own, words)

    def join(self, live) -> None:
        """This robot starts among the ``live`` members (itself included): until the others have handed it
        its words' postings (:meth:`settle`), its queries go to the members as they were without it."""
        if self.ownership is None:
            return
        self._remember(self.ownership)
        self.ownership = self.ownership.with_members(live)
        others = [r for r in live if r != self.robot]
        self.settled = self.ownership.with_members(others) if others else self.ownership

    def _remember(self, own: Ownership) -> None:
        self.past = [*self.past[-(PAST_MEMBERSHIPS - 1):], own]

    def settle(self) -> None:
        """Every live member has handed its postings on: queries go by the current owners alone."""
        self.settled = self.ownership

    @property
    def members(self) -> list[int]:
        return [] if self.ownership is None else self.ownership.members.tolist()

    def set_members(self, live, handoff: bool = True) -> int:
        """The live members changed: the words' owners move (rendezvous hashing) and this robot hands the
        postings it is the first surviving holder of on to their new owners (not when ``handoff`` is False: a
        member that said it is leaving; its words' next owners already hold copies). Returns the postings
        sent."""
        if self.ownership is None:
            return 0
        old = self.ownership
        new = old.with_members(live)
        if np.array_equal(new.members, old.members):
            return 0
        self._remember(old)
        self.ownership = new
        if not handoff:
            return 0
        plan = self.services.handoff(old, new)
        if plan:
            self._hand_off(plan)
        return sum(len(p[0]) for p in plan.values())

    def _hand_off(self, plan: dict) -> None:
        """Send every new owner its postings at once, in chunks (``handoff_chunk`` postings each); a chunk
        without an acknowledgement within the timeout is sent again (subject to the links' faults like any data
        message). What stays unacknowledged, or is refused, is counted in ``handoff_lost``."""
        chunks = []
        for dest, (rb, fr, t, w, v) in plan.items():
            for s in range(0, len(rb), self.handoff_chunk):
                c = slice(s, s + self.handoff_chunk)
                chunks.append((robot_key(dest, "ho"), dest, dict(robots=rb[c], frames=fr[c], times=t[c], words=w[c],
                                                                 weights=v[c].astype(np.float32))))
        before = self.ep.sent.bytes.get("handoff", 0)
        replies = self.ep.request_many(chunks, MsgType.POSTINGS, max(1.0, 4 * self.timeout_s),
                                       retries=max(self.max_retries, HANDOFF_RETRIES))
        self.handoff_bytes += self.ep.sent.bytes.get("handoff", 0) - before
        self.handoff_lost += sum(len(c[2]["robots"]) for c, r in zip(chunks, replies)
                                 if not any(m.type == MsgType.CONTROL for m in r))

    def _on_postings(self, m: Message):
        """A hand-off: postings of words whose owners changed, merged only from a word's holder (under a
        membership this robot knew: the sender speaks for what it held, not for anyone's words)."""
        if self.ownership is None:
            raise WireError("hand-off in a fixed fleet", "words are owned w mod n")
        words = m["words"].astype(np.int64)
        if len(words) and words.max() >= len(self.voc.weights):
            raise WireError("word outside the vocabulary", f"word {int(words.max())}")
        held = np.zeros(len(words), bool)
        for own in {id(o): o for o in [*self.past, self.settled, self.ownership]}.values():
            held |= np.any(own.owners(words) == m.sender, axis=1)
        if not held.all():
            raise WireError("hand-off of words the sender never held", f"{int((~held).sum())} postings")
        n = self.services.on_postings((m["robots"], m["frames"], m["times"], words,
                                       m["weights"].astype(np.float64)))
        return MsgType.CONTROL, dict(text=f"merged {n}")

    def bow_of(self, descriptors: np.ndarray) -> BowVector:
        words = self.voc.quantize(descriptors) if len(descriptors) else np.zeros(0, np.int64)
        return bow_from_words(words, self.voc.weights)

    # ----------------------------------------------------------------- graph
    def odometry_fields(self, indices=None) -> dict:
        with self.lock:
            ks = sorted(self.keyframes) if indices is None else list(indices)
            kfs = [self.keyframes[k] for k in ks]
        return dict(robot=self.robot, keyframes=[k.index for k in kfs], frames=[k.frame for k in kfs],
                    segments=[k.segment for k in kfs], times=[k.t for k in kfs],
                    poses=np.array([k.T_odom_cam for k in kfs]).reshape(-1, 4, 4),
                    mono=int(any(is_mono(k) for k in kfs)))

    def closure_fields(self, closures=None) -> dict:
        with self.lock:
            cl = list(self.closures.values()) if closures is None else closures
        return dict(robot_a=[c.robot_a for c in cl], kf_a=[c.kf_a for c in cl],
                    robot_b=[c.robot_b for c in cl], kf_b=[c.kf_b for c in cl],
                    T_ab=np.array([c.T_ab for c in cl]).reshape(-1, 4, 4), inliers=[c.inliers for c in cl],
                    information=np.array([c.information if c.information is not None else np.zeros((6, 6))
                                          for c in cl]).reshape(-1, 6, 6))

    def _on_graph(self, m: Message):
        what = m.text() if m.type == MsgType.CONTROL else ""
        if what == "odometry":
            return MsgType.ODOMETRY, self.odometry_fields()
        if what == "closures":
            return MsgType.CLOSURE, self.closure_fields()
        return [(MsgType.ODOMETRY, self.odometry_fields()), (MsgType.CLOSURE, self.closure_fields())]

    # ----------------------------------------------------------------- a new keyframe of this robot
    def add_keyframe(self, kf: Keyframe, dt: float) -> None:
        """Make the keyframe known locally (its features, odometry) before or without its add-query."""
        with self.lock:
            self.keyframes[kf.index] = kf
            self.dts[kf.index] = dt

    def add_query(self, kf: Keyframe, dt: float, on_lookup=None) -> QueryResult:
        """Add-query keyframe ``kf`` (``dt``: its time since the robot's start); ``on_lookup``: see
        :meth:`place_recognition.schemes.SchemeEngine.add_query`."""
        self.add_keyframe(kf, dt)
        bow = keyframe_bow(kf)
        counts, norm = bow_counts(kf.extra.get("words", np.zeros(0)), bow, self.voc.weights)
        res = self.engine.add_query(kf.index, dt, bow, self.parts.full_query(kf, kf.robot, dt, bow), counts, norm,
                                    on_lookup)
        res.times["t_lp"] = float(np.asarray(kf.extra.get("t_bow", 0.0)))
        new = [closure_of(self.robot, kf.index, v) for v in res.verifications if v.accepted]
        with self.lock:
            for c in new:
                self.closures[(c.robot_a, c.kf_a, c.robot_b, c.kf_b)] = c
        if new:
            self.ep.publish(robot_key(self.robot, "closure"), MsgType.CLOSURE, **self.closure_fields(new))
        return res


class CentralNode:
    """The centralized scheme's server: every robot's full queries, one index over all frames."""

    def __init__(self, endpoint: Endpoint, voc, parts: RobotAssembly):
        self.ep, self.K, self.voc, self.params = endpoint, parts.K, voc, parts.verification
        self.services = parts.central_services(bow_of=self.bow_of)
        serve(endpoint, self.services, voc.weights, kinds=(VQ,), K=self.K)

    def bow_of(self, descriptors: np.ndarray) -> BowVector:
        words = self.voc.quantize(descriptors) if len(descriptors) else np.zeros(0, np.int64)
        return bow_from_words(words, self.voc.weights)

    @property
    def served(self) -> dict:
        return {"vq": self.services.served[VQ]}

    def memory_bytes(self) -> int:
        return self.services.memory_bytes()


# ----------------------------------------------------------------------------- the fleet's graph
class GraphCollector:
    """Collects the fleet's odometry and closures; aligns the fleet on demand (batch, PCM + robust).

    It also relays what it heard of others on ``robot/<r>/fleet``: a member that joins late, or missed publications,
    gets from any survivor the graphs of members that died before it could ask them (``sync(fleet=True)``).

    ``use_information``: closures carry the verification's information matrix into PCM and the factors
    (else the configured sigmas)."""

    def __init__(self, node: RobotNode, cfg):
        self.node, self.cfg = node, cfg
        self.odom: dict[int, dict[int, tuple[int, int, float, np.ndarray]]] = {}
        self.closures: dict[tuple, Closure] = {}
        self.mono: set[int] = set()  # monocular robots (their chains' scale is free)
        self.online = None  # the incremental alignment (align(online=True)), made on first use
        self.lock = threading.Lock()
        node.ep.subscribe(ALL_ODOMETRY, self._on_odometry)
        node.ep.subscribe(ALL_CLOSURES, self._on_closures)
        node.ep.serve(robot_key(node.robot, "fleet"), self._on_fleet)

    def _reject(self, reason: str, count: int = 1) -> None:
        """Count content this collector refused (by reason, with the endpoint's other rejections)."""
        for _ in range(count):
            self.node.ep.received.reject(reason)

    def _on_odometry(self, m: Message, relayed: bool = False) -> None:
        """A robot's keyframes, from itself (they replace what was known) or relayed (they only fill gaps)."""
        r = int(m.scalar("robot")) if relayed else int(m.sender)  # (a robot speaks for itself alone)
        if relayed and r == self.node.robot:
            return
        if not 0 <= r < self.node.n:
            self._reject("odometry of a non-member")
            return
        with self.lock:
            d = self.odom.setdefault(r, {})
            if m.scalar("mono"):
                self.mono.add(r)
            for k, f, s, t, T in zip(m["keyframes"], m["frames"], m["segments"], m["times"], m["poses"], strict=True):
                if not relayed or int(k) not in d:
                    d[int(k)] = (int(f), int(s), float(t), T.copy())

    def _on_closures(self, m: Message, relayed: bool = False) -> None:
        """Closures from the robot that found them (published, or on its graph): each must name the sender as
        its querier, ``robot_b`` (the robot that asked for the verification and publishes its result), so that
        no member speaks for another nor overwrites another's closures; relayed ones (``robot/<r>/fleet``, what
        a member heard of others) only fill gaps. A closure naming a non-member, or one keyframe twice, is
        rejected. Each rejection is counted by its reason."""
        n, sender = self.node.n, int(m.sender)
        with self.lock:
            for i in range(len(m["robot_a"])):
                ra, ka, rb, kb = (int(m[f][i]) for f in ("robot_a", "kf_a", "robot_b", "kf_b"))
                why = ("closure names a non-member" if not (ra < n and rb < n) else
                       "closure of a keyframe with itself" if (ra, ka) == (rb, kb) else
                       "closure not from its querier" if not relayed and rb != sender else "")
                if why:
                    self.node.ep.received.reject(why)
                    continue
                if relayed and (ra, ka, rb, kb) in self.closures:
                    continue
                c = Closure(ra, ka, rb, kb, m["T_ab"][i].copy(),
                            m["information"][i].copy() if np.any(m["information"][i]) else None,
                            inliers=int(m["inliers"][i]))
                self.closures[(c.robot_a, c.kf_a, c.robot_b, c.kf_b)] = c

    def _on_fleet(self, m: Message) -> list:
        """What this robot heard of the others: one odometry message per robot, then their closures (not its
        own graph nor the asker's: ``sync`` fetches a robot's own on ``robot/<r>/graph``)."""
        mine = {self.node.robot, int(m.sender)}
        with self.lock:
            odom = {r: sorted(d.items()) for r, d in self.odom.items() if r not in mine}
            mono = set(self.mono)
            closures = [c for c in self.closures.values() if c.robot_b not in mine]  # (b: who found it)
        out = [(MsgType.ODOMETRY, dict(robot=r, keyframes=[k for k, _v in kv], frames=[v[0] for _k, v in kv],
                                       segments=[v[1] for _k, v in kv], times=[v[2] for _k, v in kv],
                                       poses=np.array([v[3] for _k, v in kv]).reshape(-1, 4, 4), mono=int(r in mono)))
               for r, kv in sorted(odom.items())]
        return [*out, (MsgType.CLOSURE, self.node.closure_fields(closures))]

    def sync(self, robots: list[int], timeout_s: float, fleet: bool = False) -> list[int]:
        """Fetch every robot's complete odometry and closures (publications may have been lost); with
        ``fleet``, also what each of them heard of the others (members that died before this robot asked)."""
        missing = set()
        # (odometry and closures one message each, so that a lost one is asked for again)
        for what in ("odometry", "closures", *(["fleet"] if fleet else [])):
            key = "fleet" if what == "fleet" else "graph"
            targets = [(robot_key(r, key), r, dict(text=what)) for r in robots if r != self.node.robot]
            got = self.node.ep.request_many(targets, MsgType.CONTROL, timeout_s, retries=max(2, self.node.max_retries))
            for (_t, r, _f), msgs in zip(targets, got, strict=True):
                if not msgs:
                    missing.add(r)
                for m in msgs:
                    if m.type == MsgType.ODOMETRY:
                        self._on_odometry(m, relayed=what == "fleet")
                    elif m.type == MsgType.CLOSURE:
                        self._on_closures(m, relayed=what == "fleet")
        self.add_local()
        return sorted(missing)

    def add_local(self) -> None:
        """This robot's own odometry and closures, as they are now."""
        f = self.node.odometry_fields()
        with self.lock:
            d = self.odom.setdefault(self.node.robot, {})
            if f["mono"]:
                self.mono.add(self.node.robot)
            for k, fr, s, t, T in zip(f["keyframes"], f["frames"], f["segments"], f["times"], f["poses"], strict=True):
                d[int(k)] = (int(fr), int(s), float(t), T)
            self.closures.update(self.node.closures)

    def align(self, online: bool = False) -> FleetAlignment:
        """The fleet's alignment now: batch (PCM + GNC over everything heard), or, with ``online`` in a stereo
        fleet, the incremental one (iSAM2, fed only what is new since the last call)."""
        from mrslam.alignment import FleetAlignment, OnlineAligner, align_graph

        with self.lock:
            odom = {r: dict(d) for r, d in self.odom.items()}
            closures = sorted(self.closures.values(), key=lambda c: (c.robot_b, c.kf_b, c.robot_a, c.kf_a))
            mono = set(self.mono)
        if not mono & set(odom):  # an SE(3) graph: a closure with a scale (a Sim(3) one) has no place in it
            closures = [c for c in closures if _rigid(c.T_ab)]
        if online and not mono:
            if self.online is None:
                self.online = OnlineAligner(self.cfg.backend)
            usable, res = self.online.update(odom, closures)
        else:
            usable, res = align_graph(odom, closures, self.cfg.backend, mono)
        return FleetAlignment.of(sorted(odom), usable, res)


__all__ = ["RobotNode", "CentralNode", "GraphCollector"]
