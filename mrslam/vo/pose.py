"""A camera pose from 3-D points and their pixels: PnP RANSAC + Levenberg-Marquardt (``pnp_pose``, the stereo
and monocular trackers'), the same refinement from a predicted pose without RANSAC (``guided_pose``: matches found
around a prediction), and the stereo tracker's refinement in which far points fix the rotation only
(``rotation_all_translation_near``, ORB-SLAM2's close and far points); the constant-velocity prediction both
trackers search around (``predict_motion``)."""

from __future__ import annotations

import cv2
import numpy as np

from mrslam.vo.stereo import SCALE_FACTOR


def _pose_vectors(T_odom_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV's (rvec, tvec) of the world-to-camera transform of T_odom_cam."""
    Tcw = np.linalg.inv(T_odom_cam)
    return cv2.Rodrigues(Tcw[:3, :3])[0], Tcw[:3, 3].reshape(3, 1).copy()


def _pose_from_vectors(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    """T_odom_cam from OpenCV's world-to-camera (rvec, tvec)."""
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = cv2.Rodrigues(rvec)[0], tvec.ravel()
    return np.linalg.inv(T)


def predict_motion(T_prev: np.ndarray, T_last: np.ndarray, frames: float = 1.0) -> np.ndarray:
    """The pose ``frames`` camera frames after T_last at the velocity from T_prev to T_last (one frame apart):
    T_last (T_prev^-1 T_last)^frames, the step's power on SE(3) (GTSAM's exponential map). ``frames`` 1 (the
    next frame) is the plain product; more when frames were skipped or dropped between the two."""
    step = np.linalg.inv(T_prev) @ T_last
    if frames == 1.0:
        return T_last @ step
    import gtsam

    return T_last @ gtsam.Pose3.Expmap(frames * gtsam.Pose3.Logmap(gtsam.Pose3(step))).matrix()


def pnp_pose(P: np.ndarray, kp: np.ndarray, octv: np.ndarray, K: np.ndarray, T_guess: np.ndarray,
             iterations: int, reprojection_px: float) -> tuple[np.ndarray | None, np.ndarray]:
    """T_odom_cam from 3-D points P and their pixels kp (octaves octv): PnP RANSAC from T_guess, LM on its
    inliers, inliers re-selected with the refined pose (2.45 px x octave scale), LM once more. Returns
    (pose or None, the re-selected inliers' indices)."""
    uv = np.asarray(kp, np.float64)
    rvec, tvec = _pose_vectors(T_guess)
    ok, rvec, tvec, inl = cv2.solvePnPRansac(P, uv, K, None, rvec, tvec, useExtrinsicGuess=True,
                                             iterationsCount=iterations, reprojectionError=reprojection_px,
                                             confidence=0.999, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok or inl is None or len(inl) < 6:
        return None, np.zeros(0, np.int64)
    inl = inl.ravel()
    rvec, tvec = cv2.solvePnPRefineLM(P[inl], uv[inl], K, None, rvec, tvec)
    proj, _ = cv2.projectPoints(P, rvec, tvec, K, None)
    err = np.linalg.norm(proj.reshape(-1, 2) - uv, axis=1)
    inl2 = np.flatnonzero(err < 2.45 * SCALE_FACTOR ** np.asarray(octv).astype(np.float64))
    if len(inl2) >= 6:
        rvec, tvec = cv2.solvePnPRefineLM(P[inl2], uv[inl2], K, None, rvec, tvec)
    return _pose_from_vectors(rvec, tvec), inl2


def guided_pose(P: np.ndarray, kp: np.ndarray, octv: np.ndarray, K: np.ndarray, T_guess: np.ndarray,
                thresholds: tuple[float, ...] = (8.0, 4.0, 2.45)) -> tuple[np.ndarray | None, np.ndarray]:
    """T_odom_cam from 3-D points P matched to pixels kp (octaves octv) by projection around the predicted pose
    T_guess, without RANSAC (ORB-SLAM's motion-only optimisation: the prediction is the hypothesis): rounds of
    Levenberg-Marquardt, each on the matches whose reprojection error under the current pose is under the
    round's threshold (px x octave scale), then the inliers selected at 2.45 px x octave scale (chi2 5.99, 2
    degrees of freedom). Returns (pose or None when fewer than 6 points are left, the inliers' indices); the
    caller decides whether the inliers are enough and falls back to :func:`pnp_pose` when not."""
    uv = np.asarray(kp, np.float64)
    s = SCALE_FACTOR ** np.asarray(octv, np.float64)
    rvec, tvec = _pose_vectors(T_guess)
    for th in (*thresholds, None):
        proj, _ = cv2.projectPoints(P, rvec, tvec, K, None)
        err = np.linalg.norm(proj.reshape(-1, 2) - uv, axis=1) / s
        sel = np.flatnonzero(err < (2.45 if th is None else th))
        if len(sel) < 6:
            return None, np.zeros(0, np.int64)
        if th is None:
            break
        rvec, tvec = cv2.solvePnPRefineLM(P[sel], uv[sel], K, None, rvec, tvec)
    return _pose_from_vectors(rvec, tvec), sel


def pose_from_prediction(P: np.ndarray, kp: np.ndarray, octv: np.ndarray, K: np.ndarray, T_pred: np.ndarray,
                         min_inliers: int) -> tuple[np.ndarray | None, np.ndarray]:
    """:func:`guided_pose`'s pose when it keeps at least ``min_inliers`` and half of the matches, else (None, no
    inliers): the caller then takes PnP RANSAC's (both trackers' rule, ``vo.track_from_prediction``)."""
    T, inl = guided_pose(P, kp, octv, K, T_pred)
    if T is None or len(inl) < max(min_inliers, 0.5 * len(P)):
        return None, np.zeros(0, np.int64)
    return T, inl


def rotation_all_translation_near(T: np.ndarray, P: np.ndarray, kp: np.ndarray, octv: np.ndarray, Z: np.ndarray,
                                  K: np.ndarray, far_m: float, min_near: int, iterations: int = 6) -> np.ndarray:
    """The pose T_odom_cam refined so that every point's bearing fixes the rotation and only the near points
    (stereo depth Z, measured where each was triangulated, under ``far_m``) fix the translation: a far
    point's depth error (a disparity off by a fraction of a pixel is several per cent of its depth) scales
    the translation it implies, its bearing still constrains the rotation well (ORB-SLAM2's close and far
    points). Gauss-Newton on the reprojection errors (whitened by the octave scale, Huber at 1 px) in which
    the far points' rows do not move the translation; with fewer than ``min_near`` near points the
    ``min_near`` nearest count as near."""
    near = Z < far_m
    if near.sum() < min_near:
        if len(Z) <= min_near:
            return T
        near = np.zeros(len(Z), bool)
        near[np.argsort(Z)[:min_near]] = True
    if near.all():
        return T
    Tcw = np.linalg.inv(T)
    R, t = Tcw[:3, :3].copy(), Tcw[:3, 3].copy()
    uv = np.asarray(kp, np.float64)
    s = SCALE_FACTOR ** np.asarray(octv, np.float64)
    fx, fy = K[0, 0], K[1, 1]
    n = len(Z)
    nearf = near.astype(np.float64)
    J = np.empty((2 * n, 6))
    Ju, Jv = J[:n], J[n:]
    r = np.empty(2 * n)
    for _ in range(iterations):
        X = P @ R.T + t
        x, y, z = X[:, 0], X[:, 1], X[:, 2]
        if np.any(z <= 0.1):
            return T
        r[:n] = (fx * x / z + K[0, 2] - uv[:, 0]) / s
        r[n:] = (fy * y / z + K[1, 2] - uv[:, 1]) / s
        # d(u, v)/dX; X = exp(omega) R P + t: dX/d(omega) = -[R P]x, dX/dt = I; d . (omega x Y) = omega . (Y x d)
        du0, du2 = fx / z / s, -fx * x / z ** 2 / s  # du/dX = (du0, 0, du2)
        dv1, dv2 = fy / z / s, -fy * y / z ** 2 / s  # dv/dX = (0, dv1, dv2)
        Y = X - t
        Y0, Y1, Y2 = Y[:, 0], Y[:, 1], Y[:, 2]
        # the cross products Y x d written out, term by term as np.cross computes them
        Ju[:, 0] = Y1 * du2 - Y2 * 0.0
        Ju[:, 1] = Y2 * du0 - Y0 * du2
        Ju[:, 2] = Y0 * 0.0 - Y1 * du0
        Ju[:, 3], Ju[:, 4], Ju[:, 5] = du0 * nearf, 0.0 * nearf, du2 * nearf
        Jv[:, 0] = Y1 * dv2 - Y2 * dv1
        Jv[:, 1] = Y2 * 0.0 - Y0 * dv2
        Jv[:, 2] = Y0 * dv1 - Y1 * 0.0
        Jv[:, 3], Jv[:, 4], Jv[:, 5] = 0.0 * nearf, dv1 * nearf, dv2 * nearf
        a = np.abs(r)
        w = np.where(a < 1.0, 1.0, 1.0 / np.maximum(a, 1e-9))
        H = J.T @ (J * w[:, None])
        dx = np.linalg.solve(H + 1e-9 * np.eye(6), -J.T @ (w * r))
        R = cv2.Rodrigues(dx[:3])[0] @ R
        t = t + dx[3:]
        if np.linalg.norm(dx) < 1e-7:
            break
    Tcw[:3, :3], Tcw[:3, 3] = R, t
    return np.linalg.inv(Tcw)
