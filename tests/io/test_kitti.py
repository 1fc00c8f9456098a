import json
import shutil

import numpy as np
import pytest

from mrslam.errors import CalibrationError, DatasetError
from mrslam.io import KittiSequence
from tests.conftest import make_kitti, run_cli


def test_real_kitti00_calibration_and_frames(kitti_root):
    seq = KittiSequence.open(kitti_root, "00")
    assert seq.calib.fx == pytest.approx(718.856)
    assert seq.calib.baseline == pytest.approx(0.5372, abs=1e-4)
    assert (seq.calib.width, seq.calib.height) == (1241, 376)
    assert len(seq) == 11
    assert seq.gt is not None and len(seq.gt) == 4541
    assert seq.gt.length() == pytest.approx(3724, abs=2)


def test_real_kitti_lazy_range_iteration(kitti_root):
    seq = KittiSequence.open(kitti_root, "00")
    it = seq.frames(3, 6)
    f = next(it)
    assert f.index == 3 and f.left.shape == (376, 1241) and f.left.dtype == np.uint8
    assert f.t == pytest.approx(seq.times_all[3])
    assert [g.index for g in it] == [4, 5]
    gt = seq.groundtruth(np.array([0, 10]))
    # KITTI 00 drives forward along +z for its first second (about 8.6 m by frame 10)
    assert np.linalg.norm(gt.poses[1][:3, 3] - gt.poses[0][:3, 3]) == pytest.approx(8.6, abs=0.2)


def test_real_dataset_info_json(kitti_root):
    r = run_cli("dataset", "info", "--kitti", str(kitti_root), "--sequence", "00", "--json", "--verify")
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    assert info["frames"] == 11 and info["fx"] == pytest.approx(718.856)
    assert info["baseline_m"] == pytest.approx(0.5372, abs=1e-4)
    assert info["poses"] and info["trajectory_length_m"] == pytest.approx(3724, abs=2)
    assert info["verified"]["images_decoded"] == 22
    assert any(s["frames"][0] <= 4447 and s["frames"][1] >= 4460 and s["revisits"][0] == 0
               for s in info["revisit_segments"])


def test_frame_subset_indexed_by_file_number(tmp_path):
    root = make_kitti(tmp_path, n=6)
    for cam in ("image_0", "image_1"):
        (root / "sequences/00" / cam / "000002.png").unlink()
    seq = KittiSequence.open(root, "00")
    assert list(seq.frame_ids) == [0, 1, 3, 4, 5]
    assert [f.index for f in seq.frames(1, 4)] == [1, 3]
    assert seq.read(3).t == pytest.approx(0.3)


def _one_error_line(r, *needles):
    assert r.returncode == 2, (r.stdout, r.stderr)
    lines = [ln for ln in r.stderr.strip().splitlines() if not ln.startswith("libpng")]
    assert len(lines) == 1, r.stderr
    assert "Traceback" not in r.stderr
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


def _info(root):
    return run_cli("dataset", "info", "--kitti", str(root), "--sequence", "00", "--verify")


def test_missing_calib(tmp_path):
    root = make_kitti(tmp_path)
    (root / "sequences/00/calib.txt").unlink()
    _one_error_line(_info(root), "calib.txt", "not found")


def test_calib_line_with_11_numbers(tmp_path):
    root = make_kitti(tmp_path)
    c = root / "sequences/00/calib.txt"
    lines = c.read_text().splitlines()
    lines[1] = lines[1].rsplit(" ", 1)[0]
    c.write_text("\n".join(lines) + "\n")
    _one_error_line(_info(root), "calib.txt:2", "P1", "12 numbers, got 11")
    with pytest.raises(CalibrationError):
        KittiSequence.open(root, "00")


def _set_calib_row(root, name: str, values: list[float]) -> None:
    c = root / "sequences/00/calib.txt"
    lines = [ln for ln in c.read_text().splitlines() if not ln.startswith(name + ":")]
    c.write_text("\n".join(lines + [f"{name}: " + " ".join(f"{v:.6e}" for v in values)]) + "\n")


def test_calib_whose_right_camera_has_another_principal_point_is_refused(tmp_path):
    """A right principal point 1.5 px off would be a disparity offset of 1.5 px on every match: refused, named."""
    root = make_kitti(tmp_path)
    _set_calib_row(root, "P1", [718.856, 0, 607.1928 + 1.5, -386.1448, 0, 718.856, 185.2157, 0, 0, 0, 1, 0])
    line = _one_error_line(_info(root), "calib.txt", "P0 and P1 differ", "cx 607.193 against 608.693")
    assert "disparity offset" in line
    with pytest.raises(CalibrationError, match="P0 and P1 differ"):
        KittiSequence.open(root, "00")


def test_calib_whose_right_camera_is_moved_vertically_is_refused(tmp_path):
    root = make_kitti(tmp_path)
    _set_calib_row(root, "P1", [718.856, 0, 607.1928, -386.1448, 0, 718.856, 185.2157, 2.0, 0, 0, 1, 0])
    _one_error_line(_info(root), "calib.txt", "off the x axis")


def test_calib_baseline_counts_both_translations(tmp_path):
    """P0 with a translation of its own (a rectified pair expressed in another reference): the baseline is the
    difference of the two, not P1's alone."""
    root = make_kitti(tmp_path)
    _set_calib_row(root, "P0", [718.856, 0, 607.1928, 100.0, 0, 718.856, 185.2157, 0, 0, 0, 1, 0])
    _set_calib_row(root, "P1", [718.856, 0, 607.1928, 100.0 - 386.1448, 0, 718.856, 185.2157, 0, 0, 0, 1, 0])
    assert abs(KittiSequence.open(root, "00").calib.baseline - 386.1448 / 718.856) < 1e-9


def test_truncated_png(tmp_path):
    root = make_kitti(tmp_path)
    p = root / "sequences/00/image_1/000002.png"
    p.write_bytes(p.read_bytes()[:100])
    _one_error_line(_info(root), "000002.png", "cannot decode")


def test_times_shorter_than_images(tmp_path):
    root = make_kitti(tmp_path, n=5)
    (root / "sequences/00/times.txt").write_text("0.0\n0.1\n0.2\n")
    _one_error_line(_info(root), "times.txt", "3 timestamps", "5 images")


def test_poses_with_nan(tmp_path):
    root = make_kitti(tmp_path)
    p = root / "poses/00.txt"
    lines = p.read_text().splitlines()
    lines[2] = "1 0 0 0 0 1 0 nan 0 0 1 1.6"
    p.write_text("\n".join(lines) + "\n")
    _one_error_line(_info(root), "00.txt:3", "NaN")


def test_missing_sequence_and_camera_mismatch(tmp_path):
    root = make_kitti(tmp_path)
    _one_error_line(run_cli("dataset", "info", "--kitti", str(root), "--sequence", "07"), "sequences/07")
    shutil.copy(root / "sequences/00/image_0/000000.png", root / "sequences/00/image_0/000009.png")
    with pytest.raises(DatasetError, match="image_1.*000009"):
        KittiSequence.open(root, "00")


def test_dropped_frames_are_missing_from_the_sequence(tmp_path):
    """--drop-frames: a forced gap in the camera's stream, as if those images were not there."""
    seq = KittiSequence.open(make_kitti(tmp_path, n=6), "00", drop=[(1, 3), (5, 99)])
    assert seq.frame_ids.tolist() == [0, 3, 4] and seq.keep(range(6)).tolist() == [0, 3, 4]
    assert sorted(seq.dropped) == [1, 2, 5]
    with pytest.raises(DatasetError, match="frame 2 dropped"):
        seq.read(2)
    assert seq.read(3).left is not None and len(KittiSequence.open(tmp_path, "00").frame_ids) == 6
