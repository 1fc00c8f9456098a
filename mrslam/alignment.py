"""The fleet's alignment from odometry chains and verified closures: one place that turns them into a
GTSAM pose graph (:mod:`backend.graph`), used by the backend robot and by the run's in-process check."""

from __future__ import annotations

import numpy as np

from backend.graph import Closure, GraphResult, PoseGraph


def usable_information(info) -> np.ndarray | None:
    """A verification's 6x6 information matrix when it is one (finite, symmetric, positive definite), else
    None (the back end then uses its configured closure sigmas). All zeros is the wire's 'none'."""
    if info is None:
        return None
    a = np.asarray(info, np.float64)
    if a.shape != (6, 6) or not np.all(np.isfinite(a)) or not np.any(a):
        return None
    a = 0.5 * (a + a.T)
    try:
        np.linalg.cholesky(a)
    except np.linalg.LinAlgError:
        return None
    return a


def align_graph(odom: dict[int, dict[int, tuple]], closures: list[Closure], backend_cfg) -> tuple[list, GraphResult]:
    """``odom``: robot -> keyframe -> (frame, segment, t, T_odom_cam). Closures whose keyframes are missing
    are left out; returns (the closures used, in their graph order, and the optimisation's result).
    ``backend_cfg.closure_information``: "verification" weights each closure by its verification's
    information matrix (PCM's Mahalanobis test and the factor), "sigmas" by the configured sigmas."""
    b = backend_cfg
    g = PoseGraph(odom_sigma_t=b.odometry_sigma_t, odom_sigma_r_deg=b.odometry_sigma_r_deg)
    for r in sorted(odom):
        ks = sorted(odom[r])
        if ks:
            g.add_chain(r, np.array(ks), np.array([odom[r][k][3] for k in ks]), np.array([odom[r][k][1] for k in ks]))
    use_info = b.closure_information == "verification"
    usable = []
    for c in sorted(closures, key=lambda c: (c.robot_b, c.kf_b, c.robot_a, c.kf_a)):
        if c.kf_a in odom.get(c.robot_a, {}) and c.kf_b in odom.get(c.robot_b, {}):
            info = usable_information(c.information) if use_info else None
            g.add_closure(Closure(c.robot_a, c.kf_a, c.robot_b, c.kf_b, c.T_ab, info, id=len(usable),
                                  inliers=c.inliers))
            usable.append(c)
    return usable, g.optimize(robust=b.robust, pcm=b.pcm)
