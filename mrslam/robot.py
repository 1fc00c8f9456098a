"""One robot of the fleet as a network service: its DII shard, its own keyframes, its query handlers.

A :class:`RobotNode` holds, for robot r of n:

* its shard of the distributed inverted index (the postings of the words it owns, every robot's frames),
  answering partial queries on ``mrslam/<fleet>/robot/<r>/pq`` with minimal partial responses (and
  inserting the partial vector for add-queries);
* an index of its own keyframes (whole BoW vectors), used when a full verification query arrives on
  ``.../vq``: DBoW2-style candidate selection, then geometric verification of the best candidate;
* :meth:`add_query` for each of its new keyframes: partial queries to every robot (its own shard answered
  locally), eq. 7 aggregation, the full query to the robot owning the best candidate.

All traffic goes through :class:`mrslam.net.transport.Endpoint`, which counts it by message type.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

import numpy as np

from mrslam.net.codec import Message, MsgType
from mrslam.net.transport import Endpoint
from mrslam.pipeline import features_of, keyframe_bow
from mrslam.vo.keyframe import Keyframe
from place_recognition.bow import BowVector, sum_score
from place_recognition.candidates import select_candidates
from place_recognition.dii import PartialQuery, PartialResponse, Shard, aggregate, split_query
from place_recognition.index import Exclusion, InvertedIndex
from place_recognition.verification import FrameFeatures, VerificationParams, verify


@dataclass
class AddQueryResult:
    robot: int
    keyframe: int
    best: tuple[int, int, float] | None = None
    match: tuple[int, int] | None = None  # verified (robot, keyframe)
    T_ab: np.ndarray | None = None  # maps the query keyframe's camera into the match's
    inliers: int = 0
    timeouts: list[int] = field(default_factory=list)


class RobotNode:
    def __init__(self, robot: int, n: int, endpoint: Endpoint, K: np.ndarray, top_k: int = 1,
                 timeout_s: float = 0.5, params: VerificationParams | None = None):
        self.robot, self.n, self.ep, self.K = robot, n, endpoint, np.asarray(K, dtype=np.float64)
        self.top_k, self.timeout_s, self.params = top_k, timeout_s, params or VerificationParams()
        self.shard = Shard(robot, n)
        self.local = InvertedIndex()
        self.keyframes: dict[int, Keyframe] = {}
        self.prev_bow: BowVector | None = None
        self.lock = threading.Lock()
        endpoint.serve(f"robot/{robot}/pq", self._on_partial_query)
        endpoint.serve(f"robot/{robot}/vq", self._on_verification_query)

    # ----------------------------------------------------------------- handlers
    def _respond(self, pq: PartialQuery) -> PartialResponse:
        with self.lock:
            return self.shard.respond(pq, self.top_k, Exclusion(robot=pq.robot, same_robot=True))

    def _on_partial_query(self, m: Message):
        pq = PartialQuery(m.scalar("query_robot"), m.scalar("query_frame"), m.scalar("t"), self.robot,
                          m["words"].astype(np.int64), m["weights"], bool(m.scalar("insert")), m.scalar("ref_score"))
        r = self._respond(pq)
        return MsgType.PARTIAL_RESPONSE, dict(query_robot=pq.robot, query_frame=pq.frame, robots=r.robots,
                                              frames=r.frames, scores=r.scores)

    def _on_verification_query(self, m: Message):
        qr, qf = m.scalar("query_robot"), m.scalar("query_frame")
        bow = BowVector(m["bow_words"].astype(np.int64), m["bow_weights"].astype(np.float64))
        pts, sig = m["points"].copy(), m["depth_sigma"].copy()
        nodepth = ~(pts[:, 2] > 0)  # the wire carries no NaN: features without depth travel as zeros
        pts[nodepth], sig[nodepth] = np.nan, np.nan
        feats = FrameFeatures(m["keypoints"], m["octaves"].astype(np.int8), m["descriptors"], pts, depth_sigma=sig)
        with self.lock:
            cands = select_candidates(self.local, bow, m.scalar("ref_score"), Exclusion(robot=qr, same_robot=True),
                                      max_candidates=1)
        out = dict(query_robot=qr, query_frame=qf, cand_robot=self.robot, cand_frame=0, accepted=0, T_ab=np.eye(4),
                   inliers=0, matches=0, information=np.eye(6), reason="no candidate")
        if cands:
            c = cands[0]
            res = verify(features_of(self.keyframes[c.frame]), feats, self.K, self.params)
            info = res.information if res.information is not None and res.information.shape == (6, 6) else np.eye(6)
            out.update(cand_frame=c.frame, accepted=int(res.accepted), T_ab=res.T_ab, inliers=res.inliers,
                       matches=res.matches, information=info, reason=res.reason or "accepted")
        return MsgType.VERIFICATION_RESPONSE, out

    # ----------------------------------------------------------------- the add-query of one keyframe
    def add_query(self, kf: Keyframe) -> AddQueryResult:
        bow = keyframe_bow(kf)
        ref = sum_score(bow, self.prev_bow) if self.prev_bow is not None else 0.0
        res = AddQueryResult(self.robot, kf.index)
        responses = []
        for pq in split_query(bow, self.robot, kf.index, kf.t, self.n, ref_score=ref):
            if pq.target == self.robot:
                responses.append(self._respond(pq))
                continue
            got = self.ep.request(f"robot/{pq.target}/pq", pq.target, MsgType.PARTIAL_QUERY, self.timeout_s,
                                  query_robot=self.robot, query_frame=kf.index, t=kf.t, ref_score=ref, insert=1,
                                  top_k=self.top_k, words=pq.words, weights=pq.weights)
            if not got:
                res.timeouts.append(pq.target)
                continue
            m = got[0]
            responses.append(PartialResponse(pq.target, self.robot, kf.index, m["robots"].astype(np.int64),
                                             m["frames"].astype(np.int64), m["scores"]))
        best = aggregate(responses)
        if best:
            res.best = best[0]
            b = best[0][0]
            got = self.ep.request(f"robot/{b}/vq", b, MsgType.VERIFICATION_QUERY, max(self.timeout_s, 2.0),
                                  query_robot=self.robot, query_frame=kf.index, t=kf.t, ref_score=ref,
                                  keypoints=kf.keypoints, octaves=kf.octaves.astype(np.uint8),
                                  descriptors=kf.descriptors, points=np.nan_to_num(kf.points_cam, nan=0.0),
                                  depth_sigma=np.nan_to_num(kf.depth_sigma, nan=0.0), bow_words=bow.words,
                                  bow_weights=bow.weights)
            if got and got[0].scalar("accepted"):
                m = got[0]
                res.match = (m.scalar("cand_robot"), m.scalar("cand_frame"))
                res.T_ab, res.inliers = m["T_ab"], m.scalar("inliers")
        with self.lock:
            self.local.add(self.robot, kf.index, kf.t, bow.words, bow.weights)
            self.keyframes[kf.index] = kf
        self.prev_bow = bow
        return res


def main(argv: list[str] | None = None) -> int:
    """A robot process driven line by line on stdin (``add K``, ``stats``, ``quit``), JSON lines on stdout.

    ``python -m mrslam.robot --fleet F --robot R --robots N --port P --peers P0,P1,... --map DIR``
    """
    import argparse
    import json
    import sys

    from mrslam.vo.keyframe import MapStore

    ap = argparse.ArgumentParser(prog="mrslam.robot")
    ap.add_argument("--fleet", required=True)
    ap.add_argument("--robot", type=int, required=True)
    ap.add_argument("--robots", type=int, required=True)
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--peers", default="", help="comma-separated ports of the robots to connect to")
    ap.add_argument("--map", required=True, help="the robot's persisted keyframe map (with BoW in it)")
    ap.add_argument("--K", required=True, help="fx,fy,cx,cy")
    ap.add_argument("--timeout", type=float, default=0.5)
    a = ap.parse_args(argv)
    fx, fy, cx, cy = (float(v) for v in a.K.split(","))
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    store = MapStore(a.map)
    kfs = {k.index: k for k in store}
    ep = Endpoint(a.fleet, a.robot, a.port, [int(p) for p in a.peers.split(",") if p])
    node = RobotNode(a.robot, a.robots, ep, K, timeout_s=a.timeout)
    print(json.dumps({"ready": a.robot, "keyframes": len(kfs)}), flush=True)
    for line in sys.stdin:
        cmd = line.split()
        if not cmd:
            continue
        if cmd[0] == "add":
            r = node.add_query(kfs[int(cmd[1])])
            print(json.dumps({"keyframe": r.keyframe, "best": list(r.best) if r.best else None,
                              "match": list(r.match) if r.match else None,
                              "T_ab": r.T_ab.tolist() if r.T_ab is not None else None, "inliers": r.inliers,
                              "timeouts": r.timeouts}), flush=True)
        elif cmd[0] == "stats":
            print(json.dumps({"sent": ep.sent.to_dict(), "received": ep.received.to_dict()}), flush=True)
        elif cmd[0] == "quit":
            break
    ep.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
