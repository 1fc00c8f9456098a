"""A recording per robot: datasets named one per robot, and the fleet's recordings as one sequence.

``mrslam run --robot-data SPEC,SPEC,...`` (or a fleet file, ``--robot-data FLEET.toml``) gives each robot its own
recording, each with its own camera and clock:

    kitti:ROOT:SEQ[:A:B]     a KITTI odometry sequence (frames A..B-1)
    euroc:DIR[:A:B]          an EuRoC ASL folder
    bag:PATH[:A:B]           a ROS 2 bag, with the command's --left-topic, --right-topic, --camera-info-topic,
                             --right-camera-info-topic and --calib (the same topics on every robot)

A fleet file holds one ``[[robot]]`` table per robot: ``kitti = "ROOT"`` and ``sequence = "00"``, or
``euroc = "DIR"``, or ``bag = "PATH"`` with ``left_topic``, ``right_topic``, ``camera_info_topic``,
``right_camera_info_topic``, ``calib``; and optionally ``frames = "A:B"`` and ``world = "NAME"`` (recordings naming
the same world have their ground truth in one frame: e.g. renders of one synthetic world, or KITTI roots that
hold pieces of one drive; without it, the same KITTI sequence and EuRoC flights of one room share theirs).

:class:`MultiSequence` lays the recordings end to end in one frame numbering, recording r's frames at
``offset_r + (frame - first_r)``, so that the fleet runner, its robot processes and the evaluation keep
addressing "frame f of the run" (the parts of the run are the recordings' blocks). A robot process opens its own
recording only. The run's ground truth is the recordings' where every one has it and all share one world frame
(the same KITTI sequence, EuRoC flights of the same room); otherwise the run has none (``gt_note`` says why).
"""

from __future__ import annotations

import hashlib
import json
import tomllib
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np

from mrslam.errors import DatasetError
from mrslam.io.common import StereoFrame, ids_between
from mrslam.io.fleetspec import FleetSpec
from mrslam.io.trajectory import Trajectory


@dataclass
class Recording:
    """One robot's recording: a KITTI sequence, an EuRoC folder or a ROS 2 bag, and the frames to use."""

    kind: str  # kitti | euroc | bag
    path: str  # the KITTI root, the EuRoC folder, the bag
    sequence: str = ""  # KITTI's
    frames: list[int] | None = None  # [a, b): the recording's frames a..b-1 (its own numbers)
    bag: dict = field(default_factory=dict)  # a bag's BagSpec fields but its path
    world_frame: str = ""  # names the world frame its ground truth is in (recordings naming the same share it)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> Recording:
        return cls(**d)

    def label(self) -> str:
        return f"kitti:{self.path}:{self.sequence}" if self.kind == "kitti" else f"{self.kind}:{self.path}"

    def open(self):
        from mrslam.io.bag import BagSequence, BagSpec
        from mrslam.io.euroc import EurocSequence
        from mrslam.io.kitti import KittiSequence

        if self.kind == "kitti":
            return KittiSequence.open(self.path, self.sequence)
        if self.kind == "euroc":
            return EurocSequence.open(self.path)
        if self.kind == "bag":
            return BagSequence.open(BagSpec(self.path, **self.bag))
        raise DatasetError(f"recording {self.label()}: unknown kind {self.kind!r}")  # pragma: no cover

    def world(self) -> str | None:
        """The world frame its ground truth is in (recordings with the same one can be compared); None: none."""
        if self.world_frame and self.kind != "bag":
            return f"named:{self.world_frame}"
        if self.kind == "kitti":
            return f"kitti:{Path(self.path).resolve()}:{self.sequence}"
        if self.kind == "euroc":
            name = Path(self.path).resolve().name
            room = name[:2] if name[:2] in ("V1", "V2", "MH") else str(Path(self.path).resolve())
            return f"euroc:{room}"  # (EuRoC's flights of one room share its Vicon / Leica frame)
        return None


def _range(text: str, where: str) -> list[int]:
    a, _, b = text.partition(":")
    try:
        lo, hi = int(a), int(b)
    except ValueError:
        raise DatasetError(f"{where}: frame range {text!r}: expected A:B") from None
    if not 0 <= lo < hi:
        raise DatasetError(f"{where}: frame range {text!r}: need 0 <= A < B")
    return [lo, hi]


def parse_robot_data(text: str, bag: dict | None = None) -> list[Recording]:
    """``--robot-data``: SPEC,SPEC,... (module docstring) or the path of a fleet file (.toml). ``bag``: the
    BagSpec fields (topics, calibration, tolerance) that ``bag:`` specs take."""
    if text.endswith(".toml"):
        return read_fleet_file(Path(text), bag)
    out = []
    for spec in (s for s in text.split(",") if s):
        kind, _, rest = spec.partition(":")
        parts = rest.split(":")
        where = f"--robot-data {spec!r}"
        if kind == "kitti":
            if len(parts) not in (2, 4):
                raise DatasetError(f"{where}: expected kitti:ROOT:SEQ or kitti:ROOT:SEQ:A:B")
            out.append(Recording("kitti", parts[0], parts[1],
                                 _range(":".join(parts[2:]), where) if len(parts) == 4 else None))
        elif kind in ("euroc", "bag"):
            if len(parts) not in (1, 3) or not parts[0]:
                raise DatasetError(f"{where}: expected {kind}:PATH or {kind}:PATH:A:B")
            if kind == "bag" and not (bag or {}).get("left_topic"):
                raise DatasetError(f"{where}: a bag needs --left-topic T (and its calibration: "
                                   "--camera-info-topic or --calib), or a fleet file")
            out.append(Recording(kind, parts[0], "", _range(":".join(parts[1:]), where) if len(parts) == 3
                                 else None, dict(bag or {}) if kind == "bag" else {}))
        else:
            raise DatasetError(f"{where}: expected kitti:ROOT:SEQ[:A:B], euroc:DIR[:A:B] or bag:PATH[:A:B]")
    if not out:
        raise DatasetError("--robot-data: no recording given")
    return out


BAG_KEYS = ("left_topic", "right_topic", "camera_info_topic", "right_camera_info_topic", "calib")


def read_fleet_file(path: Path, bag: dict | None = None) -> list[Recording]:
    """A fleet file: one [[robot]] table per robot (module docstring); relative paths from the file's folder."""
    try:
        d = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as e:
        raise DatasetError(f"{path}: cannot read the fleet file ({e.strerror})") from None
    except tomllib.TOMLDecodeError as e:
        raise DatasetError(f"{path}: not valid TOML ({e})") from None
    robots = d.get("robot")
    if not isinstance(robots, list) or not robots:
        raise DatasetError(f"{path}: no [[robot]] table")
    out = []

    def where_(p: str) -> str:
        return str(p if Path(p).is_absolute() else (path.parent / p))

    for i, t in enumerate(robots):
        w = f"{path}: robot {i}"
        kinds = [k for k in ("kitti", "euroc", "bag") if k in t]
        if len(kinds) != 1:
            raise DatasetError(f"{w}: give one of kitti = ROOT (with sequence), euroc = DIR or bag = PATH")
        kind = kinds[0]
        known = {kind, "frames", "world"} | ({"sequence"} if kind == "kitti" else set()) | \
            (set(BAG_KEYS) if kind == "bag" else set())
        extra = sorted(set(t) - known)
        if extra:
            raise DatasetError(f"{w}: unknown key {extra[0]!r} (known: {', '.join(sorted(known))})")
        frames = _range(str(t["frames"]), w) if "frames" in t else None
        if kind == "kitti":
            if "sequence" not in t:
                raise DatasetError(f"{w}: kitti needs sequence = \"SEQ\"")
            out.append(Recording("kitti", where_(t["kitti"]), str(t["sequence"]), frames,
                                 world_frame=str(t.get("world", ""))))
        elif kind == "euroc":
            out.append(Recording("euroc", where_(t["euroc"]), "", frames, world_frame=str(t.get("world", ""))))
        else:
            b = {**(bag or {}), **{k: str(t[k]) for k in BAG_KEYS if k in t}}
            if b.get("calib"):
                b["calib"] = ",".join(where_(c) for c in b["calib"].split(","))
            if not b.get("left_topic"):
                raise DatasetError(f"{w}: a bag needs left_topic")
            out.append(Recording("bag", where_(t["bag"]), "", frames, b))
    return out


@dataclass
class Block:
    """Where recording r's frames are in the run's numbering: run frame = offset + (its frame - first)."""

    offset: int
    first: int
    span: int


class MultiSequence:
    """The fleet's recordings end to end in one frame numbering (the sequence interface of the readers)."""

    def __init__(self, recordings: list[Recording], seqs: list, blocks: list[Block], drop=()):
        self.recordings, self.seqs, self.blocks = recordings, seqs, blocks
        self.total = blocks[-1].offset + blocks[-1].span if blocks else 0
        self.dropped = frozenset(int(f) for a, b in drop for f in range(max(int(a), 0), min(int(b), self.total)))
        ids, times = [], np.full(self.total, np.nan)
        for s, b in zip(seqs, blocks, strict=True):
            if s is None:
                continue
            local = np.asarray(s.frame_ids, np.int64)
            local = local[(local >= b.first) & (local < b.first + b.span)]
            g = local - b.first + b.offset
            ids.append(g)
            times[g] = np.asarray(s.times_all if hasattr(s, "times_all") else s.times)[local]
        fid = np.concatenate(ids) if ids else np.zeros(0, np.int64)
        self.frame_ids = fid[~np.isin(fid, list(self.dropped))] if self.dropped else fid
        self.times_all = times
        self.gt, self.gt_note = self._groundtruth()
        h = hashlib.sha1(json.dumps([r.to_dict() for r in recordings], sort_keys=True).encode()).hexdigest()[:10]
        self.root = recordings[0].path if len(recordings) == 1 else "recordings"
        self.sequence = recordings[0].sequence if len(recordings) == 1 and recordings[0].sequence else f"fleet-{h}"

    @classmethod
    def open(cls, recordings: list[Recording], blocks: list[Block] | None = None, only: int | None = None,
             drop=()) -> MultiSequence:
        """Open the recordings (``only``: recording ``only`` alone, a robot process; then ``blocks`` must be
        the runner's); ``drop``: run frame ranges [a, b) left out (a forced gap)."""
        seqs = [rec.open() if only is None or i == only else None for i, rec in enumerate(recordings)]
        if blocks is None:
            if only is not None:
                raise ValueError("a robot's MultiSequence needs the runner's blocks")
            blocks, off = [], 0
            for rec, s in zip(recordings, seqs, strict=True):
                local = np.asarray(s.frame_ids, np.int64)
                a, b = rec.frames if rec.frames else (0, int(local[-1]) + 1)
                b = min(int(b), int(local[-1]) + 1)
                n = int(((local >= a) & (local < b)).sum())
                if n == 0:
                    raise DatasetError(f"{rec.label()}: no frame in {a}:{b}")
                blocks.append(Block(off, int(a), int(b - a)))
                off += int(b - a)
        return cls(recordings, seqs, blocks, drop)

    # ----------------------------------------------------------------- which recording
    def recording_of(self, frame: int) -> int:
        f = int(frame)
        for i, b in enumerate(self.blocks):
            if b.offset <= f < b.offset + b.span:
                return i
        raise DatasetError(f"frame {frame} is in none of the run's recordings (0..{self.total - 1})")

    def _local(self, frame: int):
        i = self.recording_of(frame)
        s = self.seqs[i]
        if s is None:
            raise DatasetError(f"frame {frame} is recording {i}'s ({self.recordings[i].label()}), not opened here")
        return s, int(frame) - self.blocks[i].offset + self.blocks[i].first

    def parts(self) -> list[tuple[int, int]]:
        """Each recording's block of run frames [start, stop): one robot each."""
        return [(b.offset, b.offset + b.span) for b in self.blocks]

    @property
    def _opened(self) -> list:
        return [s for s in self.seqs if s is not None]

    # ----------------------------------------------------------------- the sequence interface
    def __len__(self) -> int:
        return len(self.frame_ids)

    @property
    def calib(self):
        """The first opened recording's camera (a robot process: its own)."""
        return self._opened[0].calib

    @property
    def monocular(self) -> bool:
        return all(getattr(s, "monocular", False) for s in self._opened)

    @property
    def times(self) -> np.ndarray:
        return self.times_all[self.frame_ids]

    @property
    def seq_dir(self):
        return self.root

    def ids_in(self, start: int | None = None, stop: int | None = None) -> np.ndarray:
        return ids_between(self.frame_ids, start, stop)

    def keep(self, frames) -> np.ndarray:
        f = np.asarray(frames, np.int64)
        return f[~np.isin(f, list(self.dropped))] if self.dropped else f

    def read(self, frame: int) -> StereoFrame:
        if int(frame) in self.dropped:
            raise DatasetError(f"frame {frame} dropped (--drop-frames)")
        s, f = self._local(frame)
        fr = s.read(f)
        return fr.renumbered(frame)

    def frames(self, start: int | None = None, stop: int | None = None):
        for i in self.ids_in(start, stop):
            yield self.read(int(i))

    def image_paths(self, frame: int):
        s, f = self._local(frame)
        if not hasattr(s, "image_paths"):
            raise DatasetError(f"frame {frame}: {type(s).__name__} has no image files")
        return s.image_paths(f)

    def groundtruth(self, ids=None) -> Trajectory | None:
        if self.gt is None:
            return None
        ids = self.frame_ids if ids is None else np.asarray(ids, np.int64)
        return Trajectory(self.gt.poses[ids].copy(), self.times_all[ids].copy())

    def _groundtruth(self) -> tuple[Trajectory | None, str]:
        """Every opened recording's ground truth in one world frame, at run frames; else (None, why). Each
        recording's own ground truth, in its own frame, is ``gt_own`` (at the run frames of the recordings
        ``gt_recordings``; None when none has any): a robot's own ATE needs no shared frame."""
        poses, have, notes = np.tile(np.eye(4), (self.total, 1, 1)), [], []
        for i, (rec, s, b) in enumerate(zip(self.recordings, self.seqs, self.blocks, strict=True)):
            if s is None:
                continue
            local = np.asarray(s.frame_ids, np.int64)
            local = local[(local >= b.first) & (local < b.first + b.span)]
            gt = s.groundtruth(local) if rec.world() is not None else None
            if gt is None:
                notes.append(f"{rec.label()} has no ground truth")
            elif len(gt) != len(local):
                notes.append(f"{rec.label()}: ground truth covers {len(gt)} of {len(local)} frames")
            else:
                poses[local - b.first + b.offset] = gt.poses
                have.append(i)
        self.gt_recordings = have
        self.gt_own = Trajectory(poses, self.times_all.copy()) if have else None
        if notes:
            return None, notes[0]
        worlds = sorted({self.recordings[i].world() for i in have})
        if len(worlds) > 1:
            return None, f"the recordings' ground truth is in {len(worlds)} world frames ({', '.join(worlds)})"
        return self.gt_own, ""

    def robot_cameras(self, parts: dict) -> dict[int, tuple[np.ndarray, float]] | None:
        """robot -> (K, fx * baseline) of the recording holding its first frame (``parts``: robot -> (a, b)),
        for robots whose camera differs from the first recording's; None when every robot's is that one."""
        first = self._opened[0].calib
        out = {}
        for r, (a, _b) in parts.items():
            s = self.seqs[self.recording_of(a)]
            c = first if s is None else s.calib
            if not (np.array_equal(c.K, first.K) and c.baseline == first.baseline):
                out[int(r)] = (np.asarray(c.K, np.float64), float(c.fx * c.baseline))
        return out or None

    def cameras(self) -> list[str]:
        """Each opened recording's camera (fx fy cx cy, baseline), as text: a fleet's differ when they differ."""
        return [f"{c.fx:.3f} {c.fy:.3f} {c.cx:.3f} {c.cy:.3f} {c.baseline:.4f}"
                for c in (s.calib for s in self._opened)]

    def describe(self) -> list[dict]:
        """run.json's account of the recordings: each one's spec and block."""
        return [{**r.to_dict(), "label": r.label(), "run_frames": [b.offset, b.offset + b.span]}
                for r, b in zip(self.recordings, self.blocks, strict=True)]


def robot_flags(rec: Recording, frames: tuple[int, int] | None = None) -> list[str]:
    """``mrslam robot``'s dataset flags for a recording (``frames``: its frames [a, b), its own numbers)."""
    if rec.kind == "kitti":
        out = ["--kitti", rec.path, "--sequence", rec.sequence]
    elif rec.kind == "euroc":
        out = ["--euroc", rec.path]
    else:
        out = ["--bag", rec.path]
        for k in BAG_KEYS:
            if rec.bag.get(k):
                out += [f"--{k.replace('_', '-')}", str(rec.bag[k])]
    a, b = frames if frames is not None else (rec.frames or (None, None))
    return out + ([] if a is None else ["--frames", f"{a}:{b}"])


def open_fleet_sequence(spec: FleetSpec, robot: int | None = None, drop=()):
    """The sequence of a run's fleet spec: its recordings (robot r's alone with ``robot``), else its KITTI
    sequence (``root`` / ``sequence``)."""
    if spec.recordings:
        recs = [Recording.from_dict(d) for d in spec.recordings]
        blocks = [Block(**b) for b in spec.blocks]
        only = None if robot is None or robot >= len(recs) else robot
        if robot is not None and len(recs) == 1:
            only = 0
        return MultiSequence.open(recs, blocks, only, drop)
    from mrslam.io.kitti import KittiSequence

    return KittiSequence.open(spec.root, spec.sequence, drop)


def run_sequence(run: dict):
    """The sequence a run directory's run.json names: its recordings (``describe``), else its KITTI sequence."""
    if run.get("recordings"):
        names = {f.name for f in fields(Recording)}
        recs = [Recording.from_dict({k: v for k, v in d.items() if k in names}) for d in run["recordings"]]
        blocks = [Block(int(d["run_frames"][0]), int(r.frames[0]) if r.frames else 0,
                        int(d["run_frames"][1]) - int(d["run_frames"][0])) for r, d in zip(recs, run["recordings"],
                                                                                          strict=True)]
        return MultiSequence.open(recs, blocks)
    from mrslam.io.kitti import KittiSequence

    return KittiSequence.open(run["root"], run["sequence"])
