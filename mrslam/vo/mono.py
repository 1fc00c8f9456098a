"""Monocular visual odometry: two-view initialisation, PnP tracking against a local map of triangulated
points, keyframes, triangulation of new points, windowed bundle adjustment (GTSAM), a new segment on loss.

* Initialisation: ORB matches between a reference frame and each new frame until the parallax suffices;
  an essential matrix and a homography are both fitted (RANSAC) and scored as ORB-SLAM does (symmetric
  transfer / epipolar errors under a chi-square gate); the homography is taken when R_H = S_H / (S_H + S_E)
  > 0.45 (planar or low-parallax scenes), else the essential matrix. The pose is recovered, the inliers
  triangulated and the map scaled so that the median depth of the first keyframe is 1 (the segment's scale
  is unknown: all of its points and poses share one arbitrary unit).
* Tracking: the local map (points seen by the last keyframes) projected with a constant-velocity prediction
  and matched by descriptor within a radius; PnP RANSAC + LM refinement; a fallback against the newest
  keyframe's points by descriptor alone.
* Keyframes: when the tracked share of the reference keyframe's points drops, after a number of frames, or
  a rotation. New points are triangulated between the new keyframe and the two previous ones (descriptor
  matches of unassociated features that satisfy the epipolar constraint, over 0.5 deg of parallax, positive
  depth, small reprojection error).
* Windowed BA: the last ``window`` keyframes' poses and every point they see (GTSAM projection factors,
  Huber loss, Levenberg-Marquardt); keyframes before the window that see those points are held fixed, so
  the gauge and the scale stay put; until then (a segment's start) only its first keyframe and the distance
  to its second are held (RangeFactorPose3), so the two-view initialisation is refined like the rest.
  Observations with large errors are dropped afterwards.
* A keyframe is handed out (hooks, ``keyframes``) when it leaves the window, refined; :meth:`finish` hands
  out the rest. Its ``points_cam`` are its map points in its camera frame (NaN where none), in the
  segment's unit; ``extra["mono"]`` marks it.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from mrslam.config import VOConfig
from mrslam.vo.features import detect_orb
from mrslam.vo.keyframe import Keyframe
from mrslam.vo.stereo import keypoint_arrays
from mrslam.vo.tracker import FrameResult, KeyframeHook, TimedVO, VOStats, _image_std, match_by_projection, pnp_pose
from place_recognition.verification import MONO_DEPTH_SIGMA_REL, SCALE_FACTOR, match_descriptors

CHI2_1, CHI2_2 = 3.841, 5.991


def _rot_deg(R: np.ndarray) -> float:
    return math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(R) - 1) / 2))))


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


@dataclass
class _KF:
    index: int
    frame: int
    t: float
    T: np.ndarray  # T_odom_cam
    kp: np.ndarray
    octv: np.ndarray
    desc: np.ndarray
    pid: np.ndarray  # (N,) map point id of each feature, -1 none
    emitted: bool = False
    segment: int = 0


@dataclass
class _Map:
    """Map points: position (odometry frame), descriptor, octave, and observations (keyframe, feature)."""

    P: list = field(default_factory=list)
    D: list = field(default_factory=list)
    O: list = field(default_factory=list)
    obs: list = field(default_factory=list)
    alive: list = field(default_factory=list)

    def add(self, X: np.ndarray, d: np.ndarray, o: int, obs: list[tuple[int, int]]) -> int:
        self.P.append(np.asarray(X, np.float64))
        self.D.append(d)
        self.O.append(int(o))
        self.obs.append(list(obs))
        self.alive.append(True)
        return len(self.P) - 1


class MonoVO(TimedVO):
    """Monocular VO over :class:`mrslam.io.common.StereoFrame`-like frames (only ``left`` is used)."""

    def __init__(self, K: np.ndarray, width: int, height: int, cfg: VOConfig | None = None, robot: int = 0,
                 on_keyframe: KeyframeHook | None = None, window: int = 5, local_keyframes: int = 5,
                 min_inliers: int = 40, max_kf_gap: int = 8, ba_iterations: int = 6,
                 new_point_parallax_deg: float = 0.5):
        self.K = np.asarray(K, np.float64)
        self.width, self.height = width, height
        self.cfg, self.robot = cfg or VOConfig(), robot
        self.hooks: list[KeyframeHook] = [on_keyframe] if on_keyframe else []
        self.window, self.local_n, self.min_inliers = window, local_keyframes, min_inliers
        self.max_kf_gap, self.ba_iterations = max_kf_gap, ba_iterations
        # new points need this much parallax (the initialisation 1 deg): in sharp turns a stricter gate starves
        # the tracking of points (measured on real KITTI 00: docs/results.md, "Figures moved out of code comments")
        self.new_point_parallax_deg = new_point_parallax_deg
        self.kfs: list[_KF] = []
        self.keyframes: list[Keyframe] = []  # handed out (refined)
        self.map = _Map()
        self.segment, self.seg_start = 0, 0
        self.stats = VOStats()
        self.T_last = self.T_prev = None
        self.init_ref = None  # (frame, t, kp, octv, desc) while initialising
        self.pending: list = []  # frames between the initialisation's two views
        self.since_kf = 0
        self.ref_tracked0: int | None = None
        self.track: list[tuple[int, int, np.ndarray]] = []  # (frame, keyframe position in kfs, T_kf_cam)
        self.pose_at_loss = np.eye(4)
        self.t_ba = 0.0

    # ------------------------------------------------------------------ helpers
    def _features(self, img):
        kps, desc = detect_orb(img, self.cfg.n_features, fast_threshold=self.cfg.fast_threshold)
        kp, octv = keypoint_arrays(kps)
        return kp, octv, (desc if desc is not None else np.zeros((0, 32), np.uint8))

    def _alive_of(self, kfs: list[_KF]) -> np.ndarray:
        """The alive map points these keyframes observe, sorted."""
        ids = np.unique(np.concatenate([k.pid[k.pid >= 0] for k in kfs] or [np.zeros(0, np.int64)]))
        alive = self.map.alive
        return ids[np.fromiter((alive[i] for i in ids.tolist()), bool, len(ids))].astype(np.int64)

    def _local_points(self) -> np.ndarray:
        return self._alive_of(self.kfs[-self.local_n:])

    def _match_projected(self, ids, kp, octv, desc, T_pred, radius=10.0):
        if len(ids) == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        mi, fi = match_by_projection(np.array([self.map.P[i] for i in ids]), np.array([self.map.D[i] for i in ids]),
                                     np.array([self.map.O[i] for i in ids]), T_pred, self.K, self.width, self.height,
                                     kp, octv, desc, radius, max_hamming=64, min_depth=0.0)
        return ids[mi], fi

    def _pnp(self, pids, kp, octv, fi, T_guess):
        if len(pids) < 6:
            return None, np.zeros(0, np.int64)
        return pnp_pose(np.array([self.map.P[i] for i in pids]), kp[fi], octv[fi], self.K, T_guess, iterations=150,
                        reprojection_px=2.5)

    # ------------------------------------------------------------------ keyframes and the map
    def _insert_kf(self, frame, T, kp, octv, desc, pids, fi) -> _KF:
        """A keyframe of this segment at ``frame`` observing map points ``pids`` with its features ``fi``."""
        pid = np.full(len(kp), -1, np.int64)
        pid[fi] = pids
        k = self._new_kf(frame.index, frame.t, T, kp, octv, desc, pid)
        k.segment = self.segment
        for p, f in zip(pids.tolist(), fi.tolist(), strict=True):
            self.map.obs[p].append((k.index, f))
        return k

    def _new_kf(self, frame, t, T, kp, octv, desc, pid) -> _KF:
        k = _KF(len(self.kfs), frame, t, T.copy(), kp, octv, desc, pid)
        self.kfs.append(k)
        self.stats.keyframes += 1
        self.since_kf = 0
        self.ref_tracked0 = None
        return k

    def _triangulate_new(self, k: _KF) -> int:
        """New points between keyframe k and its two predecessors (unassociated features)."""
        added = 0
        for prev in [p for p in self.kfs[-3:-1] if p.segment == k.segment][::-1]:
            fa = np.flatnonzero(prev.pid < 0)
            fb = np.flatnonzero(k.pid < 0)
            if len(fa) < 8 or len(fb) < 8:
                continue
            m = match_descriptors(prev.desc[fa], k.desc[fb], 0.75, 50)
            if len(m) < 8:
                continue
            ia, ib = fa[m[:, 0]], fb[m[:, 1]]
            pa, pb = prev.kp[ia].astype(np.float64), k.kp[ib].astype(np.float64)
            # epipolar constraint from the known poses
            T_ab = np.linalg.inv(prev.T) @ k.T
            R, tt = T_ab[:3, :3].T, -T_ab[:3, :3].T @ T_ab[:3, 3]  # X_b = R X_a + tt
            tx = np.array([[0, -tt[2], tt[1]], [tt[2], 0, -tt[0]], [-tt[1], tt[0], 0]])
            Ki = np.linalg.inv(self.K)
            F = Ki.T @ tx @ R @ Ki
            _s, ok = _score_f(F, pa, pb, 1.5)
            X, good = triangulate(self.K, prev.T, k.T, pa, pb, self.new_point_parallax_deg)
            good &= ok
            for j in np.flatnonzero(good):
                if prev.pid[ia[j]] >= 0 or k.pid[ib[j]] >= 0:
                    continue
                i = self.map.add(X[j], k.desc[ib[j]], int(k.octv[ib[j]]), [(prev.index, int(ia[j])),
                                                                            (k.index, int(ib[j]))])
                prev.pid[ia[j]] = i
                k.pid[ib[j]] = i
                added += 1
        return added

    def _bundle_adjust(self) -> None:
        """Windowed BA (see the module docstring)."""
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
        if not used_kf and not fixed:
            return
        # the gauge: keyframes outside the window fixed; at the segment's start, its first keyframe and its distance
        # to the second (a monocular map's 7 degrees of freedom: the second's rotation and direction stay free, so
        # the two-view initialisation's errors are refined away instead of frozen into the segment)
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
        self._cull(pts)
        self.t_ba += time.perf_counter() - t0

    def _cull(self, pts) -> None:
        """Drop observations over the gate after BA; points left with fewer than two die. Every observation is
        projected at once, each keyframe's inverse pose computed once."""
        pts = [int(p) for p in pts]
        counts = np.array([len(self.map.obs[p]) for p in pts])
        flat = [o for p in pts for o in self.map.obs[p]]
        if not flat:
            return
        ki, fi = np.array(flat, np.int64).reshape(-1, 2).T
        P = np.array([self.map.P[p] for p in pts])[np.repeat(np.arange(len(pts)), counts)]
        uks, inv = np.unique(ki, return_inverse=True)
        Tcw = np.linalg.inv(np.array([self.kfs[k].T for k in uks]))[inv]  # (M, 4, 4)
        Pc = np.einsum("mij,mj->mi", Tcw[:, :3, :3], P) + Tcw[:, :3, 3]
        kp = np.array([self.kfs[k].kp[f] for k, f in flat], np.float64).reshape(-1, 2)
        octv = np.array([self.kfs[k].octv[f] for k, f in flat], np.int64)
        z = Pc[:, 2]
        uv = (Pc @ self.K.T)[:, :2] / np.where(z > 0, z, 1.0)[:, None]
        e2 = ((uv - kp) ** 2).sum(axis=1) / SCALE_FACTOR ** (2 * octv)
        good = (z > 0) & (e2 < CHI2_2 * 2)
        for k, f in zip(ki[~good].tolist(), fi[~good].tolist(), strict=True):
            self.kfs[k].pid[f] = -1
        start = 0
        for p, c in zip(pts, counts.tolist(), strict=True):
            keep = [o for o, g in zip(flat[start:start + c], good[start:start + c].tolist(), strict=True) if g]
            start += c
            self.map.obs[p] = keep
            if len(keep) < 2:
                self.map.alive[p] = False
                for k, f in keep:
                    self.kfs[k].pid[f] = -1

    def _emit(self, k: _KF) -> None:
        if k.emitted:
            return
        k.emitted = True
        pts = np.full((len(k.kp), 3), np.nan, np.float32)
        has = k.pid >= 0
        if has.any():
            P = np.array([self.map.P[i] for i in k.pid[has]])
            Tcw = np.linalg.inv(k.T)
            pts[has] = (P @ Tcw[:3, :3].T + Tcw[:3, 3]).astype(np.float32)
        bad = has & ~(pts[:, 2] > 0)
        pts[bad] = np.nan
        sig = np.where(np.isfinite(pts[:, 2]), MONO_DEPTH_SIGMA_REL * pts[:, 2], np.nan).astype(np.float32)
        kf = Keyframe(self.robot, len(self.keyframes), k.frame, k.t, k.T.copy(), k.kp, k.octv, k.desc, pts, sig,
                      np.full(len(k.kp), np.nan, np.float32), self.segment_of(k), extra={"mono": np.bool_(True)})
        for h in self.hooks:
            h(kf)
        self.keyframes.append(kf)

    def segment_of(self, k: _KF) -> int:
        return k.segment

    def _emit_old(self) -> None:
        for k in self.kfs[:-self.window]:
            self._emit(k)

    def finish(self) -> None:
        """Hand out every keyframe not yet handed out (call after the last frame)."""
        for k in self.kfs:
            self._emit(k)

    # ------------------------------------------------------------------ per frame
    def _lose(self, frame, msg: str) -> FrameResult:
        if self.T_last is not None:
            self.pose_at_loss = self.T_last.copy()
            self.stats.lost += 1
            for k in self.kfs:
                self._emit(k)  # the segment ends: its keyframes are final
        self.T_last = self.T_prev = None
        self.init_ref = None
        return FrameResult(frame.index, frame.t, None, "lost", 0, self.segment, msg)

    def _initialise(self, frame, kp, octv, desc) -> FrameResult:
        if self.init_ref is None or len(self.init_ref[2]) < 100:
            self.init_ref = (frame.index, frame.t, kp, octv, desc)
            self.pending = []
            return FrameResult(frame.index, frame.t, None, "initialising", 0, self.segment)
        f0, t0, kp0, o0, d0 = self.init_ref
        m = match_descriptors(d0, desc, 0.8, 64)
        if len(m) < 100:
            self.init_ref = (frame.index, frame.t, kp, octv, desc)
            return FrameResult(frame.index, frame.t, None, "initialising", 0, self.segment,
                               f"frame {frame.index}: {len(m)} matches to initialise from; new reference")
        pa, pb = kp0[m[:, 0]].astype(np.float64), kp[m[:, 1]].astype(np.float64)
        if np.median(np.linalg.norm(pa - pb, axis=1)) < 8.0:  # not enough parallax yet
            self.pending.append((frame.index, kp, octv, desc))
            return FrameResult(frame.index, frame.t, None, "initialising", 0, self.segment)
        tv = two_view(self.K, pa, pb)
        if tv is None:
            self.pending.append((frame.index, kp, octv, desc))
            return FrameResult(frame.index, frame.t, None, "initialising", 0, self.segment)
        T_ab, model, good = tv
        base = self.pose_at_loss if self.kfs else np.eye(4)
        starting_new = bool(self.kfs)
        if starting_new:
            self.segment += 1
            self.stats.segments = self.segment
        X, _g = triangulate(self.K, np.eye(4), T_ab, pa, pb)
        depth = np.median(X[good, 2])
        s = 1.0 / depth if depth > 0 else 1.0  # the first keyframe's median depth is the segment's unit
        T_ab = T_ab.copy()
        T_ab[:3, 3] *= s
        X = X * s
        Ta, Tb = base.copy(), base @ T_ab
        Xw = X @ base[:3, :3].T + base[:3, 3]
        self.seg_start = len(self.kfs)
        ka = self._new_kf(f0, t0, Ta, kp0, o0, d0, np.full(len(kp0), -1, np.int64))
        kb = self._new_kf(frame.index, frame.t, Tb, kp, octv, desc, np.full(len(kp), -1, np.int64))
        ka.segment = kb.segment = self.segment
        for j in np.flatnonzero(good):
            i = self.map.add(Xw[j], desc[m[j, 1]], int(octv[m[j, 1]]), [(ka.index, int(m[j, 0])),
                                                                       (kb.index, int(m[j, 1]))])
            ka.pid[m[j, 0]] = i
            kb.pid[m[j, 1]] = i
        self.track.append((f0, ka.index, np.eye(4)))
        self._backfill(ka)
        self.track.append((frame.index, kb.index, np.eye(4)))
        self.T_prev, self.T_last = Ta, Tb
        self.init_ref = None
        self.stats.events.append({"frame": frame.index, "status": "initialised", "message": (
            f"initialised from frames {f0}-{frame.index} ({model}, {int(good.sum())} points)")})
        msg = (f"frame {frame.index}: new map segment {self.segment} (tracking was lost; its frame and scale are "
               "unknown relative to the previous segment)") if starting_new else ""
        return FrameResult(frame.index, frame.t, Tb.copy(), "new_segment" if starting_new else "keyframe",
                           int(good.sum()), self.segment, msg)

    def _relocalise(self, frame, kp, octv, desc) -> FrameResult | None:
        """After a loss, before a new segment: the frame matched by descriptor to the map points of each of
        the segment's last keyframes (newest first), PnP RANSAC; the first with ``relocalise_min_inliers``
        inliers wins, the frame becomes a keyframe of the same segment (same unit) and tracking goes on.
        None when none does (the initialisation of a new segment goes on)."""
        need = self.cfg.relocalise_min_inliers
        cands = [k for k in self.kfs if k.segment == self.segment][-self.cfg.relocalise_keyframes:]
        for ref in cands[::-1]:
            has = np.flatnonzero(ref.pid >= 0)
            has = has[np.array([self.map.alive[int(i)] for i in ref.pid[has]], bool)] if len(has) else has
            if len(has) < need:
                continue
            m = match_descriptors(ref.desc[has], desc, 0.8, 64)
            if len(m) < need:
                continue
            pids, fi = ref.pid[has[m[:, 0]]], m[:, 1]
            T, inl = self._pnp(pids, kp, octv, fi, ref.T)
            if T is None or len(inl) < need:
                continue
            # refined as tracking does: the local map around that keyframe projected with that pose
            ids = self._local_points_around(ref)
            p2, f2 = self._match_projected(ids, kp, octv, desc, T)
            T2, inl2 = self._pnp(p2, kp, octv, f2, T) if len(p2) >= need else (None, [])
            if T2 is not None and len(inl2) >= len(inl):
                T, pids, fi, inl = T2, p2, f2, inl2
            pids, fi = pids[inl], fi[inl]
            self.init_ref, self.pending = None, []
            self.T_prev, self.T_last = None, T.copy()
            k = self._insert_kf(frame, T, kp, octv, desc, pids, fi)
            self.track.append((frame.index, k.index, np.eye(4)))
            self.stats.relocalisations += 1
            return FrameResult(frame.index, frame.t, T.copy(), "keyframe", len(inl), self.segment,
                               f"frame {frame.index}: relocalised on keyframe {ref.index} (frame {ref.frame}, "
                               f"{len(inl)} PnP inliers); segment {self.segment} goes on", relocalised=True)
        return None

    def _local_points_around(self, ref: _KF) -> np.ndarray:
        """The alive map points seen by ``ref`` and the keyframes just before it in its segment."""
        return self._alive_of([k for k in self.kfs[:ref.index + 1] if k.segment == ref.segment][-self.local_n:])

    def _backfill(self, ka: _KF) -> None:
        """The frames seen between the two initialisation views, localised on the new map by PnP."""
        ids = np.flatnonzero(np.array(self.map.alive))
        D = np.array([self.map.D[i] for i in ids]) if len(ids) else np.zeros((0, 32), np.uint8)
        for f, kp, octv, desc in self.pending:
            m = match_descriptors(D, desc, 0.8, 64)
            T, inl = self._pnp(ids[m[:, 0]], kp, octv, m[:, 1], ka.T) if len(m) >= 6 else (None, [])
            if T is not None and len(inl) >= self.min_inliers // 2:
                self.track.append((f, ka.index, np.linalg.inv(ka.T) @ T))
        self.pending = []

    def _process(self, frame) -> FrameResult:
        img = frame.left
        if img is None or _image_std(img) < 2.0:
            return self._lose(frame, f"frame {frame.index}: blank image (no texture), tracking lost")
        kp, octv, desc = self._features(img)
        if len(kp) < 100:
            return self._lose(frame, f"frame {frame.index}: {len(kp)} features; tracking lost")
        if self.T_last is None:
            if self.kfs and self.cfg.relocalise_keyframes > 0:
                res = self._relocalise(frame, kp, octv, desc)
                if res is not None:
                    return res
            return self._initialise(frame, kp, octv, desc)
        vel = np.eye(4) if self.T_prev is None else np.linalg.inv(self.T_prev) @ self.T_last
        T_pred = self.T_last @ vel
        ids = self._local_points()
        pids, fi = self._match_projected(ids, kp, octv, desc, T_pred)
        T, inl = self._pnp(pids, kp, octv, fi, T_pred) if len(pids) >= self.min_inliers else (None, [])
        if T is None or len(inl) < self.min_inliers:  # relocalise: the whole local map by descriptor alone
            if len(ids):
                D = np.array([self.map.D[i] for i in ids])
                m = match_descriptors(D, desc, 0.8, 64)
                pids, fi = ids[m[:, 0]], m[:, 1]
                T, inl = self._pnp(pids, kp, octv, fi, self.T_last)
        if T is None or len(inl) < self.min_inliers:
            return self._lose(frame, f"frame {frame.index}: {len(inl)} PnP inliers (< {self.min_inliers}); "
                                     "tracking lost")
        pids, fi = pids[inl], fi[inl]
        step = np.linalg.inv(self.T_last) @ T
        if _rot_deg(step[:3, :3]) > 20.0:
            return self._lose(frame, f"frame {frame.index}: implausible rotation ({_rot_deg(step[:3, :3]):.1f} deg);"
                                     " tracking lost")
        self.T_prev, self.T_last = self.T_last, T
        self.since_kf += 1
        ref = self.kfs[-1]
        tracked = int(np.isin(pids, ref.pid[ref.pid >= 0]).sum())
        if self.ref_tracked0 is None:
            self.ref_tracked0 = max(tracked, 1)
        rel = np.linalg.inv(ref.T) @ T
        need = (tracked < self.cfg.keyframe_min_tracked_ratio * self.ref_tracked0 or self.since_kf >= self.max_kf_gap
                or _rot_deg(rel[:3, :3]) > self.cfg.keyframe_max_rotation_deg or len(inl) < 2 * self.min_inliers)
        if not need:
            self.track.append((frame.index, ref.index, rel))
            return FrameResult(frame.index, frame.t, T.copy(), "ok", len(inl), self.segment)
        k = self._insert_kf(frame, T, kp, octv, desc, pids, fi)
        self._triangulate_new(k)
        self._bundle_adjust()
        self.T_last = k.T.copy()
        self._emit_old()
        self.track.append((frame.index, k.index, np.eye(4)))
        return FrameResult(frame.index, frame.t, k.T.copy(), "keyframe", len(inl), self.segment)

    def trajectory(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every tracked frame on its keyframe's final pose: (frames, T_odom_cam (N,4,4), segments)."""
        fr = np.array([f for f, _k, _T in self.track], np.int64)
        P = np.array([self.kfs[k].T @ T for _f, k, T in self.track]).reshape(-1, 4, 4)
        seg = np.array([self.segment_of(self.kfs[k]) for _f, k, _T in self.track], np.int64)
        return fr, P, seg
