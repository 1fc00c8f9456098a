"""Trajectory metrics: the KITTI odometry metric (t_rel, r_rel) and ATE after alignment."""

from __future__ import annotations

import math

import numpy as np

from backend.align import ate_rmse, umeyama

LENGTHS = (100, 200, 300, 400, 500, 600, 700, 800)


def kitti_odometry_error(gt: np.ndarray, est: np.ndarray, step: int = 10,
                         lengths: tuple[int, ...] = LENGTHS) -> dict:
    """KITTI devkit metric over sub-sequences of 100..800 m starting every ``step`` frames.

    Returns t_rel (%), r_rel (deg / 100 m) averaged over all sub-sequences, and
    the number of sub-sequences; NaN when the trajectory is shorter than 100 m.
    """
    gt, est = np.asarray(gt), np.asarray(est)
    d = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1))])
    t_errs, r_errs = [], []
    for first in range(0, len(gt), step):
        for L in lengths:
            last = int(np.searchsorted(d, d[first] + L))
            if last >= len(gt):
                continue
            dg = np.linalg.inv(gt[first]) @ gt[last]
            de = np.linalg.inv(est[first]) @ est[last]
            E = np.linalg.inv(de) @ dg
            t_errs.append(np.linalg.norm(E[:3, 3]) / L)
            r_errs.append(math.acos(max(-1.0, min(1.0, (np.trace(E[:3, :3]) - 1) / 2))) / L)
    if not t_errs:
        return {"t_rel_pct": float("nan"), "r_rel_deg_per_100m": float("nan"), "subsequences": 0}
    return {"t_rel_pct": 100 * float(np.mean(t_errs)), "r_rel_deg_per_100m": float(np.degrees(np.mean(r_errs)) * 100),
            "subsequences": len(t_errs)}


def ate(gt_positions: np.ndarray, est_positions: np.ndarray, with_scale: bool = False) -> float:
    return ate_rmse(np.asarray(est_positions), np.asarray(gt_positions), with_scale)


__all__ = ["ate", "kitti_odometry_error", "umeyama"]


def rotation_angle_deg(R: np.ndarray) -> float:
    """The angle (degrees) of a rotation matrix."""
    return float(np.degrees(np.arccos(np.clip((np.trace(np.asarray(R)[:3, :3]) - 1.0) / 2.0, -1.0, 1.0))))


def relative_pose_error(G: np.ndarray, T: np.ndarray) -> dict:
    """An estimated relative pose T_ij against a reference G_ij: translation (m) and rotation (deg) error."""
    E = np.linalg.inv(G) @ T
    return {"T_ij": np.asarray(G).tolist(), "translation_error_m": float(np.linalg.norm(E[:3, 3])),
            "rotation_error_deg": rotation_angle_deg(E)}


def sampson_distances(T_ab: np.ndarray, K: np.ndarray, xa: np.ndarray, xb: np.ndarray) -> np.ndarray:
    """Sampson distances (px) of pixel correspondences xa <-> xb (N, 2) under the relative pose T_ab
    (x_a = T_ab x_b; its translation's scale is irrelevant): how far the matches are from their epipolar
    lines, whatever their depth. A relative pose that the images support puts real matches within ~1 px."""
    t = np.asarray(T_ab, np.float64)[:3, 3]
    t = t / max(float(np.linalg.norm(t)), 1e-12)
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    Ki = np.linalg.inv(K)
    F = Ki.T @ tx @ np.asarray(T_ab, np.float64)[:3, :3] @ Ki
    ha, hb = np.c_[xa, np.ones(len(xa))], np.c_[xb, np.ones(len(xb))]
    Fb, Fa = hb @ F.T, ha @ F
    return np.sqrt(np.sum(ha * Fb, 1) ** 2 / (Fb[:, 0] ** 2 + Fb[:, 1] ** 2 + Fa[:, 0] ** 2 + Fa[:, 1] ** 2))
