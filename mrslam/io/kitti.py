"""KITTI odometry layout reader.

::

    ROOT/sequences/XX/image_0/NNNNNN.png   left grey camera (cam0)
    ROOT/sequences/XX/image_1/NNNNNN.png   right grey camera (cam1)
    ROOT/sequences/XX/calib.txt            P0..P3 (3x4 projection matrices), optional Tr
    ROOT/sequences/XX/times.txt            one timestamp (s) per frame
    ROOT/poses/XX.txt                      optional ground truth T_cam0(0)_cam0(i)

Frames are identified by their file number, so a sequence may hold a subset
of frames (e.g. 0-300 and 830-900): timestamps and poses are indexed by that
number. Images are read lazily, one pair at a time.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mrslam.errors import CalibrationError, DatasetError
from mrslam.io.common import StereoCalib, StereoFrame, ids_between, read_grey, rectified_baseline
from mrslam.io.trajectory import Trajectory, read_kitti


def read_calib(path: Path) -> dict[str, np.ndarray]:
    """Parse a KITTI calib.txt into ``{"P0": 3x4, ...}``; P0 and P1 are required."""
    if not path.is_file():
        raise CalibrationError(f"{path}: calibration file not found")
    mats: dict[str, np.ndarray] = {}
    for lineno, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
        if not line.strip():
            continue
        if ":" not in line:
            raise CalibrationError(f"{path}:{lineno}: expected 'NAME: 12 numbers'")
        name, rest = line.split(":", 1)
        name = name.strip()
        try:
            vals = [float(v) for v in rest.split()]
        except ValueError:
            raise CalibrationError(f"{path}:{lineno} ({name}): not a number") from None
        if len(vals) != 12:
            raise CalibrationError(f"{path}:{lineno} ({name}): expected 12 numbers, got {len(vals)}")
        if not all(math.isfinite(v) for v in vals):
            raise CalibrationError(f"{path}:{lineno} ({name}): NaN or infinite value")
        mats[name] = np.asarray(vals, dtype=np.float64).reshape(3, 4)
    for req in ("P0", "P1"):
        if req not in mats:
            raise CalibrationError(f"{path}: missing {req}")
    P0, P1 = mats["P0"], mats["P1"]
    if P0[0, 0] <= 0 or P0[1, 1] <= 0:
        raise CalibrationError(f"{path}: P0 has a non-positive focal length")
    rectified_baseline(P0, P1, str(path))
    return mats


def read_times(path: Path) -> np.ndarray:
    if not path.is_file():
        raise DatasetError(f"{path}: times file not found")
    vals = []
    for lineno, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
        s = line.strip()
        if not s:
            continue
        try:
            v = float(s)
        except ValueError:
            raise DatasetError(f"{path}:{lineno}: not a timestamp: {s[:40]!r}") from None
        if not math.isfinite(v):
            raise DatasetError(f"{path}:{lineno}: NaN or infinite timestamp")
        vals.append(v)
    t = np.asarray(vals, dtype=np.float64)
    if len(t) > 1 and np.any(np.diff(t) <= 0):
        bad = int(np.flatnonzero(np.diff(t) <= 0)[0]) + 2
        raise DatasetError(f"{path}:{bad}: timestamps not strictly increasing")
    return t


def _frame_numbers(folder: Path) -> dict[int, Path]:
    if not folder.is_dir():
        raise DatasetError(f"{folder}: image folder not found")
    out: dict[int, Path] = {}
    for p in folder.iterdir():
        if p.suffix.lower() in (".png", ".jpg", ".jpeg") and p.stem.isdigit():
            out[int(p.stem)] = p
    return out


@dataclass
class KittiSequence:
    """A KITTI odometry sequence on disk (lazy; nothing but metadata is loaded)."""

    root: Path
    sequence: str
    calib: StereoCalib
    projections: dict[str, np.ndarray]
    frame_ids: np.ndarray  # sorted frame numbers present in both cameras
    times_all: np.ndarray  # timestamps indexed by frame number
    gt: Trajectory | None  # ground truth indexed by frame number (all lines of poses/XX.txt)
    left_paths: dict[int, Path] = field(repr=False, default_factory=dict)
    right_paths: dict[int, Path] = field(repr=False, default_factory=dict)

    dropped: frozenset = field(default_factory=frozenset)  # frames left out on purpose (``drop``)

    @classmethod
    def open(cls, root: str | Path, sequence: str | int, drop=()) -> KittiSequence:
        """``drop``: frame ranges [a, b) to leave out as if their images were missing (a forced gap in the
        camera's stream, e.g. to make a robot's VO lose track: ``mrslam run --drop-frames``)."""
        root = Path(root)
        seq = f"{int(sequence):02d}" if str(sequence).isdigit() else str(sequence)
        seq_dir = root / "sequences" / seq
        if not seq_dir.is_dir():
            raise DatasetError(f"{seq_dir}: KITTI sequence folder not found (expected ROOT/sequences/{seq})")
        proj = read_calib(seq_dir / "calib.txt")
        left = _frame_numbers(seq_dir / "image_0")
        mono = not (seq_dir / "image_1").is_dir()  # a left camera only: monocular
        right = {} if mono else _frame_numbers(seq_dir / "image_1")
        if not left:
            raise DatasetError(f"{seq_dir / 'image_0'}: no images")
        missing = [] if mono else sorted(set(left) ^ set(right))
        if missing:
            cam = "image_1" if missing[0] in left else "image_0"
            raise DatasetError(
                f"{seq_dir / cam}: frame {missing[0]:06d} missing (cameras differ in {len(missing)} frames)")
        ids = np.asarray(sorted(left), dtype=np.int64)
        times = read_times(seq_dir / "times.txt")
        if len(times) <= ids[-1]:
            raise DatasetError(
                f"{seq_dir / 'times.txt'}: {len(times)} timestamps but images go up to frame {ids[-1]} "
                f"({len(ids)} images)"
            )
        pose_file = root / "poses" / f"{seq}.txt"
        gt = None
        if pose_file.is_file():
            gt = read_kitti(pose_file)
            if len(gt) <= ids[-1]:
                raise DatasetError(f"{pose_file}: {len(gt)} poses but images go up to frame {ids[-1]}")
            gt.times = times[: len(gt)] if len(times) >= len(gt) else None
        P0, P1 = proj["P0"], proj["P1"]
        first = read_grey(seq_dir / "image_0" / left[int(ids[0])].name)
        calib = StereoCalib(K=P0[:3, :3].copy(), baseline=rectified_baseline(P0, P1, str(seq_dir / "calib.txt")),
                            width=int(first.shape[1]), height=int(first.shape[0]))
        gone = frozenset(int(f) for a, b in drop for f in range(max(int(a), 0), min(int(b), len(times))))
        if gone:
            ids = ids[~np.isin(ids, list(gone))]
            left = {f: q for f, q in left.items() if f not in gone}
            right = {f: q for f, q in right.items() if f not in gone}
        return cls(root, seq, calib, proj, ids, times, gt, left, right, gone)

    @property
    def seq_dir(self) -> Path:
        return self.root / "sequences" / self.sequence

    def __len__(self) -> int:
        return len(self.frame_ids)

    @property
    def times(self) -> np.ndarray:
        """Timestamps of the frames present, in order."""
        return self.times_all[self.frame_ids]

    def ids_in(self, start: int | None = None, stop: int | None = None) -> np.ndarray:
        """Frame numbers present with start <= id < stop."""
        return ids_between(self.frame_ids, start, stop)

    @property
    def monocular(self) -> bool:
        """True when the sequence has no right camera (no image_1 folder)."""
        return not self.right_paths

    def keep(self, frames) -> np.ndarray:
        """``frames`` without the dropped ones (as int64)."""
        f = np.asarray(frames, np.int64)
        return f[~np.isin(f, list(self.dropped))] if self.dropped else f

    def image_paths(self, frame: int) -> tuple[Path, Path | None]:
        if int(frame) in self.dropped:
            raise DatasetError(f"{self.seq_dir}: frame {frame} dropped (--drop-frames)")
        try:
            return self.left_paths[int(frame)], (None if self.monocular else self.right_paths[int(frame)])
        except KeyError:
            raise DatasetError(f"{self.seq_dir}: frame {frame} not in the sequence") from None

    def read(self, frame: int) -> StereoFrame:
        """The frame's images (``right`` is None for a monocular sequence)."""
        lp, rp = self.image_paths(frame)
        left = self._image(lp)
        # the right image is decoded when it is first read (a frame that needs depth): a loader until then
        right = None if rp is None else (lambda: self._image(rp))
        return StereoFrame(int(frame), float(self.times_all[frame]), left, right)

    def _image(self, p: Path) -> np.ndarray:
        im = read_grey(p)
        if im.shape != (self.calib.height, self.calib.width):
            raise DatasetError(
                f"{p}: image is {im.shape[1]}x{im.shape[0]}, sequence is {self.calib.width}x{self.calib.height}"
            )
        return im

    def frames(self, start: int | None = None, stop: int | None = None) -> Iterator[StereoFrame]:
        """Lazily yield the stereo frames with start <= id < stop."""
        for i in self.ids_in(start, stop):
            yield self.read(int(i))

    def groundtruth(self, ids: np.ndarray | None = None) -> Trajectory | None:
        """Ground-truth poses T_world_cam0 of the given frames (default: all present)."""
        if self.gt is None:
            return None
        ids = self.frame_ids if ids is None else np.asarray(ids)
        return Trajectory(self.gt.poses[ids].copy(), self.times_all[ids].copy())
