"""The checks of issue 36 (place_recognition.verification.checks): each test fails if its check is removed."""

import dataclasses

import cv2
import numpy as np

from place_recognition.verification import FrameFeatures, VerificationParams, verify
from place_recognition.verification.checks import pose_difference

K = np.array([[458.0, 0, 367.0], [0, 457.0, 248.0], [0, 0, 1.0]])  # EuRoC cam0-like
FB = 458.0 * 0.11  # 11 cm stereo baseline
# the checks off: the old verification
OFF = VerificationParams(second_ratio=0.0, split_chi2=float("inf"), min_visibility=0.0, min_coverage=0.0,
                         floor_t_m=0.0, floor_deg=0.0, cell_inliers=0)


def _proj(P):
    u = P @ K.T
    return u[:, :2] / u[:, 2:]


def _pose(yaw_deg, t):
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.array([0.0, np.radians(yaw_deg), 0.0]))[0]
    T[:3, 3] = t
    return T


def _frame(rng, P, kp_noise=0.3, disp_noise=0.2):
    """What a stereo camera measures of points P (its frame): noisy keypoints and disparities."""
    kp = _proj(P) + rng.normal(0, kp_noise, (len(P), 2))
    zn = FB / (FB / P[:, 2] + rng.normal(0, disp_noise, len(P)))
    pts = np.c_[(kp[:, 0] - K[0, 2]) * zn / K[0, 0], (kp[:, 1] - K[1, 2]) * zn / K[1, 1], zn]
    desc = rng.integers(0, 256, (len(P), 32), dtype=np.uint8)
    return FrameFeatures(kp.astype(np.float32), np.zeros(len(P), np.int8), desc, pts.astype(np.float32),
                         depth_sigma=(zn**2 / FB * disp_noise).astype(np.float32), fb=FB)


def _points(rng, n, z=(3.0, 7.0)):
    z = rng.uniform(*z, n)
    return np.c_[rng.uniform(-0.6, 0.6, n) * z, rng.uniform(-0.4, 0.4, n) * z, z]


def _matched(rng, Pa, Pb):
    """Frames a and b from corresponding points, a's descriptors copied to b (they match one-to-one)."""
    a, b = _frame(rng, Pa), _frame(rng, Pb)
    b.descriptors[:] = a.descriptors
    return a, b


def _aliased_scene(seed, n_true, n_alias, n_out=30):
    """Frame b's points matched in frame a under the true pose (n_true) and, on a repeated texture one period
    (0.6 m) to the side, under a pose shifted by that period (n_alias), plus random wrong matches."""
    rng = np.random.default_rng(seed)
    T = _pose(8.0, [0.3, 0.02, -0.4])
    shift = np.array([0.6, 0.0, 0.0])
    Pb = _points(rng, n_true + n_alias + n_out)
    Pa = Pb @ T[:3, :3].T + T[:3, 3]
    Pa[n_true:n_true + n_alias] += shift  # the copy of the texture one period away
    Pa[n_true + n_alias:] = _points(rng, n_out)
    a, b = _matched(rng, Pa, Pb)
    return a, b, T


def test_second_hypothesis_rejects_a_place_two_poses_explain():
    # the aliased pose has more support: without the check the verification accepts it, 0.6 m off
    for seed in range(3):
        a, b, T = _aliased_scene(seed, n_true=90, n_alias=130)
        old = verify(a, b, K, OFF)
        assert old.accepted and pose_difference(old.T_ab, T)[0] > 0.5, old.reason
        r = verify(a, b, K)
        assert not r.accepted and r.reason.startswith("ambiguous"), r.reason


def test_second_hypothesis_keeps_a_place_one_pose_explains():
    # the same scene without the repeated texture (random wrong matches instead): accepted, right, unchanged
    for seed in range(3):
        a, b, T = _aliased_scene(seed, n_true=150, n_alias=0, n_out=100)
        r = verify(a, b, K)
        assert r.accepted, r.reason
        dt, dr = pose_difference(r.T_ab, T)
        assert dt < 0.03 and dr < 0.5
        # and a second pose far weaker than the first does not reject it
        a, b, T = _aliased_scene(seed, n_true=150, n_alias=30)
        assert verify(a, b, K).accepted


def _split_scene(seed, n=400, bias_m=0.02):
    """Inliers that are not one rigid motion: the points on the image's left half moved by the true pose, those
    on the right half by the pose with its translation ``bias_m`` off sideways (an aliased patch, a depth bias):
    every point within the inlier gate of the compromise, whose error is about half the bias."""
    rng = np.random.default_rng(seed)
    T = _pose(5.0, [0.2, 0.0, -0.3])
    Pb = _points(rng, n, z=(4.0, 8.0))
    Pa = Pb @ T[:3, :3].T + T[:3, 3]
    right = _proj(Pa)[:, 0] > K[0, 2]
    Pa[right] += [bias_m, 0.0, 0.0]
    a, b = _matched(rng, Pa, Pb)
    return a, b, T


def _sigma_t(info):
    return float(np.sqrt(np.trace(np.linalg.inv(info)[3:6, 3:6])))


def test_split_halves_widen_the_covariance_of_inliers_that_disagree():
    ratios_old, ratios = [], []
    for seed in range(4):
        a, b, T = _split_scene(seed)
        old, r = verify(a, b, K, OFF), verify(a, b, K)
        assert old.accepted and r.accepted, (old.reason, r.reason)
        err = pose_difference(r.T_ab, T)[0]
        ratios_old.append(err / _sigma_t(old.information))
        ratios.append(err / _sigma_t(r.information))
        assert r.checks["split_chi2"] > 22.46
    # the old covariance is several times overconfident; the widened one covers the error
    assert np.median(ratios_old) > 2.5, ratios_old
    assert np.median(ratios) < 1.5 and max(ratios) < 2.0, ratios


def test_split_halves_leave_a_rigid_scene_alone():
    chi2 = []
    for seed in range(4):
        a, b, T = _split_scene(seed, bias_m=0.0)
        old, r = verify(a, b, K, VerificationParams(split_chi2=float("inf"))), verify(a, b, K)
        assert r.accepted
        chi2.append(r.checks["split_chi2"])
        assert np.allclose(r.information, old.information)
    assert np.median(chi2) < 12  # (6 dof: a consistent pose's halves agree within their covariance)


def test_second_hypothesis_in_sim3_when_asked():
    # a monocular side (Sim(3), no stereo constant): the same aliased place, the check on with checks_sim3
    a, b, T = _aliased_scene(0, n_true=90, n_alias=130)
    for f in (a, b):
        f.fb, f.depth_sigma = None, None
    sim3 = VerificationParams(fix_scale=False, min_inliers_sim3=40)
    old = verify(a, b, K, sim3)
    assert old.accepted and pose_difference(old.T_ab, T)[0] > 0.5, old.reason
    r = verify(a, b, K, VerificationParams(fix_scale=False, min_inliers_sim3=40, checks_sim3=True))
    assert not r.accepted and r.reason.startswith("ambiguous"), r.reason


def test_real_euroc_tuning_pair_25_43_wrong_pose_is_caught_by_the_split():
    # the tuning half's real pair 25/43 (every feature): at a 0.15 m gate, without the checks, a pose about 2 m /
    # 20 deg off is accepted on 67 inliers with a predicted sigma of 13 cm; the halves' disagreement widens it
    # and the gate rejects it (benchmarks/results/README.md, issue 36)
    from mrslam.config import Config
    from mrslam.io import EurocSequence
    from mrslam.io.euroc import interpolate
    from mrslam.io.trajectory import read_tum
    from mrslam.keyframes import frame_features
    from tests.conftest import need_data

    seq = EurocSequence.open(need_data("euroc", "V1_01_sparse"))
    evo = read_tum(need_data("euroc", "V1_01_micro", "groundtruth_tum.txt"))
    P, ok = interpolate(evo, seq.times[np.array([25, 43])], max_gap=0.1)
    assert ok.all()
    G = np.linalg.inv(P[0] @ seq.T_body_cam) @ (P[1] @ seq.T_body_cam)
    cfg = Config()
    a, b = frame_features(seq, 25, cfg), frame_features(seq, 43, cfg)
    gate = dict(max_sigma_t_m=0.15, max_sigma_r_deg=3.0)
    old = verify(a, b, seq.calib.K, dataclasses.replace(OFF, **gate))
    assert old.accepted and pose_difference(old.T_ab, G)[0] > 1.0, old.reason
    r = verify(a, b, seq.calib.K, VerificationParams(**gate))
    assert not r.accepted and r.checks["split_inflated"], r.reason


def _partly_matched_scene(seed, n=400, n_match=60, patch=False):
    """Frame a sees n points, all inside b's image under the true pose; only n_match of them (spread, or packed
    in one patch of a's image) have b's descriptor: a pose the rest of the shared view does not confirm."""
    rng = np.random.default_rng(seed)
    T = _pose(5.0, [0.2, 0.0, -0.3])
    Pb = _points(rng, n, z=(3.0, 6.0))
    Pa = Pb @ T[:3, :3].T + T[:3, 3]
    a, b = _frame(rng, Pa), _frame(rng, Pb)
    if patch:  # the n_match points nearest one corner of a's image
        sel = np.argsort(np.linalg.norm(a.keypoints - a.keypoints.min(0), axis=1))[:n_match]
    else:
        sel = rng.choice(n, n_match, replace=False)
    b.descriptors[sel] = a.descriptors[sel]
    return a, b, T


def test_visibility_rejects_a_pose_most_of_the_view_does_not_confirm():
    on = VerificationParams(min_visibility=0.5, min_coverage=0.0)
    for seed in range(3):
        a, b, T = _partly_matched_scene(seed, n_match=60)
        old = verify(a, b, K, OFF)
        assert old.accepted, old.reason  # 60 inliers: enough without the check
        assert old.checks["visibility_b"] < 0.2
        r = verify(a, b, K, on)
        assert not r.accepted and r.reason.startswith("not visible"), r.reason
        # the same view with most of it matched: accepted with the check
        a, b, T = _partly_matched_scene(seed, n_match=300)
        r = verify(a, b, K, on)
        assert r.accepted and r.checks["visibility_b"] > 0.7, r.reason
        assert pose_difference(r.T_ab, T)[0] < 0.03


def test_coverage_rejects_inliers_packed_in_one_patch():
    on = VerificationParams(min_coverage=0.3, min_visibility=0.0)
    for seed in range(3):
        a, b, T = _partly_matched_scene(seed, n_match=80, patch=True)
        old = verify(a, b, K, OFF)
        assert old.accepted, old.reason
        r = verify(a, b, K, on)
        assert not r.accepted and r.reason.startswith("inliers cover"), r.reason
        # as many inliers spread over the image: accepted
        a, b, T = _partly_matched_scene(seed, n_match=80)
        r = verify(a, b, K, on)
        assert r.accepted and r.checks["coverage_cells"] > 0.6, r.reason


def test_covariance_floor_widens_the_information_and_keeps_it_positive_definite():
    a, b, T = _partly_matched_scene(0, n_match=300)
    r0 = verify(a, b, K, OFF)
    r1 = verify(a, b, K, dataclasses.replace(OFF, floor_t_m=0.02, floor_deg=0.3))
    assert r0.accepted and r1.accepted
    np.testing.assert_allclose(r1.T_ab, r0.T_ab)
    C0, C1 = np.linalg.inv(r0.information), np.linalg.inv(r1.information)
    np.testing.assert_allclose(np.diag(C1)[3:6], np.diag(C0)[3:6] + 0.02**2, rtol=1e-6)
    np.testing.assert_allclose(np.diag(C1)[:3], np.diag(C0)[:3] + np.radians(0.3) ** 2, rtol=1e-6)
    np.testing.assert_allclose(r1.information, r1.information.T)
    assert np.linalg.eigvalsh(r1.information).min() > 0


def test_real_euroc_unrelated_5_17_is_rejected_by_the_coverage():
    # frames 5 and 17 of V1_01 sparse are over 3 m or 90 deg apart by ground truth (an unrelated pair of
    # bench_real_revisits): at a 0.15 m gate, every feature, 28 of 148 matches fit one pose, all in a few cells
    # of frame 5's image; without the coverage check it is accepted, with the default (0.135) rejected (the
    # second hypothesis off in both: run alone on these two frames it rejects the pair as well; so does the
    # disparity gate, off here too: with it only 13 matches fit the pose, too few)
    from mrslam.config import Config
    from mrslam.io import EurocSequence
    from mrslam.keyframes import frame_features
    from tests.conftest import need_data

    seq = EurocSequence.open(need_data("euroc", "V1_01_sparse"))
    cfg = Config()
    a, b = frame_features(seq, 5, cfg), frame_features(seq, 17, cfg)
    gate = dict(max_sigma_t_m=0.15, max_sigma_r_deg=3.0, second_ratio=0.0, disparity_gate=False)
    old = verify(a, b, seq.calib.K, VerificationParams(**gate, min_coverage=0.0))
    assert old.accepted and old.checks["coverage_cells"] < 0.135, old.reason
    r = verify(a, b, seq.calib.K, VerificationParams(**gate))
    assert not r.accepted and r.reason.startswith("inliers cover"), r.reason
    assert not verify(a, b, seq.calib.K, VerificationParams()).accepted


def test_cell_inliers_count_a_dense_patch_as_fewer_observations():
    # 300 inliers, 150 packed in one corner cell of the candidate's image: with at most 30 a cell counted the
    # information is below the uncapped one (the pose unchanged); spread evenly (at most ~15 a cell) it is not
    rng = np.random.default_rng(2)
    T = _pose(5.0, [0.2, 0.0, -0.3])
    for packed in (True, False):
        Pb = _points(rng, 300, z=(3.0, 6.0))
        if packed:  # half of the points in one small patch of the image
            Pb[:150] = np.c_[rng.uniform(-0.5, -0.45, 150), rng.uniform(-0.35, -0.3, 150), np.ones(150)] * \
                rng.uniform(3.0, 6.0, 150)[:, None]
        a, b = _matched(rng, Pb @ T[:3, :3].T + T[:3, 3], Pb)
        r0 = verify(a, b, K, OFF)
        r1 = verify(a, b, K, dataclasses.replace(OFF, cell_inliers=30))
        assert r0.accepted and r1.accepted and r0.inliers > 250
        np.testing.assert_allclose(r1.T_ab, r0.T_ab)
        ratio = np.trace(np.linalg.inv(r1.information)) / np.trace(np.linalg.inv(r0.information))
        if packed:
            assert ratio > 1.2, ratio
        else:
            assert abs(ratio - 1.0) < 1e-9, ratio


def test_cell_weights():
    from place_recognition.verification.stereo_ba import cell_weights

    k_all = np.array([[0.0, 0.0], [800.0, 600.0]])
    k_in = np.r_[np.full((40, 2), 10.0), [[400.0, 300.0]]]  # 40 in one cell, one alone
    w = cell_weights(k_in, k_all, 10)
    np.testing.assert_allclose(w[:40], 0.25)
    assert w[40] == 1.0
    np.testing.assert_array_equal(cell_weights(k_in, k_all, 0), 1.0)


def test_real_euroc_8_10_off_by_23_cm_on_a_checkerboard_is_rejected_with_the_cell_cap():
    # real EuRoC V1_01 sparse frames 8 and 10 (1.1 m and 35 deg apart, not a listed pair; every feature): 255
    # inliers, nearly all on the small checkerboard, give a pose 23 cm / 3.6 deg off at a predicted 5 cm when
    # every inlier counts as independent; with at most 30 a grid cell counted its predicted error passes the
    # 5 cm gate no more
    seq, (a, b), (Pa, Pb) = _euroc_sparse(8, 10)
    G = np.linalg.inv(Pa) @ Pb
    p = VerificationParams()
    assert p.cell_inliers == 30
    old = verify(a, b, seq.calib.K, dataclasses.replace(p, cell_inliers=0))
    assert old.accepted and old.inliers > 200 and pose_difference(old.T_ab, G)[0] > 0.15, old.reason
    new = verify(a, b, seq.calib.K, p)
    assert not new.accepted or pose_difference(new.T_ab, G)[0] < 0.05, new.reason


def test_disparity_gate_rejects_a_match_whose_depth_disagrees():
    # the keypoints agree under the true pose (the cameras 7 cm apart), but a third of frame a's depths are 30 %
    # off: the keypoint gate (its tolerance widened by the depth errors moved in) keeps most of them, the
    # disparity gate does not
    from place_recognition.verification.fitting import Correspondences

    rng = np.random.default_rng(5)
    T = _pose(1.0, [0.05, 0.0, -0.05])
    Pb = _points(rng, 300, z=(3.0, 6.0))
    a, b = _matched(rng, Pb @ T[:3, :3].T + T[:3, 3], Pb)
    bad = np.arange(0, 300, 3)
    a.points[bad] *= 1.3  # along a's rays: the keypoints unchanged
    pairs = np.stack([np.arange(300), np.arange(300)], 1)
    R, t, s = T[:3, :3][None], T[:3, 3][None], np.ones(1)
    old = Correspondences.of(a, b, pairs).inliers(R, t, s, K)[0]
    new = Correspondences.of(a, b, pairs, disparity=True).inliers(R, t, s, K)[0]
    good = np.setdiff1d(np.arange(300), bad)
    assert old[bad].mean() > 0.5  # the keypoint gate cannot see most of them
    assert new[bad].mean() < 0.1
    assert new[good].mean() > 0.85 and new[good].mean() >= old[good].mean() - 0.1


def test_disparity_gate_needs_both_frames_stereo():
    from place_recognition.verification.fitting import Correspondences

    rng = np.random.default_rng(6)
    T = _pose(3.0, [0.15, 0.0, -0.2])
    Pb = _points(rng, 50)
    a, b = _matched(rng, Pb @ T[:3, :3].T + T[:3, 3], Pb)
    pairs = np.stack([np.arange(50), np.arange(50)], 1)
    assert Correspondences.of(a, b, pairs, disparity=True).fb_a == FB
    assert Correspondences.of(dataclasses.replace(a, fb=None), b, pairs, disparity=True).fb_a is None
    assert Correspondences.of(a, b, pairs).fb_a is None


def _euroc_sparse(*ids):
    from mrslam.config import Config
    from mrslam.io import EurocSequence
    from mrslam.io.euroc import interpolate
    from mrslam.io.trajectory import read_tum
    from mrslam.keyframes import frame_features
    from tests.conftest import need_data

    seq = EurocSequence.open(need_data("euroc", "V1_01_sparse"))
    evo = read_tum(need_data("euroc", "V1_01_micro", "groundtruth_tum.txt"))
    P, ok = interpolate(evo, seq.times[np.array(ids)], max_gap=0.1)
    assert ok.all()
    poses = [p @ seq.T_body_cam for p in P]
    cfg = Config()
    return seq, [frame_features(seq, i, cfg) for i in ids], poses


def test_real_euroc_3_48_wrong_by_39_cm_without_the_disparity_gate():
    # real EuRoC V1_01 sparse frames 3 and 48 (2.3 m and 33 deg apart: not a listed revisit pair; frame 48 motion
    # blurred; every feature): with the keypoint gate alone a pose 39 cm / 4.2 deg off is accepted on 58 of 162
    # matches at a predicted 4.9 cm; with the disparity gate it is not accepted off
    seq, (a, b), (Pa, Pb) = _euroc_sparse(3, 48)
    G = np.linalg.inv(Pa) @ Pb
    p = VerificationParams()
    assert p.disparity_gate
    old = verify(a, b, seq.calib.K, dataclasses.replace(p, disparity_gate=False))
    assert old.accepted and pose_difference(old.T_ab, G)[0] > 0.3, old.reason
    new = verify(a, b, seq.calib.K, p)
    assert not new.accepted or pose_difference(new.T_ab, G)[0] < 0.05, new.reason


def test_real_euroc_tuning_pair_24_31_accepted_right_at_most_seeds_with_the_disparity_gate():
    # the tuning half's 24/31 (every feature, 35 deg apart, most matches on a small checkerboard): with the keypoint
    # gate alone 4 of 6 RANSAC seeds end rejected (RANSAC's best consensus a pose 3 m / 70 deg off that
    # explains as many matches as the right one, its guided matches then collapse); with the disparity gate 5
    # of 6 end accepted, within 7 cm
    seq, (a, b), (Pa, Pb) = _euroc_sparse(24, 31)
    G = np.linalg.inv(Pa) @ Pb

    def right(p):
        out = 0
        for s in range(6):
            r = verify(a, b, seq.calib.K, dataclasses.replace(p, seed=s))
            out += r.accepted and pose_difference(r.T_ab, G)[0] < 0.07
        return out

    assert right(VerificationParams(disparity_gate=False)) <= 3
    assert right(VerificationParams()) >= 5
