"""The keyframe record (docs/ARCHITECTURE.md) and its persistence: one .npz per keyframe plus an index.

``RUN/robot_X/map/kf_000123.npz`` holds one keyframe's arrays; ``index.json``
lists the keyframes in order with their segment, frame number and time. Both
are written atomically (the index after the keyframe file), so a crash leaves
a map that loads up to its last complete keyframe.
"""

from __future__ import annotations

import io
import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mrslam.errors import DatasetError
from mrslam.io.atomic import finite_json, write_bytes_atomic, write_text_atomic

MAP_FORMAT = "mrslam-map-1"


@dataclass
class Keyframe:
    robot: int
    index: int  # keyframe number within the robot's map
    frame: int  # dataset frame number
    t: float
    T_odom_cam: np.ndarray  # (4, 4)
    keypoints: np.ndarray  # (N, 2) float32
    octaves: np.ndarray  # (N,) int8
    descriptors: np.ndarray  # (N, 32) uint8
    points_cam: np.ndarray  # (N, 3) float32, NaN where no depth
    depth_sigma: np.ndarray  # (N,) float32, NaN where no depth
    right_x: np.ndarray  # (N,) float32, NaN where unmatched
    segment: int = 0  # VO map segment (a tracking loss starts a new one)
    extra: dict = field(default_factory=dict)  # hook outputs, e.g. {"words": (N,), "bow_words", "bow_weights"}

    ARRAYS = ("T_odom_cam", "keypoints", "octaves", "descriptors", "points_cam", "depth_sigma", "right_x")

    def to_bytes(self) -> bytes:
        buf = io.BytesIO()
        arrays = {k: getattr(self, k) for k in self.ARRAYS}
        arrays.update({f"extra_{k}": np.asarray(v) for k, v in self.extra.items()})
        meta = np.array(json.dumps({"robot": self.robot, "index": self.index, "frame": self.frame, "t": self.t,
                                    "segment": self.segment}))
        np.savez(buf, meta=meta, **arrays)
        return buf.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes, where: str = "keyframe") -> Keyframe:
        try:
            z = np.load(io.BytesIO(data), allow_pickle=False)
            meta = json.loads(str(z["meta"]))
            arrays = {k: z[k] for k in cls.ARRAYS}
            extra = {k[6:]: z[k] for k in z.files if k.startswith("extra_")}
        except (ValueError, KeyError, OSError, EOFError, zipfile.BadZipFile) as e:
            raise DatasetError(f"{where}: corrupt keyframe file ({e})") from None
        return cls(meta["robot"], meta["index"], meta["frame"], meta["t"], extra=extra, segment=meta["segment"],
                   **arrays)

    @staticmethod
    def read_fields(path: str | Path, names: tuple[str, ...]) -> tuple[dict, dict[str, np.ndarray]]:
        """(its metadata: robot, index, frame, t, segment; the arrays ``names``) of a keyframe file, the other
        arrays left unread (a viewer needs the pose and the points, not the descriptors)."""
        try:
            with np.load(path, allow_pickle=False) as z:
                return json.loads(str(z["meta"])), {k: z[k] for k in names}
        except (ValueError, KeyError, OSError, EOFError, zipfile.BadZipFile) as e:
            raise DatasetError(f"{path}: corrupt keyframe file ({e})") from None

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Keyframe):
            return NotImplemented
        same = (self.robot, self.index, self.frame, self.t, self.segment) == (
            other.robot, other.index, other.frame, other.t, other.segment)
        return same and all(np.array_equal(getattr(self, k), getattr(other, k), equal_nan=True)
                            for k in self.ARRAYS) and self.extra.keys() == other.extra.keys() and all(
            np.array_equal(self.extra[k], other.extra[k]) for k in self.extra)


def keyframe_path(folder: str | Path, index: int) -> Path:
    """Where a map folder keeps keyframe ``index``."""
    return Path(folder) / f"kf_{index:06d}.npz"


def _entry_text(entry: dict) -> str:
    """One keyframe's entry as it stands in index.json's list (two levels in)."""
    return "    " + json.dumps(finite_json(entry), indent=2, allow_nan=False).replace("\n", "\n    ")


def _index_text(texts: list[str]) -> str:
    """index.json from its entries' texts: the bytes ``write_json_atomic`` writes for the same content, without
    serialising every earlier entry again at each keyframe (a long map's appends were quadratic)."""
    if not texts:
        return json.dumps({"format": MAP_FORMAT, "keyframes": []}, indent=2) + "\n"
    return f'{{\n  "format": {json.dumps(MAP_FORMAT)},\n  "keyframes": [\n' + ",\n".join(texts) + "\n  ]\n}\n"


class MapStore:
    """A robot's keyframe map on disk."""

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)
        self.index_path = self.folder / "index.json"
        self.entries: list[dict] = []
        self._texts: list[str] | None = None  # each entry's JSON as index.json holds it, made once
        if self.index_path.is_file():
            try:
                d = json.loads(self.index_path.read_text())
                if d.get("format") != MAP_FORMAT:
                    raise ValueError(f"format {d.get('format')!r}")
                self.entries = d["keyframes"]
            except (ValueError, KeyError) as e:
                raise DatasetError(f"{self.index_path}: not a keyframe map index ({e})") from None

    def __len__(self) -> int:
        return len(self.entries)

    def path(self, index: int) -> Path:
        return keyframe_path(self.folder, index)

    def append(self, kf: Keyframe) -> None:
        if kf.index != len(self.entries):
            raise DatasetError(f"{self.folder}: keyframe {kf.index} appended after {len(self.entries)} keyframes")
        write_bytes_atomic(self.path(kf.index), kf.to_bytes())
        entry = {"index": kf.index, "frame": kf.frame, "t": kf.t, "segment": kf.segment}
        if self._texts is None:
            self._texts = [_entry_text(e) for e in self.entries]
        self.entries.append(entry)
        self._texts.append(_entry_text(entry))
        write_text_atomic(self.index_path, _index_text(self._texts))

    def load(self, index: int) -> Keyframe:
        p = self.path(index)
        if not p.is_file():
            raise DatasetError(f"{p}: keyframe file missing (the map index lists it)")
        return Keyframe.from_bytes(p.read_bytes(), str(p))

    def __iter__(self):
        for e in self.entries:
            yield self.load(e["index"])
