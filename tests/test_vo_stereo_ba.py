"""The stereo VO's local bundle adjustment (mrslam.vo.stereo_ba): a synthetic window it must recover, and the
real KITTI 01 frames (0-15), where it must lower the reprojection error without making the end point worse."""

import cv2
import numpy as np

from mrslam.config import Config
from mrslam.io import KittiSequence
from mrslam.io.common import StereoCalib
from mrslam.vo.keyframe import Keyframe
from mrslam.vo.stereo_ba import local_bundle_adjust
from mrslam.vo.tracker import StereoVO, _MapKF

K = np.array([[718.856, 0, 607.19], [0, 718.856, 185.22], [0, 0, 1.0]])
CAL = StereoCalib(K, 0.5372, 1241, 376)


def _pose(yaw_deg: float, z: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.array([0.0, np.radians(yaw_deg), 0.0]))[0]
    T[:3, 3] = [0.1 * z, 0.0, z]
    return T


def _project(T: np.ndarray, X: np.ndarray):
    Tcw = np.linalg.inv(T)
    Pc = X @ Tcw[:3, :3].T + Tcw[:3, 3]
    u = K[0, 0] * Pc[:, 0] / Pc[:, 2] + K[0, 2]
    v = K[1, 1] * Pc[:, 1] / Pc[:, 2] + K[1, 2]
    ur = K[0, 0] * (Pc[:, 0] - CAL.baseline) / Pc[:, 2] + K[0, 2]
    return Pc, np.c_[u, v], ur


def _window(rng, n_kf=4, n_pts=150, far_share=0.3):
    """Keyframes 1 m apart turning 2 deg each; each owns points it sees in stereo (some far, 60-90 m), tracked
    by the next two keyframes (with a right match or not); exact observations."""
    true_T = [_pose(2.0 * i, 1.0 * i) for i in range(n_kf)]
    mks = []
    for i, T in enumerate(true_T):
        far = rng.random(n_pts) < far_share
        depth = np.where(far, rng.uniform(60, 90, n_pts), rng.uniform(5, 20, n_pts))
        Pc = np.c_[rng.uniform(-0.6, 0.6, n_pts) * depth, rng.uniform(-0.15, 0.15, n_pts) * depth, depth]
        X = Pc @ T[:3, :3].T + T[:3, 3]
        _pc, uv, ur = _project(T, X)
        kf = Keyframe(0, i, i, 0.1 * i, T.copy(), uv.astype(np.float32), np.zeros(n_pts, np.int8),
                      np.zeros((n_pts, 32), np.uint8), Pc.astype(np.float32), np.zeros(n_pts, np.float32),
                      ur.astype(np.float32))
        mks.append((_MapKF(kf, X.copy(), kf.descriptors, kf.octaves, depth, np.arange(n_pts)), X))
    # the later keyframes observe the earlier ones' points: features appended to their keypoint arrays
    for i, (mk, _X) in enumerate(mks):
        for j in range(max(0, i - 2), i):
            owner, Xo = mks[j]
            Pc, uv, ur = _project(true_T[i], Xo)
            vis = np.flatnonzero((Pc[:, 2] > 1) & (uv[:, 0] > 0) & (uv[:, 0] < 1241) & (uv[:, 1] > 0)
                                 & (uv[:, 1] < 376))
            base = len(mk.kf.keypoints)
            right = np.where(rng.random(len(vis)) < 0.5, ur[vis], np.nan)  # half without a right match
            mk.kf.keypoints = np.r_[mk.kf.keypoints, uv[vis].astype(np.float32)]
            mk.kf.octaves = np.r_[mk.kf.octaves, np.zeros(len(vis), np.int8)]
            mk.kf.right_x = np.r_[mk.kf.right_x, right.astype(np.float32)]
            mk.seen.append((owner, vis, base + np.arange(len(vis))))
    return [m for m, _X in mks], true_T


def test_local_ba_recovers_perturbed_poses_and_points():
    rng = np.random.default_rng(3)
    window, true_T = _window(rng)
    for mk in window[1:]:  # the oldest is held: the others' poses and every point perturbed
        d = np.eye(4)
        d[:3, :3] = cv2.Rodrigues(rng.normal(0, np.radians(0.5), 3))[0]
        d[:3, 3] = rng.normal(0, 0.1, 3)
        mk.T = d @ mk.T
        mk.P_odom = mk.P_odom + rng.normal(0, 0.05, mk.P_odom.shape)
    r = local_bundle_adjust(window, CAL, far_m=40 * CAL.baseline, iterations=10)
    assert r is not None and r.error_after < 1e-3 * r.error_before
    assert np.array_equal(window[0].T, true_T[0])
    for mk, T in zip(window, true_T, strict=True):
        assert np.linalg.norm(mk.T[:3, 3] - T[:3, 3]) < 1e-3
        assert np.degrees(np.linalg.norm(cv2.Rodrigues(mk.T[:3, :3].T @ T[:3, :3])[0])) < 0.01
    _own, X0 = window[0], window[0].kf.points_cam @ true_T[0][:3, :3].T + true_T[0][:3, 3]
    near = window[0].Z < 20
    assert np.abs(window[0].P_odom[near] - X0[near]).max() < 5e-3


def test_local_ba_on_real_kitti01_lowers_the_error_and_keeps_the_end_point(kitti_root):
    """Frames 0-15 of the highway ramp: every local BA lowers its graph's error, and the end point against the
    ground truth is not worse than without it (measured: 0.95 m off without it, 0.69 m with it)."""
    seq = KittiSequence.open(kitti_root, "01")
    frames = [seq.read(i) for i in range(16)]
    G = seq.groundtruth(np.arange(16)).poses
    G = np.linalg.inv(G[0]) @ G
    end = {}
    for k in (0, 5):
        cfg = Config().vo
        cfg.local_ba_keyframes = k
        vo = StereoVO(seq.calib, cfg)
        P = [vo.process(f).T_odom_cam for f in frames]
        assert all(p is not None for p in P)
        end[k] = float(np.linalg.norm((np.linalg.inv(G[-1]) @ P[-1])[:3, 3]))
        if k:
            assert vo.stats.ba_runs >= 5
            assert all(r.error_after < r.error_before for r in vo.ba_log)
    assert end[5] <= end[0] + 0.02, end
