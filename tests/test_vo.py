"""Stereo VO: triangulation, PnP, persistence, tracking loss, real-data accuracy."""

import cv2
import numpy as np
import pytest

from mrslam.config import Config
from mrslam.io import EurocSequence, KittiSequence
from mrslam.io.common import StereoCalib, StereoFrame
from mrslam.vo.keyframe import Keyframe, MapStore
from mrslam.vo.run import run_vo
from mrslam.vo.stereo import stereo_features
from mrslam.vo.tracker import StereoVO

K = np.array([[718.856, 0, 607.19], [0, 718.856, 185.22], [0, 0, 1.0]])
CAL = StereoCalib(K, 0.5372, 1241, 376)


def _textured_plane_pair(Z: float, seed=0):
    """A fronto-parallel textured plane at depth Z seen by both cameras (exact disparity fx b / Z)."""
    import cv2

    rng = np.random.default_rng(seed)
    big = rng.integers(0, 255, (400, 1400)).astype(np.float32)
    big = cv2.GaussianBlur(cv2.resize(big, (2800, 800), interpolation=cv2.INTER_NEAREST), (0, 0), 1.0)
    d = K[0, 0] * CAL.baseline / Z
    M_l = np.float32([[1, 0, 100], [0, 1, 100]])
    M_r = np.float32([[1, 0, 100 + d], [0, 1, 100]])
    left = cv2.warpAffine(big, M_l, (1241, 376), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    right = cv2.warpAffine(big, M_r, (1241, 376), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    return left.astype(np.uint8), right.astype(np.uint8)


@pytest.mark.parametrize("Z,tol", [(6.0, 0.01), (15.0, 0.01), (30.0, 0.02)])  # disparity 64, 26, 13 px
def test_stereo_triangulation_on_known_geometry(Z, tol):
    left, right = _textured_plane_pair(Z)
    sf = stereo_features(left, right, CAL)
    ok = sf.has_depth
    assert ok.sum() > 500
    assert np.median(np.abs(sf.points[ok, 2] - Z) / Z) < tol
    u = sf.keypoints[ok]
    X = sf.points[ok]
    assert np.allclose(X[:, 0], (u[:, 0] - K[0, 2]) * X[:, 2] / K[0, 0], atol=1e-3)
    assert np.all(sf.depth_sigma[ok] > 0)


def _render_world_pair(seed=0):
    from mrslam.sim.render import StereoRenderer
    from mrslam.sim.route import grid_route
    from mrslam.sim.world import build_world

    traj = grid_route(blocks=2, legs=6, seed=seed)
    r = StereoRenderer(build_world(traj.poses, seed), CAL, seed=seed)
    return r, traj


def test_pnp_recovers_a_known_motion():
    r, traj = _render_world_pair()
    vo = StereoVO(CAL)
    poses = traj.poses
    for i in range(0, 12):
        left, right, _ = r.render_stereo(poses[i], frame=i)
        res = vo.process(StereoFrame(i, 0.1 * i, left, right))
        assert res.T_odom_cam is not None
    G = np.linalg.inv(poses[0]) @ poses[11]
    E = np.linalg.inv(G) @ res.T_odom_cam
    assert np.linalg.norm(E[:3, 3]) < 0.05 * np.linalg.norm(G[:3, 3])
    assert np.degrees(np.arccos(np.clip((np.trace(E[:3, :3]) - 1) / 2, -1, 1))) < 0.3
    r.release()


def test_keyframe_persistence_roundtrip(tmp_path):
    rng = np.random.default_rng(0)
    n = 50
    kf = Keyframe(2, 0, 17, 1.7, np.eye(4), rng.random((n, 2), np.float32), rng.integers(0, 8, n).astype(np.int8),
                  rng.integers(0, 256, (n, 32), dtype=np.uint8), np.where(rng.random((n, 1)) < 0.3, np.nan,
                                                                         rng.random((n, 3))).astype(np.float32),
                  rng.random(n).astype(np.float32), rng.random(n).astype(np.float32), segment=1,
                  extra={"words": np.arange(n)})
    store = MapStore(tmp_path / "map")
    store.append(kf)
    kf2 = Keyframe(**{**kf.__dict__, "index": 1, "frame": 18})
    store.append(kf2)
    back = MapStore(tmp_path / "map")
    assert len(back) == 2 and back.load(0) == kf and back.load(1) == kf2
    assert np.isnan(back.load(0).points_cam).any()
    (tmp_path / "map" / "kf_000001.npz").write_bytes(b"garbage")
    from mrslam.errors import DatasetError

    with pytest.raises(DatasetError, match="kf_000001.npz"):
        back.load(1)
    p0 = tmp_path / "map" / "kf_000000.npz"
    p0.write_bytes(p0.read_bytes()[:300])  # a truncated file (a zip without its directory)
    with pytest.raises(DatasetError, match="kf_000000.npz: corrupt keyframe file"):
        back.load(0)


def test_map_index_is_the_json_of_its_entries(tmp_path):
    """index.json, built from each entry's text once, holds the same bytes ``write_json_atomic`` writes for its
    content, after each append and after the map is opened again and appended to (a NaN time as null)."""
    import json

    from mrslam.io.atomic import write_json_atomic

    n = 5
    kf = Keyframe(0, 0, 3, float("nan"), np.eye(4), np.zeros((n, 2), np.float32), np.zeros(n, np.int8),
                  np.zeros((n, 32), np.uint8), np.zeros((n, 3), np.float32), np.zeros(n, np.float32),
                  np.zeros(n, np.float32), segment=0)
    store = MapStore(tmp_path / "map")
    for i in range(4):
        if i == 2:
            store = MapStore(tmp_path / "map")  # reopened: the earlier entries' texts from the file's content
        store.append(Keyframe(**{**kf.__dict__, "index": i, "frame": 3 + 7 * i, "t": kf.t if i == 0 else 0.1 * i,
                                 "segment": i // 3}))
        got = (tmp_path / "map" / "index.json").read_text()
        write_json_atomic(tmp_path / "want.json", {"format": "mrslam-map-1", "keyframes": store.entries})
        assert got == (tmp_path / "want.json").read_text()
    d = json.loads(got)
    assert [e["frame"] for e in d["keyframes"]] == [3, 10, 17, 24] and d["keyframes"][0]["t"] is None
    assert [e["segment"] for e in d["keyframes"]] == [0, 0, 0, 1]


def test_keyframe_fields_read_alone_are_the_keyframes(tmp_path):
    """Keyframe.read_fields (the live view's read) gives the metadata and the named arrays of the whole record,
    and a damaged file the one-line error naming it."""
    from mrslam.errors import DatasetError

    rng = np.random.default_rng(3)
    n = 40
    kf = Keyframe(2, 7, 31, 3.1, rng.random((4, 4)), rng.random((n, 2)).astype(np.float32),
                  rng.integers(0, 8, n).astype(np.int8), rng.integers(0, 255, (n, 32)).astype(np.uint8),
                  rng.random((n, 3)).astype(np.float32), rng.random(n).astype(np.float32),
                  rng.random(n).astype(np.float32), segment=2, extra={"words": np.arange(n)})
    store = MapStore(tmp_path / "map")
    for i in range(8):
        store.append(Keyframe(**{**kf.__dict__, "index": i}))
    meta, got = Keyframe.read_fields(store.path(7), ("T_odom_cam", "points_cam"))
    whole = store.load(7)
    assert (meta["robot"], meta["index"], meta["frame"], meta["t"], meta["segment"]) == (2, 7, 31, 3.1, 2)
    assert set(got) == {"T_odom_cam", "points_cam"}
    assert np.array_equal(got["T_odom_cam"], whole.T_odom_cam) and np.array_equal(got["points_cam"], whole.points_cam)
    store.path(3).write_bytes(store.path(3).read_bytes()[:200])
    with pytest.raises(DatasetError, match="kf_000003.npz: corrupt keyframe file"):
        Keyframe.read_fields(store.path(3), ("T_odom_cam",))


def test_black_frame_relocalises_on_real_kitti(kitti_root):
    """A black frame loses tracking; the next frame is found again on the segment's own keyframes (PnP on
    their points), so the map goes on in the same segment instead of a new one."""
    seq = KittiSequence.open(kitti_root, "00")
    vo = StereoVO(seq.calib)
    res = []
    for f in seq.frames(0, 11):
        if f.index == 5:
            f = StereoFrame(5, f.t, np.zeros_like(f.left), np.zeros_like(f.right))
        res.append(vo.process(f))
    assert res[5].status == "lost" and res[5].T_odom_cam is None and "lost" in res[5].message
    assert res[6].relocalised and "relocalised" in res[6].message and res[6].status == "keyframe"
    assert all(r.segment == 0 for r in res) and vo.stats.relocalisations == 1 and vo.stats.segments == 0
    assert all(r.status in ("ok", "keyframe") for r in res[7:])
    assert any(e["status"] == "relocalised" for e in vo.stats.events)
    orb = _kitti_poses(kitti_root / "estimates" / "00_orbslam.txt")
    for k in (6, 10):  # the relocalised pose and the tracking after it agree with ORB-SLAM's
        assert np.linalg.norm(res[k].T_odom_cam[:3, 3] - orb[k][:3, 3]) < 0.15


def test_a_frame_that_tracking_fails_is_relocalised_at_once_on_real_kitti(kitti_root):
    """Tracking that fails on a frame (here: the last frame's pose 5 m and 15 deg off, as after a few badly
    tracked frames in a sharp turn, so the motion model and the projection search point the wrong way) tries
    the segment's recent keyframes on the same frame before giving up: no frame lost, the pose right."""
    import copy

    seq = KittiSequence.open(kitti_root, "00")
    vo = StereoVO(seq.calib)
    for f in seq.frames(0, 7):
        vo.process(f)
    ref = copy.deepcopy(vo).process(seq.read(7))
    assert ref.status in ("ok", "keyframe") and not ref.relocalised
    off = np.eye(4)
    off[:3, :3] = cv2.Rodrigues(np.array([0.0, np.radians(15.0), 0.0]))[0]
    off[:3, 3] = [5.0, 0.0, 0.0]
    vo.T_last, vo.T_prev = vo.T_last @ off, vo.T_prev @ off
    r = vo.process(seq.read(7))
    assert r.relocalised and r.status == "keyframe" and r.segment == 0 and vo.stats.lost == 0, r.message
    assert "tracking failed" in r.message and "relocalised" in r.message
    assert np.linalg.norm(r.T_odom_cam[:3, 3] - ref.T_odom_cam[:3, 3]) < 0.05
    assert vo.process(seq.read(8)).status in ("ok", "keyframe")  # and tracking goes on from it


def test_relocalisation_across_a_gap_and_a_new_segment_when_it_fails(kitti_root):
    """Real highway 01: after a loss at frame 11 the VO is next fed frame 13..18 (3-8 m on, up to 19 deg
    turned): it relocalises on a recent keyframe each time, about as close to the ground truth as tracking
    through gets (this data's scale runs 10 % long, see test_real_kitti01_highway_ramp; measured: 0.53-1.09 m,
    12-19 % of the step, mean 0.76 m, at most 1.02 deg); fed frame 48 instead (40 m on, 95 deg turned: none of
    the keyframes sees that view) relocalisation rightly fails and a new segment starts."""
    import copy

    from mrslam.metrics import relative_pose_error

    seq = KittiSequence.open(kitti_root, "01")
    gt = seq.groundtruth(np.arange(51)).poses
    gt = np.linalg.inv(gt[0]) @ gt
    vo0 = StereoVO(seq.calib)
    for i in range(11):
        P10 = vo0.process(seq.read(i)).T_odom_cam
        assert P10 is not None
    f = seq.read(11)
    assert vo0.process(StereoFrame(11, f.t, np.zeros_like(f.left), np.zeros_like(f.right))).status == "lost"
    errs = []
    for nxt in range(13, 19):
        vo = copy.deepcopy(vo0)
        r = vo.process(seq.read(nxt))
        assert r.relocalised and r.segment == 0 and vo.stats.relocalisations == 1, nxt
        true = np.linalg.inv(gt[10]) @ gt[nxt]
        err = relative_pose_error(true, np.linalg.inv(P10) @ r.T_odom_cam)
        assert err["translation_error_m"] < 0.25 * np.linalg.norm(true[:3, 3]), (nxt, err)
        assert err["rotation_error_deg"] < 1.2, (nxt, err)
        errs.append(err["translation_error_m"])
    assert np.mean(errs) < 1.0, errs
    vo = copy.deepcopy(vo0)
    r = vo.process(seq.read(48))
    assert not r.relocalised and r.status == "new_segment" and r.segment == 1
    assert vo.stats.relocalisations == 0


def test_real_kitti_short_run(kitti_root, tmp_path):
    """Frames 0-10: tracked throughout, smooth, rotation per frame consistent with ground truth.

    The end-point figure against ground truth is reported, not asserted: vision (ours and an
    independent SGBM + PnP check) measures about 7.45 m for these frames where the ground truth
    says 8.6 m (see the VO issue's note)."""
    seq = KittiSequence.open(kitti_root, "00")
    rep = run_vo(seq, tmp_path / "vo", Config())
    assert rep["tracked"] == 11 and rep["segments"] == 1
    assert rep["per_frame_rotation_error_deg_max"] < 0.5
    assert 6.5 < rep["path_length_m"] + 0 < 9.0
    assert (tmp_path / "vo" / "frames.kitti.txt").read_text().count("\n") == 11
    assert MapStore(tmp_path / "vo" / "map").load(0).frame == 0


def test_real_euroc_ate(euroc_dir, tmp_path):
    seq = EurocSequence.open(euroc_dir)
    rep = run_vo(seq, tmp_path / "vo", Config())
    assert rep["tracked"] == 95 and rep["ate_rmse_m"] < 0.05


def _kitti_poses(path, n=11):
    from mrslam.io import read_kitti

    return read_kitti(path).poses[:n]


def test_real_kitti_agrees_with_the_published_estimates(kitti_root, tmp_path):
    """Frames 0-10 against the published ORB-SLAM and S-PTAM trajectories of the same frames.

    Both published estimates measure 7.44 m and 7.65 m for these frames, where the ground truth
    says 8.58 m (speed rising 6.7 -> 8.1 m/s, against a constant 8.6 m/s), so the ground truth of
    the first second of 00 is the outlier; our VO is checked against the estimates instead."""
    seq = KittiSequence.open(kitti_root, "00")
    run_vo(seq, tmp_path / "vo", Config())
    ours = _kitti_poses(tmp_path / "vo" / "frames.kitti.txt")
    gt = _kitti_poses(kitti_root / "poses" / "00.txt")
    orb = _kitti_poses(kitti_root / "estimates" / "00_orbslam.txt")
    sptam = _kitti_poses(kitti_root / "estimates" / "00_sptam.txt")

    def path_len(T):
        return float(np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1).sum())

    # the data fact that makes the estimates the reference here
    assert path_len(orb) < 0.9 * path_len(gt) and path_len(sptam) < 0.9 * path_len(gt)

    from mrslam.metrics import rotation_angle_deg as rot_deg

    end = np.linalg.norm(ours[10][:3, 3] - orb[10][:3, 3])
    assert end < 0.02 * path_len(orb), end  # 1.07 % (1.31 without far points); ORB-SLAM/S-PTAM differ 2.8 %
    assert min(path_len(orb), path_len(sptam)) - 0.1 < path_len(ours) < max(path_len(orb), path_len(sptam)) + 0.1
    per_frame = [rot_deg((np.linalg.inv(ours[i]) @ ours[i + 1])[:3, :3].T
                         @ (np.linalg.inv(orb[i]) @ orb[i + 1])[:3, :3]) for i in range(10)]
    assert max(per_frame) < 0.1, per_frame


def test_real_kitti01_highway_ramp(kitti_root, tmp_path):
    """The real highway ramp 01 frames 0-50 (51.8 m, 98 deg of turn, most points 40-90 m away).

    The segment's second frame is found by descriptor matching (no motion known yet): a projection search
    around the first pose put it 2.8 deg off (the car turns 2.5 deg and moves 1 m per frame), and the whole
    trajectory's heading with it. The remaining scale error is the data's: with the ground-truth motion the
    real images' disparities are 0.6 px short of their depths at every range (0.02 px on a render of the
    same drive), which makes the translation 8-10 % long (benchmarks/results/vo_real_kitti.json). Points
    farther than 40 baselines fix the rotation only (ORB-SLAM2's far points, the default). Each frame's pose is
    refined from the motion model's prediction (``vo.track_from_prediction``): PnP RANSAC put frame 25 1.16 deg
    and 1.25 m off its step (5.7 % and 0.58 deg at the end: that wrong step cancelled part of the drift);
    from the prediction every step is within 0.1 deg and 21 cm, 5.1 % and 0.97 deg at the end (the old code's
    own numerical band reached 1.17 deg). The issue's target (1.5 %, 0.3 deg) is not met yet."""
    seq = KittiSequence.open(kitti_root, "01")
    rep = run_vo(seq, tmp_path / "vo", Config(), frames=range(51))
    assert rep["tracked"] == 51 and rep["segments"] == 1
    # 2.76 deg before the second frame was matched by descriptor, 1.16 deg with PnP RANSAC for every frame
    assert rep["per_frame_rotation_error_deg_max"] < 0.3, rep["per_frame_rotation_error_deg_max"]
    # 10.5 % two sessions ago, 8.1 % without far points
    assert rep["endpoint_error_pct"] < 7.0, rep["endpoint_error_pct"]
    ours = _kitti_poses(tmp_path / "vo" / "frames.kitti.txt", 51)
    gt = seq.groundtruth(np.arange(51)).poses
    from mrslam.metrics import rotation_angle_deg as rot_deg

    heading = rot_deg(np.linalg.inv(np.linalg.inv(gt[0]) @ gt[50]) @ ours[50])
    assert heading < 1.2, heading  # 1.7 deg three sessions ago, 0.98 without far points


def test_reports_of_a_run_whose_first_segment_has_two_frames():
    """A first segment of one or two frames (lost at once, e.g. the real EuRoC sparse frames spread over a whole
    flight) has nothing to align: the reports are empty instead of failing (mrslam vo used to crash there)."""
    from types import SimpleNamespace

    from mrslam.vo.run import mono_report, trajectory_report

    T = [np.eye(4) for _ in range(5)]
    for i, P in enumerate(T):
        P[0, 3] = float(i)
    from mrslam.io.trajectory import Trajectory

    seq = SimpleNamespace(groundtruth=lambda f: Trajectory(np.array([T[int(i)] for i in f])))
    frames, segs = list(range(5)), [0, 0, 1, 1, 1]
    assert trajectory_report(seq, frames, T, segs) == {} and mono_report(seq, frames, T, segs) == {}
    rep = trajectory_report(seq, frames, T, [0, 0, 0, 1, 1])  # three frames: a report
    assert rep["ate_rmse_m"] < 1e-9 and abs(rep["path_length_m"] - 2.0) < 1e-9


def test_frames_left_out_by_the_driver_are_a_gap_the_motion_model_spans(kitti_root, tmp_path):
    """run_vo's ``skip`` (a robot dropping frames to keep up with its camera): real KITTI 01 with frames 10-14 left
    out, 5 m of road in one step. The motion model and the plausibility bound span the five frames
    (vo.motion_frame_gaps): tracked on, every frame's rotation within 0.3 deg; one frame's bound calls it an
    implausible jump and relocalises."""
    seq = KittiSequence.open(kitti_root, "01")
    got = {}
    for gaps in (True, False):
        cfg = Config()
        cfg.vo.motion_frame_gaps = gaps
        rep = run_vo(seq, tmp_path / str(gaps), cfg, frames=range(30), skip=lambda i: 10 <= i < 15)
        got[gaps] = rep
    on, off = got[True], got[False]
    assert on["dropped"] == 5 and on["tracked"] == 25 and on["frames"] == 30, on
    ids = np.load(tmp_path / "True" / "frames.npz")["frames"]
    assert not np.isin(ids, np.arange(10, 15)).any() and len(ids) == 25
    assert on["relocalisations"] == 0 and on["tracking_losses"] == 0 and on["per_frame_rotation_error_deg_max"] < 0.3
    assert off["relocalisations"] == 1 and "implausible jump" in off["events"][0], off["events"]
