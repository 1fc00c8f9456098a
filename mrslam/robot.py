"""One robot of the fleet as a network service, and the process that runs it (``python -m mrslam.robot``).

A :class:`RobotNode` holds, for robot r of n:

* its shard of the distributed inverted index (the postings of the words it owns, every robot's frames),
  answering partial queries on ``mrslam/<fleet>/robot/<r>/pq`` with minimal partial responses (and
  inserting the partial vector for add-queries);
* an index of its own keyframes (whole BoW vectors), used when a full verification query arrives on
  ``.../vq``: DBoW2-style candidate selection, then geometric verification of the best candidate;
  ``.../lq`` answers whole-vector top-1 queries on the same index (the ``query_all_gv1`` scheme);
* :meth:`RobotNode.add_query` for each of its new keyframes, by scheme: ``dii`` (partial queries to every
  robot, eq. 7, the full query to the robot owning the best candidate), ``centralized`` (the full query to
  the server), ``query_all`` (the full query to every other robot), ``query_all_gv1`` (whole BoW to every
  robot, the full query to the best).
* its odometry and the closures it verified, published on ``.../odom`` and ``.../closure`` and served on
  ``.../graph``; the backend robot (the lowest id by default) collects them and publishes the fleet's
  alignment on ``.../alignment`` when the runner asks for it.

The full (verification) query carries every feature's keypoint, octave and descriptor and the 3D point of
those with stereo depth (sent first); the receiver derives the BoW vector (the fleet shares the vocabulary)
and each depth's std from the disparity model, so neither travels.

The process (:func:`main`) reads the run's ``fleet.json``, runs stereo VO on its part of the sequence (or
loads its persisted map), and takes its orders from the fleet runner (:mod:`mrslam.fleet`) over zenoh on
``.../ctl``. It reports on ``.../status`` as JSON text.
"""

from __future__ import annotations

import json
import os
import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from backend.graph import Closure, PoseGraph
from mrslam.net.codec import ByteCounter, Message, MsgType
from mrslam.net.transport import Endpoint, Faults
from mrslam.pipeline import features_of, keyframe_bow, verification_params
from mrslam.vo.keyframe import Keyframe
from mrslam.vo.stereo import DISPARITY_SIGMA_PX, SCALE_FACTOR
from place_recognition.bow import BowVector, bow_from_words, sum_score
from place_recognition.candidates import select_candidates
from place_recognition.dii import PartialQuery, PartialResponse, Shard, aggregate, owner_mod, split_query
from place_recognition.index import Exclusion, InvertedIndex
from place_recognition.verification import FrameFeatures, VerificationParams, verify

SERVER_ID = 0xFFF0  # the centralized scheme's server, as a wire sender id
RUNNER_ID = 0xFFF1  # the fleet runner


@dataclass
class Verification:
    cand_robot: int
    cand_frame: int
    accepted: bool
    T_ab: np.ndarray  # maps the query keyframe's camera into the candidate's
    inliers: int
    matches: int
    information: np.ndarray
    reason: str
    t_cs: float = 0.0
    t_gv: float = 0.0

    def to_dict(self) -> dict:
        return {"cand_robot": self.cand_robot, "cand_frame": self.cand_frame, "accepted": self.accepted,
                "T_ab": np.asarray(self.T_ab).tolist(), "inliers": self.inliers, "matches": self.matches,
                "reason": self.reason, "t_rcs": self.t_cs, "t_rgv": self.t_gv}


@dataclass
class AddQueryResult:
    robot: int
    keyframe: int
    best: tuple[int, int, float] | None = None
    verifications: list[Verification] = field(default_factory=list)
    timeouts: list[int] = field(default_factory=list)  # robots that did not answer (after retries)
    unreachable: list[int] = field(default_factory=list)  # robots known gone (liveliness), not queried
    retries: int = 0
    bytes: ByteCounter = field(default_factory=ByteCounter)
    times: dict[str, float] = field(default_factory=dict)

    @property
    def matches(self) -> list[Verification]:
        return [v for v in self.verifications if v.accepted]

    def to_dict(self) -> dict:
        return {"robot": self.robot, "kf": self.keyframe, "best": list(self.best) if self.best else None,
                "verifications": [v.to_dict() for v in self.verifications], "timeouts": self.timeouts,
                "unreachable": self.unreachable, "retries": self.retries,
                "bytes": dict(self.bytes.bytes), "messages": dict(self.bytes.messages), "times": self.times}


# ----------------------------------------------------------------------------- the full query on the wire
def full_query_fields(kf: Keyframe, dt: float, ref: float, fb: float) -> dict:
    """A keyframe's verification query: features with depth first, 3D points only for those."""
    has = np.isfinite(kf.points_cam[:, 2]) if len(kf.points_cam) else np.zeros(0, bool)
    order = np.argsort(~has, kind="stable")
    m = int(has.sum())
    return dict(query_robot=kf.robot, query_frame=kf.index, t=dt, ref_score=ref, fb=fb,
                keypoints=kf.keypoints[order], octaves=kf.octaves[order].astype(np.uint8),
                descriptors=kf.descriptors[order], points=kf.points_cam[order[:m]])


def features_from_arrays(kp: np.ndarray, octv: np.ndarray, desc: np.ndarray, pts3: np.ndarray,
                         fb: float) -> FrameFeatures:
    """The features a receiver rebuilds from a full query: NaN points past the ones with depth, each
    depth's std from the disparity model (sigma_Z = Z^2 sigma_d / (f b))."""
    octv = np.asarray(octv).astype(np.int8)
    n, k = len(kp), len(pts3)
    pts = np.full((n, 3), np.nan, np.float32)
    pts[:k] = pts3
    sig = np.full(n, np.nan, np.float32)
    if k and fb > 0:
        sig[:k] = pts3[:, 2] ** 2 * DISPARITY_SIGMA_PX * SCALE_FACTOR ** octv[:k].astype(np.float32) / fb
    pts[:k][~(pts3[:, 2] > 0)] = np.nan  # (the codec admits no NaN; a sender never puts z <= 0 here)
    return FrameFeatures(np.asarray(kp, np.float32), octv, np.asarray(desc, np.uint8), pts, depth_sigma=sig,
                         fb=float(fb) if fb > 0 else None)


def features_from_query(m: Message) -> FrameFeatures:
    return features_from_arrays(m["keypoints"], m["octaves"], m["descriptors"], m["points"], m.scalar("fb"))


def reorder_features(fields: dict, compact: bool = False) -> FrameFeatures:
    """What the receiver of ``full_query_fields(...)`` sees (``compact``: only the features with depth,
    landmarks rounded to float16)."""
    pts = np.asarray(fields["points"], np.float32)
    kp, octv, desc = fields["keypoints"], fields["octaves"], fields["descriptors"]
    if compact:
        m = len(pts)
        kp, octv, desc, pts = kp[:m], octv[:m], desc[:m], pts.astype(np.float16).astype(np.float32)
    return features_from_arrays(kp, octv, desc, pts, fields["fb"])


def wire_bow(kf: Keyframe, bow: BowVector, idf: np.ndarray) -> tuple[np.ndarray, float]:
    """Occurrence counts of the BoW vector's words (aligned with ``bow.words``) and its norm, the
    partial queries' exact encoding of the weights (weight = count * idf / norm)."""
    words = np.asarray(kf.extra.get("words", np.zeros(0)), np.int64)
    u, c = np.unique(words, return_counts=True)
    counts = c[np.searchsorted(u, bow.words)] if len(bow.words) else np.zeros(0, np.int64)
    return counts.astype(np.uint16), float((counts * idf[bow.words]).sum())


def weights_from_wire(m: Message, idf: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """(words, weights) of a partial query; None when a word id is outside the vocabulary."""
    words = m["words"].astype(np.int64)
    if len(words) and (words.max() >= len(idf)):
        return None
    norm = m.scalar("norm")
    return words, (m["counts"].astype(np.float64) * idf[words] / norm if norm > 0 else np.zeros(len(words)))


def _reason_bytes(s: str) -> np.ndarray:
    return np.frombuffer(s.encode("utf-8")[:200], np.uint8)


def verify_candidate(m: Message, feats: FrameFeatures, cands, t0: float, lookup, K: np.ndarray,
                     params: VerificationParams, me: int) -> dict:
    """The verification response's fields: geometric verification of the best candidate (if any)."""
    t_cs = time.perf_counter() - t0
    out = dict(query_robot=m.scalar("query_robot"), query_frame=m.scalar("query_frame"), cand_robot=me,
               cand_frame=0, accepted=0, T_ab=np.eye(4), inliers=0, matches=0, information=np.eye(6),
               t_cs=t_cs, t_gv=0.0, reason=_reason_bytes("no candidate"))
    if cands:
        c = cands[0]
        t1 = time.perf_counter()
        res = verify(lookup(c), feats, K, params)
        info = res.information if res.information is not None and res.information.shape == (6, 6) else np.eye(6)
        out.update(cand_robot=c.robot, cand_frame=c.frame, accepted=int(res.accepted), T_ab=res.T_ab,
                   inliers=res.inliers, matches=res.matches, information=info, t_gv=time.perf_counter() - t1,
                   reason=_reason_bytes(res.reason or "accepted"))
    return out


class RobotNode:
    """One robot's place-recognition state and handlers (see the module docstring)."""

    def __init__(self, robot: int, n: int, endpoint: Endpoint, K: np.ndarray, voc, fb: float,
                 scheme: str = "dii", top_k: int = 1, timeout_s: float = 0.5,
                 params: VerificationParams | None = None, verify_timeout_s: float = 5.0, retries: int = 1):
        self.robot, self.n, self.ep, self.K = robot, n, endpoint, np.asarray(K, dtype=np.float64)
        self.voc, self.fb, self.scheme, self.top_k = voc, fb, scheme, top_k
        self.timeout_s, self.verify_timeout_s = timeout_s, max(verify_timeout_s, timeout_s)
        self.max_retries = retries
        self.params = params or VerificationParams()
        self.shard = Shard(robot, n)
        self.local = InvertedIndex()
        self.keyframes: dict[int, Keyframe] = {}
        self.dts: dict[int, float] = {}
        self.prev_bow: BowVector | None = None
        self.closures: dict[tuple, Closure] = {}  # verified closures this robot found as the querier
        self.lock = threading.Lock()
        self.served = {"pq": 0, "lq": 0, "vq": 0}
        self.t_ld: list[float] = []  # DII lookup times on this robot's shard
        self.gone: set[int] = set()  # robots whose liveliness token vanished: not queried any more
        self.retries = 0
        endpoint.serve(f"robot/{robot}/pq", self._on_partial_query)
        endpoint.serve(f"robot/{robot}/lq", self._on_local_query)
        endpoint.serve(f"robot/{robot}/vq", self._on_verification_query)
        endpoint.serve(f"robot/{robot}/graph", self._on_graph)

    # ----------------------------------------------------------------- handlers
    def _respond(self, pq: PartialQuery) -> PartialResponse:
        t = time.perf_counter()
        with self.lock:
            r = self.shard.respond(pq, self.top_k, Exclusion(robot=pq.robot, same_robot=True))
        self.t_ld.append(time.perf_counter() - t)
        return r

    def _on_partial_query(self, m: Message):
        self.served["pq"] += 1
        ww = weights_from_wire(m, self.voc.weights)
        if ww is None:
            self.ep.received.reject("word outside the vocabulary")
            return None
        pq = PartialQuery(m.scalar("query_robot"), m.scalar("query_frame"), m.scalar("t"), self.robot, ww[0],
                          ww[1], bool(m.scalar("insert")), m.scalar("ref_score"))
        r = self._respond(pq)
        return MsgType.PARTIAL_RESPONSE, dict(query_robot=pq.robot, query_frame=pq.frame, robots=r.robots,
                                              frames=r.frames, scores=r.scores)

    def _on_local_query(self, m: Message):
        self.served["lq"] += 1
        qr = m.scalar("query_robot")
        ww = weights_from_wire(m, self.voc.weights)
        if ww is None:
            self.ep.received.reject("word outside the vocabulary")
            return None
        with self.lock:
            top = self.local.query(ww[0], ww[1], 1, Exclusion(robot=qr, same_robot=True))
        return MsgType.PARTIAL_RESPONSE, dict(query_robot=qr, query_frame=m.scalar("query_frame"),
                                              robots=[x[0] for x in top], frames=[x[1] for x in top],
                                              scores=[x[2] for x in top])

    def bow_of(self, descriptors: np.ndarray) -> BowVector:
        words = self.voc.quantize(descriptors) if len(descriptors) else np.zeros(0, np.int64)
        return bow_from_words(words, self.voc.weights)

    def _on_verification_query(self, m: Message):
        self.served["vq"] += 1
        t0 = time.perf_counter()
        qr = m.scalar("query_robot")
        feats = features_from_query(m)
        bow = self.bow_of(feats.descriptors)
        with self.lock:
            cands = select_candidates(self.local, bow, m.scalar("ref_score"), Exclusion(robot=qr, same_robot=True),
                                      max_candidates=1)
        return MsgType.VERIFICATION_RESPONSE, self._verify_candidate(m, feats, cands, t0)

    def _verify_candidate(self, m: Message, feats: FrameFeatures, cands, t0: float) -> dict:
        return verify_candidate(m, feats, cands, t0, lambda c: features_of(self.keyframes[c.frame], self.fb), self.K,
                                self.params, self.robot)

    def odometry_fields(self, indices=None) -> dict:
        with self.lock:
            ks = sorted(self.keyframes) if indices is None else list(indices)
            kfs = [self.keyframes[k] for k in ks]
        return dict(keyframes=[k.index for k in kfs], frames=[k.frame for k in kfs],
                    segments=[k.segment for k in kfs], times=[k.t for k in kfs],
                    poses=np.array([k.T_odom_cam for k in kfs]).reshape(-1, 4, 4))

    def closure_fields(self, closures=None) -> dict:
        with self.lock:
            cl = list(self.closures.values()) if closures is None else closures
        return dict(robot_a=[c.robot_a for c in cl], frame_a=[c.frame_a for c in cl],
                    robot_b=[c.robot_b for c in cl], frame_b=[c.frame_b for c in cl],
                    T_ab=np.array([c.T_ab for c in cl]).reshape(-1, 4, 4), inliers=[c.inliers for c in cl],
                    information=np.array([c.information for c in cl]).reshape(-1, 6, 6))

    def _on_graph(self, m: Message):
        what = m.text() if m.type == MsgType.CONTROL else ""
        if what == "odometry":
            return MsgType.ODOMETRY, self.odometry_fields()
        if what == "closures":
            return MsgType.CLOSURE, self.closure_fields()
        return [(MsgType.ODOMETRY, self.odometry_fields()), (MsgType.CLOSURE, self.closure_fields())]

    def _partial_round(self, targets, responses: list[PartialResponse], kf: Keyframe, res: AddQueryResult):
        """Send the partial (or whole-BoW) queries in parallel, gather the responses, eq. 7: the best
        (robot, frame, score) or None."""
        t = time.perf_counter()
        got = self._request(targets, MsgType.PARTIAL_QUERY, self.timeout_s, res)
        res.times["t_rd"] = time.perf_counter() - t
        for (_topic, target, _f), g in zip(targets, got, strict=True):
            if not g:
                res.timeouts.append(target)
                continue
            responses.append(PartialResponse(target, self.robot, kf.index, g[0]["robots"].astype(np.int64),
                                             g[0]["frames"].astype(np.int64), g[0]["scores"]))
        agg = aggregate(responses)
        return agg[0] if agg else None

    def _request(self, targets, mtype: MsgType, timeout_s: float, res: AddQueryResult):
        before = self.ep.stats["retries"]
        got = self.ep.request_many(targets, mtype, timeout_s, res.bytes, retries=self.max_retries)
        res.retries += self.ep.stats["retries"] - before
        return got

    # ----------------------------------------------------------------- a new keyframe of this robot
    def add_keyframe(self, kf: Keyframe, dt: float) -> None:
        """Make the keyframe known locally (index of own frames, odometry) before or without its add-query."""
        with self.lock:
            self.keyframes[kf.index] = kf
            self.dts[kf.index] = dt

    def add_query(self, kf: Keyframe, dt: float) -> AddQueryResult:
        t_start = time.perf_counter()
        bow = keyframe_bow(kf)
        ref = sum_score(bow, self.prev_bow) if self.prev_bow is not None else 0.0
        res = AddQueryResult(self.robot, kf.index)
        res.times["t_lp"] = float(np.asarray(kf.extra.get("t_bow", 0.0)))
        others = [r for r in range(self.n) if r != self.robot]
        best = None
        counts, norm = wire_bow(kf, bow, self.voc.weights)
        if self.scheme == "dii":
            responses, targets = [], []
            for pq, own in zip(split_query(bow, self.robot, kf.index, dt, self.n, ref_score=ref),
                               owner_mod(bow.words, self.n)[None] == np.arange(self.n)[:, None], strict=True):
                if pq.target in self.gone:
                    res.unreachable.append(pq.target)
                    continue
                if pq.target == self.robot:
                    t = time.perf_counter()
                    responses.append(self._respond(pq))
                    res.times["t_ld"] = time.perf_counter() - t
                    continue
                targets.append((f"robot/{pq.target}/pq", pq.target,
                                dict(query_robot=self.robot, query_frame=kf.index, t=dt, ref_score=ref, insert=1,
                                     top_k=self.top_k, norm=norm, words=pq.words, counts=counts[own])))
            best = self._partial_round(targets, responses, kf, res)
            dests = [best[0]] if best else []
        elif self.scheme == "query_all_gv1":
            res.unreachable += [r for r in others if r in self.gone]
            targets = [(f"robot/{r}/lq", r, dict(query_robot=self.robot, query_frame=kf.index, t=dt, ref_score=ref,
                                                  insert=0, top_k=1, norm=norm, words=bow.words, counts=counts))
                       for r in others if r not in self.gone]
            best = self._partial_round(targets, [], kf, res)
            dests = [best[0]] if best else []
        elif self.scheme == "query_all":
            res.unreachable += [r for r in others if r in self.gone]
            dests = [r for r in others if r not in self.gone]
        else:  # centralized
            dests = [SERVER_ID]
        res.best = best
        if dests:
            fq = full_query_fields(kf, dt, ref, self.fb)
            targets = [("server/vq" if d == SERVER_ID else f"robot/{d}/vq", d, fq) for d in dests]
            t = time.perf_counter()
            got = self._request(targets, MsgType.VERIFICATION_QUERY, self.verify_timeout_s, res)
            res.times["t_full"] = time.perf_counter() - t
            for (_topic, target, _f), g in zip(targets, got, strict=True):
                if not g:
                    res.timeouts.append(int(target))
                    continue
                m = g[0]
                if m.text("reason") == "no candidate":
                    res.times["t_rcs"] = res.times.get("t_rcs", 0.0) + m.scalar("t_cs")
                    continue
                v = Verification(m.scalar("cand_robot"), m.scalar("cand_frame"), bool(m.scalar("accepted")),
                                 m["T_ab"], m.scalar("inliers"), m.scalar("matches"), m["information"],
                                 m.text("reason"), m.scalar("t_cs"), m.scalar("t_gv"))
                res.times["t_rcs"] = res.times.get("t_rcs", 0.0) + v.t_cs
                res.times["t_rgv"] = res.times.get("t_rgv", 0.0) + v.t_gv
                res.verifications.append(v)
        new = []
        with self.lock:
            if self.local.slot(self.robot, kf.index) is None:
                self.local.add(self.robot, kf.index, dt, bow.words, bow.weights.astype(np.float32))
            self.keyframes[kf.index] = kf
            self.dts[kf.index] = dt
            for v in res.matches:
                c = Closure(v.cand_robot, v.cand_frame, self.robot, kf.index, np.asarray(v.T_ab), v.information,
                            inliers=v.inliers)
                self.closures[(c.robot_a, c.frame_a, c.robot_b, c.frame_b)] = c
                new.append(c)
        self.prev_bow = bow
        if new:
            self.ep.publish(f"robot/{self.robot}/closure", MsgType.CLOSURE, **self.closure_fields(new))
        res.times["t_total"] = time.perf_counter() - t_start
        return res


class CentralServer:
    """The centralized scheme's server: every robot's full queries, one index over all frames."""

    def __init__(self, endpoint: Endpoint, K: np.ndarray, voc, params: VerificationParams | None = None):
        self.ep, self.K, self.voc = endpoint, np.asarray(K, np.float64), voc
        self.params = params or VerificationParams()
        self.index = InvertedIndex()
        self.store: dict[tuple[int, int], FrameFeatures] = {}
        self.lock = threading.Lock()
        self.served = {"vq": 0}
        endpoint.serve("server/vq", self._on_verification_query)

    def _on_verification_query(self, m: Message):
        self.served["vq"] += 1
        t0 = time.perf_counter()
        qr, qf = m.scalar("query_robot"), m.scalar("query_frame")
        feats = features_from_query(m)
        words = self.voc.quantize(feats.descriptors) if len(feats.descriptors) else np.zeros(0, np.int64)
        bow = bow_from_words(words, self.voc.weights)
        with self.lock:
            cands = select_candidates(self.index, bow, m.scalar("ref_score"), Exclusion(robot=qr, same_robot=True),
                                      max_candidates=1)
            out = verify_candidate(m, feats, cands, t0, lambda c: self.store[(c.robot, c.frame)], self.K,
                                   self.params, SERVER_ID)
            self.index.add(qr, qf, m.scalar("t"), bow.words, bow.weights.astype(np.float32))
            self.store[(qr, qf)] = feats
        return MsgType.VERIFICATION_RESPONSE, out

    def memory_bytes(self) -> int:
        return int(self.index.memory_bytes())


# ----------------------------------------------------------------------------- the backend robot
class Backend:
    """Collects the fleet's odometry and closures; aligns the fleet on demand (batch, PCM + robust)."""

    def __init__(self, node: RobotNode, cfg):
        self.node, self.cfg = node, cfg
        self.odom: dict[int, dict[int, tuple[int, int, float, np.ndarray]]] = {}
        self.closures: dict[tuple, Closure] = {}
        self.lock = threading.Lock()
        node.ep.subscribe("robot/*/odom", self._on_odometry)
        node.ep.subscribe("robot/*/closure", self._on_closures)

    def _on_odometry(self, m: Message) -> None:
        with self.lock:
            d = self.odom.setdefault(int(m.sender), {})
            for k, f, s, t, T in zip(m["keyframes"], m["frames"], m["segments"], m["times"], m["poses"], strict=True):
                d[int(k)] = (int(f), int(s), float(t), T.copy())

    def _on_closures(self, m: Message) -> None:
        with self.lock:
            for i in range(len(m["robot_a"])):
                c = Closure(int(m["robot_a"][i]), int(m["frame_a"][i]), int(m["robot_b"][i]), int(m["frame_b"][i]),
                            m["T_ab"][i].copy(), m["information"][i].copy(), inliers=int(m["inliers"][i]))
                self.closures[(c.robot_a, c.frame_a, c.robot_b, c.frame_b)] = c

    def sync(self, robots: list[int], timeout_s: float) -> list[int]:
        """Fetch every robot's complete odometry and closures (publications may have been lost)."""
        missing = set()
        for what in ("odometry", "closures"):  # one message each, so that a lost one is asked for again
            targets = [(f"robot/{r}/graph", r, dict(text=what)) for r in robots if r != self.node.robot]
            got = self.node.ep.request_many(targets, MsgType.CONTROL, timeout_s, retries=max(2, self.node.max_retries))
            for (_t, r, _f), msgs in zip(targets, got, strict=True):
                if not msgs:
                    missing.add(r)
                for m in msgs:
                    (self._on_odometry if m.type == MsgType.ODOMETRY else self._on_closures)(m)
        self._on_odometry_local()
        return sorted(missing)

    def _on_odometry_local(self) -> None:
        f = self.node.odometry_fields()
        with self.lock:
            d = self.odom.setdefault(self.node.robot, {})
            for k, fr, s, t, T in zip(f["keyframes"], f["frames"], f["segments"], f["times"], f["poses"], strict=True):
                d[int(k)] = (int(fr), int(s), float(t), T)
            self.closures.update(self.node.closures)

    def align(self) -> tuple[dict, object]:
        b = self.cfg.backend
        g = PoseGraph(odom_sigma_t=b.odometry_sigma_t, odom_sigma_r_deg=b.odometry_sigma_r_deg)
        with self.lock:
            odom = {r: dict(d) for r, d in self.odom.items()}
            closures = sorted(self.closures.values(), key=lambda c: (c.robot_b, c.frame_b, c.robot_a, c.frame_a))
        for r in sorted(odom):
            ks = sorted(odom[r])
            if ks:
                g.add_chain(r, np.array(ks), np.array([odom[r][k][3] for k in ks]),
                            np.array([odom[r][k][1] for k in ks]))
        usable = []
        for i, c in enumerate(closures):
            if c.frame_a in odom.get(c.robot_a, {}) and c.frame_b in odom.get(c.robot_b, {}):
                g.add_closure(Closure(c.robot_a, c.frame_a, c.robot_b, c.frame_b, c.T_ab, None, id=i,
                                      inliers=c.inliers))
                usable.append(c)
        res = g.optimize(robust=b.robust, pcm=b.pcm)
        robots = sorted(odom)
        kr, ki, P = [], [], []
        for r in robots:
            if r in res.poses:
                fr, poses = res.poses[r]
                kr += [r] * len(fr)
                ki += list(fr)
                P.append(poses)
        reasons = "\n".join(rep.reason or rep.status for rep in res.closures)
        fields = dict(robots=robots, aligned=[int(res.aligned(r)) for r in robots], kf_robot=kr, kf_index=ki,
                      poses=np.concatenate(P) if P else np.zeros((0, 4, 4)),
                      cl_robot_a=[c.robot_a for c in usable], cl_frame_a=[c.frame_a for c in usable],
                      cl_robot_b=[c.robot_b for c in usable], cl_frame_b=[c.frame_b for c in usable],
                      cl_accepted=[int(rep.status == "accepted") for rep in res.closures],
                      cl_reasons=np.frombuffer(reasons.encode("utf-8"), np.uint8))
        return fields, res


# ----------------------------------------------------------------------------- the process
def _die_with_parent() -> None:
    """Linux: get SIGTERM when the fleet runner dies, so that no robot is ever left orphaned."""
    try:
        import ctypes
        import signal

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


class RobotProcess:
    """State of one ``python -m mrslam.robot`` process."""

    def __init__(self, spec: dict, robot: int):
        from mrslam.config import load_config
        from mrslam.io import KittiSequence
        from place_recognition.vocabulary import VocabularyTree

        self.spec, self.robot, self.n = spec, robot, spec["robots"]
        self.cfg = load_config(spec["config"], [])
        self.seq = KittiSequence.open(spec["root"], spec["sequence"])
        self.voc = VocabularyTree.load(spec["vocabulary"])
        self.dir = Path(spec["map_root"]) / f"robot_{robot}"
        self.frames = np.arange(*spec["parts"][robot]) if robot < self.n else np.zeros(0, int)
        c = self.seq.calib
        self.fb = float(c.fx * c.baseline)
        ports = spec["ports"]
        connect = [spec["runner_port"]] + ports[:robot] + ([spec["server_port"]] if spec.get("server_port") else [])
        net = self.cfg.net
        members = set(range(self.n)) | {RUNNER_ID, SERVER_ID}
        faults = Faults(net.drop_rate, net.delay_ms, seed=1000 * int(spec.get("seed", 0)) + robot)
        self.ep = Endpoint(spec["fleet"], robot, ports[robot], connect, net.max_message_bytes, members, faults,
                           spec.get("auth_file"))
        params = verification_params(self.cfg)
        self.node = RobotNode(robot, self.n, self.ep, c.K, self.voc, self.fb, spec["scheme"],
                              self.cfg.place_recognition.top_k, net.query_timeout_s, params,
                              verify_timeout_s=net.verify_timeout_s, retries=net.retries)
        # every robot can align the fleet from what it received; the runner asks the lowest live id
        self.backend = Backend(self.node, self.cfg)
        self.ep.watch_alive(self._on_alive)
        self.ep.declare_alive(f"robot_{robot}")
        self.expected_peers = len(connect) + (self.n - 1 - robot)
        self.start_evt, self.quit_evt = threading.Event(), threading.Event()
        self.jobs: queue.Queue = queue.Queue()
        self.t0 = float(self.seq.times_all[self.frames[0]]) if len(self.frames) else 0.0
        self.adds = 0
        self.ep.serve(f"robot/{robot}/ctl", self._on_control)
        self.worker = threading.Thread(target=self._work, daemon=True)
        self.worker.start()

    def _on_alive(self, name: str, alive: bool) -> None:
        if name.startswith("robot_") and name[6:].isdigit():
            r = int(name[6:])
            if alive:
                self.node.gone.discard(r)
            elif r != self.robot:
                self.node.gone.add(r)

    def status(self, **ev) -> None:
        self.ep.publish(f"robot/{self.robot}/status", MsgType.CONTROL, text=json.dumps(ev))

    def _on_control(self, m: Message):
        try:
            cmd = json.loads(m.text())
        except ValueError:
            return None
        c = cmd.get("cmd")
        reply: dict = {"robot": self.robot, "ok": True}
        if c == "ping":
            peers = self.ep.peers()
            reply.update(peers=peers, ready=peers >= self.expected_peers)
        elif c == "start":
            self.start_evt.set()
        elif c == "add":
            self.jobs.put(("add", int(cmd["kf"])))
        elif c == "finish":
            self.jobs.put(("finish", cmd))
        elif c == "stats":
            reply.update(sent=self.ep.sent.to_dict(), received=self.ep.received.to_dict(), served=self.node.served,
                         dii_memory_bytes=int(self.node.shard.memory_bytes()),
                         local_index_bytes=int(self.node.local.memory_bytes()),
                         t_ld_mean=float(np.mean(self.node.t_ld)) if self.node.t_ld else 0.0, adds=self.adds,
                         net=dict(self.ep.stats), gone=sorted(self.node.gone))
        elif c == "quit":
            self.quit_evt.set()
        else:
            reply.update(ok=False, error=f"unknown command {c!r}")
        return MsgType.CONTROL, dict(text=json.dumps(reply))

    def _work(self) -> None:
        while True:
            job = self.jobs.get()
            try:
                if job[0] == "add":
                    kf = self.node.keyframes[job[1]]
                    r = self.node.add_query(kf, self.node.dts[job[1]])
                    self.adds += 1
                    self.status(ev="add", **r.to_dict())
                elif job[0] == "finish":
                    self._finish(job[1])
            except Exception as e:  # noqa: BLE001 - reported to the runner, the robot stays up
                self.status(ev="error", msg=f"robot {self.robot}: {type(e).__name__}: {e}")

    def _finish(self, cmd: dict) -> None:
        missing = self.backend.sync(cmd.get("robots", list(range(self.n))), cmd.get("sync_timeout_s", 5.0))
        fields, res = self.backend.align()
        self.ep.publish(f"robot/{self.robot}/alignment", MsgType.ALIGNMENT, **fields)
        self.status(ev="aligned", missing=missing, summary=res.summary())

    # ----------------------------------------------------------------- VO or the persisted map
    def _load_map(self) -> bool:
        from mrslam.vo.keyframe import MapStore

        meta = self.dir / "vo.json"
        if not meta.is_file():
            return False
        d = json.loads(meta.read_text())
        if not d.get("done"):
            return False
        store = MapStore(self.dir / "map")
        for kf in store:
            self.node.add_keyframe(kf, kf.t - self.t0)
            self.status(ev="kf", kf=kf.index, frame=kf.frame, dt=kf.t - self.t0)
        self.status(ev="vo_done", frames=d["frames"], tracked=d["tracked"], keyframes=len(store), vo_s=0.0,
                    loaded=True, events=d.get("events", []))
        return True

    def _run_vo(self) -> None:
        import shutil

        from mrslam.io.atomic import write_bytes_atomic, write_json_atomic
        from mrslam.pipeline import bow_hook
        from mrslam.vo.keyframe import MapStore
        from mrslam.vo.tracker import StereoVO

        shutil.rmtree(self.dir / "map", ignore_errors=True)  # an unfinished map is redone from its start
        store = MapStore(self.dir / "map")
        hook = bow_hook(self.voc)
        realtime = self.spec.get("realtime", False)
        new_kfs: list[Keyframe] = []

        def on_kf(kf: Keyframe) -> None:
            t = time.perf_counter()
            hook(kf)
            kf.extra["t_bow"] = np.float64(time.perf_counter() - t)
            new_kfs.append(kf)

        vo = StereoVO(self.seq.calib, self.cfg.vo, robot=self.robot, on_keyframe=on_kf)
        frames, poses, ref, events = [], [], [], []
        t_vo = time.perf_counter()

        def save_frames() -> None:
            import io

            buf = io.BytesIO()
            np.savez(buf, frames=np.array(frames, np.int64), poses=np.array(poses).reshape(-1, 4, 4),
                     keyframe=np.array(ref, np.int64))
            write_bytes_atomic(self.dir / "frames.npz", buf.getvalue())

        for i, f in enumerate(self.frames):
            if self.quit_evt.is_set():
                break
            try:
                r = vo.process(self.seq.read(int(f)))
            except Exception as e:  # noqa: BLE001 - a corrupt image: report, count it lost, go on
                events.append(f"frame {int(f)}: {e}")
                self.status(ev="warning", msg=f"robot {self.robot}: frame {int(f)}: {e}")
                continue
            if r.message:
                events.append(r.message)
                self.status(ev="warning", msg=f"robot {self.robot}: {r.message}")
            for kf in new_kfs:
                store.append(kf)
                dt = kf.t - self.t0
                self.node.add_keyframe(kf, dt)
                self.ep.publish(f"robot/{self.robot}/odom", MsgType.ODOMETRY, **self.node.odometry_fields([kf.index]))
                self.status(ev="kf", kf=kf.index, frame=kf.frame, dt=dt)
                if realtime:
                    self.jobs.put(("add", kf.index))
            new_kfs.clear()
            if r.T_odom_cam is not None:
                frames.append(int(f))
                poses.append(r.T_odom_cam)
                ref.append(len(vo.keyframes) - 1)
            dt = float(self.seq.times_all[f]) - self.t0
            if i % 5 == 4 or i == len(self.frames) - 1:
                self.status(ev="progress", dt=dt, frames=i + 1)
            if i % 100 == 99:
                save_frames()
        save_frames()
        vo_s = time.perf_counter() - t_vo
        done = not self.quit_evt.is_set()
        write_json_atomic(self.dir / "vo.json", {"done": done, "frames": len(self.frames), "tracked": len(frames),
                                                  "keyframes": len(store), "vo_s": vo_s, "events": events,
                                                  "segments": vo.stats.segments})
        self.status(ev="vo_done", frames=len(self.frames), tracked=len(frames), keyframes=len(store), vo_s=vo_s,
                    loaded=False, events=events)

    def run(self) -> int:
        while not self.start_evt.wait(0.2):
            if self.quit_evt.is_set() or os.getppid() == 1:
                return 0
        self.dir.mkdir(parents=True, exist_ok=True)
        if self.robot < self.n and not self._load_map():
            self._run_vo()
        while not self.quit_evt.wait(0.2):
            if os.getppid() == 1:
                break
        return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m mrslam.robot --spec RUN/fleet.json --robot R`` (or ``--server``): one process of a fleet."""
    import argparse
    import sys

    from mrslam.errors import FleetError, MrslamError

    _die_with_parent()
    ap = argparse.ArgumentParser(prog="mrslam.robot")
    ap.add_argument("--spec", required=True, help="the run's fleet.json (written by mrslam run)")
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--robot", type=int)
    g.add_argument("--server", action="store_true", help="the centralized scheme's server")
    a = ap.parse_args(argv)
    try:
        import cv2

        cv2.setNumThreads(1)
        try:
            spec = json.loads(Path(a.spec).read_text())
        except (OSError, ValueError) as e:
            raise FleetError(f"{a.spec}: cannot read the fleet spec ({e})") from None
        if a.server:
            return _serve_central(spec)
        proc = RobotProcess(spec, a.robot)
        try:
            return proc.run()
        finally:
            proc.ep.close()
    except MrslamError as e:
        print(f"mrslam robot {a.robot if not a.server else 'server'}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


def _serve_central(spec: dict) -> int:
    from mrslam.config import load_config
    from mrslam.io import KittiSequence
    from place_recognition.vocabulary import VocabularyTree

    cfg = load_config(spec["config"], [])
    seq = KittiSequence.open(spec["root"], spec["sequence"])
    voc = VocabularyTree.load(spec["vocabulary"])
    members = set(range(spec["robots"])) | {RUNNER_ID}
    ep = Endpoint(spec["fleet"], SERVER_ID, spec["server_port"], [spec["runner_port"]], cfg.net.max_message_bytes,
                  members, Faults(cfg.net.drop_rate, cfg.net.delay_ms, seed=1000 * int(spec.get("seed", 0)) + 999),
                  spec.get("auth_file"))
    ep.declare_alive("server")
    srv = CentralServer(ep, seq.calib.K, voc, verification_params(cfg))
    quit_evt = threading.Event()

    def ctl(m: Message):
        cmd = json.loads(m.text()).get("cmd")
        reply = {"robot": "server", "ok": True}
        if cmd == "ping":
            reply.update(peers=ep.peers(), ready=True)
        elif cmd == "stats":
            reply.update(sent=ep.sent.to_dict(), received=ep.received.to_dict(), served=srv.served,
                         index_bytes=srv.memory_bytes())
        elif cmd == "quit":
            quit_evt.set()
        return MsgType.CONTROL, dict(text=json.dumps(reply))

    ep.serve("server/ctl", ctl)
    try:
        while not quit_evt.wait(0.2):
            if os.getppid() == 1:
                break
    finally:
        ep.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
