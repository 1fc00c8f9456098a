"""Types shared by the dataset readers: calibration, stereo frames, frame ranges."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from mrslam.errors import DatasetError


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


@dataclass
class StereoFrame:
    """One rectified stereo pair (grey uint8 images) of a sequence."""

    index: int  # frame index in the sequence (KITTI: the file number)
    t: float  # seconds
    left: np.ndarray
    right: np.ndarray
    extra: dict = field(default_factory=dict)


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
