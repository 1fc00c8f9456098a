"""Stereo local bundle adjustment (ORB-SLAM2's local mapping, the BA part) over the tracker's keyframes.

After a keyframe is inserted, the last ``window`` keyframes of the segment and the map points they observe
are optimised with GTSAM: each point is a landmark with its owner keyframe's stereo observation and the
observations of the later keyframes that tracked it (their PnP inliers when they became keyframes); an
observation with a right-image match is a ``GenericStereoFactor3D`` (``Cal3_S2Stereo``), one without a
``GenericProjectionFactorCal3_S2``; all whitened by the keypoint's octave scale and robust (Huber at the
chi-square gates of 3 and 2 dof, as ORB-SLAM2). The oldest keyframe of the window and the owners of points
outside it are held (a tight prior), so the gauge stays put. Far points (stereo depth beyond ``far_m``
where they were triangulated) enter with projection factors only when ``far_bearing_only``: their bearings
across the keyframes fix the rotation and triangulate them from several views, their disparity (a fraction of
a pixel off is several per cent of their depth) does not pull the translation. The refined poses and points
are written back into the map the tracker uses; a moved keyframe's points that were not in the BA move with
it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from place_recognition.verification import SCALE_FACTOR

CHI2_2, CHI2_3 = 5.991, 7.815


@dataclass
class BAResult:
    keyframes: int = 0
    points: int = 0
    observations: int = 0
    error_before: float = 0.0  # the graph's total (robust) error at the start and at the end
    error_after: float = 0.0


def _landmarks(window: list) -> tuple[dict, list]:
    """The landmarks of the window: {(id(owner), j): (owner, j)} and the observations
    [(observer, (id(owner), j), feature)], from each window keyframe's ``seen`` records."""
    marks: dict = {}
    obs: list = []
    for mk in window:
        for owner, pj, fk in mk.seen:
            for j, f in zip(pj.tolist(), fk.tolist(), strict=True):
                key = (id(owner), j)
                marks.setdefault(key, (owner, j))
                obs.append((mk, key, f))
    return marks, obs


class _Graph:
    """The factor graph under construction: pose keys per keyframe, landmark keys per point."""

    def __init__(self, calib):
        import gtsam

        self.g = gtsam
        self.graph, self.values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        self.cal = gtsam.Cal3_S2(calib.fx, calib.fy, 0.0, calib.cx, calib.cy)
        self.cal_s = gtsam.Cal3_S2Stereo(calib.fx, calib.fy, 0.0, calib.cx, calib.cy, calib.baseline)
        h2 = gtsam.noiseModel.mEstimator.Huber.Create(math.sqrt(CHI2_2))
        h3 = gtsam.noiseModel.mEstimator.Huber.Create(math.sqrt(CHI2_3))
        iso = gtsam.noiseModel.Isotropic.Sigma
        self.n2 = [gtsam.noiseModel.Robust.Create(h2, iso(2, SCALE_FACTOR ** o)) for o in range(8)]
        self.n3 = [gtsam.noiseModel.Robust.Create(h3, iso(3, SCALE_FACTOR ** o)) for o in range(8)]
        self.pose_key: dict = {}
        self.mark_key: dict = {}
        self.n_obs = 0

    def pose(self, mk) -> int:
        k = self.pose_key.get(id(mk))
        if k is None:
            k = self.g.symbol("x", len(self.pose_key))
            self.pose_key[id(mk)] = k
            self.values.insert(k, self.g.Pose3(mk.T))
        return k

    def mark(self, key, P: np.ndarray) -> int:
        k = self.mark_key.get(key)
        if k is None:
            k = self.g.symbol("l", len(self.mark_key))
            self.mark_key[key] = k
            self.values.insert(k, np.asarray(P, np.float64))
        return k

    def observe(self, mk, f: int, lk: int, stereo: bool) -> None:
        u, v = (float(x) for x in mk.kf.keypoints[f])
        o = int(mk.kf.octaves[f]) % 8
        xr = float(mk.kf.right_x[f])
        if stereo and math.isfinite(xr):
            self.graph.add(self.g.GenericStereoFactor3D(self.g.StereoPoint2(u, xr, v), self.n3[o], self.pose(mk),
                                                        lk, self.cal_s))
        else:
            self.graph.add(self.g.GenericProjectionFactorCal3_S2(np.array([u, v]), self.n2[o], self.pose(mk), lk,
                                                                 self.cal))
        self.n_obs += 1

    def hold(self, mk) -> None:
        sig = self.g.noiseModel.Isotropic.Sigma(6, 1e-6)
        self.graph.add(self.g.PriorFactorPose3(self.pose(mk), self.g.Pose3(mk.T), sig))


def local_bundle_adjust(window: list, calib, far_m: float, far_bearing_only: bool = True,
                        iterations: int = 5) -> BAResult | None:
    """Optimise the window's keyframe poses (``mk.T``, the oldest held) and the points they observe
    (``mk.P_odom``) in place; see the module docstring. None when there is nothing to optimise."""
    if len(window) < 2:
        return None
    marks, obs = _landmarks(window)
    if not obs:
        return None
    G = _Graph(calib)
    in_win = {id(mk) for mk in window}
    held = [window[0]]
    for key, (owner, j) in marks.items():
        stereo = not (far_bearing_only and owner.Z[j] >= far_m)
        lk = G.mark(key, owner.P_odom[j])
        G.observe(owner, int(owner.feat[j]), lk, stereo)
        if id(owner) not in in_win and all(h is not owner for h in held):
            held.append(owner)
    for mk, key, f in obs:
        owner = marks[key][0]
        G.observe(mk, f, G.mark_key[key], not (far_bearing_only and owner.Z[marks[key][1]] >= far_m))
    for mk in held:
        G.hold(mk)
    gtsam = G.g
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(iterations)
    before = G.graph.error(G.values)
    try:
        res = gtsam.LevenbergMarquardtOptimizer(G.graph, G.values, params).optimize()
    except RuntimeError:  # an indeterminate system: keep the estimates
        return None
    _write_back(window, held, marks, G, res)
    return BAResult(len(G.pose_key), len(marks), G.n_obs, float(before), float(G.graph.error(res)))


def _write_back(window: list, held: list, marks: dict, G: _Graph, res) -> None:
    """The refined poses into ``mk.T``; each moved keyframe's points moved with it, then the landmarks'
    refined positions into their owners' ``P_odom``."""
    held_ids = {id(h) for h in held}
    for mk in window:
        if id(mk) in held_ids or id(mk) not in G.pose_key:
            continue
        T_new = res.atPose3(G.pose_key[id(mk)]).matrix()
        D = T_new @ np.linalg.inv(mk.T)
        mk.P_odom = mk.P_odom @ D[:3, :3].T + D[:3, 3]
        mk.T = T_new
    for key, (owner, j) in marks.items():
        owner.P_odom[j] = res.atPoint3(G.mark_key[key])
