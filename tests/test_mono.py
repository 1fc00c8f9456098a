"""Monocular VO: two-view initialisation on known geometry, and the VO on the real KITTI 00 left images."""

import json

import numpy as np
import pytest

from mrslam.vo.mono import two_view
from tests.conftest import need_data

K = np.array([[718.856, 0, 607.19], [0, 718.856, 185.22], [0, 0, 1.0]])


def _project(T_cam_world, X):
    Xc = X @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    uv = Xc @ K.T
    return uv[:, :2] / uv[:, 2:3], Xc[:, 2]


def _motion(deg, t):
    a = np.radians(deg)
    T = np.eye(4)  # T_a_b: camera b in camera a's frame (a yaw and a translation)
    T[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    T[:3, 3] = t
    return T


@pytest.mark.parametrize("scene", ["street", "wall"])
def test_two_view_recovers_a_known_motion(scene):
    """A street (depth spread over 5-40 m) is an essential-matrix scene, a wall facing the camera a homography
    scene: both recover the relative pose (translation up to scale) and triangulate the points."""
    rng = np.random.default_rng(3)
    n = 400
    if scene == "street":
        X = np.c_[rng.uniform(-15, 15, n), rng.uniform(-3, 2, n), rng.uniform(5, 40, n)]
    else:
        X = np.c_[rng.uniform(-8, 8, n), rng.uniform(-3, 3, n), np.full(n, 12.0)]
    T_ab = _motion(3.0, [1.2, 0.0, 0.6])  # (enough sideways motion that most points have > 1 deg parallax)
    ua, za = _project(np.eye(4), X)
    ub, zb = _project(np.linalg.inv(T_ab), X)
    keep = (za > 0) & (zb > 0) & (ua[:, 0] > 0) & (ua[:, 0] < 1241) & (ub[:, 0] > 0) & (ub[:, 0] < 1241)
    noise = rng.normal(0, 0.5, (n, 2))
    pa, pb = ua[keep] + noise[keep], ub[keep] + rng.normal(0, 0.5, (int(keep.sum()), 2))
    out = two_view(K, pa, pb)
    assert out is not None
    T, model, good = out
    assert model == ("essential" if scene == "street" else "homography")
    R_err = np.degrees(np.arccos(np.clip((np.trace(T[:3, :3].T @ T_ab[:3, :3]) - 1) / 2, -1, 1)))
    t_true = T_ab[:3, 3] / np.linalg.norm(T_ab[:3, 3])
    assert R_err < 1.0, R_err  # (before any bundle adjustment)
    assert np.degrees(np.arccos(np.clip(T[:3, 3] @ t_true, -1, 1))) < 3.0
    assert good.sum() > 0.8 * keep.sum()


def test_two_view_refuses_too_few_matches():
    rng = np.random.default_rng(0)
    pa = rng.uniform(0, 500, (20, 2))
    assert two_view(K, pa, pa + 5.0) is None


def test_mono_vo_on_real_kitti_left_images(tmp_path):
    """Real KITTI 00 frames 500-599 (left camera only; the folder has no image_1, so mono is chosen): every
    frame tracked, ATE after Sim(3) alignment under 1 % of the path, scale steady."""
    need_data("kitti_mono", "sequences", "00", "image_0")
    from tests.conftest import run_cli

    root = need_data("kitti_mono")
    r = run_cli("vo", "--kitti", str(root), "--sequence", "00", "--frames", "500:600", "--out", str(tmp_path / "v"))
    assert r.returncode == 0, r.stderr
    assert "no right camera: monocular VO" in r.stdout
    rep = json.loads((tmp_path / "v" / "vo.json").read_text())
    print({k: v for k, v in rep.items() if k != "events"})
    assert rep["mono"] is True and rep["tracked"] == rep["frames"] == 100 and rep["tracking_losses"] == 0
    assert rep["ate_sim3_pct"] < 1.0 and 0.9 < rep["scale_drift"] < 1.1
    from mrslam.vo.keyframe import MapStore

    kfs = list(MapStore(tmp_path / "v" / "map"))
    assert len(kfs) == rep["keyframes"] > 10 and all(bool(k.extra["mono"]) for k in kfs)
    # each keyframe carries its map points in its camera frame (arbitrary scale), in front of the camera
    depth = np.concatenate([k.points_cam[np.isfinite(k.points_cam[:, 2]), 2] for k in kfs])
    assert len(depth) > 50 * len(kfs) and (depth > 0).all()


def test_verify_on_a_left_only_sequence_is_one_line():
    root = need_data("kitti_mono")
    from tests.conftest import run_cli

    r = run_cli("verify", "--kitti", str(root), "--sequence", "00", "--frames", "500", "505")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "no right camera" in r.stderr


def _mono_run(frames, relocalise=True, gaps=True):
    from mrslam.config import Config
    from mrslam.io import KittiSequence
    from mrslam.vo.mono import MonoVO
    from mrslam.vo.run import mono_report

    seq = KittiSequence.open(need_data("kitti_mono"), "00")
    c = seq.calib
    cfg = Config().vo
    if not relocalise:
        cfg.relocalise_keyframes = 0
    cfg.motion_frame_gaps = gaps
    vo = MonoVO(c.K, c.width, c.height, cfg)
    res = [vo.process(seq.read(int(i))) for i in frames]
    vo.finish()
    fr, P, seg = vo.trajectory()
    return vo, res, fr, seg, mono_report(seq, list(fr), list(P), list(seg))


def test_frames_skipped_in_a_real_turn_are_spanned_by_the_motion_model():
    """Real KITTI 00 560-619, a turn of up to 3.8 deg per frame, with frames 580-585 skipped: the motion model
    predicts over the seven frames' interval and the rotation bound spans them (vo.motion_frame_gaps): frame 586
    is tracked, no loss, no relocalisation, one segment."""
    frames = [f for f in range(560, 620) if not 580 <= f < 586]
    vo, res, fr, seg, rep = _mono_run(frames)
    by_frame = {r.frame: r for r in res}
    assert by_frame[586].status in ("ok", "keyframe") and not any(r.relocalised for r in res)
    assert vo.stats.lost == 0 and vo.stats.segments == 0 and set(seg.tolist()) == {0}
    assert len(fr) == len(frames) and rep["ate_sim3_m"] < 0.3, rep


def test_frames_skipped_in_a_real_turn_relocalise():
    """The same input with a one-frame motion model and bound (vo.motion_frame_gaps off): frame 586 is
    lost (the step looks like a 23 deg turn); frame 587 is found again on the segment's own keyframes, so
    the whole run is one segment in one unit (Sim(3) ATE 0.10 m when last run). Without relocalisation the
    same input ends in three segments."""
    frames = [f for f in range(560, 620) if not 580 <= f < 586]
    vo, res, fr, seg, rep = _mono_run(frames, gaps=False)
    by_frame = {r.frame: r for r in res}
    assert by_frame[586].status == "lost" and by_frame[587].relocalised
    assert "relocalised" in by_frame[587].message
    assert vo.stats.segments == 0 and vo.stats.relocalisations == 1 and set(seg.tolist()) == {0}
    assert len(fr) >= len(frames) - 2 and rep["frames_compared"] == len(fr)
    assert rep["ate_sim3_m"] < 0.3, rep
    kfs = vo.keyframes
    assert [k.index for k in kfs] == list(range(len(kfs))) and all(k.segment == 0 for k in kfs)
    vo0, *_ = _mono_run(frames, relocalise=False, gaps=False)
    assert vo0.stats.segments >= 1 and vo0.stats.relocalisations == 0


def test_relocalisation_fails_far_away_and_a_new_segment_starts():
    """The same turn's first 20 frames, then frames 700-719 (120 frames on: no keyframe sees them): the
    relocalisation finds nothing and a new segment (its own unit) starts."""
    frames = list(range(560, 580)) + list(range(700, 720))
    vo, res, fr, seg, rep = _mono_run(frames)
    assert vo.stats.relocalisations == 0 and vo.stats.segments == 1
    assert any(r.status == "new_segment" for r in res) and not any(r.relocalised for r in res)
    assert set(seg.tolist()) == {0, 1}


@pytest.mark.parametrize("motion", ["forward", "sideways", "exactly_sideways"])
def test_epipolar_matching_gives_the_all_against_all_matches(motion):
    """New points' matching: the candidates near each feature's epipolar line (match_epipolar), then the
    survivors' distances to all (nearest_of_all), give exactly the matches of all against all
    (match_descriptors) that pass the epipolar gate; with look-alike features elsewhere in the image, so that
    the distinctiveness among all (ratio, mutual) removes some that the candidates alone would keep."""
    from mrslam.vo.mono_init import CHI2_1, _score_f, epipolar_geometry, match_epipolar, nearest_of_all
    from place_recognition.verification import match_descriptors

    rng = np.random.default_rng(7)
    n = 700
    X = np.c_[rng.uniform(-15, 15, n), rng.uniform(-3, 2, n), rng.uniform(4, 40, n)]
    t = {"forward": [0.1, 0.0, 1.5], "sideways": [1.0, 0.05, 0.2], "exactly_sideways": [1.0, 0.0, 0.0]}[motion]
    T_b = _motion(2.0 if motion == "forward" else 0.0, t)  # T_odom_cam of b; a at the origin
    ua, za = _project(np.eye(4), X)
    ub, zb = _project(np.linalg.inv(T_b), X)
    keep = (za > 0) & (zb > 0)
    ua, ub = ua[keep] + rng.normal(0, 0.4, (keep.sum(), 2)), ub[keep] + rng.normal(0, 0.4, (keep.sum(), 2))
    m0 = len(ua)
    da = rng.integers(0, 256, (m0, 32), dtype=np.uint8)
    flip = (rng.random((m0, 32, 8)) < 0.04).astype(np.uint8)
    db = da ^ np.packbits(flip, axis=2).reshape(m0, 32)  # each b a few bits from its a
    # look-alikes: copies (a few bits off) of some a's descriptors at random places in both images
    la = rng.choice(m0, 150)
    extra_a = da[la] ^ np.packbits(rng.random((150, 32, 8)) < 0.05, axis=2).reshape(150, 32)
    extra_b = db[la[:80]] ^ np.packbits(rng.random((80, 32, 8)) < 0.05, axis=2).reshape(80, 32)
    pa = np.r_[ua, rng.uniform([0, 0], [1241, 376], (150, 2))]
    pb = np.r_[ub, rng.uniform([0, 0], [1241, 376], (80, 2))]
    da, db = np.r_[da, extra_a], np.r_[db, extra_b]
    F, e_b = epipolar_geometry(K, np.eye(4), T_b)
    tol = 1.5 * np.sqrt(CHI2_1)

    def gated(m):
        return m[_score_f(F, pa[m[:, 0]], pb[m[:, 1]], 1.5)[1]]

    ref = gated(match_descriptors(da, db, 0.75, 50))
    local = gated(match_epipolar(F, e_b, pa, pb, da, db, 1.01 * tol, 0.75, 50))
    got = local[nearest_of_all(da, db, local, 0.75)]
    assert len(ref) > 200
    np.testing.assert_array_equal(got, ref)
    assert len(local) > len(got)  # the candidates alone keep some that are not distinct among all


def _mono_state(upto: int):
    """A monocular VO run over real KITTI 00 frames 500..upto-1 and the next frame's features, its motion model's
    prediction and its matches found by projection around that prediction, as ``MonoVO._process`` finds them."""
    from mrslam.config import Config
    from mrslam.io import KittiSequence
    from mrslam.vo.mono import MonoVO

    seq = KittiSequence.open(need_data("kitti_mono"), "00")
    c = seq.calib
    vo = MonoVO(c.K, c.width, c.height, Config().vo)
    res = [vo.process(seq.read(i)) for i in range(500, upto)]
    assert res[-1].status in ("ok", "keyframe") and vo.T_prev is not None and vo.last_inliers > 0
    kp, octv, desc = vo._features(seq.read(upto).left)
    T_pred = vo.T_last @ (np.linalg.inv(vo.T_prev) @ vo.T_last)
    pids, fi = vo._match_projected(vo._local_points(), kp, octv, desc, T_pred)
    return vo, seq, kp, octv, fi, pids, T_pred


def _pose_gap(A, B):
    """(rotation in deg, translation distance) between two poses."""
    from mrslam.vo.mono import _rot_deg

    D = np.linalg.inv(A) @ B
    return _rot_deg(D[:3, :3]), float(np.linalg.norm(D[:3, 3]))


def test_mono_pose_from_the_prediction_agrees_with_ransac_and_falls_back_when_wrong():
    """Real KITTI 00: a frame matched by projection around the motion model's prediction takes its pose from that
    prediction (no RANSAC), within 0.05 deg and 1 % of the step of PnP RANSAC's on the same matches, keeping at
    least as many inliers. Given a prediction 4 deg off (60 px in the image) or a sudden drop of inliers against
    the last frame's, the same call takes RANSAC's pose instead (the stats do not count it as from the
    prediction), and that pose is still the right one."""
    vo, seq, kp, octv, fi, pids, T_pred = _mono_state(520)
    step = float(np.linalg.norm((np.linalg.inv(vo.T_prev) @ vo.T_last)[:3, 3]))
    T_r, inl_r = vo._pnp(pids, kp, octv, fi, T_pred)
    n0 = vo.stats.guided
    T_g, inl_g = vo._pose_from_prediction(pids, kp, octv, fi, T_pred)
    assert vo.stats.guided == n0 + 1
    rot, dist = _pose_gap(T_g, T_r)
    assert rot < 0.05 and dist < 0.01 * step, (rot, dist, step)
    assert len(inl_g) >= 0.5 * len(pids) and len(inl_g) >= 0.95 * len(inl_r)
    # a prediction 4 deg off in yaw: the refinement from it keeps few matches, RANSAC takes over
    import cv2

    wrong = T_pred.copy()
    wrong[:3, :3] = T_pred[:3, :3] @ cv2.Rodrigues(np.array([0.0, np.radians(4.0), 0.0]))[0]
    T_f, inl_f = vo._pose_from_prediction(pids, kp, octv, fi, wrong)
    assert vo.stats.guided == n0 + 1
    rot, dist = _pose_gap(T_f, T_r)
    assert rot < 0.05 and dist < 0.01 * step and len(inl_f) >= 0.95 * len(inl_r), (rot, dist)
    # the drop check: the last frame had four times as many inliers as the prediction keeps now
    vo.last_inliers = 4 * len(pids) + 4
    vo._pose_from_prediction(pids, kp, octv, fi, T_pred)
    assert vo.stats.guided == n0 + 1
    # off: RANSAC always
    vo.last_inliers, vo.cfg.track_from_prediction = 0, False
    vo._pose_from_prediction(pids, kp, octv, fi, T_pred)
    assert vo.stats.guided == n0 + 1


def test_mono_tracking_takes_its_poses_from_the_prediction_on_real_frames():
    """Real KITTI 00 500-559: every tracked frame but the first after the initialisation (its motion model spans
    the initialisation's two views: from it, frame 503's pose was 1.2 deg off and the stretch's ATE 1.5 %) and
    at most three more takes its pose from the prediction, and the stretch's Sim(3) ATE stays under 0.5 % of the
    path (0.24 %; PnP RANSAC on every frame: 0.28 %)."""
    vo, res, fr, seg, rep = _mono_run(range(500, 560))
    tracked = sum(r.status in ("ok", "keyframe") and not r.relocalised for r in res[1:])
    assert len(fr) == 60 and vo.stats.lost == 0
    assert vo.stats.guided >= tracked - 4, (vo.stats.guided, tracked)
    assert rep["ate_sim3_pct"] < 0.5, rep


def test_mono_ba_stops_early_at_the_same_error(monkeypatch):
    """Real KITTI 00 500-539: every windowed BA problem, optimised as the VO does (stopped once an iteration gains
    under MonoVO.ba_min_decrease) and again to GTSAM's default tolerance (1e-5) within the same iteration cap:
    each final error within 0.01 % of the latter's, in fewer iterations over all (the third iteration gains
    under 0.01 % on these windows)."""
    import gtsam

    from mrslam.config import Config
    from mrslam.io import KittiSequence
    from mrslam.vo.mono import MonoVO

    captured = []
    real = gtsam.LevenbergMarquardtOptimizer

    def capture(graph, values, params):
        captured.append((graph.clone(), gtsam.Values(values), params))
        return real(graph, values, params)

    monkeypatch.setattr(gtsam, "LevenbergMarquardtOptimizer", capture)
    seq = KittiSequence.open(need_data("kitti_mono"), "00")
    c = seq.calib
    vo = MonoVO(c.K, c.width, c.height, Config().vo)
    for i in range(500, 540):
        vo.process(seq.read(i))
    monkeypatch.undo()
    assert len(captured) >= 5
    its = {"early": 0, "full": 0}
    for graph, values, params in captured:
        assert params.getRelativeErrorTol() == vo.ba_min_decrease > 1e-5
        early = real(graph, values, params)
        e_early = graph.error(early.optimize())
        params.setRelativeErrorTol(1e-5)
        full = real(graph, values, params)
        e_full = graph.error(full.optimize())
        assert e_early <= 1.0001 * e_full, (e_early, e_full)
        its["early"] += early.iterations()
        its["full"] += full.iterations()
    assert its["early"] < 0.85 * its["full"], its
