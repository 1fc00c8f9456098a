import cv2
import numpy as np
import pytest

from place_recognition.verification import FrameFeatures, VerificationParams, match_descriptors, verify

K = np.array([[718.856, 0, 607.19], [0, 718.856, 185.22], [0, 0, 1.0]])


def _proj(P):
    u = P @ K.T
    return u[:, :2] / u[:, 2:]


def _scene(rng, n=400, R=None, t=None, s=1.0, outlier_frac=0.5, depth_noise=0.0):
    Pb = np.c_[rng.uniform(-10, 10, n), rng.uniform(-3, 2, n), rng.uniform(5, 40, n)]
    R = cv2.Rodrigues(np.array([0.02, 0.3, -0.01]))[0] if R is None else R
    t = np.array([0.5, 0.1, -3.0]) if t is None else t
    Pa = s * Pb @ R.T + t
    ka, kb = _proj(Pa), _proj(Pb)
    out = rng.random(n) < outlier_frac
    Pa[out] = np.c_[rng.uniform(-10, 10, out.sum()), rng.uniform(-3, 2, out.sum()), rng.uniform(5, 40, out.sum())]
    ka[out] = _proj(Pa[out])
    desc = rng.integers(0, 256, (n, 32), dtype=np.uint8)
    a = FrameFeatures(ka.astype(np.float32), np.zeros(n, np.int8), desc, Pa.astype(np.float32))
    b = FrameFeatures(kb.astype(np.float32), np.zeros(n, np.int8), desc.copy(), Pb.astype(np.float32))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = s * R, t
    return a, b, T, ~out


def test_exact_se3_recovery_with_half_outliers():
    a, b, T, inl = _scene(np.random.default_rng(0))
    r = verify(a, b, K)
    assert r.accepted, r.reason
    assert np.abs(r.T_ab - T).max() < 1e-4 and r.scale == 1.0
    assert abs(r.inliers - inl.sum()) <= 2 and abs(r.inlier_ratio - inl.mean()) < 0.02
    assert r.information.shape == (6, 6) and np.all(np.linalg.eigvalsh(r.information) > 0)


def test_exact_sim3_recovery_and_stereo_scale_rejection():
    a, b, T, inl = _scene(np.random.default_rng(1), s=1.7)
    r = verify(a, b, K, VerificationParams(fix_scale=False))
    assert r.accepted, r.reason
    assert r.scale == pytest.approx(1.7, rel=1e-6) and np.abs(r.T_ab - T).max() < 1e-4
    assert r.information.shape == (7, 7)
    stereo = verify(a, b, K, VerificationParams(fix_scale=True))
    assert not stereo.accepted  # SE(3) hypotheses find no consensus at scale 1.7
    a, b, T, inl = _scene(np.random.default_rng(1), s=1.02, outlier_frac=0.2)
    stereo = verify(a, b, K, VerificationParams(fix_scale=True, max_scale_deviation=0.01))
    assert not stereo.accepted and "scale" in stereo.reason, stereo.reason


@pytest.mark.parametrize("case", ["collinear", "one_depth_one_point", "two_matches", "no_depth", "nan_points"])
def test_degenerate_inputs_are_rejected_not_raised(case):
    rng = np.random.default_rng(2)
    n = 60
    if case == "collinear":
        Pb = np.c_[np.linspace(-5, 5, n), np.zeros(n), np.full(n, 20.0)]
    elif case == "one_depth_one_point":
        Pb = np.tile([1.0, 0.5, 30.0], (n, 1))
    else:
        Pb = np.c_[rng.uniform(-5, 5, n), rng.uniform(-2, 2, n), rng.uniform(5, 30, n)]
    if case == "two_matches":
        Pb = Pb[:2]
    if case == "nan_points":
        Pb[:] = np.nan
    m = len(Pb)
    desc = rng.integers(0, 256, (m, 32), dtype=np.uint8)
    Pa = Pb + [0.1, 0, -1.0]
    a = FrameFeatures(_proj(np.nan_to_num(Pa, nan=1.0)).astype(np.float32), np.zeros(m, np.int8), desc,
                      Pa.astype(np.float32))
    if case == "no_depth":
        a.points[:] = np.nan
    b = FrameFeatures(_proj(np.nan_to_num(Pb, nan=1.0)).astype(np.float32), np.zeros(m, np.int8), desc,
                      Pb.astype(np.float32))
    r = verify(a, b, K, VerificationParams(min_matches=3, min_inliers=3, min_initial_inliers=3))
    assert not r.accepted and r.reason
    assert ("degenerate" in r.reason) or ("too few" in r.reason)


def test_descriptor_matching_ratio_and_mutual():
    rng = np.random.default_rng(3)
    da = rng.integers(0, 256, (50, 32), dtype=np.uint8)
    db = da.copy()
    db[:, 0] ^= 1  # one flipped bit: still the nearest
    p = match_descriptors(da, db)
    assert len(p) == 50 and np.all(p[:, 0] == p[:, 1])
    dup = np.vstack([db, db[:5]])  # ambiguous: two equal candidates fail the ratio test
    p = match_descriptors(da, dup)
    assert set(range(5)).isdisjoint(p[:, 0]) and len(p) == 45
    nodes_a, nodes_b = np.arange(50) % 3, (np.arange(50) + 1) % 3  # direct index: no shared node
    assert len(match_descriptors(da, db, nodes_a=nodes_a, nodes_b=nodes_b)) == 0


def _real(seq, i):
    from mrslam.vo.stereo import stereo_features

    f = seq.read(i)
    sf = stereo_features(f.left, f.right, seq.calib)
    return FrameFeatures(sf.keypoints, sf.octaves, sf.descriptors, sf.points, depth_sigma=sf.depth_sigma)


def test_real_kitti_pair_agrees_with_independent_pnp(kitti_root):
    """Frames 0 and 10 verify, and agree with OpenCV's PnP RANSAC on the same stereo points.

    (The ground truth of these frames disagrees with vision by about 1 m; see the issue note.)"""
    from mrslam.io import KittiSequence

    seq = KittiSequence.open(kitti_root, "00")
    a, b = _real(seq, 0), _real(seq, 10)
    r = verify(a, b, seq.calib.K)
    assert r.accepted and r.inliers >= 30
    pairs = match_descriptors(a.descriptors, b.descriptors, 0.9, 80)
    ok = np.isfinite(b.points[pairs[:, 1]]).all(1)
    obj, img = b.points[pairs[ok, 1]].astype(float), a.keypoints[pairs[ok, 0]].astype(float)
    _ok, rv, tv, _inl = cv2.solvePnPRansac(obj, img, seq.calib.K, None, iterationsCount=2000,
                                           reprojectionError=2.0, confidence=0.999)
    assert np.linalg.norm(r.T_ab[:3, 3] - tv.ravel()) < 0.3
    assert r.T_ab[2, 3] > 6.0  # driving forward, frame 10 ahead of frame 0


def test_real_unrelated_places_are_rejected(kitti_root, euroc_dir):
    from mrslam.io import EurocSequence, KittiSequence

    kit = KittiSequence.open(kitti_root, "00")
    eu = EurocSequence.open(euroc_dir)
    k0, e0, e50 = _real(kit, 0), _real(eu, 0), _real(eu, 50)
    for a, b in ((k0, e0), (e50, k0)):
        r = verify(a, b, kit.calib.K)
        assert not r.accepted, r
    assert verify(e0, e50, eu.calib.K).accepted  # the same place (EuRoC's start is nearly static)


def test_guided_matching_with_no_candidates_is_empty():
    from place_recognition.verification import guided_pairs

    rng = np.random.default_rng(4)
    a, b, T, _ = _scene(rng, n=50, outlier_frac=0.0)
    b.descriptors[:] = ~a.descriptors  # every descriptor as far as it gets: nothing within the threshold
    assert guided_pairs(T, a, b, K, 4.0, 90, 0.9).shape == (0, 2)
    far = np.eye(4)
    far[2, 3] = -1000.0  # everything behind the camera
    assert guided_pairs(far, a, b, K, 4.0, 90, 0.9).shape == (0, 2)


def test_real_kitti_against_synthetic_city_is_rejected(kitti_root):
    from mrslam.io import KittiSequence
    from mrslam.sim.render import StereoRenderer
    from mrslam.sim.route import grid_route
    from mrslam.sim.simulate import KITTI00
    from mrslam.sim.world import build_world
    from mrslam.vo.stereo import stereo_features

    seq = KittiSequence.open(kitti_root, "00")
    real = [_real(seq, i) for i in (0, 10)]
    traj = grid_route(blocks=2, legs=4, seed=1)
    r = StereoRenderer(build_world(traj.poses, 1), KITTI00, seed=1)
    for i in (0, 60, 120):
        left, right, _ = r.render_stereo(traj.poses[i], frame=i)
        sf = stereo_features(left, right, KITTI00)
        syn = FrameFeatures(sf.keypoints, sf.octaves, sf.descriptors, sf.points, depth_sigma=sf.depth_sigma)
        for k in real:
            assert not verify(k, syn, seq.calib.K).accepted
            assert not verify(syn, k, seq.calib.K).accepted
    r.release()
