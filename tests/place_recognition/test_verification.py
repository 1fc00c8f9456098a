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
    from mrslam.config import Config
    from mrslam.io import KittiSequence
    from mrslam.keyframes import as_received, payload_of

    seq = KittiSequence.open(kitti_root, "00")
    a, b = _real(seq, 0), _real(seq, 10)
    r = verify(a, b, seq.calib.K)
    assert r.accepted and r.inliers >= 30
    lean = verify(a, as_received(b, seq.calib.K, payload_of(Config())), seq.calib.K)  # the default full query
    assert lean.accepted and np.linalg.norm(lean.T_ab[:3, 3] - r.T_ab[:3, 3]) < 0.1
    pairs = match_descriptors(a.descriptors, b.descriptors, 0.9, 80)
    ok = np.isfinite(b.points[pairs[:, 1]]).all(1)
    obj, img = b.points[pairs[ok, 1]].astype(float), a.keypoints[pairs[ok, 0]].astype(float)
    _ok, rv, tv, _inl = cv2.solvePnPRansac(obj, img, seq.calib.K, None, iterationsCount=2000,
                                           reprojectionError=2.0, confidence=0.999)
    assert np.linalg.norm(r.T_ab[:3, 3] - tv.ravel()) < 0.3
    assert r.T_ab[2, 3] > 6.0  # driving forward, frame 10 ahead of frame 0


def _opencv_matches(da, db, ratio, max_hamming, mutual):
    """The reference: OpenCV's brute-force matcher, k = 2 ratio test, reverse nearest neighbour."""
    bf = cv2.BFMatcher(cv2.NORM_HAMMING)
    out = [(m[0].queryIdx, m[0].trainIdx) for m in bf.knnMatch(da, db, k=2)
           if m[0].distance <= max_hamming and m[0].distance < ratio * m[1].distance]
    if mutual:
        back = {m.queryIdx: m.trainIdx for m in bf.match(db, da)}
        out = [(i, j) for i, j in out if back[j] == i]
    return np.array(out, np.int64).reshape(-1, 2)


def test_descriptor_matching_equals_opencv_brute_force_on_real_frames(kitti_root, euroc_dir):
    """The vectorised matcher finds exactly OpenCV's brute-force matches (nearest of equals first) on
    real KITTI and EuRoC ORB descriptors, repeated descriptors (exact ties) included."""
    from mrslam.io import EurocSequence, KittiSequence

    kit, eu = KittiSequence.open(kitti_root, "00"), EurocSequence.open(euroc_dir)
    k0, k5, e0, e30 = (_real(s, i).descriptors for s, i in ((kit, 0), (kit, 5), (eu, 0), (eu, 30)))
    tied = np.vstack([k0, k0[:40], k5[:40]])
    cases = [(k0, k5), (k5, k0), (e0, e30), (k0, e0), (tied, tied[::-1].copy()), (tied, k5)]
    for da, db in cases:
        for ratio, hmax, mutual in ((0.8, 64, True), (0.75, 50, True), (0.9, 80, False), (1.01, 256, True)):
            got = match_descriptors(da, db, ratio, hmax, mutual)
            assert np.array_equal(got, _opencv_matches(da, db, ratio, hmax, mutual)), (len(da), len(db), ratio)
    assert len(match_descriptors(k0, k5)) > 100  # (real frames 0.5 s apart: many matches to compare)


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


# ----------------------------------------------------------------------------- two-view stereo bundle adjustment
FB = K[0, 0] * 0.5372


def _stereo_views(rng, n=150, disp_noise=0.0):
    """True points in a, T_ab, and each frame's keypoints + stereo-triangulated points (noisy disparity)."""
    R = cv2.Rodrigues(np.array([0.01, 0.25, 0.02]))[0]
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, [0.8, -0.1, 3.0]
    Xa = np.c_[rng.uniform(-12, 12, n), rng.uniform(-3, 2, n), rng.uniform(6, 45, n)]
    Xb = (Xa - T[:3, 3]) @ R  # x_a = R x_b + t
    front = Xb[:, 2] > 2.0  # seen by both cameras
    Xa, Xb = Xa[front], Xb[front]

    def observe(X):
        k = _proj(X)
        d = FB / X[:, 2] + rng.normal(0, disp_noise, len(X))
        z = FB / d
        P = np.c_[(k - K[:2, 2]) / K[0, 0] * z[:, None], z]
        return k, P

    ka, Pa = observe(Xa)
    kb, Pb = observe(Xb)
    return T, ka, Pa, kb, Pb


def test_stereo_ba_recovers_the_pose_from_a_perturbed_start():
    from place_recognition.verification import stereo_two_view_ba

    rng = np.random.default_rng(3)
    T, ka, Pa, kb, Pb = _stereo_views(rng)
    D = np.eye(4)
    D[:3, :3] = cv2.Rodrigues(np.array([0.02, -0.03, 0.01]))[0]
    D[:3, 3] = [0.3, -0.2, 0.4]
    ones = np.ones(len(ka))
    T_est = stereo_two_view_ba(T @ D, Pa, ka, ones, FB, Pb, kb, ones, FB, K, rel_tol=1e-12, iterations=30)
    assert np.linalg.norm(T_est[:3, 3] - T[:3, 3]) < 1e-4
    assert np.abs(T_est[:3, :3] - T[:3, :3]).max() < 1e-5


def test_stereo_ba_beats_the_3d_fit_under_disparity_noise():
    """Depth noise (0.3 px of disparity) biases a 3-D point fit; the bundle adjustment, which
    re-estimates every point from both stereo views, is several times closer to the truth."""
    from place_recognition.verification import stereo_two_view_ba, umeyama_batch

    rng = np.random.default_rng(5)
    e_fit, e_ba = [], []
    for _ in range(10):
        T, ka, Pa, kb, Pb = _stereo_views(rng, disp_noise=0.3)
        w = 1.0 / (Pa[:, 2] ** 4 + Pb[:, 2] ** 4)  # inverse depth variances (sigma_z ~ z^2)
        R, t, _s, _ok = umeyama_batch(Pa[None], Pb[None], with_scale=False, w=w[None])
        T0 = np.eye(4)
        T0[:3, :3], T0[:3, 3] = R[0], t[0]
        ones = np.ones(len(ka))
        T1 = stereo_two_view_ba(T0, Pa, ka, ones, FB, Pb, kb, ones, FB, K)
        e_fit.append(np.linalg.norm(T0[:3, 3] - T[:3, 3]))
        e_ba.append(np.linalg.norm(T1[:3, 3] - T[:3, 3]))
    assert np.mean(e_ba) < 0.5 * np.mean(e_fit), (np.mean(e_ba), np.mean(e_fit))


def test_stereo_ba_weighs_a_disparity_known_better_than_the_keypoint():
    """A wall 4.5-5.5 m away seen from 1 m apart through an 11 cm baseline (EuRoC's), keypoints repeatable to 1 px
    across the views but disparities matched to 0.25 px along their rows: told the disparity's std, the
    bundle adjustment is closer to the truth (mean squared error about half) than with u_l and u_r as
    independent 1 px measurements, which under-weigh the depth that tells a rotation about the wall from a
    translation; and its information predicts that error."""
    from place_recognition.verification import stereo_pose_information, stereo_two_view_ba

    rng = np.random.default_rng(21)
    Ke = np.array([[436.0, 0, 364.0], [0, 436.0, 256.0], [0, 0, 1.0]])  # EuRoC's rectified camera
    fb = Ke[0, 0] * 0.11
    R = cv2.Rodrigues(np.array([0.0, 0.17, 0.0]))[0]
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, [1.0, 0.0, 0.1]
    n = 150
    Xa = np.c_[rng.uniform(-3, 3, n), rng.uniform(-1.5, 1.5, n), rng.uniform(4.5, 5.5, n)]
    Xb = (Xa - T[:3, 3]) @ R

    def observe(X):
        k = (X @ Ke.T)[:, :2] / X[:, 2:] + rng.normal(0, 1.0, (len(X), 2))
        z = fb / (fb / X[:, 2] + rng.normal(0, 0.25, len(X)))
        return k, np.c_[(k - Ke[:2, 2]) / Ke[0, 0] * z[:, None], z]

    s, sd = np.ones(n), np.full(n, 0.25)
    e_old, e_new, pred = [], [], []
    for _ in range(20):
        ka, Pa = observe(Xa)
        kb, Pb = observe(Xb)
        T_old = stereo_two_view_ba(T, Pa, ka, s, fb, Pb, kb, s, fb, Ke, iterations=15, rel_tol=1e-9)
        T_new = stereo_two_view_ba(T, Pa, ka, s, fb, Pb, kb, s, fb, Ke, iterations=15, rel_tol=1e-9, da=sd, db=sd)
        e_old.append(float(np.sum((T_old[:3, 3] - T[:3, 3]) ** 2)))
        E = np.linalg.inv(T) @ T_new
        e_new.append(float(E[:3, 3] @ E[:3, 3]))
        C = np.linalg.inv(stereo_pose_information(T_new, Pa, ka, s, fb, Pb, kb, s, fb, Ke, da=sd, db=sd))
        pred.append(float(np.trace(C[3:, 3:])))
    print(f"RMS translation error: u_l/u_r model {np.sqrt(np.mean(e_old)):.3f} m, disparity model "
          f"{np.sqrt(np.mean(e_new)):.3f} m, predicted {np.sqrt(np.mean(pred)):.3f} m")
    assert np.mean(e_new) < 0.7 * np.mean(e_old), (np.mean(e_new), np.mean(e_old))
    assert 0.5 < np.mean(e_new) / np.mean(pred) < 2.0, np.mean(e_new) / np.mean(pred)


# ----------------------------------------------------------------------------- real data against references
def _kitti_poses(path, n=11):
    from mrslam.io import read_kitti

    return read_kitti(path).poses[:n]


def _rot_deg(R):
    from mrslam.metrics import rotation_angle_deg

    return rotation_angle_deg(R)


def test_real_kitti_pairs_agree_with_the_published_estimates(kitti_root):
    """Frames 0/1 .. 0/6 of real KITTI 00 (0.7-4.3 m apart) against the published ORB-SLAM and S-PTAM
    trajectories of the same frames (../shared/data/kitti/estimates; the ground truth of these first frames is
    contradicted by both, see the VO tests). The two disagree with each other by 4-14 cm here, mostly in
    scale (4.29 against 4.43 m at 0/6): each verified translation lies within 3 cm of the segment between
    theirs, its rotation within 0.2 deg of ORB-SLAM's. 0/2 was rejected before the LO-RANSAC refit (scale
    0.906 from a far-point-only inlier set)."""
    from mrslam.config import Config
    from mrslam.io import KittiSequence
    from mrslam.keyframes import as_received, frame_features, payload_of

    seq = KittiSequence.open(kitti_root, "00")
    orb = _kitti_poses(kitti_root / "estimates" / "00_orbslam.txt")
    spt = _kitti_poses(kitti_root / "estimates" / "00_sptam.txt")
    cfg = Config()
    f0 = frame_features(seq, 0, cfg)
    seg, er = [], []
    for j in range(1, 7):  # frame j as the query, as frame 0's robot receives it (the default lean payload)
        r = verify(f0, as_received(frame_features(seq, j, cfg), seq.calib.K, payload_of(cfg)), seq.calib.K)
        assert r.accepted, (j, r.reason)
        ta = (np.linalg.inv(orb[0]) @ orb[j])[:3, 3]
        tb = (np.linalg.inv(spt[0]) @ spt[j])[:3, 3]
        lam = np.clip((r.T_ab[:3, 3] - ta) @ (tb - ta) / ((tb - ta) @ (tb - ta)), 0.0, 1.0)
        seg.append(float(np.linalg.norm(r.T_ab[:3, 3] - (ta + lam * (tb - ta)))))
        er.append(_rot_deg(np.linalg.inv(np.linalg.inv(orb[0]) @ orb[j]) @ r.T_ab))
    assert max(seg) < 0.03, seg
    assert max(er) < 0.2, er


def test_real_euroc_widest_pairs_match_the_ground_truth(euroc_dir):
    """The widest-rotation and widest-translation pairs among the 95 real EuRoC frames, through the
    rectification, against the body ground truth moved to the rectified camera by T_BS."""
    from mrslam.config import Config
    from mrslam.io import EurocSequence
    from mrslam.keyframes import frame_features

    seq = EurocSequence.open(euroc_dir)
    P = seq.groundtruth().poses
    rel = [(_rot_deg(np.linalg.inv(P[i]) @ P[j]), float(np.linalg.norm(P[j][:3, 3] - P[i][:3, 3])), i, j)
           for i in range(len(P)) for j in range(i + 1, len(P))]
    cfg = Config()
    for _a, _d, i, j in (max(rel), max(rel, key=lambda x: x[1])):
        r = verify(frame_features(seq, i, cfg), frame_features(seq, j, cfg), seq.calib.K)
        assert r.accepted, r.reason
        E = np.linalg.inv(np.linalg.inv(P[i]) @ P[j]) @ r.T_ab
        assert np.linalg.norm(E[:3, 3]) < 0.05 and _rot_deg(E) < 1.5, (i, j, E)


def test_viewpoint_pairs_through_the_real_euroc_cameras(euroc_dir, tmp_path):
    """Rendered loop pairs 0-10 deg apart, through EuRoC V1_01's real cameras (distortion, T_BS,
    11 cm baseline) as a raw ASL folder, verified after our rectification: all accepted within
    5 cm and 1.5 deg of ground truth (benchmarks/bench_viewpoint.py measures 0-40 deg)."""
    from mrslam.config import Config
    from mrslam.io import EurocSequence
    from mrslam.keyframes import frame_features
    from mrslam.sim.viewpoint import load_pairs, render_viewpoint_pairs

    out = tmp_path / "vp"
    render_viewpoint_pairs(out, euroc_dir, [0.0, 10.0], seed=3, pairs_per_angle=2)
    seq = EurocSequence.open(out)
    assert seq.raw[0].dist[0] < -0.2  # the real radial distortion, not an ideal camera
    cfg = Config()
    pairs = load_pairs(out)
    assert len(pairs) == 4
    for p in pairs:
        i, j = p["frames"]
        gt = seq.groundtruth(np.array([i, j])).poses
        G = np.linalg.inv(gt[0]) @ gt[1]
        assert _rot_deg(G) > p["angle_deg"] - 4.0  # the views really are that far apart
        r = verify(frame_features(seq, i, cfg), frame_features(seq, j, cfg), seq.calib.K)
        assert r.accepted, (p, r.reason)
        E = np.linalg.inv(G) @ r.T_ab
        assert np.linalg.norm(E[:3, 3]) < 0.05 and _rot_deg(E) < 1.5, (p, E)


def test_viewpoint_pairs_bad_arguments_are_clear_errors(tmp_path):
    from mrslam.errors import CalibrationError, DatasetError
    from mrslam.sim.viewpoint import render_viewpoint_pairs

    with pytest.raises(DatasetError, match="0-120 deg"):
        render_viewpoint_pairs(tmp_path / "vp", tmp_path, [10.0, 200.0])
    with pytest.raises(CalibrationError, match="sensor.yaml not found"):
        render_viewpoint_pairs(tmp_path / "vp", tmp_path / "nowhere", [10.0])
    assert not (tmp_path / "vp").exists()  # nothing written


def test_stereo_ba_on_degenerate_input_returns_the_start_not_an_exception():
    from place_recognition.verification import stereo_two_view_ba

    rng = np.random.default_rng(8)
    T, ka, Pa, kb, Pb = _stereo_views(rng, n=40)
    ones = np.ones(len(ka))
    behind = T.copy()
    behind[2, 3] = 60.0  # b far ahead: every point behind its camera
    assert np.array_equal(stereo_two_view_ba(behind, Pa, ka, ones, FB, Pb, kb, ones, FB, K), behind)
    one = slice(0, 1)  # a single correspondence: 6 pose unknowns, 3 constraints left after its point
    out = stereo_two_view_ba(T, Pa[one], ka[one], ones[one], FB, Pb[one], kb[one], ones[one], FB, K)
    assert out.shape == (4, 4) and np.all(np.isfinite(out))


def test_stereo_pose_information_predicts_the_actual_error():
    """With sigma = 0.5 px noise on every stereo coordinate (u_l, u_r, v) in both frames, the Schur-complement
    information of the BA's pose predicts its translation error (mean squared, 40 draws) within a factor 2;
    J^T J with the points held fixed claims several times more precision than there is."""
    from place_recognition.verification import _information, stereo_pose_information, stereo_two_view_ba

    rng = np.random.default_rng(11)
    sig = 0.5
    R = cv2.Rodrigues(np.array([0.01, 0.2, 0.02]))[0]
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, [0.6, -0.1, 2.5]
    Xa = np.c_[rng.uniform(-8, 8, 120), rng.uniform(-3, 2, 120), rng.uniform(5, 30, 120)]
    Xb = (Xa - T[:3, 3]) @ R
    keep = Xb[:, 2] > 2.0
    Xa, Xb = Xa[keep], Xb[keep]

    def observe(X):
        ul0 = K[0, 0] * X[:, 0] / X[:, 2] + K[0, 2]
        ul = ul0 + rng.normal(0, sig, len(X))
        ur = ul0 - FB / X[:, 2] + rng.normal(0, sig, len(X))  # independent noise, as the BA's model says
        v = K[1, 1] * X[:, 1] / X[:, 2] + K[1, 2] + rng.normal(0, sig, len(X))
        z = FB / (ul - ur)
        P = np.c_[(ul - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z]
        return np.c_[ul, v], P

    s = np.full(len(Xa), sig)
    err2, pred_schur, pred_fixed = [], [], []
    for _ in range(40):
        ka, Pa = observe(Xa)
        kb, Pb = observe(Xb)
        T1 = stereo_two_view_ba(T, Pa, ka, s, FB, Pb, kb, s, FB, K, iterations=10, rel_tol=1e-9)
        E = np.linalg.inv(T) @ T1  # right perturbation: T1 = T Exp(xi)
        err2.append(float(E[:3, 3] @ E[:3, 3]))
        C = np.linalg.inv(stereo_pose_information(T1, Pa, ka, s, FB, Pb, kb, s, FB, K))
        pred_schur.append(float(np.trace(C[3:, 3:])))
        Cf = np.linalg.inv(_information(T1, Pa, Pb, ka, kb, s, s, K, with_scale=False))
        pred_fixed.append(float(np.trace(Cf[3:, 3:])))
    ratio = np.mean(err2) / np.mean(pred_schur)
    print(f"MSE / predicted: Schur {ratio:.2f}, fixed points {np.mean(err2) / np.mean(pred_fixed):.2f}")
    assert 0.5 < ratio < 2.0, ratio
    assert np.mean(err2) / np.mean(pred_fixed) > 2.0, np.mean(err2) / np.mean(pred_fixed)


# ----------------------------------------------------------------------------- Sim(3): monocular map points
def _mono_views(rng, s=2.5, n=200, depth_noise=0.08):
    """Two monocular maps of one scene: exact keypoints, map points whose depths are off by a relative
    ``depth_noise`` (a monocular map's worst coordinate), b's map in its own scale (x_a = s R x_b + t)."""
    R = cv2.Rodrigues(np.array([0.02, 0.2, -0.01]))[0]
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = s * R, [0.6, -0.1, 2.0]
    Xa = np.c_[rng.uniform(-12, 12, n), rng.uniform(-3, 2, n), rng.uniform(6, 40, n)]
    Xb = (Xa - T[:3, 3]) @ R / s
    keep = Xb[:, 2] > 0.5
    Xa, Xb = Xa[keep], Xb[keep]
    ka, kb = _proj(Xa), _proj(Xb)
    Pa = Xa * (1 + rng.normal(0, depth_noise, len(Xa)))[:, None]  # along the ray: the keypoint stays exact
    Pb = Xb * (1 + rng.normal(0, depth_noise, len(Xb)))[:, None]
    return T, ka, Pa, kb, Pb


def test_sim3_refinement_on_reprojections_beats_the_3d_fit_on_noisy_map_depths():
    """Depth-weighted Umeyama on map points with 8 % depth noise, then the reprojection refinement
    (points fixed, ORB-SLAM's Sim3 optimisation): rotation and scale several times closer to the truth."""
    from mrslam.metrics import rotation_angle_deg
    from place_recognition.verification import sim3_refine, umeyama_batch

    rng = np.random.default_rng(11)
    e_fit, e_ref, s_fit, s_ref = [], [], [], []
    for _ in range(8):
        T, ka, Pa, kb, Pb = _mono_views(rng)
        R, t, s, ok = umeyama_batch(Pa[None], Pb[None], with_scale=True)
        assert ok[0]
        T0 = np.eye(4)
        T0[:3, :3], T0[:3, 3] = s[0] * R[0], t[0]
        ones = np.ones(len(ka))
        T1 = sim3_refine(T0, Pa, Pb, ka, kb, ones, ones, K)
        for Te, e, se in ((T0, e_fit, s_fit), (T1, e_ref, s_ref)):
            sc = np.cbrt(np.linalg.det(Te[:3, :3]))
            e.append(rotation_angle_deg((Te[:3, :3] / sc).T @ (T[:3, :3] / 2.5)))
            se.append(abs(sc / 2.5 - 1))
    assert np.mean(e_ref) < 0.3 * np.mean(e_fit), (np.mean(e_ref), np.mean(e_fit))
    assert np.mean(s_ref) < 0.5 * np.mean(s_fit), (np.mean(s_ref), np.mean(s_fit))


def test_sim3_verification_needs_more_inliers_than_se3():
    """A scale-free (Sim(3)) verification is held to min_inliers_sim3 (40, ORB-SLAM's), SE(3) to min_inliers."""
    a, b, T, inl = _scene(np.random.default_rng(4), n=60, outlier_frac=0.45)
    assert 20 <= inl.sum() < 40
    assert verify(a, b, K, VerificationParams(fix_scale=True)).accepted
    r = verify(a, b, K, VerificationParams(fix_scale=False))
    assert not r.accepted and "too few inliers" in r.reason and "< 40" in r.reason, r.reason
    assert verify(a, b, K, VerificationParams(fix_scale=False, min_inliers_sim3=20)).accepted


def _far_scene(seed: int, n_far: int = 300, n_near: int = 12, n_out: int = 100):
    """A stereo pair that mostly sees far points (40-80 m: disparity noise makes their depths metres off, and
    their depth sigmas say so) and a few near ones (6-14 m), a third of the matches wrong."""
    rng = np.random.default_rng(seed)
    fb, sd_px = 718.856 * 0.537, 0.3
    z = np.r_[rng.uniform(40, 80, n_far), rng.uniform(6, 14, n_near)]
    Pb = np.c_[rng.uniform(-0.85, 0.85, len(z)) * z, rng.uniform(-0.25, 0.25, len(z)) * z, z]
    R, t = cv2.Rodrigues(np.array([0.0, np.radians(10), 0.0]))[0], np.array([1.5, 0.1, -3.0])
    Pa = Pb @ R.T + t

    def frame(P):  # what a stereo camera measures: noisy keypoints and disparities, and its depth sigma
        kp = _proj(P) + rng.normal(0, 0.5, (len(P), 2))
        zn = fb / (fb / P[:, 2] + rng.normal(0, sd_px, len(P)))
        pts = np.c_[(kp[:, 0] - K[0, 2]) * zn / K[0, 0], (kp[:, 1] - K[1, 2]) * zn / K[1, 1], zn]
        return FrameFeatures(kp.astype(np.float32), np.zeros(len(P), np.int8), np.zeros((len(P), 32), np.uint8),
                             pts.astype(np.float32), depth_sigma=(zn**2 / fb * sd_px).astype(np.float32), fb=fb)

    pairs = np.stack([np.arange(len(z))] * 2, 1)
    wrong = rng.choice(len(z), n_out, replace=False)
    pairs[wrong, 0] = rng.permutation(pairs[wrong, 0])
    return frame(Pa), frame(Pb), t, pairs


def test_a_far_point_pose_is_searched_again_near_first():
    # a minimal sample of three far points makes a translation metres off that most far points still fit: the
    # first search often ends on it (rejected: poorly constrained); the second, sampling near points first,
    # finds the pose
    # (under the absolute gate alone: the relative one, 5 % of these 3.4 m, accepts the first search's poses,
    # within 6 cm, and the second search is not needed)
    from place_recognition.verification import pipeline as ver

    p = VerificationParams(max_sigma_t_rel=0.0)
    first, final = [], []
    for seed in range(30):
        a, b, t, pairs = _far_scene(seed)
        first.append(ver._estimate(a, b, K, p, pairs, np.arange(len(pairs)), 0.0, near_first=False))
        final.append(verify(a, b, K, p, pairs=pairs))
    trapped = [i for i, r in enumerate(first) if r.reason.startswith(ver.POORLY_CONSTRAINED)]
    assert len(trapped) >= 5  # (else this scene tests nothing)
    assert sum(final[i].accepted for i in trapped) >= len(trapped) - 3
    # the second search's pose is taken only on more support than the first's
    assert all(final[i].inliers > first[i].inliers for i in trapped if final[i].accepted)
    for f, r in zip(first, final, strict=True):
        if f.accepted:  # an accepted first search is the result, untouched
            assert r.accepted and np.array_equal(r.T_ab, f.T_ab)
        if r.accepted:
            assert np.linalg.norm(r.T_ab[:3, 3] - t) < 0.1


def test_a_query_from_another_camera_verifies_as_from_the_same_one_on_real_kitti(kitti_root):
    """A robot of another camera: real KITTI 00 frames 3 and 5 resized and cropped (other fx, fy, cx, cy: a
    new camera, same rays), their features from those images, sent through the wire with their camera
    (every feature and the default lean payload), verified by frame 0's robot in its own camera: accepted,
    within 5 cm / 0.15 deg of the same-camera verification. Taken in the receiver's camera instead (what a
    query naming no camera gets, what every query got before the camera travelled) they are rejected."""
    from mrslam.config import Config
    from mrslam.io import KittiSequence
    from mrslam.io.common import StereoCalib
    from mrslam.keyframes import frame_features, payload_of
    from mrslam.net.codec import MsgType, decode, encode
    from mrslam.net.messages import full_query_fields, full_query_from
    from mrslam.query import FULL, full_query_of
    from mrslam.vo.stereo import stereo_features

    seq = KittiSequence.open(kitti_root, "00")
    cfg, K = Config(), seq.calib.K
    a = frame_features(seq, 0, cfg)
    for j in (3, 5):
        ref = verify(a, frame_features(seq, j, cfg), K)
        assert ref.accepted, ref.reason
        f = seq.read(j)
        for s, crop in ((0.8, 40), (1.0, 60)):
            left, right = (cv2.resize(im, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)[:, crop:]
                           for im in (f.left, f.right))
            K2 = K.copy()
            K2[:2] *= s
            K2[0, 2] -= crop
            cal = StereoCalib(K2, seq.calib.baseline, left.shape[1], left.shape[0])
            sf = stereo_features(left, right, cal, cfg.vo.n_features, cfg.vo.min_disparity, cfg.vo.max_disparity,
                                 cfg.vo.fast_threshold)
            for pay in (FULL, payload_of(cfg)):
                fq = full_query_of(1, j, 0.0, 0.0, sf.keypoints, sf.octaves, sf.descriptors, sf.points,
                                   cal.fx * cal.baseline, payload=pay, K=K2)
                m = decode(encode(MsgType.VERIFICATION_QUERY, 1, 1, 0, 0, **full_query_fields(fq)), 1)
                r = verify(a, full_query_from(m, K).features, K)
                assert r.accepted, (j, s, crop, pay.kind, r.reason)
                E = np.linalg.inv(ref.T_ab) @ r.T_ab
                assert np.linalg.norm(E[:3, 3]) < 0.05 and _rot_deg(E) < 0.15, (j, s, crop, pay.kind, E)
                # what a receiver made of it before the camera travelled: its depths back-projected through
                # the receiver's camera, its keypoints taken in the receiver's pixels
                fields = full_query_fields(fq) | dict(cam_fx=0.0, cam_fy=0.0, cam_cx=0.0, cam_cy=0.0)
                blind = full_query_from(decode(encode(MsgType.VERIFICATION_QUERY, 1, 1, 0, 0, **fields), 1), K)
                assert blind.features.camera is None
                assert not verify(a, blind.features, K).accepted, (j, s, crop, pay.kind)
