"""Types shared by the dataset readers: calibration, stereo frames, frame ranges."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from mrslam.errors import CalibrationError, DatasetError


def rectified_baseline(P0: np.ndarray, P1: np.ndarray, where: str, names: tuple[str, str] = ("P0", "P1")) -> float:
    """The baseline (m) of a rectified pair's projection matrices, (P0[0,3] - P1[0,3]) / fx, after checking that
    they are one: the same camera matrix (a right principal point x px off would be a silent disparity offset of
    x px, a depth error growing with depth) and the right camera moved along x only. ``where`` and ``names``
    name the source in the one-line :class:`CalibrationError`."""
    a, b = names
    entries = {"fx": (0, 0), "fy": (1, 1), "cx": (0, 2), "cy": (1, 2), "skew": (0, 1)}
    diff = [f"{n} {P0[ij]:g} against {P1[ij]:g}" for n, ij in entries.items()
            if abs(P1[ij] - P0[ij]) > 1e-6 * max(1.0, abs(P0[ij]))]
    if diff or not np.allclose(P1[:3, :3], P0[:3, :3], rtol=1e-6, atol=1e-6):
        raise CalibrationError(f"{where}: {a} and {b} differ ({', '.join(diff) or 'in their last rows'}): not a "
                               "rectified pair with one camera matrix (a right principal point x px off is a "
                               "disparity offset of x px)")
    if abs(P1[1, 3] - P0[1, 3]) > 1e-6 * P0[1, 1] or abs(P1[2, 3] - P0[2, 3]) > 1e-9:
        raise CalibrationError(f"{where}: {b} is moved off the x axis ({b}[1,3] = {P1[1, 3]:g}, {b}[2,3] = "
                               f"{P1[2, 3]:g}): not a horizontally rectified pair")
    baseline = float((P0[0, 3] - P1[0, 3]) / P0[0, 0])
    if not baseline > 0:
        raise CalibrationError(f"{where}: {b} gives a non-positive stereo baseline ({baseline:.4f} m)")
    return baseline


@dataclass(frozen=True)
class StereoCalib:
    """Rectified stereo calibration of the left camera plus the baseline.

    ``K`` is the left (reference) camera matrix; the right camera is the left
    one translated by ``baseline`` metres along +x of the left camera frame.
    """

    K: np.ndarray
    baseline: float
    width: int
    height: int

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    def to_dict(self) -> dict:
        return {
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
            "baseline_m": self.baseline,
            "width": self.width,
            "height": self.height,
        }


class StereoFrame:
    """One rectified stereo pair (grey uint8 images) of a sequence.

    ``right`` may be given as the image, None (a monocular sequence) or a callable of no arguments that
    returns it: the readers give a callable, so the right image is decoded (and checked) only when it is
    first read (``frame.right``), on the frames that need depth; the stereo VO tracks the others on the
    left image alone. ``right_loaded`` tells whether it has been.
    """

    __slots__ = ("index", "t", "left", "_right", "extra")

    def __init__(self, index: int, t: float, left: np.ndarray | None,
                 right: np.ndarray | Callable[[], np.ndarray] | None, extra: dict | None = None) -> None:
        self.index = index  # frame index in the sequence (KITTI: the file number)
        self.t = t  # seconds
        self.left = left
        self._right = right
        self.extra = {} if extra is None else extra

    @property
    def right(self) -> np.ndarray | None:
        if callable(self._right):
            self._right = self._right()
        return self._right

    @right.setter
    def right(self, value) -> None:
        self._right = value

    @property
    def right_loaded(self) -> bool:
        """False while the right image is still a loader (not decoded yet)."""
        return not callable(self._right)

    def renumbered(self, index: int) -> StereoFrame:
        """The same frame under another index (the right image still lazy when it is)."""
        return StereoFrame(int(index), self.t, self.left, self._right, self.extra)

    def __repr__(self) -> str:
        return f"StereoFrame(index={self.index}, t={self.t}, right_loaded={self.right_loaded})"


def read_grey(path: Path) -> np.ndarray:
    """Decode an image file to grey uint8, with a clear error if it cannot be."""
    if not path.is_file():
        raise DatasetError(f"{path}: image file not found")
    data = np.fromfile(path, dtype=np.uint8)
    img = cv2.imdecode(data, cv2.IMREAD_GRAYSCALE) if data.size else None
    if img is None:
        raise DatasetError(f"{path}: cannot decode image (truncated or corrupt file)")
    return img


def parse_frame_range(text: str | None, n: int) -> tuple[int, int]:
    """Parse ``a:b`` (Python slice semantics, open ends allowed) into [a, b)."""
    if text is None or text == "":
        return 0, n
    if ":" not in text:
        raise DatasetError(f"frame range {text!r}: expected the form a:b")
    a_s, b_s = text.split(":", 1)
    try:
        a = int(a_s) if a_s.strip() else 0
        b = int(b_s) if b_s.strip() else n
    except ValueError:
        raise DatasetError(f"frame range {text!r}: a and b must be integers") from None
    if a < 0 or b < a:
        raise DatasetError(f"frame range {text!r}: need 0 <= a <= b")
    return a, b


def ids_between(ids: np.ndarray, start: int | None, stop: int | None) -> np.ndarray:
    """The frame numbers of ``ids`` (sorted, possibly with gaps) with start <= id < stop (either end open)."""
    if start is not None:
        ids = ids[ids >= start]
    if stop is not None:
        ids = ids[ids < stop]
    return ids
