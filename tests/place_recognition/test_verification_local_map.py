"""The candidate's local map in verification (issue 36, deliver 2): each test fails without the local map."""

import dataclasses

import cv2
import numpy as np

from place_recognition.verification import FrameFeatures, LocalMap, VerificationParams, verify
from place_recognition.verification.checks import pose_difference

K = np.array([[458.0, 0, 367.0], [0, 457.0, 248.0], [0, 0, 1.0]])  # EuRoC cam0-like
W, H = 752, 480
FB = 458.0 * 0.11  # 11 cm stereo baseline


def _pose(yaw_deg, t):
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.array([0.0, np.radians(yaw_deg), 0.0]))[0]
    T[:3, 3] = t
    return T


def _looking_at(yaw_deg, target=(0.0, 0.0, 3.0), dist=3.0):
    """T_world_cam of a camera yawed by yaw_deg about the target, ``dist`` from it, looking at it."""
    T = _pose(yaw_deg, [0.0, 0.0, 0.0])
    T[:3, 3] = np.asarray(target) - dist * T[:3, 2]
    return T


def _in(T_world_cam, Pw):
    P = (Pw - T_world_cam[:3, 3]) @ T_world_cam[:3, :3]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = P @ K.T
        uv = u[:, :2] / u[:, 2:]
    ok = (P[:, 2] > 0.5) & (uv[:, 0] > 5) & (uv[:, 0] < W - 5) & (uv[:, 1] > 5) & (uv[:, 1] < H - 5)
    return P, ok


def _frame(rng, P, desc):
    """What a stereo camera measures of points P (its frame): noisy keypoints and disparities."""
    kp = (P @ K.T)[:, :2] / P[:, 2:] + rng.normal(0, 0.3, (len(P), 2))
    zn = FB / (FB / P[:, 2] + rng.normal(0, 0.2, len(P)))
    pts = np.c_[(kp[:, 0] - K[0, 2]) * zn / K[0, 0], (kp[:, 1] - K[1, 2]) * zn / K[1, 1], zn]
    return FrameFeatures(kp.astype(np.float32), np.zeros(len(P), np.int8), desc.copy(), pts.astype(np.float32),
                         depth_sigma=(zn**2 / FB * 0.2).astype(np.float32), fb=FB)


def _world(rng, n):
    """Points on a textured wall (and clutter before it) about the target at 3 m."""
    return np.c_[rng.uniform(-3, 3, n), rng.uniform(-1.2, 1.2, n), rng.uniform(3.0, 5.0, n)]


def _views(seed, n_shared, alias_m=0.0):
    """Candidate a (yaw 0), its neighbour n (yaw 20 deg: its robot's next keyframe) and the query b (yaw 38 deg).
    a and b match only on ``n_shared`` points (at this angle the rest of a's descriptors changed); n and b, a
    smaller angle apart, on every point both see. ``alias_m``: a's shared points are a repeated texture's copy
    that far to the side (a and b then fit a pose ``alias_m`` off), n's the true ones.
    Returns (a, n, b, T_ab true, T_an: n's pose in a, the robot's own)."""
    rng = np.random.default_rng(seed)
    Ta, Tn, Tb = _looking_at(0.0), _looking_at(20.0, dist=3.1), _looking_at(38.0)
    Pw = _world(rng, 4000)
    desc = rng.integers(0, 256, (len(Pw), 32), dtype=np.uint8)
    _, in_a = _in(Ta, Pw)
    _, in_n = _in(Tn, Pw)
    _, in_b = _in(Tb, Pw)
    ab = np.flatnonzero(in_a & in_b)[:n_shared]
    a_only = np.flatnonzero(in_a & ~in_b)[:150]
    nb = np.flatnonzero(in_n & in_b & ~np.isin(np.arange(len(Pw)), ab))[:200]
    n_only = np.flatnonzero(in_n & ~in_b)[:100]
    b_only = np.flatnonzero(in_b & ~in_n & ~in_a)[:100]
    Pa_w = Pw[np.r_[ab, a_only]].copy()
    Pa_w[:len(ab), 0] += alias_m  # what a saw: the texture's copy
    a = _frame(rng, _in(Ta, Pa_w)[0], desc[np.r_[ab, a_only]])
    a.descriptors[len(ab):] = rng.integers(0, 256, (len(a_only), 32), dtype=np.uint8)  # changed beyond the angle
    n = _frame(rng, _in(Tn, Pw[np.r_[nb, n_only]])[0], desc[np.r_[nb, n_only]])
    b = _frame(rng, _in(Tb, Pw[np.r_[ab, nb, b_only]])[0], desc[np.r_[ab, nb, b_only]])
    return a, n, b, np.linalg.inv(Ta) @ Tb, np.linalg.inv(Ta) @ Tn


def test_a_wide_angle_pair_is_accepted_only_with_the_local_map():
    for seed in range(3):
        a, n, b, T, T_an = _views(seed, n_shared=16)
        old = verify(a, b, K)
        assert not old.accepted, "the candidate alone must not suffice (16 shared matches)"
        r = verify(a, b, K, local_map=LocalMap.of([(n, T_an)]))
        assert r.accepted, r.reason
        dt, dr = pose_difference(r.T_ab, T)
        assert dt < 0.05 and dr < 0.5, (dt, dr)
        assert r.checks["local_map_inliers"] >= 100
        # the pairs name a's own features only
        assert r.pairs[:, 0].max() < len(a.keypoints)
        # the same through the frame's own field (what a robot's lookup gives)
        r2 = verify(dataclasses.replace(a, local_map=LocalMap.of([(n, T_an)])), b, K)
        assert r2.accepted and np.allclose(r2.T_ab, r.T_ab)


def test_the_local_map_lowers_the_predicted_sigma_of_a_right_pose():
    a, n, b, T, T_an = _views(0, n_shared=80)
    p = VerificationParams(floor_t_m=0.0, floor_deg=0.0)
    old = verify(a, b, K, p)
    new = verify(a, b, K, p, local_map=LocalMap.of([(n, T_an)]))
    assert old.accepted and new.accepted, (old.reason, new.reason)

    def sigma(r):
        return float(np.sqrt(np.trace(np.linalg.inv(r.information)[3:6, 3:6])))

    assert sigma(new) < 0.7 * sigma(old), (sigma(new), sigma(old))
    assert pose_difference(new.T_ab, T)[0] < 0.05


def test_the_neighbours_points_expose_an_alias_the_frame_fits():
    # a's matches are a repeated texture's copy 0.6 m away: a alone fits the aliased pose and accepts it; under
    # that pose the neighbour's points (the true scene) that fall in b's image match nowhere
    p = VerificationParams(local_map_min_share=0.3)
    for seed in range(3):
        a, n, b, T, T_an = _views(seed, n_shared=90, alias_m=0.6)
        old = verify(a, b, K, p)
        assert old.accepted and pose_difference(old.T_ab, T)[0] > 0.4, old.reason
        r = verify(a, b, K, p, local_map=LocalMap.of([(n, T_an)]))
        assert not r.accepted and r.reason.startswith("alias"), r.reason
        # the same scene without the alias: kept, the local map's points matching as the frame's own
        a, n, b, T, T_an = _views(seed, n_shared=90)
        r = verify(a, b, K, p, local_map=LocalMap.of([(n, T_an)]))
        assert r.accepted and pose_difference(r.T_ab, T)[0] < 0.1, r.reason
        assert r.checks["local_map_share"] >= 0.3 * r.checks["own_share"]


def test_an_empty_or_absent_local_map_changes_nothing():
    a, n, b, T, T_an = _views(1, n_shared=80)
    r0 = verify(a, b, K)
    r1 = verify(a, b, K, local_map=LocalMap.of([]))
    assert r0.accepted and r1.accepted and np.array_equal(r0.T_ab, r1.T_ab) and r0.inliers == r1.inliers
    assert "local_map_points" not in r0.checks


def _misplaced(T, dt_m, dr_deg):
    """T moved by dt_m along x and rotated dr_deg about y: a relative pose its robot got that far wrong."""
    E = np.eye(4)
    E[:3, :3] = cv2.Rodrigues(np.array([0.0, np.radians(dr_deg), 0.0]))[0]
    E[:3, 3] = [dt_m, 0.0, 0.0]
    return T @ E


def test_a_misplaced_local_map_with_its_placement_error_keeps_the_covariance_honest():
    # the neighbour placed 3 cm / 0.5 deg off: counted as exact, its 200 points pull the pose and shrink the
    # predicted sigma far below the error; with the placement's error they weigh what they are worth
    p = VerificationParams(floor_t_m=0.0, floor_deg=0.0)
    z_exact, z_placed = [], []
    for seed in range(4):
        a, n, b, T, T_an = _views(seed, n_shared=60)
        T_bad = _misplaced(T_an, 0.03, 0.5)
        for views, out in (([(n, T_bad)], z_exact), ([(n, T_bad, 0.03, 0.5)], z_placed)):
            r = verify(a, b, K, p, local_map=LocalMap.of(views))
            assert r.accepted, r.reason
            st = float(np.sqrt(np.trace(np.linalg.inv(r.information)[3:6, 3:6])))
            out.append(pose_difference(r.T_ab, T)[0] / st)
    assert max(z_exact) > 3.0 and max(z_placed) < 3.0, (z_exact, z_placed)
