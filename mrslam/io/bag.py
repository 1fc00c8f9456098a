"""ROS 2 bag reader (the ``rosbags`` library, the optional extra ``ros``): a recorded camera as a sequence.

A bag (a rosbag2 directory: ``metadata.yaml`` and its ``.mcap`` or ``.db3`` storage; or a bare ``.mcap``
file) holds::

    LEFT_TOPIC    sensor_msgs/msg/Image (mono8, bgr8, rgb8, bgra8, rgba8, 8UC1, 8UC3, 8UC4)
                  or sensor_msgs/msg/CompressedImage (any format OpenCV decodes: jpeg, png, ...)
    RIGHT_TOPIC   the same for the right camera (optional: without it the sequence is monocular)
    INFO_TOPIC    optional sensor_msgs/msg/CameraInfo of the left (and right) camera

Frames are the left camera's messages in header-stamp order, numbered 0..N-1; a frame's time is its header
stamp. A right image belongs to the left one whose stamp is nearest, within ``tolerance_s``
(``bag.stereo_tolerance_s``); left images without a right one are left out (``unpaired``), and a bag where at
most half of them find one is refused as unsynchronised.

Calibration, one of:

- CameraInfo: the images are taken as rectified (``image_rect``, like KITTI's): fx, fy, cx, cy from the
  left P, the baseline from the two P's (``-(P_r[0,3] - P_l[0,3]) / fx``);
- a KITTI ``calib.txt``: the images are rectified, P0 / P1 as the KITTI reader reads them;
- EuRoC ``sensor.yaml`` files (``LEFT.yaml,RIGHT.yaml``, or one for a monocular bag): the images are the raw,
  distorted ones, rectified (undistorted) exactly as the EuRoC reader does.

Images are read lazily: ``read(i)`` fetches frame i's messages by their log time.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

from mrslam.errors import CalibrationError, DatasetError
from mrslam.io.common import StereoCalib, StereoFrame, rectified_baseline
from mrslam.optional import require

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"

# encoding -> (channels, cv2 conversion to grey or None)
ENCODINGS: dict[str, tuple[int, int | None]] = {
    "mono8": (1, None), "8uc1": (1, None),
    "bgr8": (3, cv2.COLOR_BGR2GRAY), "8uc3": (3, cv2.COLOR_BGR2GRAY), "rgb8": (3, cv2.COLOR_RGB2GRAY),
    "bgra8": (4, cv2.COLOR_BGRA2GRAY), "8uc4": (4, cv2.COLOR_BGRA2GRAY), "rgba8": (4, cv2.COLOR_RGBA2GRAY),
}


class BagError(DatasetError):
    """A ROS 2 bag cannot be read as a camera sequence (a missing topic, an encoding, unsynchronised stereo)."""


@dataclass
class BagSpec:
    """Where a bag's cameras are: its topics and its calibration (a CameraInfo topic or a file)."""

    path: str
    left_topic: str
    right_topic: str = ""  # empty: monocular
    camera_info_topic: str = ""  # the left camera's CameraInfo
    right_camera_info_topic: str = ""  # default: RIGHT_TOPIC's sibling camera_info, when the bag has it
    calib: str = ""  # a KITTI calib.txt, or EuRoC sensor.yaml files (LEFT.yaml,RIGHT.yaml)
    tolerance_s: float = 0.005  # stereo pairing by header stamp (bag.stereo_tolerance_s)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> BagSpec:
        return cls(**d)


def _stamp_ns(msg) -> int:
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


def _deserialize(ts, raw: bytes, msgtype: str, where: str):
    """A message from its CDR bytes; BagError naming ``where`` for a message that does not decode."""
    try:
        return ts.deserialize_cdr(raw, msgtype)
    except Exception as e:  # noqa: BLE001 - rosbags' decoding errors: a truncated or foreign message
        raise BagError(f"{where}: a {msgtype} message does not decode ({type(e).__name__}: {e})") from None


def decode_image(msg, msgtype: str, where: str) -> np.ndarray:
    """A sensor_msgs Image or CompressedImage as a grey uint8 image; BagError naming ``where`` otherwise."""
    if msgtype == COMPRESSED:
        data = np.asarray(msg.data, dtype=np.uint8)
        img = cv2.imdecode(data, cv2.IMREAD_GRAYSCALE) if data.size else None
        if img is None:
            raise BagError(f"{where}: cannot decode the compressed image (format {msg.format!r})")
        return img
    enc = str(msg.encoding).lower()
    if enc not in ENCODINGS:
        raise BagError(f"{where}: image encoding {msg.encoding!r} not supported (supported: mono8, bgr8, rgb8, "
                       f"bgra8, rgba8, 8UC1, 8UC3, 8UC4, or a sensor_msgs/msg/CompressedImage topic)")
    ch, conv = ENCODINGS[enc]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    buf = np.asarray(msg.data, dtype=np.uint8)
    if h <= 0 or w <= 0 or step < w * ch or buf.size < h * step:
        raise BagError(f"{where}: a {w}x{h} {msg.encoding} image with step {step} and {buf.size} bytes of data")
    img = buf[: h * step].reshape(h, step)[:, : w * ch]
    if conv is None:
        return np.ascontiguousarray(img)
    return cv2.cvtColor(np.ascontiguousarray(img.reshape(h, w, ch)), conv)


@dataclass
class _Stream:
    """One image topic's messages: header stamps and log times (ns), in stamp order."""

    topic: str
    msgtype: str
    connections: list
    stamps: np.ndarray
    log: np.ndarray


def _undistort_map(cam, where: str):
    """The remap tables that undistort one raw camera (sensor.yaml) into its own K."""
    w, h = cam.size
    m = cv2.initUndistortRectifyMap(cam.K, cam.dist, None, cam.K, (w, h), cv2.CV_32FC1)
    return StereoCalib(K=cam.K.copy(), baseline=0.0, width=w, height=h), (m[0], m[1])


def _need(path: Path, reader, topics: dict, topic: str, types: tuple[str, ...], what: str) -> list:
    """The bag's connections of ``topic``; BagError when it has none or of another type."""
    if topic not in topics:
        have = ", ".join(f"{t} ({m})" for t, m in sorted(topics.items())) or "none"
        raise BagError(f"{path}: no topic {topic} ({what}); the bag has: {have}")
    if topics[topic] not in types:
        raise BagError(f"{path}: topic {topic} is {topics[topic]}, expected {' or '.join(types)} ({what})")
    return [c for c in reader.connections if c.topic == topic]


def _stream(path: Path, reader, ts, topics: dict, topic: str, what: str) -> _Stream:
    """An image topic's stream: its messages' header stamps (sorted, unique) and log times."""
    conns = _need(path, reader, topics, topic, (IMAGE, COMPRESSED), what)
    stamps, log = [], []
    for conn, t, raw in reader.messages(connections=conns):
        stamps.append(_stamp_ns(_deserialize(ts, raw, conn.msgtype, f"{path} {topic}")))
        log.append(int(t))
    if not stamps:
        raise BagError(f"{path}: topic {topic} has no messages")
    s, lg = np.asarray(stamps, np.int64), np.asarray(log, np.int64)
    order = np.argsort(s, kind="stable")
    s, lg = s[order], lg[order]
    if np.any(np.diff(s) <= 0):
        k = int(np.flatnonzero(np.diff(s) <= 0)[0])
        raise BagError(f"{path}: topic {topic} has two images stamped {s[k] * 1e-9:.9f} s")
    return _Stream(topic, topics[topic], conns, s, lg)


def _first_info(path: Path, reader, ts, topics: dict, topic: str, what: str):
    conns = _need(path, reader, topics, topic, (CAMERA_INFO,), what)
    for conn, _t, raw in reader.messages(connections=conns):
        return _deserialize(ts, raw, conn.msgtype, f"{path} {topic}")
    raise BagError(f"{path}: topic {topic} ({what}) has no messages")


def _calibration(path: Path, spec: BagSpec, reader, ts, topics: dict, stereo: bool):
    """The bag's calibration: from files (``spec.calib``) or its CameraInfo topics; (calib, rectification maps)."""
    if spec.calib:
        return _calib_from_files(spec.calib, stereo)
    if not spec.camera_info_topic:
        raise CalibrationError(f"{path}: no calibration: give a CameraInfo topic (--camera-info-topic) or a "
                               "file (--calib KITTI calib.txt, or EuRoC sensor.yaml files LEFT.yaml,RIGHT.yaml)")
    li = _first_info(path, reader, ts, topics, spec.camera_info_topic, "the left camera's CameraInfo")
    ri = None
    if stereo:
        rtopic = spec.right_camera_info_topic or f"{spec.right_topic.rsplit('/', 1)[0]}/camera_info"
        if rtopic not in topics and not spec.right_camera_info_topic:
            raise CalibrationError(
                f"{path}: stereo needs the right camera's CameraInfo for the baseline: no {rtopic}; give "
                "--right-camera-info-topic or --calib")
        ri = _first_info(path, reader, ts, topics, rtopic, "the right camera's CameraInfo")
    return _calib_from_info(li, ri, f"{path} {spec.camera_info_topic}"), None


@dataclass
class BagSequence:
    """A ROS 2 bag's camera(s) as a sequence (the KITTI/EuRoC readers' interface; lazy)."""

    path: Path
    spec: BagSpec
    calib: StereoCalib
    left: _Stream = field(repr=False)
    right: _Stream | None = field(repr=False)
    pairs: np.ndarray  # (N, 2): each frame's index into left's and right's messages (right -1: monocular)
    maps: tuple | None = field(repr=False, default=None)  # remap tables from sensor.yaml (raw images), or None
    unpaired: int = 0  # left images without a right one within the tolerance (left out)
    gt = None  # a bag carries no ground truth
    kind = "bag"
    _reader: object = field(repr=False, default=None)
    _typestore: object = field(repr=False, default=None)

    # ----------------------------------------------------------------- opening
    @classmethod
    def open(cls, spec: BagSpec) -> BagSequence:
        rosbag2 = require("rosbags.rosbag2", "reading a ROS 2 bag (--bag)")
        typesys = require("rosbags.typesys", "reading a ROS 2 bag (--bag)")
        path = Path(spec.path)
        if not path.exists():
            raise BagError(f"{path}: bag not found")
        ts = typesys.get_typestore(typesys.Stores.ROS2_HUMBLE)
        try:
            reader = rosbag2.Reader(path)
            reader.open()
        except Exception as e:  # noqa: BLE001 - rosbags' own errors: not a bag, a broken one
            raise BagError(f"{path}: not a readable ROS 2 bag ({type(e).__name__}: {e})") from None
        seq = None
        try:
            seq = cls._index(path, spec, reader, ts)
            return seq
        finally:
            if seq is None:
                reader.close()

    @classmethod
    def _index(cls, path: Path, spec: BagSpec, reader, ts) -> BagSequence:
        topics = {c.topic: c.msgtype for c in reader.connections}
        left = _stream(path, reader, ts, topics, spec.left_topic, "the left camera")
        right = _stream(path, reader, ts, topics, spec.right_topic, "the right camera") if spec.right_topic else None
        pairs, unpaired = cls._pair(path, spec, left, right)
        calib, maps = _calibration(path, spec, reader, ts, topics, right is not None)
        seq = cls(path, spec, calib, left, right, pairs, maps, unpaired, reader, ts)
        first = seq._image(left, int(pairs[0, 0]))
        if calib.width == 0:  # a KITTI calib.txt has no image size: the first image's
            seq.calib = calib = StereoCalib(calib.K, calib.baseline, int(first.shape[1]), int(first.shape[0]))
        if first.shape != (calib.height, calib.width):
            raise CalibrationError(f"{path}: {spec.left_topic}'s images are {first.shape[1]}x{first.shape[0]}, the "
                                   f"calibration's {calib.width}x{calib.height}")
        return seq

    @staticmethod
    def _pair(path: Path, spec: BagSpec, left: _Stream, right: _Stream | None) -> tuple[np.ndarray, int]:
        """Each left image's right one: the nearest stamp within the tolerance (mutually nearest)."""
        n = len(left.stamps)
        if right is None:
            return np.stack([np.arange(n), np.full(n, -1)], axis=1).astype(np.int64), 0
        rs = right.stamps
        j = np.clip(np.searchsorted(rs, left.stamps), 1, max(len(rs) - 1, 1)) if len(rs) > 1 else np.zeros(n, int)
        if len(rs) > 1:
            j = np.where(np.abs(rs[j - 1] - left.stamps) <= np.abs(rs[j] - left.stamps), j - 1, j)
        off = (rs[j] - left.stamps).astype(np.float64) * 1e-9
        ok = np.abs(off) <= spec.tolerance_s
        # a right image goes to one left image only: the nearest of those that chose it
        for jj in np.unique(j[ok]):
            cand = np.flatnonzero(ok & (j == jj))
            if len(cand) > 1:
                keep = cand[np.argmin(np.abs(off[cand]))]
                ok[cand[cand != keep]] = False
        if ok.sum() * 2 <= n:
            med = float(np.median(off))
            raise BagError(
                f"{path}: stereo images not synchronised: {int(n - ok.sum())} of {n} left images ({left.topic}) "
                f"have no right image ({right.topic}) within the tolerance bag.stereo_tolerance_s = "
                f"{spec.tolerance_s:g} s (offset found: median {med:+.6f} s, "
                f"largest {float(np.max(np.abs(off))):.6f} s)")
        idx = np.flatnonzero(ok)
        return np.stack([idx, j[idx]], axis=1).astype(np.int64), int(n - ok.sum())

    # ----------------------------------------------------------------- the sequence interface
    def __len__(self) -> int:
        return len(self.pairs)

    @property
    def stamps_ns(self) -> np.ndarray:
        return self.left.stamps[self.pairs[:, 0]]

    @property
    def times(self) -> np.ndarray:
        return self.stamps_ns / 1e9

    @property
    def times_all(self) -> np.ndarray:
        """Timestamps indexed by frame number (frames are 0..N-1)."""
        return self.times

    @property
    def frame_ids(self) -> np.ndarray:
        return np.arange(len(self), dtype=np.int64)

    @property
    def seq_dir(self) -> Path:
        return self.path

    @property
    def monocular(self) -> bool:
        return self.right is None

    def ids_in(self, start: int | None = None, stop: int | None = None) -> np.ndarray:
        return np.arange(len(self), dtype=np.int64)[slice(start, stop)]

    def keep(self, frames) -> np.ndarray:
        return np.asarray(frames, np.int64)

    def _image(self, s: _Stream, k: int) -> np.ndarray:
        want, t = int(s.stamps[k]), int(s.log[k])
        for conn, _t, raw in self._reader.messages(connections=s.connections, start=t, stop=t + 1):
            msg = _deserialize(self._typestore, raw, conn.msgtype, f"{self.path} {s.topic}")
            if _stamp_ns(msg) == want:
                return decode_image(msg, s.msgtype, f"{self.path} {s.topic} at {want * 1e-9:.9f} s")
        raise BagError(f"{self.path}: {s.topic}: the image stamped {want * 1e-9:.9f} s is gone")  # pragma: no cover

    def read(self, i: int) -> StereoFrame:
        if not 0 <= int(i) < len(self):
            raise DatasetError(f"{self.path}: frame {i} not in the bag's 0..{len(self) - 1}")
        a, b = (int(x) for x in self.pairs[int(i)])
        left = self._camera(int(i), self.left, a, 0)
        # the right image is read from the bag, decoded and rectified when it is first read: a loader until then
        right = (lambda: self._camera(int(i), self.right, b, 2)) if self.right is not None else None
        return StereoFrame(int(i), float(self.stamps_ns[int(i)] / 1e9), left, right)

    def _camera(self, i: int, s: _Stream, k: int, m: int) -> np.ndarray:
        """Message k of stream s (frame i's image), checked and rectified (maps m, m + 1)."""
        if self._reader is None:
            raise BagError(f"{self.path}: {s.topic} frame {i}: the bag is closed (its right image is read lazily)")
        im = self._image(s, k)
        want = (self.calib.height, self.calib.width)
        if im.shape != want:
            raise DatasetError(f"{self.path}: {s.topic} frame {i} is {im.shape[1]}x{im.shape[0]}, the camera "
                               f"{want[1]}x{want[0]}")
        if self.maps is not None:
            im = cv2.remap(im, self.maps[m], self.maps[m + 1], cv2.INTER_LINEAR)
        return im

    def frames(self, start: int | None = None, stop: int | None = None) -> Iterator[StereoFrame]:
        for i in self.ids_in(start, stop):
            yield self.read(int(i))

    def groundtruth(self, ids=None):
        return None

    def close(self) -> None:
        if self._reader is not None:
            self._reader.close()
            self._reader = None

    def __del__(self) -> None:  # a sequence nobody closed (a command's): its storage file closes with it
        try:
            self.close()
        except Exception:  # noqa: BLE001 - at interpreter exit the reader's modules may be gone
            pass

    def __enter__(self) -> BagSequence:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _calib_from_info(li, ri, where: str) -> StereoCalib:
    """fx, fy, cx, cy from the left CameraInfo's P; the baseline from the right one's (rectified images)."""
    P = np.asarray(li.p, np.float64).reshape(3, 4)
    if not np.all(np.isfinite(P)) or P[0, 0] <= 0 or P[1, 1] <= 0:
        raise CalibrationError(f"{where}: the CameraInfo's P has no positive focal length (camera not calibrated?)")
    w, h = int(li.width), int(li.height)
    if w <= 0 or h <= 0:
        raise CalibrationError(f"{where}: the CameraInfo's size is {w}x{h}")
    baseline = 0.0
    if ri is not None:
        baseline = rectified_baseline(P, np.asarray(ri.p, np.float64).reshape(3, 4), where,
                                      ("the left CameraInfo's P", "the right CameraInfo's P"))
    return StereoCalib(K=P[:3, :3].copy(), baseline=baseline, width=w, height=h)


def _calib_from_files(text: str, stereo: bool) -> tuple[StereoCalib, tuple | None]:
    """--calib: a KITTI calib.txt (rectified images: no maps) or EuRoC sensor.yaml files (raw images: maps)."""
    from mrslam.io.euroc import read_sensor_yaml, rectify_stereo
    from mrslam.io.kitti import read_calib

    files = [Path(x) for x in text.split(",") if x]
    if len(files) == 1 and files[0].suffix.lower() not in (".yaml", ".yml"):
        proj = read_calib(files[0])
        P0, P1 = proj["P0"], proj["P1"]
        return StereoCalib(K=P0[:3, :3].copy(), baseline=rectified_baseline(P0, P1, str(files[0])) if stereo else 0.0,
                           width=0, height=0), None  # (the size: the first image's)
    cams = [read_sensor_yaml(f) for f in files]
    if stereo:
        if len(cams) != 2:
            raise CalibrationError(
                f"{text}: a stereo bag needs both cameras' sensor.yaml: --calib LEFT.yaml,RIGHT.yaml")
        return rectify_stereo(cams[0], cams[1], text)[:2]
    if len(cams) != 1:
        raise CalibrationError(f"{text}: a monocular bag takes one sensor.yaml")
    return _undistort_map(cams[0], text)

