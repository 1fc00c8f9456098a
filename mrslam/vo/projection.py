"""Map points matched to a frame's features by projection: each point projected with a predicted pose, the
features within a radius (scaled by the point's pyramid octave, octaves at most one apart) its candidates, the
best descriptor within a Hamming bound; one map point per feature (the stereo and monocular trackers'). The
point's octave is the one it was seen at, or the one its predicted depth gives (``z_ref``)."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from mrslam.vo.stereo import SCALE_FACTOR


def _pairs_within(u: np.ndarray, v: np.ndarray, ov: np.ndarray, kp: np.ndarray, fo: np.ndarray, radius: float,
                  width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Every (point i, feature j) with the feature within radius x scale^ov[i] of the point (u[i], v[i]) and at most
    one octave from it (fo[j]): one grid per point octave, cells of its radius, holding the features of the
    octaves next to it; each point's 3 x 3 cells are gathered as three runs of consecutive cells (numpy, no
    per-point loop). The same pairs as a ball query per point."""
    octs = np.unique(ov)
    r = radius * SCALE_FACTOR ** octs.astype(np.float64)
    W = np.floor(width / r).astype(np.int64) + 3  # cells per row: one spare on each side, one for rounding
    H = np.floor(height / r).astype(np.int64) + 3
    base = np.concatenate([[0], np.cumsum(W * H)])  # each octave's grid's first cell
    cid, fid = [], []
    for k, o in enumerate(octs):
        near = np.flatnonzero(np.abs(fo - o) <= 1)
        cid.append(base[k] + (np.floor(kp[near, 1] / r[k]).astype(np.int64) + 1) * W[k]
                   + np.floor(kp[near, 0] / r[k]).astype(np.int64) + 1)
        fid.append(near)
    cid, fid = np.concatenate(cid), np.concatenate(fid)
    order = np.argsort(cid, kind="stable")
    start = np.zeros(base[-1] + 1, np.int64)  # features of cell c: order[start[c]:start[c + 1]]
    np.cumsum(np.bincount(cid, minlength=base[-1]), out=start[1:])
    k = np.searchsorted(octs, ov)
    rk, Wk = r[k], W[k]
    cell = base[k] + (np.floor(v / rk).astype(np.int64) + 1) * Wk + np.floor(u / rk).astype(np.int64) + 1
    first = np.concatenate([cell - Wk - 1, cell - 1, cell + Wk - 1])  # the first of each row's three cells
    lo, hi = start[first], start[first + 3]
    cnt = hi - lo
    tot = int(cnt.sum())
    ii = np.repeat(np.tile(np.arange(len(u)), 3), cnt)
    jj = fid[order[np.repeat(lo - np.concatenate([[0], np.cumsum(cnt)[:-1]]), cnt) + np.arange(tot)]]
    kx, ky = np.ascontiguousarray(kp[:, 0]), np.ascontiguousarray(kp[:, 1])
    dx, dy = u[ii] - kx[jj], v[ii] - ky[jj]
    keep = dx * dx + dy * dy <= rk[ii] * rk[ii]
    return ii[keep], jj[keep]


def match_by_projection(P: np.ndarray, D: np.ndarray, O: np.ndarray, T_pred: np.ndarray, K: np.ndarray,
                        width: int, height: int, kp: np.ndarray, octv: np.ndarray, desc: np.ndarray, radius: float,
                        max_hamming: int, min_depth: float, z_ref: np.ndarray | None = None,
                        n_octaves: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Map points P (odometry frame; descriptors D, octaves O) projected with the predicted pose T_pred and
    matched to the frame's features (kp, octv, desc) within radius x octave scale, octaves at most one apart,
    the best descriptor within ``max_hamming``; one map point per feature. Returns (map index, feature index).

    ``z_ref``: each point's depth where it was seen at octave O; the point is then searched at the octave its
    predicted depth z gives, O + log(z_ref / z) / log(SCALE_FACTOR) rounded into [0, n_octaves - 1] (after
    ORB-SLAM's predicted scale level: nearer, larger, a coarser octave)."""
    none = np.zeros(0, np.int64), np.zeros(0, np.int64)
    Tcw = np.linalg.inv(T_pred)
    Pc = P @ Tcw[:3, :3].T + Tcw[:3, 3]
    front = Pc[:, 2] > min_depth
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * Pc[:, 0] / Pc[:, 2] + K[0, 2]
        v = K[1, 1] * Pc[:, 1] / Pc[:, 2] + K[1, 2]
    vis = np.flatnonzero(front & (u >= 0) & (u < width) & (v >= 0) & (v < height))
    if len(vis) == 0 or len(kp) == 0:
        return none
    kp64 = np.asarray(kp, np.float64)
    tree = cKDTree(kp64)  # (its leaves' order breaks ties below)
    ov = O[vis].astype(np.int64)
    if z_ref is not None:
        shift = np.log(z_ref[vis] / Pc[vis, 2]) / np.log(SCALE_FACTOR)
        ov = np.clip(np.rint(ov + shift), 0, n_octaves - 1).astype(np.int64)
    ii, fi = _pairs_within(u[vis], v[vis], ov, kp64, octv.astype(np.int64), radius, width, height)
    mi = vis[ii]
    if len(mi) == 0:
        return none
    c = np.bitwise_count(D[mi].view(np.uint64) ^ desc[fi].view(np.uint64))
    ham = c[:, 0].astype(np.int64) + c[:, 1] + c[:, 2] + c[:, 3]
    # per map point its smallest distance; among equal ones the feature the tree's ball query lists first
    # (its leaves' order, tree.indices): the smallest key distance x n + position in the tree, unique per pair
    n = len(kp)
    tpos = np.empty(n, np.int64)
    tpos[tree.indices] = np.arange(n)
    none_key = np.iinfo(np.int64).max
    best = np.full(len(P), none_key, np.int64)
    np.minimum.at(best, mi, ham * n + tpos[fi])
    mi = np.flatnonzero(best != none_key)
    ham, fi = best[mi] // n, tree.indices[best[mi] % n].astype(np.int64)
    good = ham <= max_hamming
    mi, fi, ham = mi[good], fi[good], ham[good]
    if len(mi) == 0:
        return none
    o = np.lexsort((ham, fi))  # one map point per feature
    keep = np.r_[True, fi[o][1:] != fi[o][:-1]]
    return mi[o][keep], fi[o][keep]
