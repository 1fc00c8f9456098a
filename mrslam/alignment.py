"""The fleet's alignment from odometry chains and verified closures: one place that turns them into a
GTSAM pose graph (:mod:`backend.graph`), used by the backend robot and by the run's in-process check."""

from __future__ import annotations

import math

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


#: Sim(3) graphs: the log-scale sigma of a stereo robot's odometry edge (metric: the scale is known) and of a
#: monocular one's (its scale drifts), and of a closure's when its verification's information has none
STEREO_SCALE_SIGMA, MONO_SCALE_SIGMA, CLOSURE_SCALE_SIGMA = 1e-4, 0.02, 0.05


def _odometry_information(n: int, b, scale_sigma: float) -> np.ndarray:
    r, t = math.radians(b.odometry_sigma_r_deg), b.odometry_sigma_t
    return np.repeat(np.diag(1.0 / np.array([r, r, r, t, t, t, scale_sigma]) ** 2)[None], max(n - 1, 0), axis=0)


def align_graph(odom: dict[int, dict[int, tuple]], closures: list[Closure], backend_cfg, mono=()
                ) -> tuple[list, GraphResult]:
    """``odom``: robot -> keyframe -> (frame, segment, t, T_odom_cam). Closures whose keyframes are missing
    are left out; returns (the closures used, in their graph order, and the optimisation's result).
    ``backend_cfg.closure_information``: "verification" weights each closure by its verification's
    information matrix (PCM's Mahalanobis test and the factor), "sigmas" by the configured sigmas.

    ``mono``: the monocular robots. With any, the graph is Sim(3) (``BetweenFactorSimilarity3``): the
    robots' frames and scales are aligned; stereo chains are metric (a tight scale sigma on their edges and a
    scale prior of 1), so a component with a stereo robot is solved in metres, whichever robot is its root
    (``res.world_scale`` says which)."""
    b = backend_cfg
    sim = bool(set(mono) & set(odom))
    g = PoseGraph(mode="sim3" if sim else "se3", odom_sigma_t=b.odometry_sigma_t,
                  odom_sigma_r_deg=b.odometry_sigma_r_deg)
    for r in sorted(odom):
        ks = sorted(odom[r])
        if ks:
            info = _odometry_information(len(ks), b, MONO_SCALE_SIGMA if r in mono else STEREO_SCALE_SIGMA) \
                if sim else None
            g.add_chain(r, np.array(ks), np.array([odom[r][k][3] for k in ks]), np.array([odom[r][k][1] for k in ks]),
                        information=info, metric=r not in mono)
    use_info = b.closure_information == "verification"
    usable = []
    for c in sorted(closures, key=lambda c: (c.robot_b, c.kf_b, c.robot_a, c.kf_a)):
        if c.kf_a in odom.get(c.robot_a, {}) and c.kf_b in odom.get(c.robot_b, {}):
            info = usable_information(c.information) if use_info else None
            if info is not None and sim:
                info = np.pad(info, ((0, 1), (0, 1)))
                info[6, 6] = 1.0 / CLOSURE_SCALE_SIGMA ** 2
            g.add_closure(Closure(c.robot_a, c.kf_a, c.robot_b, c.kf_b, c.T_ab, info, id=len(usable),
                                  inliers=c.inliers))
            usable.append(c)
    res = g.optimize(robust=b.robust, pcm=b.pcm)
    if sim:
        _metric_world(res, mono)
    return usable, res


def _metric_world(res: GraphResult, mono) -> None:
    """Say the scale of a Sim(3) solution: a component holding a stereo robot is solved in metres (the graph
    roots it there and holds every stereo chain's scale at 1), else in its lowest robot's monocular unit."""
    comp = res.components[0] if res.components else []
    stereo = sorted({r for r, _s in comp if r not in mono})
    if stereo:
        res.world_scale = "metric" if comp[0][0] not in mono else f"metric (stereo robot {stereo[0]})"
    else:
        res.world_scale = f"robot {comp[0][0]}'s unit (monocular)" if comp else "none"


def sim3_poses(res: GraphResult, r: int) -> np.ndarray:
    """Robot r's optimised keyframe poses as [sR | t] (Sim(3); plain poses in an SE(3) graph)."""
    _fr, P = res.poses[r]
    if r not in res.scales:
        return P
    out = P.copy()
    out[:, :3, :3] *= np.asarray(res.scales[r])[:, None, None]
    return out
