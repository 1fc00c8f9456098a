"""What the fleet says on the wire, written once: ids, key expressions, and the conversions between the
place-recognition objects (partial queries, full queries, replies) and :mod:`mrslam.net.codec` fields.

Key expressions, under ``mrslam/<fleet>/`` (other tools, e.g. ROS 2 over rmw_zenoh, can listen on them)::

    robot/<r>/pq        queryable: partial queries -> partial responses
    robot/<r>/lq        queryable: whole-vector queries on the robot's own frames (query_all_gv1)
    robot/<r>/vq        queryable: full (verification) queries -> verification responses
    robot/<r>/graph     queryable: the robot's odometry and closures (the backend's sync)
    robot/<r>/ctl       queryable: control commands of the fleet runner (JSON text)
    robot/<r>/odom      publication: odometry summaries
    robot/<r>/closure   publication: verified closures
    robot/<r>/status    publication: keyframes, progress, query results (JSON text)
    robot/<r>/alignment publication: the backend robot's alignment of the fleet
    server/vq, server/ctl   the centralized scheme's server
"""

from __future__ import annotations

import numpy as np

from mrslam.net.codec import OBSERVER, Message, MsgType, message_size
from mrslam.vo.mono import MONO_DEPTH_SIGMA_REL
from mrslam.vo.stereo import DISPARITY_SIGMA_PX
from place_recognition.bow import BowVector
from place_recognition.dii import PartialQuery, PartialResponse
from place_recognition.schemes import LQ, PQ, SERVER, VQ, FullQuery, MessageSizes, VerificationReply
from place_recognition.verification import SCALE_FACTOR, FrameFeatures

SERVER_ID = SERVER  # the centralized scheme's server, as a wire sender id
RUNNER_ID = 0xFFF1  # the fleet runner
OBSERVER_ID = OBSERVER  # mrslam fleet status
REASON_MAX = 200  # bytes of a verification response's reason that travel


# ----------------------------------------------------------------------------- key expressions
def robot_key(r: int, what: str) -> str:
    """``robot/<r>/<what>`` (the server's keys for :data:`SERVER_ID`)."""
    return f"server/{what}" if r == SERVER_ID else f"robot/{r}/{what}"


ALL_ODOMETRY = "robot/*/odom"
ALL_CLOSURES = "robot/*/closure"
ALL_STATUS = "robot/*/status"
ALL_ALIGNMENTS = "robot/*/alignment"


def member_name(r: int) -> str:
    """A member's liveliness token name."""
    return "server" if r == SERVER_ID else f"robot_{r}"


def member_id(name: str) -> int | None:
    """The robot id of a liveliness token name, None for other members."""
    if name.startswith("robot_") and name[6:].isdigit():
        return int(name[6:])
    return None


# ----------------------------------------------------------------------------- the full query
def full_query_of(robot: int, frame: int, t: float, ref: float, keypoints, octaves, descriptors, points_cam,
                  fb: float, bow: BowVector | None = None, compact: bool = False) -> FullQuery:
    """A keyframe's full query, with the features exactly as its receiver rebuilds them: those with stereo
    depth first (only their 3D points travel), each depth's std from the disparity model. ``compact``: only
    the features with depth, landmarks rounded to float16 (a payload variant of the protocol)."""
    pc = np.asarray(points_cam)
    has = np.isfinite(pc[:, 2]) if len(pc) else np.zeros(0, bool)
    order = np.argsort(~has, kind="stable")
    m = int(has.sum())
    kp, octv, desc = np.asarray(keypoints)[order], np.asarray(octaves)[order], np.asarray(descriptors)[order]
    pts = pc[order[:m]].astype(np.float32)
    if compact:
        kp, octv, desc, pts = kp[:m], octv[:m], desc[:m], pts.astype(np.float16).astype(np.float32)
    return FullQuery(robot, frame, t, ref, features_from_arrays(kp, octv, desc, pts, fb), bow)


def features_from_arrays(kp: np.ndarray, octv: np.ndarray, desc: np.ndarray, pts3: np.ndarray,
                         fb: float) -> FrameFeatures:
    """The features a receiver rebuilds from a full query: NaN points past the ones with depth, each
    depth's std from the disparity model (sigma_Z = Z^2 sigma_d / (f b)), or, from a monocular sender
    (fb = 0), the mono map's model (a share of the depth)."""
    octv = np.asarray(octv).astype(np.int8)
    n, k = len(kp), len(pts3)
    pts = np.full((n, 3), np.nan, np.float32)
    pts[:k] = pts3
    sig = np.full(n, np.nan, np.float32)
    if k and fb > 0:
        sig[:k] = pts3[:, 2] ** 2 * DISPARITY_SIGMA_PX * SCALE_FACTOR ** octv[:k].astype(np.float32) / fb
    elif k:
        sig[:k] = MONO_DEPTH_SIGMA_REL * np.abs(pts3[:, 2])
    pts[:k][~(pts3[:, 2] > 0)] = np.nan  # (the codec admits no NaN; a sender never puts z <= 0 here)
    return FrameFeatures(np.asarray(kp, np.float32), octv, np.asarray(desc, np.uint8), pts, depth_sigma=sig,
                         fb=float(fb) if fb > 0 else None)


def _depth_count(f: FrameFeatures) -> int:
    return int(np.isfinite(f.points[:, 2]).sum()) if len(f.points) else 0


def full_query_fields(fq: FullQuery) -> dict:
    f = fq.features
    m = _depth_count(f)
    return dict(query_robot=fq.robot, query_kf=fq.frame, t=fq.t, ref_score=fq.ref_score, fb=f.fb or 0.0,
                keypoints=f.keypoints, octaves=f.octaves.astype(np.uint8), descriptors=f.descriptors,
                points=f.points[:m])


def full_query_from(m: Message) -> FullQuery:
    feats = features_from_arrays(m["keypoints"], m["octaves"], m["descriptors"], m["points"], m.scalar("fb"))
    return FullQuery(m.scalar("query_robot"), m.scalar("query_kf"), m.scalar("t"), m.scalar("ref_score"), feats)


# ----------------------------------------------------------------------------- partial queries
def partial_query_fields(pq: PartialQuery, idf: np.ndarray, top_k: int) -> dict:
    """The wire's exact encoding of v_q's weights: word occurrence counts and the vector's norm (weight =
    count * idf / norm); the counts must travel with the query."""
    if pq.counts is None:
        raise ValueError("a partial query for the wire needs its word counts")
    return dict(query_robot=pq.robot, query_kf=pq.frame, t=pq.t, ref_score=pq.ref_score, insert=int(pq.insert),
                top_k=top_k if pq.top_k is None else pq.top_k, norm=pq.norm, words=pq.words,
                counts=pq.counts.astype(np.uint16))


def partial_query_from(m: Message, target: int, idf: np.ndarray) -> PartialQuery | None:
    """The partial query of a wire message; None when a word id is outside the vocabulary."""
    words = m["words"].astype(np.int64)
    if len(words) and (words.max() >= len(idf)):
        return None
    norm = m.scalar("norm")
    w = m["counts"].astype(np.float64) * idf[words] / norm if norm > 0 else np.zeros(len(words))
    return PartialQuery(m.scalar("query_robot"), m.scalar("query_kf"), m.scalar("t"), target, words, w,
                        bool(m.scalar("insert")), m.scalar("ref_score"), top_k=int(m.scalar("top_k")))


def partial_response_fields(r: PartialResponse) -> dict:
    return dict(query_robot=r.query_robot, query_kf=r.query_kf, robots=r.robots, frames=r.frames,
                scores=r.scores)


def partial_response_from(m: Message, responder: int) -> PartialResponse:
    return PartialResponse(responder, m.scalar("query_robot"), m.scalar("query_kf"),
                           m["robots"].astype(np.int64), m["frames"].astype(np.int64), m["scores"])


def bow_counts(words_of_image: np.ndarray, bow: BowVector, idf: np.ndarray) -> tuple[np.ndarray, float]:
    """Occurrence counts of the BoW vector's words (aligned with ``bow.words``) in an image's word ids, and
    the vector's norm (sum of count * idf)."""
    words = np.asarray(words_of_image, np.int64)
    u, c = np.unique(words, return_counts=True)
    counts = c[np.searchsorted(u, bow.words)] if len(bow.words) else np.zeros(0, np.int64)
    return counts.astype(np.int64), float((counts * idf[bow.words]).sum())


# ----------------------------------------------------------------------------- verification responses
def _reason_bytes(s: str) -> np.ndarray:
    return np.frombuffer(s.encode("utf-8")[:REASON_MAX], np.uint8)


def reply_fields(fq: FullQuery | Message, v: VerificationReply, me: int) -> dict:
    qr, qf = (fq.robot, fq.frame) if isinstance(fq, FullQuery) else (fq.scalar("query_robot"),
                                                                      fq.scalar("query_kf"))
    # all zeros: none; a Sim(3) verification's 7x7 travels as its pose block (the back end's scale sigma rules)
    info = np.zeros((6, 6)) if v.information is None else np.asarray(v.information)[:6, :6]
    return dict(query_robot=qr, query_kf=qf, cand_robot=v.cand_robot if v.candidate else me,
                cand_kf=v.cand_kf, accepted=int(v.accepted), T_ab=v.T_ab, inliers=v.inliers,
                matches=v.matches, information=info, t_cs=v.t_cs, t_gv=v.t_gv, reason=_reason_bytes(v.reason))


def reply_from(m: Message) -> VerificationReply:
    info = m["information"]
    return VerificationReply(m.scalar("cand_robot"), m.scalar("cand_kf"), bool(m.scalar("accepted")),
                             m["T_ab"], m.scalar("inliers"), m.scalar("matches"), info if np.any(info) else None,
                             m.text("reason"), m.scalar("t_cs"), m.scalar("t_gv"))


# ----------------------------------------------------------------------------- sizes, for the loopback
class WireSizes(MessageSizes):
    """Sizes of mrslam's wire messages (:mod:`mrslam.net.codec`), for the in-process replay. ``compact``:
    the compact full query's landmarks travel as float16 (6 B fewer per landmark)."""

    def __init__(self, compact: bool = False):
        self.compact = compact

    def partial_query(self, pq) -> int:
        w = len(pq.words)
        return message_size(MsgType.PARTIAL_QUERY, words=(w,), counts=(w,))

    def partial_response(self, resp) -> int:
        k = len(resp.robots)
        return message_size(MsgType.PARTIAL_RESPONSE, robots=(k,), frames=(k,), scores=(k,))

    def full_query(self, fq: FullQuery) -> int:
        n, m = len(fq.features.keypoints), _depth_count(fq.features)
        size = message_size(MsgType.VERIFICATION_QUERY, keypoints=(n, 2), octaves=(n,), descriptors=(n, 32),
                            points=(m, 3))
        return size - 6 * m if self.compact else size

    def verification_response(self, reply: VerificationReply) -> int:
        return message_size(MsgType.VERIFICATION_RESPONSE, T_ab=(4, 4), information=(6, 6),
                            reason=(len(reply.reason.encode("utf-8")[:REASON_MAX]),))


KINDS = {PQ: MsgType.PARTIAL_QUERY, LQ: MsgType.PARTIAL_QUERY, VQ: MsgType.VERIFICATION_QUERY}
