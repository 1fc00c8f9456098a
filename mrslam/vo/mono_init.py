"""Monocular VO's two-view geometry: ORB-SLAM's homography / fundamental scores, two-view triangulation, the
relative pose refined on the Sampson distance, and the two-view initialisation (``two_view``) that picks a
homography or an essential matrix (see ``mrslam.vo.mono``)."""

from __future__ import annotations

import math

import cv2
import numpy as np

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
