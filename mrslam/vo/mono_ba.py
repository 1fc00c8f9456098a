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
    from gtsam.symbol_shorthand import X

    t0 = time.perf_counter()
    seg = [k for k in self.kfs if k.index >= self.seg_start]
    win = seg[-self.window:]
    if len(seg) < 3:
        return
    win_ids = {k.index for k in win}
    ids = np.unique(np.concatenate([k.pid[k.pid >= 0] for k in win]))
    pts = ids[self.map.alive[ids]].tolist()
    graph, values, used_kf, fixed, in_ba, flat, lens = _observations(self, gtsam, win_ids, pts)
    if not used_kf and not fixed:
        return
    fixed = _gauge(self, gtsam, graph, values, seg, used_kf, fixed)
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(self.ba_iterations)
    params.setRelativeErrorTol(self.ba_min_decrease)  # (an early stop: MonoVO.ba_min_decrease)
    # eliminated in the keys' own order, every point (its id) before every pose (X(k), above them): the points
    # first, then the window's few poses (a Schur complement; no COLAMD ordering to compute), sequentially; on
    # the windows of real KITTI 00 500-799 the same final errors to six digits as multifrontal COLAMD, in 16 %
    # less time
    params.setLinearSolverType("SEQUENTIAL_CHOLESKY")
    params.setOrdering(gtsam.Ordering.NaturalNonlinearFactorGraph(graph))
    try:
        res = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    except RuntimeError:  # an indeterminate system (a point seen along one ray): keep the estimates
        return
    for ki in used_kf:
        if ki not in fixed:
            self.kfs[ki].T = res.atPose3(X(ki)).matrix()
    if len(in_ba):  # the points' keys are their ids, below every pose key: extractPoint3 lists them in id order
        self.map.P[in_ba] = gtsam.utilities.extractPoint3(res)
    cull(self, pts, flat, lens)
    self.t_ba += time.perf_counter() - t0


def _observations(self, gtsam, win_ids: set, pts: list):
    """The projection factors of the points ``pts`` (sorted ids; those seen at least twice in the segment):
    (graph, values with the points, the window's keyframes used, the keyframes held fixed, the points in the
    problem, every observation of ``pts`` as (keyframe, feature) rows and their number per point). A point's
    key is its id. The window's factors are inserted per keyframe and octave at once
    (gtsam.utilities.insertProjectionFactors: one call, not one per observation)."""
    from gtsam.symbol_shorthand import X

    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    cal = gtsam.Cal3_S2(self.K[0, 0], self.K[1, 1], 0.0, self.K[0, 2], self.K[1, 2])
    huber = gtsam.noiseModel.mEstimator.Huber.Create(math.sqrt(CHI2_2))
    noises = [gtsam.noiseModel.Robust.Create(huber, gtsam.noiseModel.Isotropic.Sigma(2, SCALE_FACTOR ** o))
              for o in range(8)]
    obs = self.map.obs
    used_kf, fixed = set(), set()
    lens = np.fromiter(map(len, map(obs.__getitem__, pts)), np.int64, len(pts))
    flat = np.array([o for p in pts for o in obs[p]], np.int64).reshape(-1, 2)
    owner = np.repeat(np.arange(len(pts)), lens)
    in_seg = flat[:, 0] >= self.seg_start  # (a keyframe's index is its place in kfs)
    enough = np.bincount(owner[in_seg], minlength=len(pts)) >= 2
    pts = np.asarray(pts, np.int64)
    in_ba = pts[enough]
    if len(in_ba) == 0:
        return graph, values, used_kf, fixed, in_ba, flat, lens
    for p, xyz in zip(in_ba.tolist(), np.take(self.map.P, in_ba, axis=0), strict=True):
        values.insert(p, xyz)
    sel = in_seg & enough[owner]
    ki, fi = flat[sel].T
    pid = pts[owner[sel]]
    for k in np.unique(ki).tolist():
        kf = self.kfs[k]
        sel = np.flatnonzero(ki == k)
        uv, octv, J = kf.kp[fi[sel]].astype(np.float64), kf.octv[fi[sel]] % 8, pid[sel]
        if k not in win_ids or kf.emitted:  # handed out (before a loss it relocalised from): final
            # a fixed keyframe is a constant camera, not a variable held by an equality constraint
            # (the same problem; a constrained factor makes GTSAM eliminate with QR, several times slower)
            fixed.add(k)
            camera = gtsam.PinholeCameraCal3_S2(gtsam.Pose3(kf.T), cal)
            for z, o, j in zip(uv, octv.tolist(), J.tolist(), strict=True):
                graph.add(gtsam.TriangulationFactorCal3_S2(camera, z, noises[o], j))
            continue
        used_kf.add(k)
        for o in np.unique(octv).tolist():
            s = octv == o
            gtsam.utilities.insertProjectionFactors(graph, X(k), J[s].astype(np.float64),
                                                    np.ascontiguousarray(uv[s].T), noises[o], cal)
    return graph, values, used_kf, fixed, in_ba, flat, lens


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


def cull(self, pts, flat: np.ndarray | None = None, counts: np.ndarray | None = None) -> None:
    """Drop observations over the gate after BA; points left with fewer than two die. Every observation is
    projected at once, each keyframe's inverse pose computed once, each keyframe's keypoints gathered at once;
    only the points that lose an observation are rewritten. ``flat``, ``counts``: the points' observations as
    (keyframe, feature) rows and their number per point, when the caller has them (``_observations``)."""
    pts = [int(p) for p in pts]
    obs = self.map.obs
    if flat is None or counts is None:
        counts = np.fromiter(map(len, (obs[p] for p in pts)), np.int64, len(pts))
        flat = np.array([o for p in pts for o in obs[p]], np.int64).reshape(-1, 2)
    if len(flat) == 0:
        return
    ki, fi = flat.T
    owner = np.repeat(np.arange(len(pts)), counts)
    P = np.take(self.map.P, np.take(np.array(pts, np.int64), owner), axis=0)
    uks, inv = np.unique(ki, return_inverse=True)
    Tcw = np.take(np.linalg.inv(np.array([self.kfs[k].T for k in uks])), inv, axis=0)  # (M, 4, 4)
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
        keep = [tuple(o) for o in flat[s:s + c][good[s:s + c]].tolist()]
        obs[p] = keep
        if len(keep) < 2:
            self.map.alive[p] = False
            for k, f in keep:
                self.kfs[k].pid[f] = -1
