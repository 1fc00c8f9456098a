"""Monocular VO's two-view geometry: ORB-SLAM's homography / fundamental scores, two-view triangulation, the
relative pose refined on the Sampson distance, and the two-view initialisation (``two_view``) that picks a
homography or an essential matrix (see ``mrslam.vo.mono``); and the descriptor matching of two posed views
along their epipolar lines (``match_epipolar``, new points between keyframes)."""

from __future__ import annotations

import math

import cv2
import numpy as np

from place_recognition.verification import hamming_distances

CHI2_1, CHI2_2 = 3.841, 5.991


def _score_h(H: np.ndarray, pa: np.ndarray, pb: np.ndarray, sigma: float = 1.0) -> tuple[float, np.ndarray]:
    """ORB-SLAM's homography score: symmetric transfer errors under the 2-dof gate."""
    def transfer(M, p):
        q = np.c_[p, np.ones(len(p))] @ M.T
        return q[:, :2] / q[:, 2:3]
    try:
        Hi = np.linalg.inv(H)
    except np.linalg.LinAlgError:
        return 0.0, np.zeros(len(pa), bool)
    e1 = ((transfer(H, pa) - pb) ** 2).sum(1) / sigma ** 2
    e2 = ((transfer(Hi, pb) - pa) ** 2).sum(1) / sigma ** 2
    ok = (e1 < CHI2_2) & (e2 < CHI2_2)
    return float(((CHI2_2 - e1) * ok + (CHI2_2 - e2) * ok).sum()), ok


def _score_f(F: np.ndarray, pa: np.ndarray, pb: np.ndarray, sigma: float = 1.0) -> tuple[float, np.ndarray]:
    """ORB-SLAM's fundamental score: point-to-epipolar-line distances under the 1-dof gate (scored as 2 dof)."""
    ha, hb = np.c_[pa, np.ones(len(pa))], np.c_[pb, np.ones(len(pb))]
    l2 = ha @ F.T  # lines in b
    l1 = hb @ F  # lines in a
    d2 = (hb * l2).sum(1) ** 2 / np.maximum((l2[:, :2] ** 2).sum(1), 1e-12) / sigma ** 2
    d1 = (ha * l1).sum(1) ** 2 / np.maximum((l1[:, :2] ** 2).sum(1), 1e-12) / sigma ** 2
    ok = (d1 < CHI2_1) & (d2 < CHI2_1)
    return float(((CHI2_2 - d1) * ok + (CHI2_2 - d2) * ok).sum()), ok


def triangulate(K: np.ndarray, T_a: np.ndarray, T_b: np.ndarray, pa: np.ndarray, pb: np.ndarray,
                min_parallax_deg: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Points (odometry frame) from two views with poses T_odom_cam; and a mask of the good ones: in front
    of both cameras, reprojection within 2 px in both, parallax over ``min_parallax_deg``."""
    Pa = K @ np.linalg.inv(T_a)[:3]
    Pb = K @ np.linalg.inv(T_b)[:3]
    X = cv2.triangulatePoints(Pa, Pb, pa.T.astype(np.float64), pb.T.astype(np.float64))
    with np.errstate(divide="ignore", invalid="ignore"):
        X = (X[:3] / X[3]).T
    ok = np.all(np.isfinite(X), axis=1)
    good = np.zeros(len(X), bool)
    if not ok.any():
        return X, good
    Xh = np.c_[X, np.ones(len(X))]
    ca, cb = (np.linalg.inv(T_a) @ Xh.T).T, (np.linalg.inv(T_b) @ Xh.T).T
    with np.errstate(divide="ignore", invalid="ignore"):
        ua = (ca[:, :3] @ K.T)
        ua = ua[:, :2] / ua[:, 2:3]
        ub = (cb[:, :3] @ K.T)
        ub = ub[:, :2] / ub[:, 2:3]
    ra, rb = X - T_a[:3, 3], X - T_b[:3, 3]
    cos = (ra * rb).sum(1) / np.maximum(np.linalg.norm(ra, axis=1) * np.linalg.norm(rb, axis=1), 1e-12)
    good = (ok & (ca[:, 2] > 0) & (cb[:, 2] > 0) & (np.linalg.norm(ua - pa, axis=1) < 2.0)
            & (np.linalg.norm(ub - pb, axis=1) < 2.0) & (cos < math.cos(math.radians(min_parallax_deg))))
    return X, good


def epipolar_geometry(K: np.ndarray, T_a: np.ndarray, T_b: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """The fundamental matrix F (x_b' F x_a = 0) of two views with poses T_odom_cam, and b's epipole (a's centre
    in b's image, pixels; a point far along its direction when it is at infinity); None without a baseline."""
    T_ab = np.linalg.inv(T_a) @ T_b
    R, tt = T_ab[:3, :3].T, -T_ab[:3, :3].T @ T_ab[:3, 3]  # X_b = R X_a + tt
    if not np.linalg.norm(tt) > 1e-12:
        return None
    tx = np.array([[0, -tt[2], tt[1]], [tt[2], 0, -tt[0]], [-tt[1], tt[0], 0]])
    Ki = np.linalg.inv(K)
    e = K @ tt
    far = 1e-12 * np.linalg.norm(e)
    return Ki.T @ tx @ R @ Ki, e[:2] / (e[2] if abs(e[2]) > far else far)


def match_epipolar(F: np.ndarray, e_b: np.ndarray, pa: np.ndarray, pb: np.ndarray, da: np.ndarray, db: np.ndarray,
                   tol: float, ratio: float, max_hamming: int) -> np.ndarray:
    """(M, 2) pairs (ia, ib) of features of two views with the fundamental matrix F (x_b' F x_a = 0) and b's
    epipole e_b (pixels): each a's nearest b in Hamming distance among the b features within ``tol`` px of its
    epipolar line (and it within ``tol`` of theirs), within ``max_hamming`` and under ``ratio`` x the second
    nearest of those candidates; mutual (b's nearest a among its candidates is it). Ties go to the first.
    A pair of ``match_descriptors(da, db, ratio, max_hamming)`` within ``tol`` of each other's line is among
    these (the nearest of all is the nearest of the candidates, the second nearest of all no farther than
    theirs); :func:`nearest_of_all` tells which of these it gives.

    The candidates without a distance per pair of features: every epipolar line in b passes through e_b, so
    a feature at radius r from it lies within tol of a line whose direction is at most asin(tol / r) from
    its own; b's features in bands of radius, each sorted by direction, give each line its few candidates by
    binary search; the exact distances are tested on those alone."""
    none = np.zeros((0, 2), np.int64)
    na, nb = len(pa), len(pb)
    if na == 0 or nb == 0:
        return none
    la = pa @ F[:, :2].T + F[:, 2]  # a's epipolar lines in b (F x_a)
    lb = pb @ F[:2] + F[2]  # b's epipolar lines in a (x_b' F)
    nla = np.hypot(la[:, 0], la[:, 1])
    phi = np.arctan2(la[:, 0], -la[:, 1]) % np.pi  # each line's direction, modulo pi
    d = pb - e_b
    r = np.hypot(d[:, 0], d[:, 1])
    theta = np.arctan2(d[:, 1], d[:, 0]) % np.pi
    # bands of radius (the first: under 4 tol, every line a candidate); a band's features sorted by
    # direction on one axis, band k at 16 k (16 > 3 pi: each feature also at its direction -+ pi, for the
    # wrap-around), so that one binary search gives every (line, band) its window of directions
    edges = tol * 2.0 ** np.arange(2.0, 24.0, 0.5)
    band = np.searchsorted(edges, r, "right")
    r_lo = np.r_[0.0, edges][band]
    w_b = np.full(nb, np.pi / 2)
    far = r_lo > 0
    w_b[far] = np.arcsin(np.minimum(1.0, tol / r_lo[far])) * 1.001 + 1e-12  # (a margin for rounding)
    key = band * 16.0 + theta
    order = np.argsort(np.concatenate([key - np.pi, key, key + np.pi]), kind="stable")
    ext_key = np.concatenate([key - np.pi, key, key + np.pi])[order]
    ext_b = np.tile(np.arange(nb), 3)[order]
    present, first = np.unique(band, return_index=True)
    w = np.minimum(w_b[first], np.pi / 2)  # (a band's half-width, the same for its features)
    centre = present * 16.0 + phi[:, None]  # (na, bands)
    lo = np.searchsorted(ext_key, (centre - w).ravel(), "left")
    hi = np.searchsorted(ext_key, (centre + w).ravel(), "left")  # (half-open: pi wide at most, no repeats)
    cnt = hi - lo
    tot = int(cnt.sum())
    if tot == 0:
        return none
    ia = np.repeat(np.repeat(np.arange(na), len(present)), cnt)
    ib = ext_b[np.repeat(lo - (np.cumsum(cnt) - cnt), cnt) + np.arange(tot)]
    l0, l1, l2 = (np.ascontiguousarray(c) for c in la.T)
    xb, yb = np.ascontiguousarray(pb[:, 0]), np.ascontiguousarray(pb[:, 1])
    s = np.abs(l0[ia] * xb[ib] + l1[ia] * yb[ib] + l2[ia])  # |x_b' F x_a|
    ok = (s < (tol * nla)[ia]) & (s < (tol * np.hypot(lb[:, 0], lb[:, 1]))[ib])
    ia, ib = ia[ok], ib[ok]
    if len(ia) == 0:
        return none
    # (np.take: a row gather several times faster than fancy indexing of these narrow rows)
    c = np.bitwise_count(np.take(np.ascontiguousarray(da).view(np.uint64), ia, axis=0)
                         ^ np.take(np.ascontiguousarray(db).view(np.uint64), ib, axis=0))
    ham = c[:, 0].astype(np.int64) + c[:, 1] + c[:, 2] + c[:, 3]
    big = np.iinfo(np.int64).max
    best = np.full(na, big, np.int64)  # per a: distance x nb + b's index (the first of equals)
    np.minimum.at(best, ia, ham * nb + ib)
    second = np.full(na, 1 << 20, np.int64)  # the others' smallest distance (none: no ratio to pass)
    np.minimum.at(second, ia, np.where(ham * nb + ib == best[ia], 1 << 20, ham))
    best_b = np.full(nb, big, np.int64)  # per b: its nearest a among its candidates
    np.minimum.at(best_b, ib, ham * na + ia)
    a = np.flatnonzero(best != big)
    d1, b = best[a] // nb, best[a] % nb
    good = (d1 <= max_hamming) & (d1 < ratio * second[a]) & (best_b[b] % na == a)
    return np.stack([a[good], b[good]], 1).astype(np.int64)


def nearest_of_all(da: np.ndarray, db: np.ndarray, pairs: np.ndarray, ratio: float) -> np.ndarray:
    """Which pairs (ia, ib) ``match_descriptors(da, db, ratio)`` (mutual) would give: b is a's nearest of all
    b (the first of equals), under ``ratio`` x a's second nearest of all, and a is b's nearest of all a. The
    distances of the pairs' rows and columns alone, not of every a against every b."""
    if len(pairs) == 0:
        return np.zeros(0, bool)
    ia, ib = pairs[:, 0], pairs[:, 1]
    rows = hamming_distances(da[ia], db)  # (M, nb)
    cols = hamming_distances(db[ib], da)  # (M, na)
    r = np.arange(len(pairs))
    i1 = rows.argmin(1)
    d1 = rows[r, i1]
    rows[r, i1] = np.iinfo(np.uint16).max
    d2 = rows.min(1)
    return (i1 == ib) & (d1.astype(np.float64) < ratio * d2.astype(np.float64)) & (cols.argmin(1) == ia)


def refine_relative_pose(K: np.ndarray, R: np.ndarray, t: np.ndarray, pa: np.ndarray, pb: np.ndarray
                         ) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) of X_b = R X_a + t, |t| = 1, refined on inlier pixels by minimising their Sampson distances
    (robust loss), 5 degrees of freedom: a rotation vector and the direction of t."""
    from scipy.optimize import least_squares

    Ki = np.linalg.inv(K)
    ha, hb = np.c_[pa, np.ones(len(pa))] @ Ki.T, np.c_[pb, np.ones(len(pb))] @ Ki.T
    t = t / np.linalg.norm(t)
    # t = Rt @ (sin a cos b, sin a sin b, cos a): Rt's third column is the initial direction
    u = np.array([1.0, 0.0, 0.0]) if abs(t[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(t, u)
    e1 /= np.linalg.norm(e1)
    Rt = np.c_[e1, np.cross(t, e1), t]
    f = K[0, 0]

    def unpack(x):
        Rx = cv2.Rodrigues(x[:3])[0] @ R
        a, b = x[3], x[4]
        tx = Rt @ np.array([math.sin(a) * math.cos(b), math.sin(a) * math.sin(b), math.cos(a)])
        return Rx, tx

    def resid(x):
        Rx, tx = unpack(x)
        E = np.array([[0, -tx[2], tx[1]], [tx[2], 0, -tx[0]], [-tx[1], tx[0], 0]]) @ Rx
        Ea, Etb = ha @ E.T, hb @ E
        num = (hb * Ea).sum(1)
        den = Ea[:, 0] ** 2 + Ea[:, 1] ** 2 + Etb[:, 0] ** 2 + Etb[:, 1] ** 2
        return f * num / np.sqrt(np.maximum(den, 1e-18))  # in pixels

    x = least_squares(resid, np.zeros(5), loss="huber", f_scale=1.0, max_nfev=50).x
    return unpack(x)


def two_view(K: np.ndarray, pa: np.ndarray, pb: np.ndarray, min_points: int = 80):
    """Relative pose of view b (T_a_b, unit translation) from matched pixels, by homography or essential
    matrix (whichever scores better); returns (T_a_b, model, inlier mask of the triangulated points) or
    None."""
    if len(pa) < min_points:
        return None
    E, me = cv2.findEssentialMat(pa, pb, K, cv2.RANSAC, 0.999, 1.0)
    H, mh = cv2.findHomography(pa, pb, cv2.RANSAC, 2.0)
    if E is None or E.shape != (3, 3):
        return None
    Ki = np.linalg.inv(K)
    F = Ki.T @ E @ Ki
    s_f, ok_f = _score_f(F, pa, pb)
    s_h, ok_h = _score_h(H, pa, pb) if H is not None else (0.0, np.zeros(len(pa), bool))
    r_h = s_h / max(s_h + s_f, 1e-12)
    cands = []
    if r_h > 0.45:
        n, Rs, ts, _ = cv2.decomposeHomographyMat(H, K)
        cands = [(Rs[i], ts[i].ravel()) for i in range(n)]
        model, mask = "homography", ok_h
    else:
        _n, R, t, _m = cv2.recoverPose(E, pa, pb, K, mask=(ok_f.astype(np.uint8) * 255).reshape(-1, 1))
        cands = [refine_relative_pose(K, R, t.ravel(), pa[ok_f], pb[ok_f])]
        model, mask = "essential", ok_f
    best = None
    for R, t in cands:  # R, t map a's camera into b's: X_b = R X_a + t
        if np.linalg.norm(t) < 1e-9:
            continue
        T_b_a = np.eye(4)
        T_b_a[:3, :3], T_b_a[:3, 3] = R, t / np.linalg.norm(t)
        T_a_b = np.linalg.inv(T_b_a)
        _X, good = triangulate(K, np.eye(4), T_a_b, pa, pb)
        good &= mask
        if best is None or good.sum() > best[2].sum():
            best = (T_a_b, model, good)
    if best is None or best[2].sum() < min_points:
        return None
    return best
