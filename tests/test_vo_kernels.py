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

    from mrslam.vo.tracker import match_by_projection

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
