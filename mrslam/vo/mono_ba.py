"""Monocular VO's windowed bundle adjustment (GTSAM; see ``mrslam.vo.mono``'s docstring): the last
``window`` keyframes' poses and every point they see, projection factors with a Huber loss, Levenberg-Marquardt;
keyframes before the window (or handed out) that see those points are constant cameras, so the gauge and the
scale stay put; at a segment's start its first keyframe and its distance to the second are held. Observations
over the gate are dropped afterwards (``cull``). The functions take the ``MonoVO`` whose map they refine."""

from __future__ import annotations

import math
import time

import numpy as np

from mrslam.vo.mono_init import CHI2_2
from place_recognition.verification import SCALE_FACTOR


def bundle_adjust(self) -> None:
    """Windowed BA of the monocular VO ``self`` (the module docstring)."""
    import gtsam
    from gtsam.symbol_shorthand import L, X

    t0 = time.perf_counter()
    seg = [k for k in self.kfs if k.index >= self.seg_start]
    win = seg[-self.window:]
    if len(seg) < 3:
        return
    win_ids = {k.index for k in win}
    pts = set()
    for k in win:
        pts.update(int(i) for i in k.pid[k.pid >= 0] if self.map.alive[int(i)])
    graph, values, used_kf, fixed = _observations(self, gtsam, win_ids, pts)
    if not used_kf and not fixed:
        return
    fixed = _gauge(self, gtsam, graph, values, seg, used_kf, fixed)
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(self.ba_iterations)
    try:
        res = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    except RuntimeError:  # an indeterminate system (a point seen along one ray): keep the estimates
        return
    for ki in used_kf:
        if ki not in fixed:
            self.kfs[ki].T = res.atPose3(X(ki)).matrix()
    for pi in pts:
        if res.exists(L(pi)):
            self.map.P[pi] = np.asarray(res.atPoint3(L(pi)))
    cull(self, pts)
    self.t_ba += time.perf_counter() - t0


def _observations(self, gtsam, win_ids: set, pts: set):
    """The projection factors of the points ``pts`` (those seen at least twice in the segment): (graph,
    values with the points, the window's keyframes used, the keyframes held fixed)."""
    from gtsam.symbol_shorthand import L, X

    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    cal = gtsam.Cal3_S2(self.K[0, 0], self.K[1, 1], 0.0, self.K[0, 2], self.K[1, 2])
    huber = gtsam.noiseModel.mEstimator.Huber.Create(math.sqrt(CHI2_2))
    noises = {o: gtsam.noiseModel.Robust.Create(huber, gtsam.noiseModel.Isotropic.Sigma(2, SCALE_FACTOR ** o))
              for o in range(8)}
    used_kf = set()
    fixed = set()
    cameras: dict = {}
    kp64: dict = {}  # per keyframe: its keypoints as float64 and its octaves' noise models
    for pi in pts:
        obs = [(ki, fi) for ki, fi in self.map.obs[pi] if self.kfs[ki].index >= self.seg_start]
        if len(obs) < 2:
            continue
        values.insert(L(pi), np.asarray(self.map.P[pi], np.float64))
        for ki, fi in obs:
            k = self.kfs[ki]
            if ki not in kp64:
                kp64[ki] = (k.kp.astype(np.float64), [noises[o % 8] for o in k.octv.tolist()])
            uv, noise = kp64[ki][0][fi], kp64[ki][1][fi]
            if ki not in win_ids or k.emitted:  # handed out (before a loss it relocalised from): final
                # a fixed keyframe is a constant camera, not a variable held by an equality constraint
                # (the same problem; a constrained factor makes GTSAM eliminate with QR, several times slower)
                fixed.add(ki)
                if ki not in cameras:
                    cameras[ki] = gtsam.PinholeCameraCal3_S2(gtsam.Pose3(k.T), cal)
                graph.add(gtsam.TriangulationFactorCal3_S2(cameras[ki], uv, noise, L(pi)))
            else:
                graph.add(gtsam.GenericProjectionFactorCal3_S2(uv, noise, X(ki), L(pi), cal))
                used_kf.add(ki)
    return graph, values, used_kf, fixed


def _gauge(self, gtsam, graph, values, seg: list, used_kf: set, fixed: set) -> set:
    """The window's poses into ``values``; the gauge: keyframes outside the window fixed; at the segment's
    start, its first keyframe and its distance to the second (a monocular map's 7 degrees of freedom: the
    second's rotation and direction stay free, so the two-view initialisation's errors are refined away
    instead of frozen into the segment). Returns the fixed keyframes."""
    from gtsam.symbol_shorthand import X

    if not fixed:
        a, b = seg[0].index, seg[1].index
        fixed = {a}
        used_kf.update((a, b))
        graph.add(gtsam.RangeFactorPose3(X(a), X(b), float(np.linalg.norm(self.kfs[b].T[:3, 3]
                                                                           - self.kfs[a].T[:3, 3])),
                                         gtsam.noiseModel.Isotropic.Sigma(1, 1e-4)))
    for ki in used_kf:
        values.insert(X(ki), gtsam.Pose3(self.kfs[ki].T))
        if ki in fixed:
            graph.add(gtsam.NonlinearEqualityPose3(X(ki), gtsam.Pose3(self.kfs[ki].T)))
    return fixed


def cull(self, pts) -> None:
    """Drop observations over the gate after BA; points left with fewer than two die. Every observation is
    projected at once, each keyframe's inverse pose computed once, each keyframe's keypoints gathered at once;
    only the points that lose an observation are rewritten."""
    pts = [int(p) for p in pts]
    obs = self.map.obs
    counts = np.fromiter(map(len, (obs[p] for p in pts)), np.int64, len(pts))
    flat = [o for p in pts for o in obs[p]]
    if not flat:
        return
    ki, fi = np.array(flat, np.int64).reshape(-1, 2).T
    owner = np.repeat(np.arange(len(pts)), counts)
    P = np.array([self.map.P[p] for p in pts])[owner]
    uks, inv = np.unique(ki, return_inverse=True)
    Tcw = np.linalg.inv(np.array([self.kfs[k].T for k in uks]))[inv]  # (M, 4, 4)
    Pc = np.einsum("mij,mj->mi", Tcw[:, :3, :3], P) + Tcw[:, :3, 3]
    kp = np.empty((len(flat), 2), np.float64)
    octv = np.empty(len(flat), np.int64)
    for j, k in enumerate(uks.tolist()):
        sel = np.flatnonzero(inv == j)
        kp[sel] = self.kfs[k].kp[fi[sel]]
        octv[sel] = self.kfs[k].octv[fi[sel]]
    z = Pc[:, 2]
    uv = (Pc @ self.K.T)[:, :2] / np.where(z > 0, z, 1.0)[:, None]
    e2 = ((uv - kp) ** 2).sum(axis=1) / SCALE_FACTOR ** (2 * octv)
    good = (z > 0) & (e2 < CHI2_2 * 2)
    for k, f in zip(ki[~good].tolist(), fi[~good].tolist(), strict=True):
        self.kfs[k].pid[f] = -1
    n_good = np.bincount(owner, weights=good, minlength=len(pts))
    starts = np.r_[0, np.cumsum(counts)[:-1]]
    # a point keeps its list when every observation passed and it has two; the others are rewritten
    for i in np.flatnonzero((n_good < counts) | (n_good < 2)).tolist():
        p, s, c = pts[i], int(starts[i]), int(counts[i])
        keep = [o for o, g in zip(flat[s:s + c], good[s:s + c].tolist(), strict=True) if g]
        obs[p] = keep
        if len(keep) < 2:
            self.map.alive[p] = False
            for k, f in keep:
                self.kfs[k].pid[f] = -1
