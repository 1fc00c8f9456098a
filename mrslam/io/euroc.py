"""EuRoC MAV (ASL layout) stereo reader with undistortion and rectification.

::

    DIR/mav0/cam0/data.csv        #timestamp [ns],filename
    DIR/mav0/cam0/data/*.png
    DIR/mav0/cam0/sensor.yaml     intrinsics, distortion (radial-tangential), T_BS
    DIR/mav0/cam1/...             same for the right camera
    DIR/mav0/state_groundtruth_estimate0/data.csv   optional ground truth (EuRoC csv)
    DIR/groundtruth_tum.txt       optional ground truth (TUM text), body frame

Both raw cameras are undistorted and rectified with OpenCV's stereoRectify
from the yaml files; frames come out as rectified pairs with the rectified
left camera's K and the baseline. ``T_body_cam`` maps points from the
rectified left camera frame to the body (IMU) frame, so ground truth, which
EuRoC gives for the body, converts to the camera.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import yaml

from mrslam.errors import CalibrationError, DatasetError
from mrslam.io.common import StereoCalib, StereoFrame, read_grey
from mrslam.io.trajectory import Trajectory, check_rotation, read_tum


@dataclass(frozen=True)
class CameraYaml:
    K: np.ndarray
    dist: np.ndarray
    T_BS: np.ndarray
    size: tuple[int, int]  # (width, height)


def read_sensor_yaml(path: Path) -> CameraYaml:
    if not path.is_file():
        raise CalibrationError(f"{path}: camera sensor.yaml not found")
    text = path.read_text(encoding="utf-8", errors="replace")
    text = "\n".join(line for line in text.splitlines() if not line.startswith("%YAML"))
    try:
        d = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise CalibrationError(f"{path}: not valid YAML ({str(e).splitlines()[0]})") from None
    if not isinstance(d, dict):
        raise CalibrationError(f"{path}: not a camera description")
    try:
        fu, fv, cu, cv = (float(v) for v in d["intrinsics"])
        dist = np.asarray([float(v) for v in d["distortion_coefficients"]], dtype=np.float64)
        T = np.asarray([float(v) for v in d["T_BS"]["data"]], dtype=np.float64).reshape(4, 4)
        w, h = (int(v) for v in d["resolution"])
    except (KeyError, TypeError, ValueError) as e:
        raise CalibrationError(f"{path}: missing or malformed field ({e})") from None
    model = d.get("distortion_model", "radial-tangential")
    if model not in ("radial-tangential", "radtan"):
        raise CalibrationError(f"{path}: distortion model {model!r} not supported (radial-tangential only)")
    if len(dist) not in (4, 5):
        raise CalibrationError(f"{path}: expected 4 or 5 distortion coefficients, got {len(dist)}")
    if not (np.all(np.isfinite(dist)) and np.all(np.isfinite(T)) and all(map(math.isfinite, (fu, fv, cu, cv)))):
        raise CalibrationError(f"{path}: NaN or infinite value")
    if fu <= 0 or fv <= 0 or w <= 0 or h <= 0:
        raise CalibrationError(f"{path}: non-positive focal length or resolution")
    check_rotation(T[:3, :3], f"{path} T_BS")
    K = np.array([[fu, 0, cu], [0, fv, cv], [0, 0, 1]], dtype=np.float64)
    return CameraYaml(K, dist, T, (w, h))


def rectify_stereo(c0: CameraYaml, c1: CameraYaml, where: str, alpha: float = 0.0):
    """OpenCV's stereoRectify of two raw cameras (their sensor.yaml): (the rectified left camera's
    :class:`StereoCalib`, the remap tables (map0x, map0y, map1x, map1y), ``T_cam0_rect`` mapping points
    from the rectified left camera to the raw cam0). ``where`` names the source in errors."""
    if c0.size != c1.size:
        raise CalibrationError(f"{where}: cam0 and cam1 resolutions differ")
    # T_c1_c0 maps cam0 points into cam1: x1 = R x0 + t
    T_c1_c0 = np.linalg.inv(c1.T_BS) @ c0.T_BS
    R1, R2, P1, P2, _Q, _roi1, _roi2 = cv2.stereoRectify(
        c0.K, c0.dist, c1.K, c1.dist, c0.size, T_c1_c0[:3, :3].copy(), T_c1_c0[:3, 3].reshape(3, 1).copy(),
        flags=cv2.CALIB_ZERO_DISPARITY, alpha=alpha,
    )
    m0 = cv2.initUndistortRectifyMap(c0.K, c0.dist, R1, P1, c0.size, cv2.CV_32FC1)
    m1 = cv2.initUndistortRectifyMap(c1.K, c1.dist, R2, P2, c1.size, cv2.CV_32FC1)
    baseline = float(-P2[0, 3] / P2[0, 0])
    if baseline <= 0:
        raise CalibrationError(f"{where}: cameras give a non-positive baseline ({baseline:.4f} m)")
    T_cam0_rect = np.eye(4)
    T_cam0_rect[:3, :3] = R1.T  # x_rect = R1 x_cam0
    calib = StereoCalib(K=P1[:3, :3].copy(), baseline=baseline, width=c0.size[0], height=c0.size[1])
    return calib, (m0[0], m0[1], m1[0], m1[1]), T_cam0_rect


def _read_data_csv(path: Path) -> list[tuple[int, str]]:
    if not path.is_file():
        raise DatasetError(f"{path}: camera data.csv not found")
    rows = []
    for lineno, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = [p.strip() for p in s.split(",")]
        if len(parts) != 2 or not parts[0].isdigit():
            raise DatasetError(f"{path}:{lineno}: expected 'timestamp_ns,filename'")
        rows.append((int(parts[0]), parts[1]))
    if not rows:
        raise DatasetError(f"{path}: no frames listed")
    return rows


def read_euroc_groundtruth_csv(path: Path) -> Trajectory:
    """EuRoC state_groundtruth_estimate0/data.csv: t_ns, p_xyz, q_wxyz, ... (body in world)."""
    from scipy.spatial.transform import Rotation  # (scipy.spatial: half a second to import)

    rows = []
    for lineno, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.split(",")
        if len(parts) < 8:
            raise DatasetError(f"{path}:{lineno}: expected at least 8 columns, got {len(parts)}")
        try:
            vals = [float(p) for p in parts[:8]]
        except ValueError:
            raise DatasetError(f"{path}:{lineno}: not a number") from None
        if not all(map(math.isfinite, vals)):
            raise DatasetError(f"{path}:{lineno}: NaN or infinite value")
        rows.append(vals)
    if not rows:
        raise DatasetError(f"{path}: no poses")
    a = np.asarray(rows)
    poses = np.tile(np.eye(4), (len(a), 1, 1))
    poses[:, :3, 3] = a[:, 1:4]
    poses[:, :3, :3] = Rotation.from_quat(a[:, [5, 6, 7, 4]]).as_matrix()
    return Trajectory(poses, a[:, 0] * 1e-9)


def interpolate(traj: Trajectory, times: np.ndarray, max_gap: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """Poses at ``times`` (linear position, slerp rotation); returns (poses, valid mask)."""
    from scipy.spatial.transform import Rotation, Slerp  # (scipy.spatial: half a second to import)

    assert traj.times is not None
    t = traj.times
    times = np.asarray(times, dtype=np.float64)
    valid = (times >= t[0] - 1e-6) & (times <= t[-1] + 1e-6)
    tc = np.clip(times, t[0], t[-1])
    j = np.clip(np.searchsorted(t, tc), 1, len(t) - 1) if len(t) > 1 else np.zeros(len(tc), int)
    if len(t) > 1:
        near = np.minimum(np.abs(t[j] - tc), np.abs(t[j - 1] - tc))
        valid &= near <= max_gap
    out = np.tile(np.eye(4), (len(times), 1, 1))
    if len(t) == 1:
        out[:] = traj.poses[0]
        return out, valid & (np.abs(times - t[0]) <= max_gap)
    for d in range(3):
        out[:, d, 3] = np.interp(tc, t, traj.positions[:, d])
    out[:, :3, :3] = Slerp(t, Rotation.from_matrix(traj.poses[:, :3, :3]))(tc).as_matrix()
    return out, valid


@dataclass
class EurocSequence:
    """An EuRoC ASL stereo sequence, rectified on the fly."""

    path: Path
    calib: StereoCalib
    T_body_cam: np.ndarray  # rectified left camera -> body
    stamps_ns: np.ndarray  # stereo frame timestamps (ns), both cameras present
    left_files: list[Path]
    right_files: list[Path]
    maps: tuple  # (map0x, map0y, map1x, map1y)
    raw: tuple[CameraYaml, CameraYaml]

    @classmethod
    def open(cls, path: str | Path, alpha: float = 0.0) -> EurocSequence:
        path = Path(path)
        mav = path / "mav0" if (path / "mav0").is_dir() else path
        if not (mav / "cam0").is_dir():
            raise DatasetError(f"{path}: not an EuRoC ASL folder (no mav0/cam0)")
        c0 = read_sensor_yaml(mav / "cam0" / "sensor.yaml")
        c1 = read_sensor_yaml(mav / "cam1" / "sensor.yaml")
        r0 = dict(_read_data_csv(mav / "cam0" / "data.csv"))
        r1 = dict(_read_data_csv(mav / "cam1" / "data.csv"))
        stamps = np.asarray(sorted(set(r0) & set(r1)), dtype=np.int64)
        if len(stamps) == 0:
            raise DatasetError(f"{mav}: cam0 and cam1 share no timestamps")
        calib, maps, T_cam0_rect = rectify_stereo(c0, c1, str(mav), alpha)
        return cls(
            path=path, calib=calib, T_body_cam=c0.T_BS @ T_cam0_rect, stamps_ns=stamps,
            left_files=[mav / "cam0" / "data" / r0[s] for s in stamps],
            right_files=[mav / "cam1" / "data" / r1[s] for s in stamps],
            maps=maps, raw=(c0, c1),
        )

    def __len__(self) -> int:
        return len(self.stamps_ns)

    @property
    def times(self) -> np.ndarray:
        return self.stamps_ns / 1e9  # (correctly rounded: the nearest double to the ns stamp)

    @property
    def frame_ids(self) -> np.ndarray:
        return np.arange(len(self), dtype=np.int64)

    def ids_in(self, start: int | None = None, stop: int | None = None) -> np.ndarray:
        return np.arange(len(self), dtype=np.int64)[slice(start, stop)]

    def read_raw(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        return read_grey(self.left_files[i]), read_grey(self.right_files[i])

    def rectify(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        m0x, m0y, m1x, m1y = self.maps
        return (cv2.remap(left, m0x, m0y, cv2.INTER_LINEAR), cv2.remap(right, m1x, m1y, cv2.INTER_LINEAR))

    def _camera(self, i: int, cam: int) -> np.ndarray:
        """Camera ``cam``'s (0 left, 1 right) image of frame i, decoded, checked and rectified."""
        p = (self.left_files, self.right_files)[cam][i]
        im = read_grey(p)
        want = (self.calib.height, self.calib.width)
        if im.shape != want:
            raise DatasetError(f"{p}: image is {im.shape[1]}x{im.shape[0]}, camera is {want[1]}x{want[0]}")
        mx, my = self.maps[2 * cam], self.maps[2 * cam + 1]
        return cv2.remap(im, mx, my, cv2.INTER_LINEAR)

    def read(self, i: int) -> StereoFrame:
        """Frame i; its right image is decoded and rectified when it is first read (a loader until then)."""
        i = int(i)
        self.left_files[i]  # (an index out of range fails here, not at the right image's first use)
        return StereoFrame(i, float(self.stamps_ns[i] / 1e9), self._camera(i, 0), lambda: self._camera(i, 1))

    def frames(self, start: int | None = None, stop: int | None = None) -> Iterator[StereoFrame]:
        for i in self.ids_in(start, stop):
            yield self.read(int(i))

    def groundtruth_body(self) -> Trajectory | None:
        """Ground truth T_world_body from the TUM file or the EuRoC csv, if present."""
        for cand in (self.path / "groundtruth_tum.txt", self.path.parent / "groundtruth_tum.txt"):
            if cand.is_file():
                return read_tum(cand)
        mav = self.path / "mav0" if (self.path / "mav0").is_dir() else self.path
        csv = mav / "state_groundtruth_estimate0" / "data.csv"
        if csv.is_file():
            return read_euroc_groundtruth_csv(csv)
        return None

    def groundtruth(self, ids: np.ndarray | None = None) -> Trajectory | None:
        """Ground truth of the rectified left camera, T_world_cam, at the frames' times.

        Frames outside the ground truth's time span are dropped (returned
        trajectory keeps only covered frames, with their timestamps).
        """
        body = self.groundtruth_body()
        if body is None:
            return None
        ids = self.frame_ids if ids is None else np.asarray(ids)
        t = self.times[ids]
        poses, valid = interpolate(body, t)
        poses = poses @ self.T_body_cam
        return Trajectory(poses[valid], t[valid])
