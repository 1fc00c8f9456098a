"""What the fleet says on the wire, written once: ids, key expressions, and the conversions between the
place-recognition objects (partial queries, full queries, replies) and :mod:`mrslam.net.codec` fields. What a
query contains (the payloads, the lean subset, a byte budget's feature count) is decided above the wire, in
:mod:`mrslam.query`; this module only encodes and decodes it.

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

import functools

import numpy as np

from mrslam.net.codec import OBSERVER, SIG_BYTES, Message, MsgType, WireError, message_size, varint_size
from place_recognition.dii import PartialQuery, PartialResponse
from place_recognition.schemes import LQ, PQ, SERVER, VQ, FullQuery, MessageSizes, VerificationReply
from place_recognition.verification import DISPARITY_SIGMA_PX, MONO_DEPTH_SIGMA_REL, SCALE_FACTOR, FrameFeatures

SERVER_ID = SERVER  # the centralized scheme's server, as a wire sender id
RUNNER_ID = 0xFFF1  # the fleet runner
OBSERVER_ID = OBSERVER  # mrslam fleet status
REASON_MAX = 200  # bytes of a verification response's reason that travel
FB_MIN = 1e-3  # a stereo camera's fx * baseline (px m) below this is no camera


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
KP_SCALE_MAX = 16  # keypoints travel as uint16 in 1/16 px (images up to 4095 px wide; coarser beyond)
F16_MAX = 65000.0  # the largest depth a lean query's float16 carries


def kp_scale(kp: np.ndarray) -> int:
    """The fixed-point scale of a full query's keypoints: the finest power of two up to 16 that fits uint16."""
    top = float(np.max(kp)) if len(kp) else 0.0
    s = KP_SCALE_MAX
    while s > 1 and top * s > 65535:
        s //= 2
    return s


def quantized_keypoints(kp: np.ndarray, scale: int) -> np.ndarray:
    """Keypoints as they travel: uint16 in 1/scale px."""
    return np.clip(np.rint(np.asarray(kp, np.float64) * scale), 0, 65535).astype(np.uint16)


def backproject(kp: np.ndarray, z: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(N, 3) float32 camera points of keypoints at depths z."""
    K = np.asarray(K, np.float64)
    z = np.asarray(z, np.float64)
    x = (kp[:, 0] - K[0, 2]) * z / K[0, 0]
    y = (kp[:, 1] - K[1, 2]) * z / K[1, 1]
    return np.stack([x, y, z], 1).astype(np.float32)


def full_query_size(n: int, with_points: int, depths: int) -> int:
    """Bytes at the wire of a full query of ``n`` features, ``with_points`` of them with a 3-D point (the
    paper's payload) or ``depths`` of them with a depth (lean)."""
    return _wire_size(MsgType.VERIFICATION_QUERY, (("keypoints", (n, 2)), ("octaves", (n,)),
                                                   ("descriptors", (n, 32)), ("points", (with_points, 3)),
                                                   ("depths", (depths,))))


def reply_reserve() -> int:
    """The largest verification response: what a budget keeps back for the reply to a full query."""
    return _wire_size(MsgType.VERIFICATION_RESPONSE, (("T_ab", (4, 4)), ("information", (6, 6)),
                                                      ("reason", (REASON_MAX,))))


def features_from_arrays(kp: np.ndarray, octv: np.ndarray, desc: np.ndarray, pts3: np.ndarray,
                         fb: float, subset: bool = False, camera=None) -> FrameFeatures:
    """The features a receiver rebuilds from a full query: NaN points past the ones with depth, each
    depth's std from the disparity model (sigma_Z = Z^2 sigma_d / (f b)), or, from a monocular sender
    (fb = 0), the mono map's model (a share of the depth); ``camera``: the sender's (None: the receiver's)."""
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
    cam = None if camera is None else np.asarray(camera, np.float64)
    return FrameFeatures(np.asarray(kp, np.float32), octv, np.asarray(desc, np.uint8), pts, depth_sigma=sig,
                         fb=float(fb) if fb > 0 else None, subset=subset, camera=cam)


def _depth_count(f: FrameFeatures) -> int:
    return int(np.isfinite(f.points[:, 2]).sum()) if len(f.points) else 0


def full_query_fields(fq: FullQuery) -> dict:
    f = fq.features
    m = _depth_count(f)
    s = kp_scale(f.keypoints)
    pts, z = (np.zeros((0, 3), np.float32), f.points[:, 2]) if fq.lean else (f.points[:m], np.zeros(0))
    cam = (0.0,) * 4 if f.camera is None else tuple(float(f.camera[i, j]) for i, j in ((0, 0), (1, 1), (0, 2), (1, 2)))
    return dict(query_robot=fq.robot, query_kf=fq.frame, t=fq.t, ref_score=fq.ref_score, fb=f.fb or 0.0,
                cam_fx=cam[0], cam_fy=cam[1], cam_cx=cam[2], cam_cy=cam[3], kp_scale=s,
                keypoints=quantized_keypoints(f.keypoints, s), octaves=f.octaves.astype(np.uint8),
                descriptors=f.descriptors, points=pts, depths=z)


def sender_camera(m: Message) -> np.ndarray | None:
    """A full query's camera (3x3), None when it names none (all 0: the receiver's); WireError when it names
    a camera without a positive focal length."""
    fx, fy, cx, cy = (float(m.scalar(k)) for k in ("cam_fx", "cam_fy", "cam_cx", "cam_cy"))
    if fx == fy == cx == cy == 0.0:
        return None
    if not (fx >= 1.0 and fy >= 1.0):  # (a focal length under a pixel is no camera)
        raise WireError("bad value", f"VERIFICATION_QUERY camera: fx {fx}, fy {fy} (both >= 1 px, or all 0)")
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def full_query_from(m: Message, K=None) -> FullQuery:
    """The full query of a wire message, its features in its sender's camera (when it names one): the
    verification re-expresses them in the receiver's (:func:`place_recognition.verification.in_camera`). A
    lean one (depths instead of points) is back-projected through the sender's camera, or the receiver's
    ``K`` when it names none."""
    if int(m.scalar("query_robot")) != m.sender:
        raise WireError("query_robot is not the sender", f"query_robot {m.scalar('query_robot')}, "
                                                         f"sender {m.sender}")
    if 0 < m.scalar("fb") < FB_MIN:
        raise WireError("bad value", f"VERIFICATION_QUERY.fb: {m.scalar('fb')} (0: monocular, else fx * baseline)")
    s = m.scalar("kp_scale")  # (1..16, the codec's schema; its lengths too)
    kp = m["keypoints"].astype(np.float32) / s
    z = m["depths"].astype(np.float32)
    lean = len(z) > 0
    cam = sender_camera(m)
    if lean:
        if K is None and cam is None:
            raise ValueError("a lean full query (depths, not points) and no camera to back-project it")
        pts = backproject(kp, z, K if cam is None else cam)
    else:
        pts = m["points"]
    feats = features_from_arrays(kp, m["octaves"], m["descriptors"], pts, m.scalar("fb"), subset=lean, camera=cam)
    return FullQuery(m.scalar("query_robot"), m.scalar("query_kf"), m.scalar("t"), m.scalar("ref_score"), feats,
                     lean=lean)


# ----------------------------------------------------------------------------- partial queries
def partial_query_fields(pq: PartialQuery, idf: np.ndarray, top_k: int) -> dict:
    """The wire's exact encoding of v_q's weights: word occurrence counts and the vector's norm (weight =
    count * idf / norm); the counts must travel with the query."""
    if pq.counts is None:
        raise ValueError("a partial query for the wire needs its word counts")
    return dict(query_robot=pq.robot, query_kf=pq.frame, t=pq.t, ref_score=pq.ref_score, insert=int(pq.insert),
                top_k=top_k if pq.top_k is None else pq.top_k, norm=pq.norm, words=pq.words,
                counts=pq.counts.astype(np.uint16))


def partial_query_from(m: Message, target: int, idf: np.ndarray) -> PartialQuery:
    """The partial query of a wire message, filed under its sender (a robot speaks for itself alone); WireError
    when a word id is outside the vocabulary, its weights are not a part of a normalised vector (they sum to
    at most 1), or it names another robot as its querier."""
    words = m["words"].astype(np.int64)
    if len(words) and (words.max() >= len(idf)):
        raise WireError("word outside the vocabulary", f"word {int(words.max())} of {len(idf)}")
    if int(m.scalar("query_robot")) != m.sender:
        raise WireError("query_robot is not the sender", f"query_robot {m.scalar('query_robot')}, "
                                                         f"sender {m.sender}")
    norm = m.scalar("norm")
    with np.errstate(over="ignore", invalid="ignore"):
        w = m["counts"].astype(np.float64) * idf[words] / norm if norm > 0 else np.zeros(len(words))
    if not np.all(np.isfinite(w)) or w.sum() > 1 + 1e-6:
        raise WireError("bad value", "PARTIAL_QUERY: weights over a normalised vector's")
    return PartialQuery(m.sender, m.scalar("query_kf"), m.scalar("t"), target, words, w,
                        bool(m.scalar("insert")), m.scalar("ref_score"), top_k=int(m.scalar("top_k")))


def partial_response_fields(r: PartialResponse) -> dict:
    return dict(query_robot=r.query_robot, query_kf=r.query_kf, robots=r.robots, frames=r.frames,
                scores=r.scores)


def partial_response_from(m: Message, responder: int) -> PartialResponse:
    return PartialResponse(responder, m.scalar("query_robot"), m.scalar("query_kf"),
                           m["robots"].astype(np.int64), m["frames"].astype(np.int64), m["scores"])


# ----------------------------------------------------------------------------- verification responses
def _reason_bytes(s: str) -> np.ndarray:
    return np.frombuffer(s.encode("utf-8")[:REASON_MAX], np.uint8)


def reply_fields(fq: FullQuery | Message, v: VerificationReply, me: int) -> dict:
    qr, qf = (fq.robot, fq.frame) if isinstance(fq, FullQuery) else (fq.scalar("query_robot"),
                                                                      fq.scalar("query_kf"))
    # all zeros: none; a Sim(3) verification's information arrives as its 6x6 marginal over the scale
    # (place_recognition.services._pose_information; the back end's scale sigma rules)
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
@functools.lru_cache(maxsize=8192)
def _wire_size(mtype: MsgType, shapes: tuple) -> int:
    """(message_size, memoised: a replay asks the same few shapes hundreds of thousands of times)"""
    return message_size(mtype, **dict(shapes))


class WireSizes(MessageSizes):
    """Sizes of mrslam's wire messages (:mod:`mrslam.net.codec`), for the in-process replay; ``signed``: each
    message carries its sender's signature (:data:`mrslam.net.codec.SIG_BYTES` more, as in a signed fleet)."""

    def __init__(self, signed: bool = False):
        self.extra = SIG_BYTES if signed else 0

    def partial_query(self, pq) -> int:
        counts = pq.counts if pq.counts is not None else np.ones(len(pq.words), np.int64)
        w, c = varint_size(pq.words, "dv4"), varint_size(counts, "v2")
        return _wire_size(MsgType.PARTIAL_QUERY, (("words", (w,)), ("counts", (c,)))) + self.extra

    def partial_response(self, resp) -> int:
        k = len(resp.robots)
        return (_wire_size(MsgType.PARTIAL_RESPONSE, (("robots", (k,)), ("frames", (k,)), ("scores", (k,))))
                + self.extra)

    def full_query(self, fq: FullQuery) -> int:
        n = len(fq.features.keypoints)
        return (full_query_size(n, 0, n) if fq.lean else full_query_size(n, _depth_count(fq.features), 0)) \
            + self.extra

    def verification_response(self, reply: VerificationReply) -> int:
        r = len(reply.reason.encode("utf-8")[:REASON_MAX])
        return _wire_size(MsgType.VERIFICATION_RESPONSE, (("T_ab", (4, 4)), ("information", (6, 6)),
                                                          ("reason", (r,)))) + self.extra


KINDS = {PQ: MsgType.PARTIAL_QUERY, LQ: MsgType.PARTIAL_QUERY, VQ: MsgType.VERIFICATION_QUERY}
