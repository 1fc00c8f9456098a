"""Monocular visual odometry: two-view initialisation, PnP tracking against a local map of triangulated
points, keyframes, triangulation of new points, windowed bundle adjustment (GTSAM), a new segment on loss.

* Initialisation: ORB matches between a reference frame and each new frame until the parallax suffices;
  an essential matrix and a homography are both fitted (RANSAC) and scored as ORB-SLAM does (symmetric
  transfer / epipolar errors under a chi-square gate); the homography is taken when R_H = S_H / (S_H + S_E)
  > 0.45 (planar or low-parallax scenes), else the essential matrix. The pose is recovered, the inliers
  triangulated and the map scaled so that the median depth of the first keyframe is 1 (the segment's scale
  is unknown: all of its points and poses share one arbitrary unit).
* Tracking: the local map (points seen by the last keyframes) projected with a constant-velocity prediction
  and matched by descriptor within a radius; the pose refined from the prediction without RANSAC
  (``vo.track_from_prediction``, ``pose.guided_pose``), PnP RANSAC + LM refinement when that keeps too few or
  drops against the last frame (``vo.track_drop_ratio``) and on the first frame after an initialisation or a
  relocalisation; a fallback against the local map's points by descriptor alone.
* Keyframes: when the tracked share of the reference keyframe's points drops, after a number of frames, or
  a rotation. New points are triangulated between the new keyframe and the two previous ones (descriptor
  matches of unassociated features, mutual nearest under a ratio test, that satisfy the epipolar constraint,
  over 0.5 deg of parallax, positive depth, small reprojection error; the candidates near each feature's
  epipolar line found first, ``match_epipolar``, and only the survivors' distances to all, not all
  against all).
* Windowed BA: the last ``window`` keyframes' poses and every point they see (GTSAM projection factors,
  Huber loss, Levenberg-Marquardt, stopped once an iteration gains under ``ba_min_decrease``); keyframes
  before the window that see those points are held fixed, so the gauge and the scale stay put; until then (a
  segment's start) only its first keyframe and the distance to its second are held (RangeFactorPose3), so the
  two-view initialisation is refined like the rest.
  Observations with large errors are dropped afterwards.
* A keyframe is handed out (hooks, ``keyframes``) when it leaves the window, refined; :meth:`finish` hands
  out the rest. Its ``points_cam`` are its map points in its camera frame (NaN where none), in the
  segment's unit; ``extra["mono"]`` marks it.
"""


from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mrslam.config import VOConfig
from mrslam.vo.features import detect_orb
from mrslam.vo.keyframe import Keyframe
from mrslam.vo.mono_ba import bundle_adjust
from mrslam.vo.mono_init import (
    CHI2_1,
    CHI2_2,
    _score_f,
    _score_h,
    epipolar_geometry,
    match_epipolar,
    nearest_of_all,
    refine_relative_pose,
    triangulate,
    two_view,
)
from mrslam.vo.pose import pose_from_prediction, predict_motion
from mrslam.vo.projection import match_by_projection
from mrslam.vo.stereo import keypoint_arrays
from mrslam.vo.tracker import (
    FrameResult,
    KeyframeHook,
    TimedVO,
    VOStats,
    _image_std,
    motion_frames,
    pnp_pose,
    step_frames,
)
from place_recognition.verification import MONO_DEPTH_SIGMA_REL, match_descriptors

__all__ = ["CHI2_1", "CHI2_2", "MonoVO", "_score_f", "_score_h", "refine_relative_pose", "triangulate", "two_view"]


EPIPOLAR_SIGMA_PX = 1.5  # a new point's pixels: within sqrt(CHI2_1) x this of each other's epipolar line


def _rot_deg(R: np.ndarray) -> float:
    return math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(R) - 1) / 2))))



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


class _Map:
    """Map points: position (odometry frame), descriptor, octave, alive, as arrays (grown by doubling: a
    point's row is its id), and observations (keyframe, feature) as a list per point."""

    def __init__(self):
        self.n = 0
        self._P, self._D = np.zeros((64, 3), np.float64), np.zeros((64, 32), np.uint8)
        self._O, self._alive = np.zeros(64, np.int64), np.zeros(64, bool)
        self.obs: list = []

    # views of the first n rows (taken afresh after an add: a growth moves the arrays)
    P = property(lambda self: self._P[:self.n])
    D = property(lambda self: self._D[:self.n])
    O = property(lambda self: self._O[:self.n])
    alive = property(lambda self: self._alive[:self.n])

    def add(self, X: np.ndarray, d: np.ndarray, o: int, obs: list[tuple[int, int]]) -> int:
        return int(self.add_many(np.asarray(X)[None], np.asarray(d)[None], np.array([o]), [obs])[0])

    def add_many(self, X: np.ndarray, d: np.ndarray, o: np.ndarray, obs: list) -> np.ndarray:
        """New points (rows of X, d, o; a list of observations each); their ids."""
        m, i = len(X), self.n
        while i + m > len(self._P):
            self._P, self._D, self._O, self._alive = (np.concatenate([a, np.zeros_like(a)]) for a in
                                                      (self._P, self._D, self._O, self._alive))
        self._P[i:i + m], self._D[i:i + m], self._O[i:i + m], self._alive[i:i + m] = X, d, o, True
        self.obs.extend(list(ob) for ob in obs)
        self.n += m
        return np.arange(i, i + m, dtype=np.int64)


class MonoVO(TimedVO):
    """Monocular VO over :class:`mrslam.io.common.StereoFrame`-like frames (only ``left`` is used)."""

    def __init__(self, K: np.ndarray, width: int, height: int, cfg: VOConfig | None = None, robot: int = 0,
                 on_keyframe: KeyframeHook | None = None, window: int = 5, local_keyframes: int = 5,
                 min_inliers: int = 40, max_kf_gap: int = 8, ba_iterations: int = 6, ba_min_decrease: float = 3e-3,
                 new_point_parallax_deg: float = 0.5):
        self.K = np.asarray(K, np.float64)
        self.width, self.height = width, height
        self.cfg, self.robot = cfg or VOConfig(), robot
        self.hooks: list[KeyframeHook] = [on_keyframe] if on_keyframe else []
        self.window, self.local_n, self.min_inliers = window, local_keyframes, min_inliers
        self.max_kf_gap, self.ba_iterations = max_kf_gap, ba_iterations
        # the windowed BA stops once an iteration lowers its error by less than this share (on real KITTI 00
        # 500-799 the second lowered it by 0.04-0.3 %, the third by under 0.01 %: stopping after the second,
        # every window's final error within 0.004 % of that of up to six iterations, 30 % fewer iterations)
        self.ba_min_decrease = ba_min_decrease
        # new points need this much parallax (the initialisation 1 deg): in sharp turns a stricter gate starves
        # the tracking of points (measured on real KITTI 00: docs/results.md, "Figures moved out of code comments")
        self.new_point_parallax_deg = new_point_parallax_deg
        self.kfs: list[_KF] = []
        self.keyframes: list[Keyframe] = []  # handed out (refined)
        self.map = _Map()
        self.segment, self.seg_start = 0, 0
        self.stats = VOStats()
        self.T_last = self.T_prev = None
        self.f_last = self.f_prev = 0  # their frames' indices (the motion model's frame gaps)
        self.init_ref = None  # (frame, t, kp, octv, desc) while initialising
        self.pending: list = []  # frames between the initialisation's two views
        self.since_kf = 0
        self.ref_tracked0: int | None = None
        self.track: list[tuple[int, int, np.ndarray]] = []  # (frame, keyframe position in kfs, T_kf_cam)
        self.pose_at_loss = np.eye(4)
        self.t_ba = 0.0
        # the last tracked frame's inliers, for the drop check (0 after a loss: the first frame tracked after an
        # initialisation or a relocalisation takes RANSAC's pose)
        self.last_inliers = 0

    # ------------------------------------------------------------------ helpers
    def _features(self, img):
        kps, desc = detect_orb(img, self.cfg.n_features, fast_threshold=self.cfg.fast_threshold)
        kp, octv = keypoint_arrays(kps)
        return kp, octv, (desc if desc is not None else np.zeros((0, 32), np.uint8))

    def _alive_of(self, kfs: list[_KF]) -> np.ndarray:
        """The alive map points these keyframes observe, sorted."""
        ids = np.unique(np.concatenate([k.pid[k.pid >= 0] for k in kfs] or [np.zeros(0, np.int64)]))
        return ids[self.map.alive[ids]].astype(np.int64)

    def _local_points(self) -> np.ndarray:
        return self._alive_of(self.kfs[-self.local_n:])

    def _match_projected(self, ids, kp, octv, desc, T_pred, radius=10.0):
        if len(ids) == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        m = self.map  # (np.take: a row gather several times faster than fancy indexing of narrow rows)
        mi, fi = match_by_projection(np.take(m.P, ids, axis=0), np.take(m.D, ids, axis=0), m.O[ids], T_pred, self.K,
                                     self.width, self.height, kp, octv, desc, radius, max_hamming=64, min_depth=0.0)
        return ids[mi], fi

    def _pnp(self, pids, kp, octv, fi, T_guess):
        if len(pids) < 6:
            return None, np.zeros(0, np.int64)
        return pnp_pose(np.take(self.map.P, pids, axis=0), kp[fi], octv[fi], self.K, T_guess, iterations=150,
                        reprojection_px=2.5)

    def _pose_from_prediction(self, pids, kp, octv, fi, T_pred):
        """The pose of a frame matched by projection around ``T_pred``: with ``vo.track_from_prediction`` the
        prediction refined without RANSAC (``pose.guided_pose``), taken when it keeps at least half the matches
        and ``min_inliers`` and not under ``vo.track_drop_ratio`` of the last frame's inliers (the drop check: a
        turn the motion model did not see coming); else PnP RANSAC on the same matches. The first frame tracked
        after an initialisation or a relocalisation (no last frame's inliers) takes RANSAC's: its motion model
        is not one frame's (the initialisation's spans its two views; real KITTI 00 frame 503: 1.2 deg off)."""
        if self.cfg.track_from_prediction and self.last_inliers > 0 and len(pids) >= 6:
            T, inl = pose_from_prediction(np.take(self.map.P, pids, axis=0), kp[fi], octv[fi], self.K, T_pred,
                                          self.min_inliers)
            if T is not None and len(inl) >= self.cfg.track_drop_ratio * self.last_inliers:
                self.stats.guided += 1
                return T, inl
        return self._pnp(pids, kp, octv, fi, T_pred)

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
            # the epipolar geometry of the known poses: candidates near each feature's epipolar line only
            geo = epipolar_geometry(self.K, prev.T, k.T)
            if geo is None:
                continue
            F, e_b = geo
            # (a margin over the gate below, so that no pair it passes is missed by rounding)
            da, db = prev.desc[fa], k.desc[fb]
            m = match_epipolar(F, e_b, prev.kp[fa].astype(np.float64), k.kp[fb].astype(np.float64), da, db,
                               1.01 * EPIPOLAR_SIGMA_PX * math.sqrt(CHI2_1), 0.75, 50)
            if len(m) < 8:
                continue
            ia, ib = fa[m[:, 0]], fb[m[:, 1]]
            pa, pb = prev.kp[ia].astype(np.float64), k.kp[ib].astype(np.float64)
            _s, ok = _score_f(F, pa, pb, EPIPOLAR_SIGMA_PX)
            X, good = triangulate(self.K, prev.T, k.T, pa, pb, self.new_point_parallax_deg)
            good &= ok
            # of those, the matches of all against all (match_descriptors: distinct among every feature, not
            # only among the candidates), told from the good ones' distances alone
            sel = np.flatnonzero(good)
            good[sel[~nearest_of_all(da, db, m[sel], 0.75)]] = False
            # (mutual matches: no feature twice, so the features still free can be taken at once)
            sel = np.flatnonzero(good)
            sel = sel[(prev.pid[ia[sel]] < 0) & (k.pid[ib[sel]] < 0)]
            ja, jb = ia[sel], ib[sel]
            ids = self.map.add_many(X[sel], k.desc[jb], k.octv[jb].astype(np.int64),
                                    [[(prev.index, a), (k.index, b)] for a, b in zip(ja.tolist(), jb.tolist(),
                                                                                      strict=True)])
            prev.pid[ja] = ids
            k.pid[jb] = ids
            added += len(sel)
        return added

    def _bundle_adjust(self) -> None:
        """Windowed BA (see the module docstring and ``mrslam.vo.mono_ba``)."""
        bundle_adjust(self)

    def _emit(self, k: _KF) -> None:
        if k.emitted:
            return
        k.emitted = True
        pts = np.full((len(k.kp), 3), np.nan, np.float32)
        has = k.pid >= 0
        if has.any():
            P = self.map.P[k.pid[has]]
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
        self.last_inliers = 0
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
        self.f_prev, self.f_last = int(f0), int(frame.index)  # (the initialisation's views: several frames apart)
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
            has = has[self.map.alive[ref.pid[has]]]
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
            self.T_prev, self.T_last, self.f_last = None, T.copy(), int(frame.index)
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
        ids = np.flatnonzero(self.map.alive)
        D = self.map.D[ids]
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
        gap = motion_frames(self.cfg, frame.index, self.f_last, self.f_prev)
        T_pred = self.T_last.copy() if self.T_prev is None else predict_motion(self.T_prev, self.T_last, gap)
        ids = self._local_points()
        pids, fi = self._match_projected(ids, kp, octv, desc, T_pred)
        T, inl = (self._pose_from_prediction(pids, kp, octv, fi, T_pred) if len(pids) >= self.min_inliers
                  else (None, []))
        if T is None or len(inl) < self.min_inliers:  # relocalise: the whole local map by descriptor alone
            if len(ids):
                D = np.take(self.map.D, ids, axis=0)
                m = match_descriptors(D, desc, 0.8, 64)
                pids, fi = ids[m[:, 0]], m[:, 1]
                T, inl = self._pnp(pids, kp, octv, fi, self.T_last)
        if T is None or len(inl) < self.min_inliers:
            return self._lose(frame, f"frame {frame.index}: {len(inl)} PnP inliers (< {self.min_inliers}); "
                                     "tracking lost")
        pids, fi = pids[inl], fi[inl]
        self.last_inliers = len(inl)
        step = np.linalg.inv(self.T_last) @ T
        span = step_frames(self.cfg, frame.index, self.f_last)  # (frames dropped or left out)
        if _rot_deg(step[:3, :3]) > 20.0 * span:
            return self._lose(frame, f"frame {frame.index}: implausible rotation ({_rot_deg(step[:3, :3]):.1f} deg);"
                                     " tracking lost")
        self.T_prev, self.T_last = self.T_last, T
        self.f_prev, self.f_last = self.f_last, int(frame.index)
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
