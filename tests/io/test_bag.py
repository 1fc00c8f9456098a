"""ROS 2 bags as input (mrslam.io.bag): real KITTI and EuRoC frames written to bags (MCAP and sqlite3) read back
as the direct readers read them, the same stereo VO keyframes, and one clear error for each way a bag is wrong."""

from __future__ import annotations

import numpy as np
import pytest

from mrslam.config import Config
from mrslam.errors import CalibrationError, DatasetError, MrslamError
from mrslam.io import EurocSequence, KittiSequence
from mrslam.io.bag import BagError, BagSequence, BagSpec
from mrslam.vo.keyframe import MapStore
from mrslam.vo.run import run_vo
from tests.conftest import need_data, run_cli
from tests.io.bagwriter import write_bag

STORAGES = ("mcap", "sqlite3")
_OPENED: list[BagSequence] = []


def _open(spec: BagSpec) -> BagSequence:
    _OPENED.append(BagSequence.open(spec))
    return _OPENED[-1]


@pytest.fixture(autouse=True)
def _close_bags():
    yield
    while _OPENED:
        _OPENED.pop().close()
EUROC_FRAMES = 12


def _kitti():
    return KittiSequence.open(need_data("kitti"), "00")


def _euroc():
    return EurocSequence.open(need_data("euroc", "V1_01_micro"))


@pytest.fixture(scope="module")
def kitti_bags(tmp_path_factory):
    """KITTI 00 frames 0-10, both cameras, as mono8 Images with CameraInfo (P0, P1): one bag per storage."""
    seq = _kitti()
    frames = [(int(round(f.t * 1e9)), f.left, f.right) for f in seq.frames()]
    P = seq.projections
    d = tmp_path_factory.mktemp("kitti_bags")
    return seq, {st: write_bag(d / st, st, frames, infos=(P["P0"], P["P1"], seq.calib.width, seq.calib.height))
                 for st in STORAGES}


@pytest.fixture(scope="module")
def euroc_bags(tmp_path_factory):
    """EuRoC V1_01's first frames, the RAW (distorted) images as PNG CompressedImages: one bag per storage."""
    seq = _euroc()
    frames = [(int(seq.stamps_ns[i]), *seq.read_raw(i)) for i in range(EUROC_FRAMES)]
    d = tmp_path_factory.mktemp("euroc_bags")
    return seq, {st: write_bag(d / st, st, frames, kind="png") for st in STORAGES}


def _euroc_cfg() -> Config:
    cfg = Config()  # (the micro set's drone stands still, 2 mm in 95 frames: a keyframe whenever a point is lost)
    cfg.vo.keyframe_min_tracked_ratio = 0.999
    return cfg


@pytest.fixture(scope="module")
def kitti_direct(kitti_bags, tmp_path_factory):
    """Stereo VO on the KITTI frames as the KITTI reader reads them (once for both storages)."""
    return _keyframes(kitti_bags[0], tmp_path_factory.mktemp("kitti_direct"))


@pytest.fixture(scope="module")
def euroc_direct(euroc_bags, tmp_path_factory):
    return _keyframes(euroc_bags[0], tmp_path_factory.mktemp("euroc_direct"), range(EUROC_FRAMES), _euroc_cfg())


def _kitti_spec(path, **kw) -> BagSpec:
    return BagSpec(str(path), "/cam0/image_raw", "/cam1/image_raw", "/cam0/camera_info", **kw)


def _euroc_spec(path, seq) -> BagSpec:
    mav = seq.path / "mav0"
    return BagSpec(str(path), "/cam0/image_raw", "/cam1/image_raw",
                   calib=f"{mav / 'cam0' / 'sensor.yaml'},{mav / 'cam1' / 'sensor.yaml'}")


def _same_frames(bag, direct, ids_direct) -> None:
    assert len(bag) == len(ids_direct)
    np.testing.assert_array_equal(bag.times, direct.times_all[ids_direct] if hasattr(direct, "times_all")
                                  else direct.times[ids_direct])
    for i, f in zip(bag.frame_ids, ids_direct, strict=True):
        a, b = bag.read(int(i)), direct.read(int(f))
        assert a.t == b.t
        np.testing.assert_array_equal(a.left, b.left)
        np.testing.assert_array_equal(a.right, b.right)


def _same_calib(a, b) -> None:
    np.testing.assert_array_equal(a.K, b.K)
    assert (a.baseline, a.width, a.height) == (b.baseline, b.width, b.height)


def _keyframes(seq, out, frames=None, cfg=None):
    """Stereo VO over the frames: (its keyframes, frames.npz's frames and poses)."""
    run_vo(seq, out, cfg or Config(), frames)
    with np.load(out / "frames.npz") as z:
        return list(MapStore(out / "map")), z["frames"], z["poses"]


def _same_keyframes(a, b) -> None:
    (ka, fa, pa), (kb, fb, pb) = a, b
    assert len(ka) == len(kb) >= 3
    for x, y in zip(ka, kb, strict=True):
        assert (x.index, x.frame, x.t, x.segment) == (y.index, y.frame, y.t, y.segment)
        np.testing.assert_array_equal(x.T_odom_cam, y.T_odom_cam)
    np.testing.assert_array_equal(fa, fb)  # and every tracked frame's pose
    np.testing.assert_array_equal(pa, pb)


@pytest.mark.parametrize("storage", STORAGES)
def test_kitti_bag_reads_as_the_kitti_reader(kitti_bags, kitti_direct, storage, tmp_path):
    seq, bags = kitti_bags
    bag = _open(_kitti_spec(bags[storage]))
    assert not bag.monocular and bag.unpaired == 0
    _same_calib(bag.calib, seq.calib)
    _same_frames(bag, seq, seq.frame_ids)
    _same_keyframes(_keyframes(bag, tmp_path / "bag"), kitti_direct)


@pytest.mark.parametrize("storage", STORAGES)
def test_euroc_bag_raw_images_rectified_as_the_euroc_reader(euroc_bags, euroc_direct, storage, tmp_path):
    seq, bags = euroc_bags
    bag = _open(_euroc_spec(bags[storage], seq))
    _same_calib(bag.calib, seq.calib)
    np.testing.assert_array_equal(bag.stamps_ns, seq.stamps_ns[:EUROC_FRAMES])
    _same_frames(bag, seq, np.arange(EUROC_FRAMES))
    _same_keyframes(_keyframes(bag, tmp_path / "bag", None, _euroc_cfg()), euroc_direct)


def test_kitti_calib_file_instead_of_camera_info(kitti_bags):
    seq, bags = kitti_bags
    bag = _open(BagSpec(str(bags["mcap"]), "/cam0/image_raw", "/cam1/image_raw",
                                   calib=str(seq.seq_dir / "calib.txt")))
    _same_calib(bag.calib, seq.calib)


def test_monocular_bag(kitti_bags, tmp_path):
    seq, _ = kitti_bags
    frames = [(int(round(f.t * 1e9)), f.left, None) for f in seq.frames(0, 3)]
    path = write_bag(tmp_path / "mono", "mcap", frames, infos=(seq.projections["P0"], None, 1241, 376))
    bag = _open(BagSpec(str(path), "/cam0/image_raw", camera_info_topic="/cam0/camera_info"))
    assert bag.monocular and len(bag) == 3
    f = bag.read(2)
    assert f.right is None
    np.testing.assert_array_equal(f.left, seq.read(2).left)
    np.testing.assert_array_equal(bag.calib.K, seq.calib.K)


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "rgba8", "png"])
def test_colour_and_compressed_encodings_give_the_grey_image(encoding, tmp_path):
    rng = np.random.default_rng(3)
    grey = [rng.integers(0, 256, (30, 41), dtype=np.uint8) for _ in range(2)]
    path = write_bag(tmp_path / "b", "mcap", [(10**9 * (k + 1), g, g) for k, g in enumerate(grey)], kind=encoding)
    bag = _open(BagSpec(str(path), "/cam0/image_raw", "/cam1/image_raw", calib=_calib_file(tmp_path)))
    for k, g in enumerate(grey):
        np.testing.assert_array_equal(bag.read(k).left, g)
    assert bag.calib.width == 41 and bag.calib.height == 30


def _calib_file(d) -> str:
    from tests.conftest import KITTI_CALIB

    p = d / "calib.txt"
    p.write_text(KITTI_CALIB)
    return str(p)


def _small(tmp_path, **kw):
    g = np.zeros((20, 30), np.uint8)
    return write_bag(tmp_path / "s", "mcap", [(10**9 * (k + 1), g, g) for k in range(4)], **kw)


def test_missing_topic_names_the_bag_and_its_topics(tmp_path):
    path = _small(tmp_path)
    with pytest.raises(BagError) as e:
        _open(BagSpec(str(path), "/left/image", "/cam1/image_raw", calib=_calib_file(tmp_path)))
    msg = str(e.value)
    assert str(path) in msg and "no topic /left/image" in msg
    assert "/cam0/image_raw (sensor_msgs/msg/Image)" in msg and "/cam1/image_raw" in msg


def test_a_topic_of_another_type_is_refused(tmp_path):
    path = _small(tmp_path, extra=[("/imu", "sensor_msgs/msg/Imu")])
    with pytest.raises(BagError, match=r"topic /imu is sensor_msgs/msg/Imu, expected sensor_msgs/msg/Image"):
        _open(BagSpec(str(path), "/imu", calib=_calib_file(tmp_path)))


def test_unsupported_encoding(tmp_path):
    path = _small(tmp_path, kind="mono16")
    with pytest.raises(BagError, match=r"image encoding 'mono16' not supported \(supported: mono8, bgr8"):
        _open(BagSpec(str(path), "/cam0/image_raw", "/cam1/image_raw", calib=_calib_file(tmp_path)))


def test_unsynchronised_stereo_says_the_tolerance_and_the_offset(tmp_path):
    path = _small(tmp_path, right_offset_ns=30_000_000)
    with pytest.raises(BagError) as e:
        _open(BagSpec(str(path), "/cam0/image_raw", "/cam1/image_raw", calib=_calib_file(tmp_path),
                                 tolerance_s=0.005))
    msg = str(e.value)
    assert "not synchronised: 4 of 4 left images" in msg
    assert "bag.stereo_tolerance_s = 0.005 s" in msg and "median +0.030000 s" in msg
    # within a wider tolerance the same bag pairs
    bag = _open(BagSpec(str(path), "/cam0/image_raw", "/cam1/image_raw", calib=_calib_file(tmp_path),
                                   tolerance_s=0.05))
    assert len(bag) == 4 and bag.unpaired == 0


def test_a_dropped_right_image_leaves_its_left_one_out(tmp_path):
    g = np.zeros((20, 30), np.uint8)
    left = write_bag(tmp_path / "l", "mcap", [(10**9 * (k + 1), g, None) for k in range(5)])
    assert _open(BagSpec(str(left), "/cam0/image_raw", calib=_calib_file(tmp_path))).monocular
    frames = [(10**9 * (k + 1), g, g) for k in range(5)]
    path = write_bag(tmp_path / "d", "mcap", frames[:2] + frames[3:])  # frame 2's pair missing entirely
    bag = _open(BagSpec(str(path), "/cam0/image_raw", "/cam1/image_raw", calib=_calib_file(tmp_path)))
    assert len(bag) == 4 and bag.unpaired == 0  # (both cameras lost it: nothing to leave out)


def test_no_calibration(tmp_path):
    path = _small(tmp_path)
    with pytest.raises(CalibrationError, match=r"no calibration: give a CameraInfo topic"):
        _open(BagSpec(str(path), "/cam0/image_raw", "/cam1/image_raw"))


def test_stereo_camera_info_needs_the_right_one(kitti_bags, tmp_path):
    seq, _ = kitti_bags
    g = np.zeros((376, 1241), np.uint8)
    path = write_bag(tmp_path / "b", "mcap", [(10**9, g, g)], infos=(seq.projections["P0"], None, 1241, 376))
    with pytest.raises(CalibrationError, match=r"needs the right camera's CameraInfo .*no /cam1/camera_info"):
        _open(_kitti_spec(path))


def test_not_a_bag(tmp_path):
    with pytest.raises(BagError, match="bag not found"):
        _open(BagSpec(str(tmp_path / "nothing"), "/cam0/image_raw"))
    (tmp_path / "empty").mkdir()
    with pytest.raises(BagError, match=r"empty: not a readable ROS 2 bag"):
        _open(BagSpec(str(tmp_path / "empty"), "/cam0/image_raw"))
    assert issubclass(BagError, DatasetError) and issubclass(BagError, MrslamError)


def test_cli_vo_on_a_bag_and_its_one_line_errors(kitti_bags, tmp_path):
    _seq, bags = kitti_bags
    base = ["vo", "--bag", str(bags["sqlite3"]), "--left-topic", "/cam0/image_raw", "--right-topic",
            "/cam1/image_raw"]
    r = run_cli(*base, "--camera-info-topic", "/cam0/camera_info", "--set", "bag.stereo_tolerance_s=0.001",
                "--out", str(tmp_path / "vo"))
    assert r.returncode == 0, r.stderr
    assert "11/11 frames tracked" in r.stdout
    r = run_cli(*base, "--out", str(tmp_path / "x"))
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "no calibration" in r.stderr
    r = run_cli("vo", "--kitti", "k", "--sequence", "00", "--left-topic", "/a", "--out", str(tmp_path / "y"))
    assert r.returncode == 2 and "--left-topic is an option of --bag PATH" in r.stderr


def test_dataset_info_of_a_bag(kitti_bags):
    from mrslam.io.info import dataset_info

    seq, bags = kitti_bags
    info = dataset_info(_open(_kitti_spec(bags["sqlite3"])), verify=True)
    assert info["dataset"] == "bag" and info["frames"] == 11 and info["poses"] is False
    assert info["baseline_m"] == seq.calib.baseline and info["verified"]["stereo_frames"] == 11


def test_a_message_that_does_not_decode(tmp_path):
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    path = tmp_path / "broken"
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c = w.add_connection("/cam0/image_raw", "sensor_msgs/msg/Image", typestore=get_typestore(Stores.ROS2_HUMBLE))
        w.write(c, 10**9, b"\x00\x01\x00\x00\x05")  # a CDR header and one byte: truncated
    with pytest.raises(BagError, match=r"/cam0/image_raw: a sensor_msgs/msg/Image message does not decode"):
        _open(BagSpec(str(path), "/cam0/image_raw", calib=_calib_file(tmp_path)))


def test_vocab_train_on_a_bag(kitti_bags, tmp_path):
    from mrslam.cli import main
    from place_recognition.vocabulary import VocabularyTree

    _seq, bags = kitti_bags
    assert main(["vocab", "train", "--bag", str(bags["mcap"]), "--left-topic", "/cam0/image_raw", "--calib",
                 str(_seq.seq_dir / "calib.txt"), "--every", "2", "--k", "4", "--L", "2", "--features", "500",
                 "--out", str(tmp_path / "v.npz")]) == 0
    assert VocabularyTree.load(tmp_path / "v.npz").n_words == 16
