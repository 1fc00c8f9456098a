"""Replay persisted keyframe maps through a scheme in one process, with the wire's exact message sizes.

The networked runtime (:mod:`mrslam.fleet`) is the system; this replay is its measuring instrument for
sweeps (the paper's protocol over many n and trials) and for ``mrslam eval``'s centralized reference.
It runs the same query logic (:class:`place_recognition.schemes.InProcessFleet`), the same candidate
selection and the same verification on the features exactly as a receiving robot sees them, and counts
every message at the size :mod:`mrslam.net.codec` encodes it (a test checks it against a networked run).
"""

from __future__ import annotations

import time

import numpy as np

from mrslam.config import Config
from mrslam.net.codec import MsgType, message_size
from mrslam.pipeline import features_of, keyframe_bow, verification_params
from mrslam.robot import full_query_fields, reorder_features
from mrslam.vo.keyframe import Keyframe
from place_recognition.candidates import Candidate
from place_recognition.schemes import InProcessFleet, MessageSizes
from place_recognition.verification import VerificationResult, verify


class WireSizes(MessageSizes):
    """Sizes of mrslam's wire messages (:mod:`mrslam.net.codec`)."""

    def partial_query(self, pq) -> int:
        w = len(pq.words)
        return message_size(MsgType.PARTIAL_QUERY, words=(w,), counts=(w,))

    def partial_response(self, resp) -> int:
        k = len(resp.robots)
        return message_size(MsgType.PARTIAL_RESPONSE, robots=(k,), frames=(k,), scores=(k,))

    def verification_response(self, reason: str) -> int:
        return message_size(MsgType.VERIFICATION_RESPONSE, T_ab=(4, 4), information=(6, 6),
                            reason=(len(reason.encode("utf-8")[:200]),))

    def centralized_sends_bow(self) -> bool:
        return False  # the server derives the BoW vector from the full query's descriptors


def full_query_bytes(kf: Keyframe, compact: bool = False) -> int:
    n = len(kf.keypoints)
    m = int(np.isfinite(kf.points_cam[:, 2]).sum()) if n else 0
    if compact:  # only features with depth, landmarks as float16
        return message_size(MsgType.VERIFICATION_QUERY, keypoints=(m, 2), octaves=(m,), descriptors=(m, 32),
                            points=(m, 3)) - 6 * m
    return message_size(MsgType.VERIFICATION_QUERY, keypoints=(n, 2), octaves=(n,), descriptors=(n, 32),
                        points=(m, 3))


def replay(maps: dict[int, list[Keyframe]], t0: dict[int, float], scheme: str, cfg: Config, K: np.ndarray,
           fb: float, verify_candidates: bool = True, top_k: int | None = None, compact: bool = False):
    """Add-query every keyframe in dataset-time order (time since its robot's start, ties by robot).

    ``maps``: robot -> its keyframes. Returns (fleet, add-query records in the runtime's format, timings).
    """
    robots = sorted(maps)
    idx = {r: i for i, r in enumerate(robots)}
    kfs = {(r, k.index): k for r in robots for k in maps[r]}
    params = verification_params(cfg)
    wire = {}
    timing = {"t_rgv": [], "verifications": 0}
    current: list[dict] = []

    def received(r: int, k: int):
        if (r, k) not in wire:
            wire[(r, k)] = reorder_features(full_query_fields(kfs[(r, k)], 0.0, 0.0, fb), compact=compact)
        return wire[(r, k)]

    def verifier(qi: int, qk: int, c: Candidate):
        qr, cr = robots[qi], robots[c.robot]
        if not verify_candidates:
            res = VerificationResult(False, "not verified")
        else:
            t = time.perf_counter()
            cand = received(cr, c.frame) if scheme == "centralized" else features_of(kfs[(cr, c.frame)], fb)
            res = verify(cand, received(qr, qk), K, params)
            timing["t_rgv"].append(time.perf_counter() - t)
            timing["verifications"] += 1
        current.append({"cand_robot": cr, "cand_frame": c.frame, "accepted": bool(res.accepted),
                        "T_ab": np.asarray(res.T_ab).tolist(), "inliers": res.inliers, "matches": res.matches,
                        "reason": res.reason or "accepted"})
        return res

    pr = cfg.place_recognition
    fleet = InProcessFleet(len(robots), scheme, top_k=top_k or pr.top_k, verifier=verifier, min_score=pr.min_score,
                           sizes=WireSizes())
    order = sorted((k.t - t0[r], r, k.index) for r in robots for k in maps[r])
    records = []
    for dt, r, ki in order:
        kf = kfs[(r, ki)]
        current.clear()
        q = fleet.add_keyframe(idx[r], ki, dt, keyframe_bow(kf), full_query_bytes(kf, compact))
        msgs = {"verification_query": len(q.contacted) + (1 if scheme == "centralized" else 0)}
        records.append({"robot": r, "kf": ki, "verifications": list(current), "timeouts": [],
                        "bytes": dict(q.bytes), "messages": msgs, "times": {}})
    return fleet, records, timing
