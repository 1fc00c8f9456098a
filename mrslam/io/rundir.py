"""THE run directory: one schema, one writer (:func:`write_run_dir`) and one reader (:func:`read_run_dir`), the
same for ``mrslam run`` (a runner and robot processes) and ``mrslam robot`` (one standalone robot's ``--out``).

::

    RUN/run.json                 what ran: kind ("fleet", "robot"; "live": mrslam run --live), dataset root and
                                 sequence, robots, parts, scheme, where the maps are (map_root, relative to RUN;
                                 "{r}" stands for the robot)
    RUN/config.toml              resolved configuration
    RUN/robots/robot_<r>/        (mrslam run; mrslam robot: RUN/robot_<r>/) a robot's keyframe map (map/),
                                 frames.npz, vo.json
    RUN/merged.kitti.txt         EVERY aligned frame: the frames of every segment in the world component, sorted
                                 by (frame, robot); a standalone robot knows the other members' keyframes only
    RUN/merged.frames.txt        "robot frame" of each line of merged.kitti.txt
    RUN/keyframes.csv            every keyframe: robot, keyframe, frame, segment, aligned, component, its line in
                                 merged.kitti.txt (-1: not there) and its pose (T00..T23)
    RUN/groundtruth.kitti.txt    the ground truth of merged.kitti.txt's frames, line by line (where it exists)
    RUN/robot_<c>.kitti.txt      a robot's aligned frames in the world frame (a robot with no aligned segment:
    RUN/robot_<c>.tum.txt        all its frames in its own frame), with times (TUM) and frame numbers
    RUN/robot_<c>.frames.txt
    RUN/queries.jsonl            every add-query: bytes by message type, verifications, timings
    RUN/closures.csv             every verification and closure (CLOSURE_COLUMNS): keyframes, frames, verdict,
                                 reason, inliers, ground-truth error when known, T_ab
    RUN/report.json              the run's figures; ``segments`` (every robot's VO segments: frame ranges,
                                 keyframes, aligned, component) and ``headline`` ("N of M frames aligned ...")
    RUN/plots/trajectories.png   before / after alignment, in the world's unit
    RUN/plots/bytes_per_query.png
    RUN/map.ply                  landmarks of every aligned segment (open3d), coloured by robot
    RUN/report.html              the report as a page
    RUN/compare/<scheme>/        queries.jsonl and closures.csv of another scheme (``mrslam run --compare``)

The writer takes a :class:`RunOutputs` (plain arrays and rows; :mod:`mrslam.eval.outputs` builds it from a
run's maps and its back end's result), so this module imports nothing above :mod:`mrslam.io`.
"""

from __future__ import annotations

import csv
import io
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from backend.keys import robot_char
from mrslam.errors import DatasetError
from mrslam.io.atomic import atomic_open, write_json_atomic, write_text_atomic
from mrslam.io.fleetspec import FleetSpec
from mrslam.io.html import write_report_html
from mrslam.io.trajectory import Trajectory, read_kitti, write_kitti, write_tum

#: closures.csv: one row per verification (the query robot's add-query) or closure heard
CLOSURE_COLUMNS = ["query_robot", "query_keyframe", "query_frame", "candidate_robot", "candidate_keyframe",
                   "candidate_frame", "status", "reason", "inliers", "matches", "gt_error_m", "gt_error_deg",
                   *[f"T{i}{j}" for i in range(3) for j in range(4)]]
KEYFRAME_COLUMNS = ["robot", "keyframe", "frame", "segment", "aligned", "component", "line",
                    *[f"T{i}{j}" for i in range(3) for j in range(4)]]
RUN_JSON = "run.json"


@dataclass
class Segment:
    """One VO map segment of a robot (a tracking loss starts a new one): a chain of its own in the back end."""

    robot: int
    segment: int
    first_frame: int
    last_frame: int
    frames: int  # tracked frames
    keyframes: int
    aligned: bool  # in the world component
    component: int  # index in the back end's components (-1: not in the graph)

    def to_dict(self) -> dict:
        return {"robot": self.robot, "segment": self.segment, "frames": [self.first_frame, self.last_frame],
                "tracked_frames": self.frames, "keyframes": self.keyframes, "aligned": self.aligned,
                "component": self.component}


@dataclass
class Track:
    """A robot's frames as output: dataset frame, pose (world frame where aligned, else its segment's own),
    time, segment, keyframe index (-1: not a keyframe), aligned."""

    frames: np.ndarray
    poses: np.ndarray
    times: np.ndarray
    segments: np.ndarray
    keyframe: np.ndarray
    aligned: np.ndarray

    def output(self) -> np.ndarray:
        """The lines robot_<c>.kitti.txt holds: its aligned frames, or all when none is aligned."""
        return self.aligned if self.aligned.any() else np.ones(len(self.frames), bool)


@dataclass
class RunOutputs:
    run: dict  # run.json
    tracks: dict[int, Track]
    segments: list[Segment]
    closures: list[dict]  # CLOSURE_COLUMNS rows
    queries: list[dict]
    report: dict
    components: list[list] = field(default_factory=list)  # the back end's components [[robot, segment], ...]
    gt_poses: np.ndarray | None = None  # the sequence's ground truth, indexed by frame (evaluation only)
    metric: bool = True  # the world frame is in metres (else in a monocular robot's unit: ``unit``)
    unit: str = "m"
    odometry: dict[int, np.ndarray] = field(default_factory=dict)  # each robot's own positions (the "before")
    closure_lines: list = field(default_factory=list)  # accepted closures: (p_a, p_b) in the world frame
    points: dict[int, np.ndarray] = field(default_factory=dict)  # landmarks of aligned segments, world frame
    bytes_per_scheme: dict[str, dict] = field(default_factory=dict)  # scheme -> {message type: bytes}
    compare: dict[str, tuple[list, list]] = field(default_factory=dict)  # scheme -> (queries, closure rows)
    plots: bool = True
    ply: bool = True


# ----------------------------------------------------------------------------- the writer
def merged_of(tracks: dict[int, Track]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every aligned frame of every robot, sorted by (frame, robot): (robots, frames, poses)."""
    R, F, P = [], [], []
    for r in sorted(tracks):
        t = tracks[r]
        R.append(np.full(int(t.aligned.sum()), r, np.int64))
        F.append(t.frames[t.aligned])
        P.append(t.poses[t.aligned])
    if not R:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 4, 4))
    R, F, P = np.concatenate(R), np.concatenate(F), np.concatenate(P).reshape(-1, 4, 4)
    o = np.argsort(F, kind="stable")
    return R[o], F[o], P[o]


def write_lines(path: Path, values) -> None:
    with atomic_open(path) as fh:
        fh.write("".join(f"{int(x)}\n" for x in values))


def write_queries(path: Path, add_results: list[dict]) -> None:
    """Every add-query, one JSON record per line (``mrslam eval`` reads them back)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_open(path) as fh:
        fh.write("".join(json.dumps(a) + "\n" for a in add_results))


def write_closures(path: Path, rows: list[dict]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_open(path) as fh:
        w = csv.DictWriter(fh, CLOSURE_COLUMNS)
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.6f}" if isinstance(v, float) else v) for k, v in r.items()})


def _write_tracks(out: Path, o: RunOutputs) -> None:
    for r, t in sorted(o.tracks.items()):
        sel = t.output()
        c = robot_char(r)
        tr = Trajectory(t.poses[sel], t.times[sel])
        write_kitti(out / f"robot_{c}.kitti.txt", tr)
        write_tum(out / f"robot_{c}.tum.txt", tr)
        write_lines(out / f"robot_{c}.frames.txt", t.frames[sel])
    R, F, P = merged_of(o.tracks)
    write_kitti(out / "merged.kitti.txt", Trajectory(P))
    write_text_atomic(out / "merged.frames.txt", "# robot frame\n" + "".join(f"{a} {b}\n" for a, b in zip(R, F,
                                                                                                         strict=True)))
    if o.gt_poses is not None:
        ok = F < len(o.gt_poses)
        write_kitti(out / "groundtruth.kitti.txt", Trajectory(o.gt_poses[F[ok]]))
    line = {(int(a), int(b)): i for i, (a, b) in enumerate(zip(R, F, strict=True))}
    comp = {(int(r), int(s)): i for i, cs in enumerate(o.components) for r, s in cs}
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(KEYFRAME_COLUMNS)
    for r, t in sorted(o.tracks.items()):
        for i in np.flatnonzero(t.keyframe >= 0):
            s = int(t.segments[i])
            w.writerow([r, int(t.keyframe[i]), int(t.frames[i]), s, int(bool(t.aligned[i])), comp.get((r, s), -1),
                        line.get((r, int(t.frames[i])), -1) if t.aligned[i] else -1,
                        *[f"{x:.9g}" for x in t.poses[i][:3].ravel()]])
    write_text_atomic(out / "keyframes.csv", buf.getvalue())


def write_run_dir(out: str | Path, o: RunOutputs) -> dict:
    """Every artefact of the run directory ``out`` from ``o``; returns the report (also report.json)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / RUN_JSON, o.run)
    _write_tracks(out, o)
    write_queries(out / "queries.jsonl", o.queries)
    write_closures(out / "closures.csv", o.closures)
    for s, (q, rows) in o.compare.items():
        write_queries(out / "compare" / s / "queries.jsonl", q)
        write_closures(out / "compare" / s / "closures.csv", rows)
    if o.plots:
        from mrslam.io.plots import bytes_plot, trajectory_plot

        (out / "plots").mkdir(exist_ok=True)
        trajectory_plot(out / "plots" / "trajectories.png", o)
        if o.bytes_per_scheme:
            bytes_plot(out / "plots" / "bytes_per_query.png", o.bytes_per_scheme, len(o.tracks))
    if o.ply:
        _ply(out, o.points)
    write_json_atomic(out / "report.json", o.report)
    write_report_html(out, o.report, o.closures)
    return o.report


def _ply(out: Path, points: dict[int, np.ndarray]) -> None:
    from mrslam.io.plots import robot_colours

    pts = {r: p for r, p in points.items() if len(p)}
    if not pts:
        return
    from mrslam.optional import MissingDependencyError, require

    try:
        o3d = require("open3d", "writing the run's map.ply")
    except MissingDependencyError as e:  # the trajectories and reports are written; only the map is missing
        print(f"warning: map.ply not written: {e}", file=sys.stderr)
        return

    palette = np.array([c[:3] for c in robot_colours(max(max(pts) + 1, 1))])  # the plots' colours
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.concatenate(list(pts.values()))))
    pc.colors = o3d.utility.Vector3dVector(np.concatenate([np.repeat(palette[r][None], len(p), 0)
                                                           for r, p in pts.items()]))
    tmp = out / ".map.tmp.ply"
    if not o3d.io.write_point_cloud(str(tmp), pc, write_ascii=False):
        raise OSError(f"{out / 'map.ply'}: open3d could not write the point cloud")
    tmp.replace(out / "map.ply")


# ----------------------------------------------------------------------------- the reader
@dataclass
class RobotLines:
    """A robot's output lines (robot_<c>.*): frames, poses, times; ``aligned``: in the world frame."""

    frames: np.ndarray
    poses: np.ndarray
    times: np.ndarray
    aligned: bool


@dataclass
class RunDir:
    """A run directory read back (either kind): see the module docstring for what each field's file holds."""

    path: Path
    run: dict
    report: dict
    merged_robots: np.ndarray
    merged_frames: np.ndarray
    merged_poses: np.ndarray
    keyframes: list[dict]
    closures: list[dict]
    robots: dict[int, RobotLines]

    @property
    def kind(self) -> str:
        return self.run.get("kind", "fleet")

    def map_dir(self, r: int) -> Path:
        """Robot r's VO folder (its map/, frames.npz, vo.json), wherever this kind of run keeps it."""
        return (self.path / self.run.get("map_root", "robots").format(r=r)) / f"robot_{r}"

    @property
    def parts(self) -> dict[int, tuple[int, int]]:
        return {int(r): (int(a), int(b)) for r, (a, b) in self.run.get("parts", {}).items()}

    def queries(self) -> list[dict]:
        p = self.path / "queries.jsonl"
        if not p.is_file():
            raise DatasetError(f"{p}: not found (is {self.path} a run directory?)")
        out = []
        for i, line in enumerate(p.read_text().splitlines(), 1):
            try:
                out.append(json.loads(line))
            except ValueError:
                raise DatasetError(f"{p}:{i}: not a JSON record") from None
        return out


def _run_json(d: Path) -> dict:
    """run.json; a run directory written before it existed: its fleet.json (mrslam run)."""
    for name in (RUN_JSON, "fleet.json"):
        p = d / name
        if p.is_file():
            try:
                spec = json.loads(p.read_text())
            except ValueError as e:
                raise DatasetError(f"{p}: not JSON ({e})") from None
            if name == RUN_JSON:
                return spec
            fs = FleetSpec.from_json(spec, str(p))
            return {"kind": "fleet", "root": fs.root, "sequence": fs.sequence, "robots": fs.robots,
                    "scheme": fs.scheme, "map_root": "robots", "parts": {str(r): p for r, p in enumerate(fs.parts)}}
    raise DatasetError(f"{d}: not a run directory (no {RUN_JSON})")


def _int_table(path: Path, cols: int | None) -> np.ndarray:
    """A file of integer columns (``cols``; None: as many as its first line has)."""
    if not path.is_file():
        return np.zeros((0, cols or 2), np.int64)
    try:
        a = np.loadtxt(path, dtype=np.int64, ndmin=2, comments="#")
    except ValueError as e:
        raise DatasetError(f"{path}: expected {cols or 'some'} integers a line ({e})") from None
    if a.size == 0:
        return np.zeros((0, cols or 2), np.int64)
    if cols is not None and a.shape[1] != cols:
        raise DatasetError(f"{path}: expected {cols} integers a line, found {a.shape[1]}")
    return a


def _csv(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    with path.open() as fh:
        return list(csv.DictReader(fh))


def _poses(path: Path) -> np.ndarray:
    return read_kitti(path).poses if path.is_file() and path.stat().st_size else np.zeros((0, 4, 4))


def read_run_dir(path: str | Path) -> RunDir:
    """A run directory of ``mrslam run`` or ``mrslam robot``, read through one schema."""
    d = Path(path)
    if not d.is_dir():
        raise DatasetError(f"{d}: no such run directory")
    run = _run_json(d)
    try:
        report = json.loads((d / "report.json").read_text()) if (d / "report.json").is_file() else {}
    except ValueError as e:
        raise DatasetError(f"{d / 'report.json'}: not JSON ({e})") from None
    mf = _int_table(d / "merged.frames.txt", None)
    if mf.shape[1] == 1:  # (written before merged.frames.txt said the robot: a frame a line)
        mf = np.concatenate([np.full_like(mf, -1), mf], axis=1)
    P = _poses(d / "merged.kitti.txt")
    if len(P) != len(mf):
        raise DatasetError(f"{d / 'merged.kitti.txt'}: {len(P)} poses but {len(mf)} lines in merged.frames.txt")
    kfs = _csv(d / "keyframes.csv")
    aligned = {int(k["robot"]) for k in kfs if k["aligned"] == "1"}
    robots = {}
    for r in range(int(run.get("robots", 0))):
        c = robot_char(r)
        kt = d / f"robot_{c}.kitti.txt"
        if not kt.is_file():
            continue
        Pr = _poses(kt)
        fr = _int_table(d / f"robot_{c}.frames.txt", 1)[:, 0]
        tt = d / f"robot_{c}.tum.txt"
        t = np.loadtxt(tt, ndmin=2)[:, 0] if tt.is_file() and tt.stat().st_size else np.zeros(0)
        if not len(fr) == len(t) == len(Pr):
            raise DatasetError(f"{kt}: {len(Pr)} poses but {len(fr)} frames and {len(t)} times beside it")
        robots[r] = RobotLines(fr, Pr, t, r in aligned)
    return RunDir(d, run, report, mf[:, 0], mf[:, 1], P, kfs, _csv(d / "closures.csv"), robots)


__all__ = ["CLOSURE_COLUMNS", "KEYFRAME_COLUMNS", "RunDir", "RunOutputs", "Segment", "Track", "merged_of",
           "read_run_dir", "write_closures", "write_queries", "write_run_dir"]
