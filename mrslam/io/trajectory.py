"""Trajectory files: KITTI (12 numbers per line, row-major 3x4 T_world_cam) and
TUM (``timestamp tx ty tz qx qy qz qw``).

Poses are 4x4 float64 matrices T_world_body (docs/ARCHITECTURE.md conventions). Readers
validate every line (column count, finite numbers, rigid rotation) and raise
:class:`~mrslam.errors.TrajectoryError` naming the file and line. Writers are
atomic.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mrslam.errors import TrajectoryError
from mrslam.io.atomic import atomic_open

#: tolerance on |R^T R - I| (max abs entry) for a rotation to count as rigid;
#: KITTI's files store 9-10 significant digits, far inside this.
ROTATION_TOL = 1e-4


@dataclass
class Trajectory:
    """A sequence of poses T_world_body with optional timestamps (seconds)."""

    poses: np.ndarray  # (N, 4, 4) float64
    times: np.ndarray | None = None  # (N,) float64

    def __post_init__(self) -> None:
        self.poses = np.asarray(self.poses, dtype=np.float64).reshape(-1, 4, 4)
        if self.times is not None:
            self.times = np.asarray(self.times, dtype=np.float64).reshape(-1)
            if len(self.times) != len(self.poses):
                raise ValueError("times and poses differ in length")

    def __len__(self) -> int:
        return len(self.poses)

    @property
    def positions(self) -> np.ndarray:
        return self.poses[:, :3, 3]

    def length(self) -> float:
        """Path length in metres (sum of distances between consecutive positions)."""
        if len(self) < 2:
            return 0.0
        return float(np.linalg.norm(np.diff(self.positions, axis=0), axis=1).sum())

    def slice(self, start: int, stop: int) -> Trajectory:
        times = None if self.times is None else self.times[start:stop]
        return Trajectory(self.poses[start:stop].copy(), times)


def check_rotation(R: np.ndarray, where: str) -> None:
    err = np.abs(R.T @ R - np.eye(3)).max()
    if not np.isfinite(err) or err > ROTATION_TOL or np.linalg.det(R) <= 0:
        raise TrajectoryError(f"{where}: rotation is not rigid (|R^T R - I| = {err:.2g}, det = {np.linalg.det(R):.4g})")


def _parse_numeric_lines(path: Path, ncols: int, fmt: str) -> np.ndarray:
    if not path.is_file():
        raise TrajectoryError(f"{path}: file not found")
    rows: list[list[float]] = []
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise TrajectoryError(f"{path}: not a text file") from None
    for lineno, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.replace(",", " ").split()
        if len(parts) != ncols:
            raise TrajectoryError(
                f"{path}:{lineno}: expected {ncols} numbers per line ({fmt} format), got {len(parts)}"
            )
        try:
            vals = [float(p) for p in parts]
        except ValueError:
            raise TrajectoryError(f"{path}:{lineno}: not a number in {s[:60]!r}") from None
        if not all(math.isfinite(v) for v in vals):
            raise TrajectoryError(f"{path}:{lineno}: NaN or infinite value")
        rows.append(vals)
    if not rows:
        raise TrajectoryError(f"{path}: no poses in file")
    return np.asarray(rows, dtype=np.float64)


def read_kitti(path: str | os.PathLike[str], times: np.ndarray | None = None) -> Trajectory:
    """Read a KITTI pose file (one 3x4 row-major matrix per line)."""
    p = Path(path)
    a = _parse_numeric_lines(p, 12, "KITTI 3x4")
    poses = np.tile(np.eye(4), (len(a), 1, 1))
    poses[:, :3, :4] = a.reshape(-1, 3, 4)
    for i, T in enumerate(poses):
        check_rotation(T[:3, :3], f"{p}:{i + 1}")
    if times is not None and len(times) != len(poses):
        raise TrajectoryError(f"{p}: {len(poses)} poses but {len(times)} timestamps")
    return Trajectory(poses, times)


def quat_to_rot(q: np.ndarray) -> np.ndarray:
    """Rotation matrix from a quaternion (qx, qy, qz, qw); normalizes it."""
    from scipy.spatial.transform import Rotation  # (scipy.spatial: half a second to import)

    return Rotation.from_quat(np.asarray(q, dtype=np.float64)).as_matrix()


def rot_to_quat(R: np.ndarray) -> np.ndarray:
    """Quaternion (qx, qy, qz, qw) with qw >= 0 from a rotation matrix."""
    from scipy.spatial.transform import Rotation  # (scipy.spatial: half a second to import)

    q = Rotation.from_matrix(np.asarray(R, dtype=np.float64)).as_quat()
    return -q if q[3] < 0 else q


def read_tum(path: str | os.PathLike[str]) -> Trajectory:
    """Read a TUM trajectory (timestamp tx ty tz qx qy qz qw)."""
    from scipy.spatial.transform import Rotation  # (scipy.spatial: half a second to import)

    p = Path(path)
    a = _parse_numeric_lines(p, 8, "TUM")
    poses = np.tile(np.eye(4), (len(a), 1, 1))
    norms = np.linalg.norm(a[:, 4:8], axis=1)
    bad = np.flatnonzero(np.abs(norms - 1.0) > 1e-2)
    if len(bad):
        raise TrajectoryError(f"{p}:{bad[0] + 1}: quaternion norm {norms[bad[0]]:.4g} is not 1")
    poses[:, :3, :3] = Rotation.from_quat(a[:, 4:8]).as_matrix()
    poses[:, :3, 3] = a[:, 1:4]
    return Trajectory(poses, a[:, 0].copy())


def format_kitti(traj: Trajectory) -> str:
    return "".join(" ".join(f"{v:.9e}" for v in T[:3, :4].reshape(-1)) + "\n" for T in traj.poses)


def format_tum(traj: Trajectory) -> str:
    from scipy.spatial.transform import Rotation  # (scipy.spatial: half a second to import)

    if traj.times is None:
        raise ValueError("TUM format needs timestamps")
    lines = []
    quats = Rotation.from_matrix(traj.poses[:, :3, :3]).as_quat()
    quats[quats[:, 3] < 0] *= -1
    for t, T, q in zip(traj.times, traj.poses, quats, strict=True):
        x, y, z = T[:3, 3]
        lines.append(f"{t:.6f} {x:.9f} {y:.9f} {z:.9f} {q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}\n")
    return "".join(lines)


def write_kitti(path: str | os.PathLike[str], traj: Trajectory) -> None:
    with atomic_open(path) as fh:
        fh.write(format_kitti(traj))


def write_tum(path: str | os.PathLike[str], traj: Trajectory) -> None:
    with atomic_open(path) as fh:
        fh.write("# timestamp tx ty tz qx qy qz qw\n")
        fh.write(format_tum(traj))
