"""Descriptor matching for verification: Hamming nearest neighbours (ratio test, mutual check, optional
vocabulary-node mask) and matching by projection (guided matching)."""

from __future__ import annotations

import cv2
import numpy as np
from scipy.spatial import cKDTree

from place_recognition.verification.fitting import _project
from place_recognition.verification.records import GUIDED_K, SCALE_FACTOR, FrameFeatures, VerificationParams


def hamming_distances(da: np.ndarray, db: np.ndarray, block: int = 256) -> np.ndarray:
    """(len(da), len(db)) uint16 Hamming distances of 32-byte descriptors, in row blocks that stay in cache
    (about twice OpenCV's brute-force matcher here, which has no vectorised popcount in this build)."""
    A = np.ascontiguousarray(da).view(np.uint64)
    B = np.ascontiguousarray(np.ascontiguousarray(db).view(np.uint64).T)
    out = np.empty((len(A), B.shape[1]), np.uint16)
    for i in range(0, len(A), block):
        a = A[i:i + block]
        d = np.bitwise_count(a[:, 0, None] ^ B[0])  # (two words per uint8 sum: at most 128)
        d += np.bitwise_count(a[:, 1, None] ^ B[1])
        e = np.bitwise_count(a[:, 2, None] ^ B[2])
        e += np.bitwise_count(a[:, 3, None] ^ B[3])
        np.add(d, e, out=out[i:i + block], dtype=np.uint16)
    return out


def match_descriptors(da: np.ndarray, db: np.ndarray, ratio: float = 0.8, max_hamming: int = 64,
                      mutual: bool = True, nodes_a: np.ndarray | None = None,
                      nodes_b: np.ndarray | None = None) -> np.ndarray:
    """(M, 2) index pairs (ia, ib) of matched descriptors: each a's nearest b (the first of equals) within
    ``max_hamming`` and under ``ratio`` x the second nearest; ``mutual``: b's nearest a is it too.
    ``nodes_a``/``nodes_b``: only descriptors of the same vocabulary node match."""
    if len(da) < 2 or len(db) < 2:
        return np.zeros((0, 2), np.int64)
    if nodes_a is not None and nodes_b is not None:
        return _match_masked(da, db, ratio, max_hamming, mutual, nodes_a, nodes_b)
    D = hamming_distances(da, db)
    rows = np.arange(len(D))
    i1 = D.argmin(1)
    d1 = D[rows, i1]
    D[rows, i1] = np.iinfo(np.uint16).max
    d2 = D.min(1)
    D[rows, i1] = d1
    d1, d2 = d1.astype(np.float64), d2.astype(np.float64)
    keep = (d1 <= max_hamming) & (d1 < ratio * d2)
    p = np.stack([rows[keep], i1[keep]], 1).astype(np.int64)
    if mutual and len(p):
        cols = np.unique(p[:, 1])  # b's nearest a, only for the b descriptors that were matched
        rev = np.full(len(db), -1, np.int64)
        rev[cols] = D[:, cols].argmin(0)
        p = p[rev[p[:, 1]] == p[:, 0]]
    return p


def _match_masked(da, db, ratio, max_hamming, mutual, nodes_a, nodes_b) -> np.ndarray:
    """match_descriptors restricted to equal vocabulary nodes (OpenCV's matcher with a mask)."""
    bf = cv2.BFMatcher(cv2.NORM_HAMMING)
    mask = (np.asarray(nodes_a)[:, None] == np.asarray(nodes_b)[None, :]).astype(np.uint8)
    knn = bf.knnMatch(da, db, k=2, mask=mask)
    # (one pass over OpenCV's DMatch objects into arrays, then the tests vectorised)
    inf = float("inf")
    rows = np.array([(m[0].queryIdx, m[0].trainIdx, m[0].distance, m[1].distance if len(m) > 1 else inf)
                     for m in knn if m], np.float64).reshape(-1, 4)
    keep = (rows[:, 2] <= max_hamming) & (rows[:, 2] < ratio * rows[:, 3])
    p = rows[keep, :2].astype(np.int64)
    if mutual and len(p):
        cols = np.unique(p[:, 1])
        back = bf.match(np.ascontiguousarray(db[cols]), da, mask=np.ascontiguousarray(mask.T[cols]))
        rev = np.full(len(db), -1, np.int64)
        if back:
            qt = np.array([(m.queryIdx, m.trainIdx) for m in back], np.int64)
            rev[cols[qt[:, 0]]] = qt[:, 1]
        p = p[rev[p[:, 1]] == p[:, 0]]
    return p


def guided_pairs(T: np.ndarray, a: FrameFeatures, b: FrameFeatures, K: np.ndarray, radius_px: float,
                 max_hamming: int, ratio: float, tree_a: cKDTree | None = None) -> np.ndarray:
    """Match by projection: each of b's 3-D points, moved into a by T (x_a = T x_b), takes the best
    descriptor among a's keypoints with depth within ``radius_px`` x octave scale; one-to-one.
    ``tree_a``: a KD-tree of a's keypoints with depth, when the caller has one."""
    ia = np.flatnonzero(np.isfinite(a.points).all(1))
    ib = np.flatnonzero(np.isfinite(b.points).all(1))
    if len(ia) == 0 or len(ib) == 0:
        return np.zeros((0, 2), np.int64)
    Pb = b.points[ib].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    uv, front = _project(K, Pb)
    ib, uv = ib[front], uv[front]
    ka = a.keypoints[ia].astype(np.float64)
    rad = radius_px * SCALE_FACTOR ** b.octaves[ib].astype(np.float64)
    inside = np.isfinite(uv).all(1)
    ib, uv, rad = ib[inside], uv[inside], rad[inside]
    if len(ib) == 0:
        return np.zeros((0, 2), np.int64)
    # the k nearest keypoints within the largest radius, then each point's own radius (vectorised)
    tree = tree_a if tree_a is not None and tree_a.n == len(ka) else cKDTree(ka)
    dist, idx = tree.query(uv, k=min(GUIDED_K, len(ka)), distance_upper_bound=float(rad.max()))
    dist, idx = dist.reshape(len(uv), -1), idx.reshape(len(uv), -1)
    hit = (idx < len(ka)) & (dist <= rad[:, None])
    if not hit.any():
        return np.zeros((0, 2), np.int64)
    near_b, col = np.nonzero(hit)
    near_a = idx[near_b, col]
    oct_ok = np.abs(a.octaves[ia[near_a]].astype(int) - b.octaves[ib[near_b]].astype(int)) <= 2
    near_b, near_a = near_b[oct_ok], near_a[oct_ok]
    if len(near_b) == 0:
        return np.zeros((0, 2), np.int64)
    ham = np.bitwise_count(a.descriptors[ia[near_a]].view(np.uint64)
                           ^ b.descriptors[ib[near_b]].view(np.uint64)).sum(1)
    order = np.lexsort((ham, near_b))
    near_b, near_a, ham = near_b[order], near_a[order], ham[order]
    first = np.flatnonzero(np.r_[True, near_b[1:] != near_b[:-1]])
    second = np.full(len(first), 1 << 20)
    has2 = np.r_[first[1:], len(near_b)] - first > 1
    second[has2] = ham[first[has2] + 1]
    good = (ham[first] <= max_hamming) & (ham[first] < ratio * second)
    pb, pa, hb = near_b[first][good], near_a[first][good], ham[first][good]
    if len(pa) == 0:
        return np.zeros((0, 2), np.int64)
    # one-to-one: a keypoint claimed twice keeps its best match
    o = np.lexsort((hb, pa))
    keep = np.r_[True, pa[o][1:] != pa[o][:-1]]
    pa, pb = pa[o][keep], pb[o][keep]
    return np.stack([ia[pa], ib[pb]], 1)


def _candidate_pairs(a: FrameFeatures, b: FrameFeatures, p: VerificationParams, da_ok: np.ndarray,
                     pairs: np.ndarray | None) -> np.ndarray:
    """(M, 2) correspondences between points with depth: descriptor matches, or the given ``pairs`` kept
    where both points have depth."""
    if pairs is not None:
        pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
        return pairs[np.isfinite(a.points[pairs[:, 0]]).all(1) & np.isfinite(b.points[pairs[:, 1]]).all(1)]
    db_ok = np.flatnonzero(np.isfinite(b.points).all(1))
    na = None if a.nodes is None else a.nodes[da_ok]
    nb = None if b.nodes is None else b.nodes[db_ok]
    if b.subset and not a.subset:
        m = match_descriptors(b.descriptors[db_ok], a.descriptors[da_ok], p.ratio, p.max_hamming, p.mutual, nb, na)
        m = m[:, ::-1]
    else:
        m = match_descriptors(a.descriptors[da_ok], b.descriptors[db_ok], p.ratio, p.max_hamming, p.mutual, na, nb)
    return np.stack([da_ok[m[:, 0]], db_ok[m[:, 1]]], 1) if len(m) else np.zeros((0, 2), np.int64)

