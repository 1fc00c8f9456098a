"""Two-view stereo bundle adjustment (both frames stereo): the pose and every inlier's 3-D point, observed as
(u_left, u_right, v) in both frames, Huber-robust, and its Schur complement as the pose's information."""

from __future__ import annotations

import math

import cv2
import numpy as np

from place_recognition.verification.fitting import Correspondences, grid_cells
from place_recognition.verification.records import FrameFeatures, VerificationParams


def _stereo_project(P: np.ndarray, K: np.ndarray, fb: float) -> tuple[np.ndarray, np.ndarray]:
    """(u_left, u_right, v) of points P (N, 3) and the Jacobian d(u_l, u_r, v)/dP (N, 3, 3)."""
    fx, fy = K[0, 0], K[1, 1]
    x, y, z = P[:, 0], P[:, 1], P[:, 2]
    iz = 1.0 / z
    ul = fx * x * iz + K[0, 2]
    v = fy * y * iz + K[1, 2]
    J = np.zeros((len(P), 3, 3))
    J[:, 0, 0] = J[:, 1, 0] = fx * iz
    J[:, 0, 2] = -fx * x * iz**2
    J[:, 1, 2] = -(fx * x - fb) * iz**2
    J[:, 2, 1] = fy * iz
    J[:, 2, 2] = -fy * y * iz**2
    return np.stack([ul, ul - fb * iz, v], 1), J


def _skew(p: np.ndarray) -> np.ndarray:
    S = np.zeros((len(p), 3, 3))
    S[:, 0, 1], S[:, 0, 2], S[:, 1, 2] = -p[:, 2], p[:, 1], -p[:, 0]
    S[:, 1, 0], S[:, 2, 0], S[:, 2, 1] = p[:, 2], -p[:, 1], p[:, 0]
    return S


def _stereo_setup(T_ab, Pa, ka, fb_a, Pb, kb, fb_b):
    """Both frames' stereo observations (u_l, u_r, v), recovered from keypoint and depth, and T_ba as (R, t)."""
    za = np.stack([ka[:, 0], ka[:, 0] - fb_a / Pa[:, 2], ka[:, 1]], 1)
    zb = np.stack([kb[:, 0], kb[:, 0] - fb_b / Pb[:, 2], kb[:, 1]], 1)
    Rba = T_ab[:3, :3].T.copy()
    return za, zb, Rba, -Rba @ T_ab[:3, 3]


def _stereo_whitening(s: np.ndarray, sd: np.ndarray | None) -> np.ndarray:
    """(N, 3, 3) maps from a stereo residual (u_l, u_r, v) to whitened (u_l / s, disparity / sd, v / s).

    ``s``: the keypoint's std (px, its octave's scale); ``sd``: its disparity's std (px). The left
    keypoint moves with the viewpoint (ORB's detector is repeatable to about its octave's scale) while
    the disparity, matched along one rectified row, is known several times better: two independent
    sigmas s on u_l and u_r (a disparity variance of 2 s^2) would count a stereo depth with the features'
    0.5 s disparity std as an eighth of what it is worth, and let a rotation about a far plane trade
    against a translation. ``sd`` None: u_r as uncertain as u_l,
    independently (the disparity's std is then sqrt(2) s)."""
    s = np.asarray(s, np.float64)
    L = np.zeros((len(s), 3, 3))
    L[:, 0, 0] = L[:, 2, 2] = 1.0 / s
    if sd is None:
        L[:, 1, 1] = 1.0 / s
    else:
        sd = np.asarray(sd, np.float64)
        L[:, 1, 0], L[:, 1, 1] = 1.0 / sd, -1.0 / sd
    return L


def _ba_normal_equations(X, Rba, tba, za, zb, La, Lb, fb_a, fb_b, K, huber):
    """Huber-weighted normal equations of the two-view stereo BA: pose block (6x6), pose-point blocks
    (N, 6, 3), point blocks (N, 3, 3) and the gradients; pose = left perturbation (dtheta, dt) of T_ba.
    ``La``/``Lb``: each observation's whitening (:func:`_stereo_whitening`)."""
    Pbx = X @ Rba.T + tba
    ua, Ja = _stereo_project(X, K, fb_a)
    ub, Jb = _stereo_project(Pbx, K, fb_b)
    ra = (La @ (ua - za)[:, :, None])[:, :, 0]  # whitened residuals
    rb = (Lb @ (ub - zb)[:, :, None])[:, :, 0]
    # Huber weights per observation (on the whitened 3-vector's norm)
    ha = np.minimum(1.0, huber / np.maximum(np.linalg.norm(ra, axis=1), 1e-12))
    hb = np.minimum(1.0, huber / np.maximum(np.linalg.norm(rb, axis=1), 1e-12))
    Ja = La @ Ja
    JbX = Lb @ Jb @ Rba  # d ub / d X
    Jbx = Lb @ np.concatenate([-Jb @ _skew(Pbx), Jb], 2)  # d ub / d (dtheta, dt)
    JbxT = np.transpose(Jbx, (0, 2, 1)) * hb[:, None, None]  # (N, 6, 3), weighted
    JaT = np.transpose(Ja, (0, 2, 1)) * ha[:, None, None]
    JbXT = np.transpose(JbX, (0, 2, 1)) * hb[:, None, None]
    Hxx = (JbxT @ Jbx).sum(0)
    Hxl = JbxT @ JbX
    Hll = JaT @ Ja + JbXT @ JbX
    gx = (JbxT @ rb[:, :, None]).sum(0)[:, 0]
    gl = (JaT @ ra[:, :, None] + JbXT @ rb[:, :, None])[:, :, 0]
    return Hxx, Hxl, Hll, gx, gl


def stereo_pose_information(T_ab, Pa, ka, sa, fb_a, Pb, kb, sb, fb_b, K, huber: float = math.inf,
                            da: np.ndarray | None = None, db: np.ndarray | None = None) -> np.ndarray:
    """Information (6x6, (rotation, translation)) of T_ab from both frames' stereo observations, the
    3-D points marginalised out (Schur complement): unlike J^T J with the points held fixed, it counts
    each point's depth uncertainty. A right perturbation T_ab Exp(xi) is the left perturbation -xi of T_ba,
    so the pose block needs no change of coordinates. Unweighted by default (the inputs are inliers):
    Huber weights evaluated at the single-frame points, not at the BA's, would understate it ~2x.
    ``da``/``db``: disparity stds (px), as in :func:`stereo_two_view_ba`."""
    za, zb, Rba, tba = _stereo_setup(T_ab, Pa, ka, fb_a, Pb, kb, fb_b)
    La, Lb = _stereo_whitening(sa, da), _stereo_whitening(sb, db)
    Hxx, Hxl, Hll, _gx, _gl = _ba_normal_equations(Pa.astype(np.float64), Rba, tba, za, zb, La, Lb, fb_a, fb_b,
                                                   K, huber)
    try:
        W = Hxl @ np.linalg.inv(Hll + 1e-9 * np.eye(3))
    except np.linalg.LinAlgError:
        return np.full((6, 6), np.nan)
    S = Hxx - (W @ np.transpose(Hxl, (0, 2, 1))).sum(0)
    return 0.5 * (S + S.T)


def stereo_two_view_ba(T_ab: np.ndarray, Pa: np.ndarray, ka: np.ndarray, sa: np.ndarray, fb_a: float,
                       Pb: np.ndarray, kb: np.ndarray, sb: np.ndarray, fb_b: float, K: np.ndarray,
                       iterations: int = 3, huber: float = 1.345, rel_tol: float = 1e-3,
                       da: np.ndarray | None = None, db: np.ndarray | None = None) -> np.ndarray:
    """Two-view stereo bundle adjustment: the pose T_ab and one 3-D point per correspondence.

    Each correspondence n is a point X_n (in a's frame) seen by a's rectified stereo pair at
    (u_l, u_r, v) = (ka_n, ka_n.x - fb_a / za_n) and by b's at b's; residuals are whitened by
    the keypoint's octave scale (sa, sb px) and the disparity's std (da, db px; None: u_r as noisy
    as u_l, independently) and Huber-weighted. Levenberg-Marquardt on the pose
    with the points eliminated by the Schur complement (3x3 blocks), vectorised over points.
    Frame a is fixed. Returns the refined T_ab (SE(3)); the input if nothing improves.
    (Over 60 lines: one Levenberg-Marquardt loop whose Schur elimination shares its blocks with the step.)
    """
    X = Pa.astype(np.float64).copy()
    za, zb, Rba, tba = _stereo_setup(T_ab, Pa, ka, fb_a, Pb, kb, fb_b)
    La, Lb = _stereo_whitening(sa, da), _stereo_whitening(sb, db)

    def cost(X, Rba, tba):
        Pbx = X @ Rba.T + tba
        if np.any(X[:, 2] <= 1e-6) or np.any(Pbx[:, 2] <= 1e-6):
            return np.inf
        ea = np.linalg.norm((La @ (_stereo_project(X, K, fb_a)[0] - za)[:, :, None])[:, :, 0], axis=1)
        eb = np.linalg.norm((Lb @ (_stereo_project(Pbx, K, fb_b)[0] - zb)[:, :, None])[:, :, 0], axis=1)
        e = np.concatenate([ea, eb])
        return float(np.where(e <= huber, 0.5 * e**2, huber * (e - 0.5 * huber)).sum())

    lam = 1e-3
    c0 = cost(X, Rba, tba)
    if not math.isfinite(c0):
        return T_ab
    for _ in range(iterations):
        Hxx, Hxl, Hll, gx, gl = _ba_normal_equations(X, Rba, tba, za, zb, La, Lb, fb_a, fb_b, K, huber)
        improved = False
        for _try in range(5):
            Hll_d = Hll + lam * (Hll * np.eye(3)) + 1e-9 * np.eye(3)
            try:
                Hll_inv = np.linalg.inv(Hll_d)
            except np.linalg.LinAlgError:
                return T_ab
            W = Hxl @ Hll_inv  # (N, 6, 3)
            S = Hxx + lam * np.diag(np.diag(Hxx)) - (W @ np.transpose(Hxl, (0, 2, 1))).sum(0)
            rhs = -gx + (W @ gl[:, :, None]).sum(0)[:, 0]
            try:
                dx = np.linalg.solve(S, rhs)
            except np.linalg.LinAlgError:
                return T_ab
            dl = -(Hll_inv @ (gl + np.transpose(Hxl, (0, 2, 1)) @ dx)[:, :, None])[:, :, 0]
            dR = cv2.Rodrigues(dx[:3].reshape(3, 1))[0]
            R_new, t_new, X_new = dR @ Rba, dR @ tba + dx[3:], X + dl
            c1 = cost(X_new, R_new, t_new)
            if c1 < c0:
                # converged: the cost barely moves, or the pose step is below 1e-5 rad / 1e-4 m
                converged = c0 - c1 < rel_tol * c0 or (np.abs(dx[:3]).max() < 1e-5 and np.abs(dx[3:]).max() < 1e-4)
                Rba, tba, X, c0 = R_new, t_new, X_new, c1
                lam = max(lam / 10.0, 1e-7)
                improved = True
                break
            lam *= 10.0
        if not improved or converged:
            break
    T = np.eye(4)
    T[:3, :3] = Rba.T
    T[:3, 3] = -Rba.T @ tba
    return T


def _disparity_sigmas(a: FrameFeatures, b: FrameFeatures, pairs: np.ndarray):
    """The disparity std (px) of each correspondence's point in a and in b, from its depth std:
    sigma_d = sigma_z f b / z^2; (None, None) when a frame carries no depth stds."""
    if a.depth_sigma is None or b.depth_sigma is None:
        return None, None
    za = a.points[pairs[:, 0], 2].astype(np.float64)
    zb = b.points[pairs[:, 1], 2].astype(np.float64)
    da = a.depth_sigma[pairs[:, 0]].astype(np.float64) * a.fb / za**2
    db = b.depth_sigma[pairs[:, 1]].astype(np.float64) * b.fb / zb**2
    return np.maximum(da, 1e-3), np.maximum(db, 1e-3)


def cell_weights(k_in: np.ndarray, k_all: np.ndarray, cap: int) -> np.ndarray:
    """Each inlier's weight as an independent observation: 1, or ``cap`` / n for an inlier in a grid cell holding
    n > ``cap`` of them (the coverage check's 8 x 6 grid over the frame's keypoints ``k_all``,
    :func:`~place_recognition.verification.fitting.grid_cells`)."""
    if cap <= 0 or len(k_in) == 0:
        return np.ones(len(k_in))
    cell = grid_cells(k_in, k_all)
    return np.minimum(1.0, cap / np.bincount(cell)[cell])


def _stereo_finish(T: np.ndarray, c: Correspondences, a: FrameFeatures, b: FrameFeatures, K: np.ndarray,
                   p: VerificationParams):
    """Both frames stereo: the two-view BA on (at most ``p.ba_max_points`` of) the inliers ``c``, each
    disparity weighed by its own std, and the information of the adjusted pose over every inlier (its Schur
    complement; at most ``p.cell_inliers`` of a grid cell counted as independent, :func:`cell_weights`).
    Returns (T, information)."""
    Pa, Pb, ka, kb, sa, sb = c.Pa, c.Pb, c.ka, c.kb, c.sa, c.sb
    da, db = _disparity_sigmas(a, b, c.pairs)
    sel = np.arange(len(Pa))
    if len(sel) > p.ba_max_points:  # evenly over depth: near points fix the translation, far ones the rotation
        sel = np.argsort(Pa[:, 2], kind="stable")[np.linspace(0, len(sel) - 1, p.ba_max_points).round().astype(int)]
    T = stereo_two_view_ba(T, Pa[sel], ka[sel], sa[sel], a.fb, Pb[sel], kb[sel], sb[sel], b.fb, K,
                           iterations=p.ba_iterations, da=None if da is None else da[sel],
                           db=None if db is None else db[sel])
    # the information counts at most p.cell_inliers inliers of a grid cell (their stds widened by 1 / sqrt(weight))
    f = 1.0 / np.sqrt(cell_weights(ka, a.keypoints[np.isfinite(a.points).all(1)].astype(np.float64), p.cell_inliers))
    return T, stereo_pose_information(T, Pa, ka, sa * f, a.fb, Pb, kb, sb * f, b.fb, K,
                                      da=None if da is None else da * f, db=None if db is None else db * f)
