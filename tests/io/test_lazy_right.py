"""The right image of a stereo frame is decoded only when it is first read (issue 38): every reader gives a
loader, the stereo VO reads it only on the frames that need depth, and a bad right image still fails with a
clear error naming its file, at that first read."""

import shutil

import cv2
import numpy as np
import pytest

from mrslam.config import Config
from mrslam.errors import DatasetError
from mrslam.io import EurocSequence, KittiSequence
from mrslam.io.common import StereoFrame, read_grey
from mrslam.io.recordings import MultiSequence, Recording
from mrslam.vo.tracker import StereoVO
from tests.conftest import make_kitti


def test_stereo_frame_decodes_its_right_image_once():
    calls = []
    img = np.full((4, 5), 7, np.uint8)

    def load():
        calls.append(1)
        return img

    f = StereoFrame(3, 0.3, np.zeros((4, 5), np.uint8), load)
    assert not f.right_loaded and calls == []
    assert f.right is img and f.right is img
    assert f.right_loaded and calls == [1]
    g = StereoFrame(4, 0.4, f.left, None)
    assert g.right is None and g.right_loaded
    h = StereoFrame(5, 0.5, f.left, lambda: img).renumbered(9)
    assert h.index == 9 and h.t == 0.5 and not h.right_loaded and h.right is img


def test_kitti_right_image_is_lazy_and_identical(kitti_root):
    seq = KittiSequence.open(kitti_root, "01")
    f = seq.read(7)
    assert not f.right_loaded
    lp, rp = seq.image_paths(7)
    np.testing.assert_array_equal(f.left, read_grey(lp))
    np.testing.assert_array_equal(f.right, read_grey(rp))
    assert f.right_loaded


def test_kitti_bad_right_image_fails_at_its_first_read_naming_the_file(tmp_path):
    root = make_kitti(tmp_path, n=3)
    right = root / "sequences/00/image_1/000001.png"
    right.write_bytes(right.read_bytes()[:40])  # truncated
    small = root / "sequences/00/image_1/000002.png"
    cv2.imwrite(str(small), np.zeros((10, 10), np.uint8))
    seq = KittiSequence.open(root, "00")
    f = seq.read(1)  # the left image is fine: the frame reads
    with pytest.raises(DatasetError, match=r"000001\.png: cannot decode image"):
        _ = f.right
    with pytest.raises(DatasetError, match=r"image_1/000002\.png: image is 10x10, sequence is 64x48"):
        _ = seq.read(2).right


def test_euroc_right_image_is_lazy_and_rectified_as_before(euroc_dir):
    seq = EurocSequence.open(euroc_dir)
    f = seq.read(12)
    assert not f.right_loaded
    lr, rr = seq.rectify(*seq.read_raw(12))
    np.testing.assert_array_equal(f.left, lr)
    np.testing.assert_array_equal(f.right, rr)


def test_recordings_keep_the_right_image_lazy(kitti_root):
    ms = MultiSequence.open([Recording("kitti", str(kitti_root), "00"), Recording("kitti", str(kitti_root), "01")])
    f = ms.read(13)
    assert f.index == 13 and not f.right_loaded
    np.testing.assert_array_equal(f.right, KittiSequence.open(kitti_root, "01").read(2).right)


def test_stereo_vo_decodes_the_right_image_only_on_frames_that_need_depth(kitti_root):
    seq = KittiSequence.open(kitti_root, "01")
    vo = StereoVO(seq.calib, Config().vo)
    loaded = {}
    for f in seq.frames(0, 20):
        r = vo.process(f)
        loaded[r.status] = loaded.get(r.status, []) + [f.right_loaded]
    # tracked frames that were not keyframes never decoded their right image; keyframes did
    assert loaded.get("ok") and not any(loaded["ok"]), loaded
    assert loaded.get("keyframe") and all(loaded["keyframe"]), loaded
    assert "lost" not in loaded


def test_a_copied_sequence_reads_the_same_poses_without_its_right_images_on_tracked_frames(kitti_root, tmp_path):
    # the right images of the frames the VO tracks without depth can be missing entirely: never read
    src = kitti_root / "sequences" / "01"
    vo = StereoVO(KittiSequence.open(kitti_root, "01").calib, Config().vo)
    need = [f.index for f in KittiSequence.open(kitti_root, "01").frames(0, 12)
            if vo.process(f).status != "ok"]
    dst = tmp_path / "sequences" / "01"
    for cam in ("image_0", "image_1"):
        (dst / cam).mkdir(parents=True)
    for name in ("calib.txt", "times.txt"):
        shutil.copy(src / name, dst / name)
    for i in range(12):
        shutil.copy(src / "image_0" / f"{i:06d}.png", dst / "image_0")
        p = src / "image_1" / f"{i:06d}.png"
        # present but undecodable where no depth is needed: reading them would fail
        (dst / "image_1" / p.name).write_bytes(p.read_bytes() if i in need else b"not a png")
    seq = KittiSequence.open(tmp_path, "01")
    ref = StereoVO(seq.calib, Config().vo)
    poses = [ref.process(f).T_odom_cam for f in KittiSequence.open(kitti_root, "01").frames(0, 12)]
    vo2 = StereoVO(seq.calib, Config().vo)
    got = [vo2.process(f).T_odom_cam for f in seq.frames(0, 12)]
    for a, b in zip(poses, got):
        np.testing.assert_array_equal(a, b)
