"""Stereo visual odometry: frame-to-local-map tracking with PnP, keyframes, tracking-loss handling.

Per frame: ORB + stereo (``mrslam.vo.stereo``). The 3-D points of the last
few keyframes (the local map, in the odometry frame) are projected with a
constant-velocity prediction and matched by descriptor within a search radius
(falling back to matching without prediction when that finds too little);
OpenCV's PnP RANSAC and Levenberg-Marquardt refinement give the camera pose.
A frame becomes a keyframe when the share of the reference keyframe's points
still tracked drops below a ratio, or after a translation or rotation
threshold. Tracking is lost when the frame has too few features (blank,
black, corrupt), PnP finds too few inliers, or the motion jumps beyond what
the vehicle can do; the tracker then starts a new map segment at the next
good frame and says so. A hook turns each new keyframe into place-recognition
data (word ids, BoW) without this module depending on place_recognition.
With ``vo.local_ba_keyframes`` a local bundle adjustment (``mrslam.vo.stereo_ba``) refines the last
keyframes' poses and points after each keyframe, in the map tracking uses (off by default: docs/results.md);
the keyframes already handed to the hooks keep the poses they were tracked with.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import cv2
import numpy as np

from mrslam.config import VOConfig
from mrslam.io.common import StereoCalib, StereoFrame
from mrslam.vo.keyframe import Keyframe
from mrslam.vo.pose import (  # noqa: F401 (pnp_pose: also mono)
    pnp_pose,
    pose_from_prediction,
    predict_motion,
    rotation_all_translation_near,
)
from mrslam.vo.projection import match_by_projection
from mrslam.vo.stereo import StereoFeatures, left_features, stereo_features
from mrslam.vo.stereo_ba import local_bundle_adjust

KeyframeHook = Callable[[Keyframe], None]


@dataclass
class FrameResult:
    frame: int
    t: float
    T_odom_cam: np.ndarray | None  # None when lost
    status: str  # ok | keyframe | lost | new_segment
    inliers: int = 0
    segment: int = 0
    message: str = ""
    relocalised: bool = False  # tracking was lost and this frame was found again on the segment's keyframes


@dataclass
class _MapKF:
    kf: Keyframe
    P_odom: np.ndarray  # (M, 3) points with depth, odometry frame
    desc: np.ndarray  # (M, 32)
    octaves: np.ndarray  # (M,)
    Z: np.ndarray  # (M,) stereo depth where the point was triangulated (m)
    feat: np.ndarray | None = None  # (M,) each point's feature index in kf
    T: np.ndarray | None = None  # T_odom_cam as the map holds it (refined by the local BA; kf's is as tracked)
    # the earlier keyframes' points this keyframe tracked when it was made: [(owner, point idx, feature idx)]
    seen: list = field(default_factory=list)

    def __post_init__(self):
        if self.T is None:
            self.T = self.kf.T_odom_cam.copy()


def _image_std(img: np.ndarray) -> float:
    """The image's standard deviation (OpenCV's one pass; numpy's std builds float64 copies of the image)."""
    if img.ndim == 2 and img.dtype in (np.uint8, np.uint16, np.float32, np.float64) and img.strides[1] == img.itemsize:
        return float(cv2.meanStdDev(img)[1][0, 0])
    return float(img.std())


def motion_frames(cfg: VOConfig, index: int, f_last: int, f_prev: int) -> float:
    """How many of the last step's lengths the motion model predicts to frame ``index``: the frames since the
    last over the last step's frames (2 when one frame was dropped between), 1 with ``vo.motion_frame_gaps``
    off or frame indices that do not increase."""
    gap, last = int(index) - int(f_last), int(f_last) - int(f_prev)
    if not cfg.motion_frame_gaps or gap <= 0 or last <= 0 or gap == last:
        return 1.0
    return gap / last


def step_frames(cfg: VOConfig, index: int, f_last: int) -> int:
    """How many frames' worth of motion a step from frame ``f_last`` to ``index`` may hold (the plausibility
    bound's multiplier): the frames between (frames dropped or left out), 1 with ``vo.motion_frame_gaps`` off."""
    return max(1, int(index) - int(f_last)) if cfg.motion_frame_gaps else 1


def _rot_deg(R: np.ndarray) -> float:
    return math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(R) - 1) / 2))))


@dataclass
class VOStats:
    frames: int = 0
    keyframes: int = 0
    lost: int = 0
    segments: int = 0
    relocalisations: int = 0
    seconds: float = 0.0
    ba_runs: int = 0
    ba_seconds: float = 0.0
    guided: int = 0  # poses taken from a prediction without RANSAC (vo.track_from_prediction; accepted refinements)
    reference_tracked: int = 0  # frames tracked on the reference keyframe after a drop (vo.track_drop_ratio)
    events: list = field(default_factory=list)


class TimedVO:
    """Per-frame bookkeeping shared by the stereo and monocular trackers: ``process`` times ``_process``
    and records losses and new segments in ``stats.events``."""

    stats: VOStats

    def _process(self, frame) -> FrameResult:
        raise NotImplementedError

    def process(self, frame) -> FrameResult:
        t0 = time.perf_counter()
        self.stats.frames += 1
        res = self._process(frame)
        self.stats.seconds += time.perf_counter() - t0
        if res.status in ("lost", "new_segment") or res.relocalised:
            self.stats.events.append({"frame": frame.index, "status": "relocalised" if res.relocalised else res.status,
                                      "message": res.message})
        return res


class StereoVO(TimedVO):
    def __init__(self, calib: StereoCalib, cfg: VOConfig | None = None, robot: int = 0,
                 on_keyframe: KeyframeHook | None = None, local_map_keyframes: int = 3,
                 max_step_m: float = 4.0, max_step_deg: float = 20.0, min_inliers: int = 25):
        self.calib, self.cfg, self.robot = calib, cfg or VOConfig(), robot
        self.hooks: list[KeyframeHook] = [on_keyframe] if on_keyframe else []
        self.K = calib.K.astype(np.float64)
        self.local_n = local_map_keyframes
        self.max_step_m, self.max_step_deg, self.min_inliers = max_step_m, max_step_deg, min_inliers
        self.far_baselines, self.min_near = self.cfg.far_point_baselines, self.cfg.min_near_points
        self.local: list[_MapKF] = []
        self.recent: list[_MapKF] = []  # the segment's last keyframes: relocalisation candidates
        self.keyframes: list[Keyframe] = []
        self.T_last: np.ndarray | None = None
        self.T_prev: np.ndarray | None = None
        self.f_last = self.f_prev = 0  # their frames' indices (the motion model's frame gaps)
        self.segment = 0
        self.lost = False
        self.pose_at_loss = np.eye(4)
        self.ref_tracked0: int | None = None
        self.ba_window: list[_MapKF] = []  # the segment's last keyframes: the local BA's window
        self.ba_log: list = []  # each local BA's BAResult
        self.inliers: tuple[np.ndarray, np.ndarray] | None = None  # the last PnP's (map index, feature index)
        self.stats = VOStats()
        # the last tracked frame's PnP inliers, for the drop check (a segment's second frame and the first after a
        # relocalisation, with no motion known, are tracked without it)
        self.last_inliers = 0

    # ------------------------------------------------------------------ keyframes
    def _make_keyframe(self, frame: StereoFrame, sf: StereoFeatures, T: np.ndarray,
                       tracked: tuple[np.ndarray, np.ndarray] | None = None) -> Keyframe:
        """A keyframe at ``frame`` with pose T; ``tracked``: the local-map points (indices into the local
        map's concatenation) and this frame's features that PnP took as inliers (the local BA's observations)."""
        kf = Keyframe(self.robot, len(self.keyframes), frame.index, frame.t, T.copy(), sf.keypoints, sf.octaves,
                      sf.descriptors, sf.points, sf.depth_sigma, sf.right_x, self.segment)
        for h in self.hooks:
            h(kf)
        self.keyframes.append(kf)
        ok = sf.has_depth
        P = sf.points[ok].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
        mk = _MapKF(kf, P, sf.descriptors[ok], sf.octaves[ok], sf.points[ok, 2].astype(np.float64),
                    np.flatnonzero(ok))
        if tracked is not None and self.cfg.local_ba_keyframes > 0:
            mk.seen = self._seen(*tracked)
        self.local.append(mk)
        self.local = self.local[-self.local_n:]
        self.recent.append(mk)
        self.recent = self.recent[-max(self.cfg.relocalise_keyframes, 1):]
        window = self.ba_window + [mk]
        for old in window[:-max(self.cfg.local_ba_keyframes, 1)]:
            old.seen = []  # out of the window for good: its records (and the older keyframes they hold) go
        self.ba_window = window[-max(self.cfg.local_ba_keyframes, 1):]
        self.stats.keyframes += 1
        self.ref_tracked0 = None  # set by the first frame tracked against this keyframe
        return kf

    def _seen(self, mi: np.ndarray, fi: np.ndarray) -> list:
        """Local-map indices mi (tracked by features fi) grouped by the keyframe that owns each point."""
        out, off = [], 0
        for m in self.local:
            n = len(m.P_odom)
            sel = (mi >= off) & (mi < off + n)
            if sel.any():
                out.append((m, mi[sel] - off, fi[sel]))
            off += n
        return out

    def _local_ba(self) -> None:
        """The local BA over the segment's last ``local_ba_keyframes`` keyframes (the newest is this frame),
        and the motion model moved with the newest keyframe's correction."""
        mk = self.ba_window[-1]
        T_old = mk.T.copy()
        t0 = time.perf_counter()
        r = local_bundle_adjust(self.ba_window, self.calib, self.far_baselines * self.calib.baseline
                                if self.far_baselines > 0 else np.inf, self.cfg.local_ba_far_bearing_only,
                                self.cfg.local_ba_iterations)
        self.stats.ba_seconds += time.perf_counter() - t0
        if r is None:
            return
        self.stats.ba_runs += 1
        self.ba_log.append(r)
        D = mk.T @ np.linalg.inv(T_old)
        self.T_last = mk.T.copy()
        if self.T_prev is not None:
            self.T_prev = D @ self.T_prev

    # ------------------------------------------------------------------ matching
    def _match_projected(self, sf: StereoFeatures, T_pred: np.ndarray, radius: float):
        """Local-map points projected with T_pred, matched by descriptor within radius x octave scale."""
        return match_by_projection(np.concatenate([m.P_odom for m in self.local]),
                                   np.concatenate([m.desc for m in self.local]),
                                   np.concatenate([m.octaves for m in self.local]), T_pred, self.K,
                                   self.calib.width, self.calib.height, sf.keypoints, sf.octaves, sf.descriptors,
                                   radius, max_hamming=70, min_depth=0.3,
                                   z_ref=np.concatenate([m.Z for m in self.local]) if self.cfg.predict_octave else None)

    def _match_global(self, sf: StereoFeatures):
        """Fallback: descriptor matching against the newest keyframe without a prediction."""
        m = self.local[-1]
        if len(m.desc) < 2 or len(sf) < 2:
            return np.zeros(0, int), np.zeros(0, int)
        knn = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(m.desc, sf.descriptors, k=2)
        pairs = [(x[0].queryIdx, x[0].trainIdx) for x in knn
                 if len(x) == 2 and x[0].distance < 0.8 * x[1].distance and x[0].distance < 64]
        if not pairs:
            return np.zeros(0, int), np.zeros(0, int)
        p = np.asarray(pairs)
        off = sum(len(x.desc) for x in self.local[:-1])
        return p[:, 0] + off, p[:, 1]

    def _pnp(self, sf, mi, fi, T_guess, guided: bool = False):
        """The frame's pose from local-map points mi matched to features fi: PnP RANSAC from T_guess, or with
        ``guided`` (matches found by projection around T_guess, ``vo.track_from_prediction`` on) the prediction
        refined without RANSAC, RANSAC only when that keeps under half the matches or under ``min_inliers``."""
        self.inliers = None
        if len(mi) < 6:
            return None, 0
        P = np.concatenate([m.P_odom for m in self.local])[mi]
        T, inl = None, np.zeros(0, np.int64)
        if guided and self.cfg.track_from_prediction:
            T, inl = pose_from_prediction(P, sf.keypoints[fi], sf.octaves[fi], self.K, T_guess, self.min_inliers)
            self.stats.guided += T is not None
        if T is None:
            T, inl = pnp_pose(P, sf.keypoints[fi], sf.octaves[fi], self.K, T_guess, iterations=200,
                              reprojection_px=2.0)
        self.inliers = (mi[inl], fi[inl])
        if T is not None and self.far_baselines > 0:
            Z = np.concatenate([m.Z for m in self.local])[mi][inl]
            T = rotation_all_translation_near(T, P[inl], sf.keypoints[fi][inl], sf.octaves[fi][inl], Z, self.K,
                                      self.far_baselines * self.calib.baseline, self.min_near)
        return T, int(len(inl))

    # ------------------------------------------------------------------ relocalisation
    def _relocalise(self, frame: StereoFrame, sf: StereoFeatures, failed: str = "") -> FrameResult | None:
        """After a loss, or when tracking this frame failed (``failed`` says how; an implausible jump from the
        last frame may be that frame's error, not this one's): the frame matched by descriptor to each of the
        segment's last keyframes (newest first), PnP RANSAC on that keyframe's 3-D points; the first with
        ``relocalise_min_inliers`` inliers wins and tracking goes on in the same segment (ORB-SLAM's
        relocalisation, with the recent keyframes as the candidates). None when none does: a new segment starts
        (after a loss) or tracking is lost."""
        from place_recognition.verification import match_descriptors

        need = self.cfg.relocalise_min_inliers
        for mk in self.recent[::-1]:
            m = match_descriptors(mk.desc, sf.descriptors, 0.8, 64)
            if len(m) < need:
                continue
            T, inl = pnp_pose(mk.P_odom[m[:, 0]], sf.keypoints[m[:, 1]], sf.octaves[m[:, 1]], self.K,
                              mk.T, iterations=300, reprojection_px=2.0)
            if T is None or len(inl) < need:
                continue
            step = np.linalg.inv(mk.T) @ T
            if np.linalg.norm(step[:3, 3]) > self.max_step_m * 10:
                continue
            self.local = [x for x in self.recent if x is not mk][-(self.local_n - 1):] + [mk]
            # refined as tracking does: the local map's points projected with that pose, PnP on them
            mi, fi = self._match_projected(sf, T, 8.0)
            T2, n2 = self._pnp(sf, mi, fi, T)
            tracked = None
            if T2 is not None and n2 >= len(inl):
                T, inl, tracked = T2, np.arange(n2), self.inliers
            self.lost = False
            self.T_prev, self.T_last, self.f_last = None, T.copy(), int(frame.index)
            self.stats.relocalisations += 1
            self._make_keyframe(frame, sf, T, tracked)
            self._maybe_ba()
            why = f"tracking failed ({failed}); " if failed else ""
            return FrameResult(frame.index, frame.t, T.copy(), "keyframe", int(len(inl)), self.segment,
                               f"frame {frame.index}: {why}relocalised on keyframe {mk.kf.index} (frame "
                               f"{mk.kf.frame}, {len(inl)} PnP inliers); segment {self.segment} goes on",
                               relocalised=True)
        return None

    # ------------------------------------------------------------------ main
    def _lose(self, frame: StereoFrame, msg: str) -> FrameResult:
        if not self.lost:
            self.lost = True
            self.pose_at_loss = self.T_last.copy() if self.T_last is not None else np.eye(4)
            self.stats.lost += 1
        return FrameResult(frame.index, frame.t, None, "lost", 0, self.segment, msg)

    def _stereo(self, frame: StereoFrame, lf: StereoFeatures) -> tuple[StereoFeatures, FrameResult | None]:
        """The frame's stereo depth added to its left features; with a loss when there are too few."""
        c = self.cfg
        sf = stereo_features(frame.left, frame.right, self.calib, c.n_features, c.min_disparity, c.max_disparity,
                             c.fast_threshold, features=lf)
        n_depth = int(sf.has_depth.sum())
        if len(sf) < 100 or n_depth < 30:
            return sf, self._lose(frame, f"frame {frame.index}: {len(sf)} features, {n_depth} with depth; "
                                         "tracking lost")
        return sf, None

    def _maybe_ba(self) -> None:
        if self.cfg.local_ba_keyframes > 1 and len(self.ba_window) > 1:
            self._local_ba()

    def _start(self, frame: StereoFrame, lf: StereoFeatures) -> FrameResult:
        """A frame with no map to track against (the first, or after a loss): relocalised on the segment's
        recent keyframes, or the first keyframe of a new segment."""
        sf, lost = self._stereo(frame, lf)
        if lost is not None:
            return lost
        n_depth = int(sf.has_depth.sum())
        if self.lost and self.recent and self.cfg.relocalise_keyframes > 0:
            res = self._relocalise(frame, sf)
            if res is not None:
                return res
        starting_new = bool(self.keyframes)
        if starting_new:
            self.segment += 1
            self.stats.segments = self.segment
        T = self.pose_at_loss if self.lost else np.eye(4)
        self.lost = False
        self.local, self.recent, self.ba_window = [], [], []
        self.T_prev, self.T_last, self.f_last = None, T.copy(), int(frame.index)
        self._make_keyframe(frame, sf, T)
        msg = (f"frame {frame.index}: new map segment {self.segment} (tracking was lost; its frame is "
               "unknown relative to the previous segment)") if starting_new else ""
        return FrameResult(frame.index, frame.t, T.copy(), "new_segment" if starting_new else "keyframe",
                           n_depth, self.segment, msg)

    def _track_reference(self, lf: StereoFeatures) -> tuple[np.ndarray | None, int, np.ndarray]:
        """The frame matched by descriptor to the newest keyframe (no prediction), PnP RANSAC from the last pose,
        then the local map projected around that pose (the last pose when RANSAC failed) and the pose refined on
        it; RANSAC's pose when the projection finds under ``min_inliers`` (ORB-SLAM's reference keyframe
        tracking): (T, inliers, map indices)."""
        mi0, fi0 = self._match_global(lf)
        T0, n0 = self._pnp(lf, mi0, fi0, self.T_last)
        kept = (T0, n0, mi0, self.inliers)
        T_pred = T0 if T0 is not None and n0 >= self.min_inliers else self.T_last
        mi, fi = self._match_projected(lf, T_pred, 8.0)
        T, n_in = self._pnp(lf, mi, fi, T_pred, guided=True) if len(mi) >= self.min_inliers else (None, 0)
        if T is None or n_in < self.min_inliers:
            T, n_in, mi, self.inliers = kept
        return T, n_in, mi

    def _track(self, lf: StereoFeatures, index: int) -> tuple[np.ndarray | None, int, np.ndarray, str]:
        """Frame ``index``'s pose on the local map: (T, PnP inliers, the matched map indices, why it failed or
        "")."""
        if self.T_prev is None:
            # no motion known yet (the segment's second frame): a projection search around the last pose
            # finds the wrong neighbours when the camera moved far (a car at 1 m and 2.5 deg per frame moves
            # the image 30 px)
            T, n_in, mi = self._track_reference(lf)
        else:
            T_pred = predict_motion(self.T_prev, self.T_last, motion_frames(self.cfg, index, self.f_last, self.f_prev))
            mi, fi = self._match_projected(lf, T_pred, 8.0)
            T, n_in = self._pnp(lf, mi, fi, T_pred, guided=True) if len(mi) >= self.min_inliers else (None, 0)
            # too few, or a sudden drop from the last frame's inliers: the motion model's prediction is off (a
            # turn begins: 2.3 deg after a straight road moves the image 28 px, past the search radius), and a
            # few wrong matches near it would pass; tracked on the reference keyframe instead if that finds more
            drop = n_in < self.cfg.track_drop_ratio * self.last_inliers
            if T is None or n_in < self.min_inliers or drop:
                kept = (T, n_in, mi, self.inliers)
                T, n_in, mi = self._track_reference(lf)
                if T is None or n_in <= kept[1]:
                    T, n_in, mi, self.inliers = kept
                elif drop:
                    self.stats.reference_tracked += 1
        if T is None or n_in < self.min_inliers:
            return T, n_in, mi, f"{n_in} PnP inliers (< {self.min_inliers})"
        step = np.linalg.inv(self.T_last) @ T
        # a plausible step per camera frame: over a gap (frames dropped or left out), that many frames' worth
        span = step_frames(self.cfg, index, self.f_last)
        if (np.linalg.norm(step[:3, 3]) > self.max_step_m * span
                or _rot_deg(step[:3, :3]) > self.max_step_deg * span):
            return T, n_in, mi, (f"implausible jump ({np.linalg.norm(step[:3, 3]):.1f} m, "
                                 f"{_rot_deg(step[:3, :3]):.1f} deg)")
        return T, n_in, mi, ""

    def _process(self, frame: StereoFrame) -> FrameResult:
        c = self.cfg
        if frame.left is None or _image_std(frame.left) < 2.0:
            return self._lose(frame, f"frame {frame.index}: blank image (no texture), tracking lost")
        # tracking needs only the left image's features; the right image's (stereo matching, depth) only a frame
        # that starts, re-finds or extends the map: a keyframe, or one about to be lost (its message says which)
        lf = left_features(frame.left, c.n_features, c.fast_threshold)
        if len(lf) < 100 or self.lost or not self.local:
            return self._start(frame, lf)
        T, n_in, mi, why = self._track(lf, frame.index)
        tracked_pairs = self.inliers
        if why:
            sf, lost = self._stereo(frame, lf)  # (too little depth: lost for that, as every frame checked first)
            if lost is not None:
                return lost
            # the local map's projection and the newest keyframe failed: the same frame is tried on the segment's
            # recent keyframes first (a sharp turn that outran the motion model is often found there), and only
            # then is tracking lost
            if self.recent and c.relocalise_keyframes > 0:
                res = self._relocalise(frame, sf, why)
                if res is not None:
                    return res
            return self._lose(frame, f"frame {frame.index}: {why}; tracking lost")
        ref = self.local[-1]
        off = sum(len(x.desc) for x in self.local[:-1])
        tracked = int(np.count_nonzero(mi >= off)) if len(mi) else 0
        rel = np.linalg.inv(ref.T) @ T
        ref_tracked0 = tracked if self.ref_tracked0 is None else self.ref_tracked0
        need = (tracked < c.keyframe_min_tracked_ratio * ref_tracked0
                or np.linalg.norm(rel[:3, 3]) > c.keyframe_max_translation_m
                or _rot_deg(rel[:3, :3]) > c.keyframe_max_rotation_deg)
        if need:
            sf, lost = self._stereo(frame, lf)
            if lost is not None:
                return lost
        self.T_prev, self.T_last = self.T_last, T
        self.f_prev, self.f_last = self.f_last, int(frame.index)
        self.last_inliers = n_in
        self.ref_tracked0 = ref_tracked0
        if need:
            self._make_keyframe(frame, sf, T, tracked_pairs)
            self._maybe_ba()
            return FrameResult(frame.index, frame.t, T.copy(), "keyframe", n_in, self.segment)
        return FrameResult(frame.index, frame.t, T.copy(), "ok", n_in, self.segment)
