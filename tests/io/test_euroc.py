import cv2
import numpy as np
import pytest

from mrslam.errors import CalibrationError
from mrslam.io import EurocSequence


def _stereo_dy(left, right):
    orb = cv2.ORB_create(2000)
    k1, d1 = orb.detectAndCompute(left, None)
    k2, d2 = orb.detectAndCompute(right, None)
    matches = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(d1, d2)
    p1 = np.array([k1[m.queryIdx].pt for m in matches])
    p2 = np.array([k2[m.trainIdx].pt for m in matches])
    # geometric gate only to drop gross mismatches: right point to the left, within 20 px of the row
    ok = (p1[:, 0] - p2[:, 0] > 0) & (np.abs(p1[:, 1] - p2[:, 1]) < 20)
    return np.abs(p1[ok, 1] - p2[ok, 1]), int(ok.sum())


def test_rectification_aligns_rows_on_real_euroc(euroc_dir):
    seq = EurocSequence.open(euroc_dir)
    assert len(seq) == 95
    assert seq.calib.baseline == pytest.approx(0.110, abs=0.002)
    rect, raw = [], []
    for i in (0, 40, 90):
        f = seq.read(i)
        dy, n = _stereo_dy(f.left, f.right)
        assert n > 200
        rect.append(np.median(dy))
        raw.append(np.median(_stereo_dy(*seq.read_raw(i))[0]))
    assert max(rect) < 0.5
    # the physical check can fail: without rectification the rows are off by pixels
    assert min(raw) > 1.0


def test_groundtruth_is_converted_to_the_camera(euroc_dir):
    seq = EurocSequence.open(euroc_dir)
    gt = seq.groundtruth()
    body = seq.groundtruth_body()
    assert len(gt) == 95
    # the camera sits ~6 cm from the body origin in EuRoC; the conversion applies T_BS
    d = np.linalg.norm(gt.positions - np.array([body.positions[np.argmin(np.abs(body.times - t))]
                                                for t in gt.times]), axis=1)
    assert 0.03 < np.median(d) < 0.15
    R = gt.poses[:, :3, :3]
    assert np.allclose(np.einsum("nij,nkj->nik", R, R), np.eye(3), atol=1e-9)


def test_bad_sensor_yaml(tmp_path, euroc_dir):
    import shutil

    dst = tmp_path / "seq"
    shutil.copytree(euroc_dir, dst)
    y = dst / "mav0/cam1/sensor.yaml"
    y.write_text(y.read_text().replace("intrinsics:", "intrinsic_typo:"))
    with pytest.raises(CalibrationError, match="cam1/sensor.yaml"):
        EurocSequence.open(dst)
