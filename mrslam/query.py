"""What a query contains, decided above the wire: the full query's payloads (:class:`Payload`), the lean
subset of a keyframe's features (:func:`lean_subset`), a byte budget's feature count (:func:`budgeted_features`),
a keyframe's full query (:func:`full_query_of`) and its partial queries' word counts (:func:`bow_counts`).
:mod:`mrslam.net.messages` encodes what this module builds."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from mrslam.net.messages import (
    F16_MAX,
    backproject,
    features_from_arrays,
    full_query_size,
    kp_scale,
    quantized_keypoints,
    reply_reserve,
)
from place_recognition.bow import BowVector, subset_bow
from place_recognition.schemes import FullQuery

#: The full query's payloads. ``full``: every feature (keypoint, octave, descriptor) and the 3-D points of those
#: with depth (the paper's Table II). ``lean``: only features with depth, at most ``features`` of them spread
#: over the image (0 = all), each point as its depth in float16 (the receiver back-projects the keypoint
#: through its camera: the fleet shares one camera model, as the verification assumes).
PAYLOADS = ("full", "lean")
LEAN_GRID = (8, 4)  # lean subset: cells over the keypoints' extent, filled round-robin


@dataclass(frozen=True)
class Payload:
    kind: str = "lean"
    features: int = 700
    # the progressive full query (lean only): a rejection with at least this many inliers is asked again
    # (0: never; see place_recognition.schemes.SchemeEngine) with a lean query of ``second_features`` features
    # (0: the complete query, the paper's payload)
    second_round: int = 0
    second_features: int = 0

    @property
    def second(self) -> Payload:
        """The payload of the progressive query's second round."""
        return Payload("lean", self.second_features) if self.second_features else FULL

    def __post_init__(self):
        if self.kind not in PAYLOADS:
            raise ValueError(f"full query payload must be one of {PAYLOADS}, got {self.kind!r}")


FULL = Payload("full", 0)


def lean_subset(kp: np.ndarray, octaves: np.ndarray, z: np.ndarray, n: int) -> np.ndarray:
    """Indices (ascending) of the features a lean query sends: those with a depth float16 holds, all of them
    when they are at most ``n`` (or ``n`` = 0), else ``n`` spread over a grid of the keypoints' extent:
    round-robin over the cells, each cell's features finest octave first, then nearest (the most precise
    depth)."""
    ok = np.flatnonzero(np.isfinite(z) & (z > 0) & (z < F16_MAX))
    if n <= 0 or len(ok) <= n:
        return ok
    gx, gy = LEAN_GRID
    x, y = kp[ok, 0].astype(np.float64), kp[ok, 1].astype(np.float64)
    cx = np.minimum(((x - x.min()) / (np.ptp(x) + 1e-9) * gx).astype(np.int64), gx - 1)
    cy = np.minimum(((y - y.min()) / (np.ptp(y) + 1e-9) * gy).astype(np.int64), gy - 1)
    cell = cy * gx + cx
    order = np.lexsort((z[ok], np.asarray(octaves)[ok], cell))
    sc = cell[order]
    rank = np.arange(len(order)) - np.searchsorted(sc, sc)  # position within its cell
    return np.sort(ok[order[np.lexsort((sc, rank))][:n]])


def full_query_of(robot: int, frame: int, t: float, ref: float, keypoints, octaves, descriptors, points_cam,
                  fb: float, *, bow: BowVector | None = None, payload: Payload = FULL, K=None,
                  words=None, room: float | None = None) -> FullQuery:
    """A keyframe's full query, with the features exactly as its receiver rebuilds them (keypoints in
    1/16 px). ``full``: features with depth first (only their 3-D points travel), each depth's std from the
    disparity model. ``lean`` (:class:`Payload`): the :func:`lean_subset`, back-projected through ``K`` from
    float16 depths; with ``bow`` and ``words`` (each feature's vocabulary word) it carries the subset's BoW
    vector, which is what the receiver derives from the descriptors it gets. ``room``: the bytes a byte budget
    leaves for the query and its reply (:class:`~place_recognition.schemes.SchemeEngine`): a lean query then
    carries as many features as fit, never fewer than ``payload.features``, never more than its second
    round's."""
    pc = np.asarray(points_cam)
    kp0 = np.asarray(keypoints)
    s = kp_scale(kp0)
    if payload.kind == "lean":
        if K is None:
            raise ValueError("a lean full query needs the camera matrix")
        def lean(n: int) -> FullQuery:
            sel = lean_subset(kp0, np.asarray(octaves), pc[:, 2] if len(pc) else np.zeros(0), n)
            kp = quantized_keypoints(kp0[sel], s).astype(np.float32) / s
            z = pc[sel, 2].astype(np.float16).astype(np.float32)
            feats = features_from_arrays(kp, np.asarray(octaves)[sel], np.asarray(descriptors)[sel],
                                         backproject(kp, z, K), fb, subset=True, camera=K)
            sub = subset_bow(bow, words, sel) if words is not None and bow is not None else None
            return FullQuery(robot, frame, t, ref, feats, sub, lean=True)

        complete = full_query_of(robot, frame, t, ref, keypoints, octaves, descriptors, points_cam, fb, bow=bow, K=K)
        second = lean(payload.second_features) if payload.second_round and payload.second_features else None
        return dataclasses.replace(lean(budgeted_features(payload, room, len(pc))), complete=complete,
                                   second=second)
    has = np.isfinite(pc[:, 2]) if len(pc) else np.zeros(0, bool)
    order = np.argsort(~has, kind="stable")
    m = int(has.sum())
    kp = quantized_keypoints(kp0[order], s).astype(np.float32) / s
    octv, desc = np.asarray(octaves)[order], np.asarray(descriptors)[order]
    pts = pc[order[:m]].astype(np.float32)
    return FullQuery(robot, frame, t, ref, features_from_arrays(kp, octv, desc, pts, fb, camera=K), bow)


def budgeted_features(payload: Payload, room: float | None, available: int) -> int:
    """A lean query's feature count under a byte budget's ``room`` for it and its reply (None: no budget):
    as many as fit, at least ``payload.features``, at most the second round's (all ``available``, when the
    second round is the complete query). ``payload.features`` = 0 (every feature) stays 0."""
    n = payload.features
    if room is None or n <= 0:
        return n
    cap = max(n, payload.second_features if payload.second_features else available)
    return min(cap, max(n, lean_features_within(room - reply_reserve())))


def lean_features_within(nbytes: float) -> int:
    """The most features a lean full query carries within ``nbytes`` at the wire (0 when none fits): its size
    is affine in the count (the codec's shapes are fixed-width), a fixed part plus the same bytes a feature."""
    base = full_query_size(0, 0, 0)
    return max(0, int((nbytes - base) // (full_query_size(1, 0, 1) - base)))


def bow_counts(words_of_image: np.ndarray, bow: BowVector, idf: np.ndarray) -> tuple[np.ndarray, float]:
    """Occurrence counts of the BoW vector's words (aligned with ``bow.words``) in an image's word ids, and
    the vector's norm (sum of count * idf)."""
    words = np.asarray(words_of_image, np.int64)
    u, c = np.unique(words, return_counts=True)
    counts = c[np.searchsorted(u, bow.words)] if len(bow.words) else np.zeros(0, np.int64)
    return counts.astype(np.int64), float((counts * idf[bow.words]).sum())
