"""The stereo VO's vectorised kernels against plain per-point references (the same definition, written as loops)."""

import cv2
import numpy as np
import pytest

from mrslam.vo.features import detect_orb
from mrslam.vo.stereo import keypoint_arrays, match_stereo, refine_disparity


def _images(dtype, seed=0):
    rng = np.random.default_rng(seed)
    big = cv2.GaussianBlur(rng.integers(0, 256, (120, 400)).astype(np.float32), (0, 0), 1.2)
    left = np.clip(big[:, :300] * 1.5 - 60, 0, 255)
    right = np.clip(np.roll(big, -7, axis=1)[:, :300] * 1.5 - 60, 0, 255)  # shifted 7 px, clipped: flat spots
    return left.astype(dtype), right.astype(dtype)


def _refine_reference(left, right, pl, xr, half=5, search=5):
    """ORB-SLAM's SAD search written point by point: the patches minus their centre values, shifts
    -search-1..search+1, the best inner shift, a parabola through its neighbours."""
    h, w = left.shape
    out, valid = xr.astype(np.float32).copy(), np.zeros(len(pl), bool)
    L, R = left.astype(np.float64), right.astype(np.float64)
    for i, ((x, y), r) in enumerate(zip(pl, xr, strict=True)):
        ul, vl, ur = int(np.round(x)), int(np.round(y)), int(np.round(r))
        if not (ul - half >= 0 and ul + half < w and vl - half >= 0 and vl + half < h
                and ur - half - search - 1 >= 0 and ur + half + search + 1 < w):
            continue
        pa = L[vl - half:vl + half + 1, ul - half:ul + half + 1]
        pa = pa - pa[half, half]
        sad = []
        for s in range(-search - 1, search + 2):
            pb = R[vl - half:vl + half + 1, ur + s - half:ur + s + half + 1]
            sad.append(np.abs(pa - (pb - pb[half, half])).sum())
        sad = np.float32(sad)
        b = int(np.argmin(sad[1:-1])) + 1
        d1, d2, d3 = sad[b - 1], sad[b], sad[b + 1]
        den = 2.0 * (d1 + d3 - 2.0 * d2)
        delta = (d1 - d3) / den if den > 0 else 0.0
        if abs(delta) < 1.0 and 1 < b < len(sad) - 2:
            out[i], valid[i] = np.float32(ur + (b - search - 1) + delta), True
    return out, valid


@pytest.mark.parametrize("dtype", [np.uint8, np.float32])
def test_refine_disparity_equals_the_point_by_point_search(dtype):
    left, right = _images(dtype)
    rng = np.random.default_rng(1)
    n = 400
    pl = np.c_[rng.uniform(-3, 303, n), rng.uniform(-3, 123, n)].astype(np.float32)  # some off the borders
    xr = (pl[:, 0] - 7 + rng.uniform(-4, 4, n)).astype(np.float32)
    got, ok = refine_disparity(left, right, pl, xr)
    want, ok_want = _refine_reference(left, right, pl, xr)
    assert ok.sum() > 200 and (~ok).sum() > 20  # both outcomes exercised
    np.testing.assert_array_equal(ok, ok_want)
    if dtype is np.uint8:
        np.testing.assert_array_equal(got, want)  # integer SADs: exactly the same
    else:
        np.testing.assert_allclose(got, want, atol=1e-4)
    assert np.median(np.abs(got[ok] - (pl[ok, 0] - 7))) < 0.5  # and it finds the 7 px shift (start: up to 4 off)


def test_keypoint_arrays_hold_the_keypoints_fields():
    left, _ = _images(np.uint8, seed=3)
    img = cv2.resize(left, (900, 360))
    kps, desc = detect_orb(img, 500)
    pts, octs = keypoint_arrays(kps)
    assert len(kps) == len(desc) == len(pts) > 100 and pts.dtype == np.float32 and octs.dtype == np.int8
    np.testing.assert_array_equal(pts, np.array([k.pt for k in kps], np.float32))
    np.testing.assert_array_equal(octs, np.array([k.octave for k in kps], np.int8))
    assert len(set(octs.tolist())) > 2


def _match_stereo_reference(pl, ol, dl, pr, orr, dr, min_disp, max_disp, max_hamming=75, ratio=0.9, row_tol=2.0):
    """Per left keypoint: the right ones within the row band (row_tol x octave scale), the disparity range and
    one octave; the smallest Hamming distance wins (among equal ones the first by row, np.argsort's order) if it
    is under max_hamming and under ratio x the next smallest."""
    rank = np.empty(len(pr), int)
    rank[np.argsort(pr[:, 1])] = np.arange(len(pr))
    bits = np.unpackbits(dl, axis=1), np.unpackbits(dr, axis=1)
    out = np.full(len(pl), -1)
    for i in range(len(pl)):
        band = row_tol * 1.2 ** float(ol[i])
        disp = pl[i, 0] - pr[:, 0]
        cand = np.flatnonzero((np.abs(pr[:, 1] - pl[i, 1]) <= band) & (disp >= min_disp) & (disp <= max_disp)
                              & (np.abs(orr.astype(int) - int(ol[i])) <= 1))
        if len(cand) == 0:
            continue
        ham = (bits[0][i] != bits[1][cand]).sum(axis=1)
        cand, ham = cand[np.lexsort((rank[cand], ham))], np.sort(ham)
        second = ham[1] if len(ham) > 1 else 1 << 20
        if ham[0] <= max_hamming and ham[0] < ratio * second:
            out[i] = cand[0]
    return out


def test_match_stereo_equals_the_per_keypoint_search():
    left, right = _images(np.uint8, seed=5)
    left, right = cv2.resize(left, (900, 360)), cv2.resize(right, (900, 360))
    kl, dl = detect_orb(left, 600)
    kr, dr = detect_orb(right, 900)
    pl, ol = keypoint_arrays(kl)
    pr, orr = keypoint_arrays(kr)
    rng = np.random.default_rng(2)
    dr = dr.copy()
    dr[rng.random(len(dr)) < 0.2] = dr[0]  # repeated descriptors: ties to break
    for args in ((0.5, 300.0), (-4.0, 40.0, 50, 0.8)):
        got = match_stereo(pl, ol, dl, pr, orr, dr, *args)
        want = _match_stereo_reference(pl, ol, dl, pr, orr, dr, *args)
        np.testing.assert_array_equal(got, want)
        assert (got >= 0).sum() > 100


def test_match_by_projection_equals_the_per_point_search():
    from scipy.spatial import cKDTree

    from mrslam.vo.projection import match_by_projection

    rng = np.random.default_rng(4)
    K = np.array([[500.0, 0, 320], [0, 500.0, 120], [0, 0, 1]])
    w, h = 640, 240
    kp = np.c_[rng.uniform(0, w, 1500), rng.uniform(0, h, 1500)].astype(np.float32)
    octv = rng.integers(0, 8, 1500).astype(np.int8)
    desc = rng.integers(0, 256, (1500, 32)).astype(np.uint8)
    desc[rng.random(1500) < 0.3] = desc[0]  # repeated descriptors: equal distances to break
    n = 1200
    src = rng.integers(0, 1500, n)  # each point seen near a feature, some off the image or behind
    uvz = np.c_[kp[src] + rng.normal(0, 4, (n, 2)), rng.uniform(-1, 30, n)]
    P = np.c_[(uvz[:, 0] - 320) * uvz[:, 2] / 500, (uvz[:, 1] - 120) * uvz[:, 2] / 500, uvz[:, 2]]
    D = desc[src] ^ (rng.random((n, 32)) < 0.02).astype(np.uint8)
    O = rng.integers(0, 8, n).astype(np.int8)
    mi, fi = match_by_projection(P, D, O, np.eye(4), K, w, h, kp, octv, desc, 8.0, 70, 0.3)
    # the reference: per visible point, the features a k-d tree's ball query lists (its order), the first
    # with the smallest Hamming distance; then per feature the point with the smallest distance
    tree = cKDTree(kp.astype(np.float64))
    bits, fbits = np.unpackbits(D, axis=1), np.unpackbits(desc, axis=1)
    best = {}
    for i in range(n):
        if not (uvz[i, 2] > 0.3 and 0 <= uvz[i, 0] < w and 0 <= uvz[i, 1] < h):
            continue
        u, v = K[0, 0] * P[i, 0] / P[i, 2] + K[0, 2], K[1, 1] * P[i, 1] / P[i, 2] + K[1, 2]
        c = [j for j in tree.query_ball_point([u, v], 8.0 * 1.2 ** float(O[i])) if abs(int(O[i]) - int(octv[j])) <= 1]
        if not c:
            continue
        ham = (bits[i] != fbits[c]).sum(axis=1)
        j = c[int(np.argmin(ham))]
        if ham.min() <= 70 and (j not in best or ham.min() < best[j][1]):
            best[j] = (i, int(ham.min()))
    want = sorted((i, j) for j, (i, _) in best.items())
    assert len(want) > 200
    assert sorted(zip(mi.tolist(), fi.tolist())) == want


def test_projection_searches_a_point_at_the_octave_its_predicted_depth_gives():
    """vo.predict_octave: a point seen at octave o at depth z_ref is searched at o + log(z_ref / z) / log(1.2)
    (rounded, within the pyramid) where the prediction puts it at depth z, with that octave's radius."""
    from mrslam.vo.projection import match_by_projection

    K = np.array([[500.0, 0, 320], [0, 500.0, 120], [0, 0, 1]])
    w, h = 640, 240
    desc = np.random.default_rng(1).integers(0, 256, (1, 32)).astype(np.uint8)
    # seen at octave 0 from 10 m; now 10 / 1.2^2 m away: it appears 1.44x larger, detected at octave 2
    z = 10.0 / 1.2**2
    P = np.array([[0.0, 0.0, z]])
    kp = np.array([[320.0 + 9.0, 120.0]], np.float32)  # 9 px off: within 8 px x 1.2^o for o >= 1, not o = 0
    for octave, z_ref, found in ((2, None, False), (2, np.array([10.0]), True), (0, np.array([10.0]), False),
                                 (1, np.array([z]), False), (1, np.array([10.0 / 1.2]), True)):
        mi, fi = match_by_projection(P, desc, np.array([0], np.int8), np.eye(4), K, w, h, kp,
                                     np.array([octave], np.int8), desc, 8.0, 70, 0.3, z_ref=z_ref)
        assert (len(mi) == 1) == found, (octave, z_ref)
    # every point of a random scene: the same pairs as the per-point search at the predicted octaves
    rng = np.random.default_rng(5)
    kp = np.c_[rng.uniform(0, w, 1500), rng.uniform(0, h, 1500)].astype(np.float32)
    octv = rng.integers(0, 8, 1500).astype(np.int8)
    desc = rng.integers(0, 256, (1500, 32)).astype(np.uint8)
    n = 1000
    src = rng.integers(0, 1500, n)
    uvz = np.c_[kp[src] + rng.normal(0, 6, (n, 2)), rng.uniform(1, 30, n)]
    P = np.c_[(uvz[:, 0] - 320) * uvz[:, 2] / 500, (uvz[:, 1] - 120) * uvz[:, 2] / 500, uvz[:, 2]]
    D = desc[src] ^ (rng.random((n, 32)) < 0.02).astype(np.uint8)
    O = rng.integers(0, 8, n).astype(np.int8)
    z_ref = uvz[:, 2] * rng.uniform(0.5, 2.0, n)
    mi, fi = match_by_projection(P, D, O, np.eye(4), K, w, h, kp, octv, desc, 8.0, 70, 0.3, z_ref=z_ref)
    bits, fbits = np.unpackbits(D, axis=1), np.unpackbits(desc, axis=1)
    best = {}
    for i in range(n):
        if not (0 <= uvz[i, 0] < w and 0 <= uvz[i, 1] < h):
            continue
        o = min(7, max(0, int(np.rint(O[i] + np.log(z_ref[i] / uvz[i, 2]) / np.log(1.2)))))
        near = np.hypot(kp[:, 0] - uvz[i, 0], kp[:, 1] - uvz[i, 1]) <= 8.0 * 1.2**o
        c = np.flatnonzero(near & (np.abs(octv.astype(int) - o) <= 1))
        if not len(c):
            continue
        ham = (bits[i] != fbits[c]).sum(axis=1)
        if ham.min() <= 70:
            j = int(c[np.argmin(ham)])
            if j not in best or ham.min() < best[j][1]:
                best[j] = (i, int(ham.min()))
    got = dict(zip(fi.tolist(), mi.tolist()))
    assert len(best) > 150
    # (ties between equal Hamming distances aside, which the two searches may break apart)
    agree = sum(got.get(j) == i for j, (i, _) in best.items())
    assert agree >= 0.97 * len(best) and len(got) == len(best)


def test_stereo_vo_adds_depth_only_where_needed_and_keyframes_match_the_eager_features(kitti_root, monkeypatch):
    """Tracking uses the left image's features; the right image is matched only for a keyframe (or a loss):
    each keyframe's points are those stereo_features computes for its frame from scratch, and frames that
    stay non-keyframes never run the stereo matching."""
    import mrslam.vo.tracker as tracker
    from mrslam.io import KittiSequence
    from mrslam.vo.stereo import stereo_features

    seq = KittiSequence.open(kitti_root, "01")
    frames = list(seq.frames(0, 14))
    stereo_frames = []
    real = tracker.stereo_features
    monkeypatch.setattr(tracker, "stereo_features",
                        lambda left, *a, **k: stereo_frames.append(left) or real(left, *a, **k))
    vo = tracker.StereoVO(seq.calib)
    res = [vo.process(f) for f in frames]
    kf_frames = [r.frame for r in res if r.status == "keyframe"]
    assert 3 <= len(kf_frames) < len(frames) and all(r.status in ("ok", "keyframe") for r in res)
    assert len(stereo_frames) == len(kf_frames)  # only the keyframes' right images were matched
    for kf in vo.keyframes:
        f = frames[kf.frame]
        sf = stereo_features(f.left, f.right, seq.calib)
        np.testing.assert_array_equal(kf.points_cam, sf.points)
        np.testing.assert_array_equal(kf.right_x, sf.right_x)
        np.testing.assert_array_equal(kf.descriptors, sf.descriptors)


def test_blank_check_std_equals_numpys_on_any_layout():
    from mrslam.vo.tracker import _image_std

    a = _images(np.uint8, seed=6)[0]
    for img in (a, a[::2], a[:, ::3], a.T, a.astype(np.float32), a.astype(np.int16), np.zeros((40, 50), np.uint8)):
        assert abs(_image_std(img) - float(img.astype(np.float64).std())) < 1e-6


def _pnp_scene(seed, n=600, outliers=0.2, noise_px=0.5):
    """Points in front of a camera at a known pose, their pixels with noise, a share of them moved 3-7 px (wrong
    matches that a projection search around a prediction still finds)."""
    rng = np.random.default_rng(seed)
    K = np.array([[700.0, 0, 600], [0, 700.0, 180], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.array([0.02, -0.05, 0.01]))[0]
    T[:3, 3] = [0.3, -0.1, 1.5]  # T_odom_cam
    Xc = np.c_[rng.uniform(-15, 15, n), rng.uniform(-4, 4, n), rng.uniform(4, 60, n)]
    P = Xc @ T[:3, :3].T + T[:3, 3]  # in the odometry frame
    uv = np.c_[K[0, 0] * Xc[:, 0] / Xc[:, 2] + K[0, 2], K[1, 1] * Xc[:, 1] / Xc[:, 2] + K[1, 2]]
    uv += rng.normal(0, noise_px, uv.shape)
    bad = rng.random(n) < outliers
    ang = rng.uniform(0, 2 * np.pi, n)
    uv[bad] += (rng.uniform(3, 7, n) * np.c_[np.cos(ang), np.sin(ang)].T).T[bad]
    return P, uv.astype(np.float32), np.zeros(n, np.int8), K, T, bad


def test_guided_pose_refines_a_prediction_and_drops_the_wrong_matches():
    """From a prediction a few pixels off, the rounds of Levenberg-Marquardt reach the pose PnP RANSAC reaches,
    and the inliers are the right matches (each wrong one moved 3-7 px: over the 2.45 px bound)."""
    from mrslam.vo.pose import guided_pose, pnp_pose

    P, uv, octv, K, T, bad = _pnp_scene(1)
    pred = T.copy()
    pred[:3, :3] = cv2.Rodrigues(np.array([0.0, 0.006, 0.0]))[0] @ T[:3, :3]  # ~0.34 deg: ~4 px
    pred[:3, 3] += [0.08, 0.0, -0.1]
    Tg, inl = guided_pose(P, uv, octv, K, pred)
    Tr, inl_r = pnp_pose(P, uv, octv, K, pred, iterations=200, reprojection_px=2.0)
    assert Tg is not None
    assert np.linalg.norm(Tg[:3, 3] - T[:3, 3]) < 0.02 and np.linalg.norm(Tg[:3, 3] - Tr[:3, 3]) < 0.01
    assert np.degrees(np.arccos(min(1.0, (np.trace(Tg[:3, :3].T @ T[:3, :3]) - 1) / 2))) < 0.05
    got = np.zeros(len(P), bool)
    got[inl] = True
    assert (got & bad).sum() <= 0.02 * bad.sum() and (got & ~bad).sum() >= 0.97 * (~bad).sum()


def test_guided_pose_keeps_few_inliers_from_a_wrong_prediction():
    """A prediction far off (the camera turned 3 deg more than predicted: ~35 px) leaves few points under the
    bounds: the tracker then falls back to RANSAC (it needs half the matches)."""
    from mrslam.vo.pose import guided_pose

    P, uv, octv, K, T, _bad = _pnp_scene(2, outliers=0.0)
    pred = T.copy()
    pred[:3, :3] = cv2.Rodrigues(np.array([0.0, np.radians(3.0), 0.0]))[0] @ T[:3, :3]
    Tg, inl = guided_pose(P, uv, octv, K, pred)
    assert Tg is None or len(inl) < 0.5 * len(P)


def test_stereo_tracking_from_the_prediction_on_real_frames(kitti_root):
    """On real KITTI 01 (a highway ramp), every tracked frame after the second takes its pose from the
    prediction (no RANSAC), and its steps are nearer the ground truth's than PnP RANSAC's."""
    from mrslam.config import Config
    from mrslam.io import KittiSequence
    from mrslam.vo.tracker import StereoVO

    seq = KittiSequence.open(kitti_root, "01")
    frames = list(seq.frames(0, 12))
    runs = {}
    for flag in (True, False):
        cfg = Config().vo
        cfg.track_from_prediction = flag
        vo = StereoVO(seq.calib, cfg)
        runs[flag] = (np.array([vo.process(f).T_odom_cam for f in frames]), vo.stats.guided)
    (Pg, guided), (Pr, none) = runs[True], runs[False]
    assert none == 0 and guided >= len(frames) - 2
    G = seq.groundtruth(np.arange(len(frames))).poses
    truth = np.linalg.inv(G[:-1]) @ G[1:]

    def step_errors(P):
        D = np.linalg.inv(truth) @ (np.linalg.inv(P[:-1]) @ P[1:])
        return np.linalg.norm(D[:, :3, 3], axis=1), np.degrees(np.arccos(np.clip(
            (np.trace(D[:, :3, :3], axis1=1, axis2=2) - 1) / 2, -1, 1)))

    (tg, rg), (tr, rr) = step_errors(Pg), step_errors(Pr)
    assert tg.mean() < tr.mean() and tg.max() < 0.15 and rg.max() < 0.1, (tg, rg, tr, rr)


def test_a_sudden_drop_of_inliers_is_tracked_on_the_reference_keyframe(kitti_root):
    """Real KITTI 01 with frames 9-10 missing, the motion model one step long (vo.motion_frame_gaps off: the
    camera turned 7 deg more than it predicts, as at a turn's start): the projection search around the
    prediction keeps a few dozen matches, enough for the minimum but wrong by degrees; under a quarter of the
    last frame's inliers, the frame is tracked on the reference keyframe by descriptor instead, on hundreds of
    inliers, its heading right to a fraction of a degree."""
    from mrslam.config import Config
    from mrslam.io import KittiSequence
    from mrslam.metrics import rotation_angle_deg
    from mrslam.vo.tracker import StereoVO

    seq = KittiSequence.open(kitti_root, "01")
    G = seq.groundtruth(np.arange(12)).poses
    ids = [0, 1, 2, 3, 4, 5, 6, 7, 8, 11]
    got = {}
    for ratio in (0.0, 0.25):
        cfg = Config().vo
        cfg.track_drop_ratio = ratio
        cfg.motion_frame_gaps = False  # (a prediction one frame's motion long, as at a turn's start)
        vo = StereoVO(seq.calib, cfg)
        res = [vo.process(seq.read(i)) for i in ids]
        E = np.linalg.inv(np.linalg.inv(G[0]) @ G[11]) @ res[-1].T_odom_cam
        got[ratio] = (res[-1].inliers, rotation_angle_deg(E), vo.stats.reference_tracked)
    (n0, r0, k0), (n1, r1, k1) = got[0.0], got[0.25]
    assert k0 == 0 and r0 > 2.0 and n0 < 100, got  # the wrong pose the prediction's few matches give
    assert k1 >= 1 and r1 < 0.6 and n1 > 300, got


def test_the_motion_model_spans_a_gap_of_frames(kitti_root):
    """The same gap (real KITTI 01, frames 9-10 missing), the drop check off: the motion model's prediction over
    the three frames' interval (vo.motion_frame_gaps) finds frame 11 on hundreds of inliers, its rotation right
    to a fraction of a degree; one frame's motion finds a few dozen, degrees off (the test above)."""
    from mrslam.config import Config
    from mrslam.io import KittiSequence
    from mrslam.metrics import rotation_angle_deg
    from mrslam.vo.tracker import StereoVO

    seq = KittiSequence.open(kitti_root, "01")
    G = seq.groundtruth(np.arange(12)).poses
    ids = [0, 1, 2, 3, 4, 5, 6, 7, 8, 11]
    got = {}
    for gaps in (False, True):
        cfg = Config().vo
        cfg.track_drop_ratio, cfg.motion_frame_gaps = 0.0, gaps
        vo = StereoVO(seq.calib, cfg)
        res = [vo.process(seq.read(i)) for i in ids]
        E = np.linalg.inv(np.linalg.inv(G[0]) @ G[11]) @ res[-1].T_odom_cam
        got[gaps] = (res[-1].inliers, rotation_angle_deg(E), vo.stats.reference_tracked, res[-1].status)
    (n0, r0, _k0, _s0), (n1, r1, k1, s1) = got[False], got[True]
    assert n0 < 100 and r0 > 2.0, got
    assert k1 == 0 and n1 > 300 and r1 < 0.6 and s1 in ("ok", "keyframe"), got


def test_predict_motion_is_a_power_of_the_last_step():
    """Two frames' prediction is the step applied twice; half a step applied twice is one step; one frame is
    the plain product."""
    from mrslam.vo.pose import predict_motion

    rng = np.random.default_rng(3)
    T_prev = np.eye(4)
    T_prev[:3, 3] = rng.normal(size=3)
    step = np.eye(4)
    step[:3, :3] = cv2.Rodrigues(np.array([0.02, -0.05, 0.01]))[0]
    step[:3, 3] = [0.3, -0.1, 1.2]
    T_last = T_prev @ step
    assert np.array_equal(predict_motion(T_prev, T_last, 1.0), T_last @ (np.linalg.inv(T_prev) @ T_last))
    np.testing.assert_allclose(predict_motion(T_prev, T_last, 2.0), T_last @ step @ step, atol=1e-12)
    half = np.linalg.inv(T_last) @ predict_motion(T_prev, T_last, 0.5)
    np.testing.assert_allclose(half @ half, step, atol=1e-12)
