"""The live 3D view of a fleet (rerun, the optional extra ``viz``: ``pip install -e '.[viz]'``).

:class:`FleetView` turns what a run learns, as it learns it, into a rerun recording stream: to a viewer
(spawned, or at a URL) and to ``.rrd`` files (``RUNDIR/run.rrd``, written as ``run.rrd.part`` and renamed
when the run ends). It takes arrays only; :mod:`mrslam.fleet.launcher` (``mrslam run``) and
:mod:`mrslam.fleet.standalone` (``mrslam robot``) feed it. Entity paths (KITTI camera axes: x right, y down,
z forward; one colour per robot, the plots' colours)::

    world                              view coordinates (RDF)
    world/robot_<r>                    Transform3D: robot r's odometry frame in the world. Until r is aligned
                                       its own frame, lifted LIFT_M metres per robot id (visibly apart);
                                       at each alignment the aligned world frame (the fleet's lowest robot's)
    world/robot_<r>/trajectory         LineStrips3D: its keyframes' positions so far
    world/robot_<r>/camera             Transform3D: its latest keyframe's pose
    world/robot_<r>/camera/image       Pinhole + its latest keyframe's left image (JPEG, <= 320 px wide)
    world/robot_<r>/landmarks/kf_<k>   Points3D: keyframe k's landmarks (at most 300), coloured by robot
    world/closures/verified            LineStrips3D: every verified inter-robot closure so far (yellow)
    world/closures/accepted            ... at an alignment: those the back end accepted (green)
    world/closures/rejected            ... and those it rejected (red)
    stats/bytes/<message type>         Scalars: each add-query's bytes by message type (and ``total``)
    stats/closures/verified            Scalars: verified closures so far (``accepted``: by the back end)
    stats/alignment/aligned_robots     Scalars: robots aligned, at each alignment update
    log                                TextLog: warnings

A standalone robot r (``mrslam robot --view``: every member may stream to the same viewer, one recording per
fleet) logs only its own ``world/robot_<r>``, the closures it found under ``world/closures/robot_<r>/...``
and its statistics under ``stats/robot_<r>/...``, so that the members' streams do not overwrite each other.

Timelines: ``run_time`` (seconds since the robots were told to start) and ``data_time`` (the dataset time
since each robot's first frame, the replay's order).
"""

from __future__ import annotations

import math
import os
import shutil
import sys
import threading
from pathlib import Path

import numpy as np

from mrslam.errors import MrslamError

LIFT_M = 15.0  # an unaligned robot's own frame is drawn this far above the previous robot's
IMAGE_WIDTH = 320
LANDMARKS_PER_KEYFRAME = 300
DEFAULT_PORT = 9876


class ViewError(MrslamError):
    """The live view cannot be opened (the viz extra is missing, a recording cannot be written, ...)."""


def available() -> bool:
    """Whether rerun (the viz extra) is installed (found, not imported: the import takes seconds)."""
    import importlib.util

    return importlib.util.find_spec("rerun") is not None


def _rerun():
    try:
        import rerun as rr
    except ImportError:
        raise ViewError("the live view needs rerun, the optional extra viz: pip install -e '.[viz]'") from None
    return rr


def _colours(n: int) -> np.ndarray:
    from mrslam.io.plots import robot_colours

    return (np.array([c[:3] for c in robot_colours(max(n, 1))]) * 255).astype(np.uint8)


def _lift(r: int) -> np.ndarray:
    T = np.eye(4)
    T[1, 3] = -LIFT_M * r  # y points down: up is -y
    return T


def thumbnail(image: np.ndarray) -> tuple[bytes, float]:
    """A keyframe image as the view shows it: JPEG bytes of the image shrunk by a whole factor to at most
    ``IMAGE_WIDTH`` px wide (KITTI's 1241 px: a quarter, 310 px; OpenCV's area resize has a fast path for a
    whole factor, a few times quicker than to an arbitrary size), and that scale. Needs OpenCV only (a robot
    makes it from the image its VO read; the view's process logs the bytes)."""
    import cv2

    s = 1.0 / max(1, math.ceil(image.shape[1] / IMAGE_WIDTH))
    small = image if s == 1.0 else cv2.resize(image, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
    ok, jpg = cv2.imencode(".jpg", small, [cv2.IMWRITE_JPEG_QUALITY, 75])
    if not ok:
        raise ViewError(f"cannot encode a {image.shape} image as JPEG")
    return jpg.tobytes(), s


class FleetView:
    """One recording of a fleet. ``rrd``: files to write; ``viewer``: None, "spawn" (start rerun's viewer
    here, or reuse one on ``DEFAULT_PORT``) or a gRPC URL (``rerun+http://HOST:PORT/proxy``)."""

    def __init__(self, recording_id: str, robots: int, rrd: list[Path] = (), viewer: str | None = None,
                 member: int | None = None):
        rr = _rerun()
        self.rr = rr
        self.n = robots
        self.lock = threading.RLock()  # a standalone robot logs from its VO, query and alignment threads
        self.member = member
        self.cl_path = "world/closures" if member is None else f"world/closures/robot_{member}"
        self.st_path = "stats" if member is None else f"stats/robot_{member}"
        self.placed: dict[tuple[int, int], np.ndarray] = {}  # other robots' keyframes, world positions
        self.colours = _colours(robots)
        self.rec = rr.RecordingStream("mrslam", recording_id=recording_id)
        if viewer == "spawn":  # first: a viewer that cannot start leaves nothing behind
            viewer = spawn_viewer()
        self.files = [(Path(p), Path(p).with_name(Path(p).name + ".part")) for p in rrd]
        sinks = []
        for final, part in self.files:
            try:
                final.parent.mkdir(parents=True, exist_ok=True)
                part.touch()
            except OSError as e:
                raise ViewError(f"{final}: cannot write the recording ({e.strerror})") from None
            sinks.append(rr.FileSink(str(part)))
        if viewer:
            sinks.append(rr.GrpcSink(viewer))
        self.rec.set_sinks(*sinks)
        self.T_world = {r: _lift(r) for r in range(robots)}  # robot r's odometry frame in the world
        self.aligned: set[int] = set()
        self.pos: dict[int, dict[int, np.ndarray]] = {r: {} for r in range(robots)}  # keyframe positions (odom)
        self.closures: dict[str, list[tuple[int, int, int, int]]] = {"verified": [], "accepted": [], "rejected": []}
        self.cameras: set[int] = set()
        self.rec.log("world", rr.ViewCoordinates.RDF, static=True)
        self.time(0.0)
        for r in range(robots) if member is None else [member]:
            self._robot_frame(r)

    # ----------------------------------------------------------------- clocks
    def time(self, run_s: float, data_s: float | None = None) -> None:
        self.rec.set_time("run_time", duration=max(0.0, float(run_s)))
        if data_s is not None:
            self.rec.set_time("data_time", duration=max(0.0, float(data_s)))

    # ----------------------------------------------------------------- what a robot makes
    def keyframe(self, r: int, k: int, T_odom_cam: np.ndarray, points_cam: np.ndarray | None = None,
                 image: np.ndarray | None = None, K: np.ndarray | None = None,
                 jpeg: tuple[bytes, float] | None = None) -> None:
        """Robot r's keyframe k: its pose in r's odometry frame, its landmarks (camera frame), its image (or
        ``jpeg``: the image's :func:`thumbnail` made elsewhere, (bytes, scale))."""
        with self.lock:
            self._keyframe(r, k, T_odom_cam, points_cam, image, K, jpeg)

    def _keyframe(self, r, k, T_odom_cam, points_cam, image, K, jpeg=None) -> None:
        rr = self.rr
        T = np.asarray(T_odom_cam, np.float64)
        self.pos[r][k] = T[:3, 3].copy()
        base = f"world/robot_{r}"
        self._trajectory(r)
        self.rec.log(f"{base}/camera", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
        if jpeg is not None and K is not None:
            self._jpeg(r, bytes(jpeg[0]), float(jpeg[1]), K)
        elif image is not None and K is not None:
            self._image(r, image, K)
        if points_cam is not None:
            p = np.asarray(points_cam, np.float64)
            p = p[np.isfinite(p).all(axis=1)]
            if len(p) > LANDMARKS_PER_KEYFRAME:
                p = p[np.linspace(0, len(p) - 1, LANDMARKS_PER_KEYFRAME).astype(int)]
            if len(p):
                self.rec.log(f"{base}/landmarks/kf_{k}", rr.Points3D(p @ T[:3, :3].T + T[:3, 3],
                                                                      colors=self.colours[r % len(self.colours)],
                                                                      radii=0.05))

    def _image(self, r: int, image: np.ndarray, K: np.ndarray) -> None:
        try:
            jpg, s = thumbnail(image)
        except ViewError:  # (an image OpenCV cannot encode: the view goes on without it)
            return
        self._jpeg(r, jpg, s, K)

    def _jpeg(self, r: int, jpg: bytes, s: float, K: np.ndarray) -> None:
        """Robot r's keyframe image as :func:`thumbnail` made it: JPEG bytes, ``s`` its scale of the image."""
        rr = self.rr
        path = f"world/robot_{r}/camera/image"
        if r not in self.cameras:
            import cv2

            small = cv2.imdecode(np.frombuffer(jpg, np.uint8), cv2.IMREAD_GRAYSCALE)  # (its size, once)
            if small is None:
                return
            self.cameras.add(r)
            self.rec.log(path, rr.Pinhole(focal_length=[K[0, 0] * s, K[1, 1] * s],
                                          principal_point=[K[0, 2] * s, K[1, 2] * s],
                                          width=small.shape[1], height=small.shape[0], image_plane_distance=1.0),
                         static=True)
        self.rec.log(path, rr.EncodedImage(contents=jpg, media_type="image/jpeg"))

    def _trajectory(self, r: int) -> None:
        ks = sorted(self.pos[r])
        if ks:
            self.rec.log(f"world/robot_{r}/trajectory",
                         self.rr.LineStrips3D([np.array([self.pos[r][k] for k in ks])],
                                              colors=self.colours[r % len(self.colours)], radii=0.08))

    def _robot_frame(self, r: int) -> None:
        T = self.T_world[r]
        self.rec.log(f"world/robot_{r}", self.rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))

    # ----------------------------------------------------------------- what the fleet finds
    def add_query(self, robot: int, result: dict) -> None:
        """One add-query's result (``QueryResult.to_dict()``): its bytes by type, its verified closures."""
        rr = self.rr
        b = result.get("bytes") or {}
        new = [(int(v["cand_robot"]), int(v["cand_kf"]), int(robot), int(result["kf"]))
               for v in result.get("verifications") or [] if v.get("accepted") and int(v["cand_robot"]) != robot]
        with self.lock:
            for t, v in b.items():
                self.rec.log(f"{self.st_path}/bytes/{t}", rr.Scalars(float(v)))
            self.rec.log(f"{self.st_path}/bytes/total", rr.Scalars(float(sum(b.values()))))
            if new:
                self.closures["verified"] += new
                self._closures("verified")
                self.rec.log(f"{self.st_path}/closures/verified", rr.Scalars(float(len(self.closures["verified"]))))

    def _closures(self, status: str) -> None:
        colour = {"verified": (240, 200, 0), "accepted": (0, 200, 60), "rejected": (220, 30, 30)}[status]
        strips = []
        for ra, ka, rb, kb in self.closures[status]:
            a, b = self._world(ra, ka), self._world(rb, kb)
            if a is not None and b is not None:
                strips.append([a, b])
        self.rec.log(f"{self.cl_path}/{status}", self.rr.LineStrips3D(strips, colors=colour, radii=0.1))

    def _world(self, r: int, k: int) -> np.ndarray | None:
        p = self.pos.get(r, {}).get(k)
        if p is None:
            return self.placed.get((r, k))
        T = self.T_world[r]
        return T[:3, :3] @ p + T[:3, 3]

    def place(self, r: int, k: int, p_world: np.ndarray) -> None:
        """Another robot's keyframe, where this member's alignment puts it (a closure's far end)."""
        with self.lock:
            self.placed[(int(r), int(k))] = np.asarray(p_world, np.float64)

    def alignment(self, T_world_odom: dict[int, np.ndarray], accepted=None, rejected=None,
                  aligned: int | None = None) -> None:
        """An alignment update: each aligned robot's odometry frame in the world (the others stay lifted);
        ``accepted`` / ``rejected``: the closures (robot_a, kf_a, robot_b, kf_b) the back end judged;
        ``aligned``: how many robots the alignment aligned (default: those given a frame here)."""
        with self.lock:
            for r in range(self.n) if self.member is None else [self.member]:
                T = T_world_odom.get(r)
                if T is not None:
                    self.aligned.add(r)
                    self.T_world[r] = np.asarray(T, np.float64)
                self._robot_frame(r)
            for status, cl in (("accepted", accepted), ("rejected", rejected)):
                if cl is not None:
                    self.closures[status] = [tuple(int(x) for x in c) for c in cl]
            for status in self.closures:
                self._closures(status)
            if accepted is not None:
                self.rec.log(f"{self.st_path}/closures/accepted",
                             self.rr.Scalars(float(len(self.closures["accepted"]))))
            self.rec.log(f"{self.st_path}/alignment/aligned_robots",
                         self.rr.Scalars(float(len(self.aligned) if aligned is None else aligned)))

    def optimised(self, r: int, T_world_cam: dict[int, np.ndarray]) -> np.ndarray | None:
        """The back end's keyframe poses of robot r (world frame): its keyframes move to them and its
        odometry frame becomes their rigid fit (its landmarks go with that frame). Returns the fitted
        T_world_odom (to give :meth:`alignment`), or None when fewer than 3 keyframes can be fitted."""
        from backend.align import umeyama

        with self.lock:
            ks = [k for k in sorted(T_world_cam) if k in self.pos[r]]
            if len(ks) < 3:
                return None
            src = np.array([self.pos[r][k] for k in ks])
            dst = np.array([np.asarray(T_world_cam[k])[:3, 3] for k in ks])
            R, t, _s = umeyama(src, dst)
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R, t
            for k, p in zip(ks, (dst - t) @ R, strict=True):  # the optimised positions, in the fitted frame
                self.pos[r][k] = p
            self._trajectory(r)
            return T

    def warning(self, msg: str) -> None:
        with self.lock:
            self.rec.log("log", self.rr.TextLog(str(msg), level=self.rr.TextLogLevel.WARN))

    def close(self) -> list[Path]:
        """Flush and end the stream; the recordings get their final names. Returns their paths."""
        try:
            self.rec.flush()
        except RuntimeError as e:  # a viewer that went away (or never answered): the files still hold it all
            print(f"warning: the live view: {e}", flush=True)
        finally:
            self.rec.disconnect()
        done = []
        for final, part in self.files:
            if part.is_file():
                os.replace(part, final)
                done.append(final)
        return done


def spawn_viewer(port: int = DEFAULT_PORT, wait_s: float = 15.0) -> str:
    """Start rerun's viewer on this machine, listening on 127.0.0.1:``port`` (or reuse the one already
    there); its gRPC URL."""
    import socket
    import subprocess
    import tempfile
    import time

    def listening() -> bool:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
        except OSError:
            return False
        return True

    if listening():
        return f"rerun+http://127.0.0.1:{port}/proxy"
    with tempfile.TemporaryFile() as err:
        p = subprocess.Popen([rerun_executable(), "--bind", "127.0.0.1", "--port", str(port)],
                             stdout=subprocess.DEVNULL, stderr=err, start_new_session=True)
        deadline = time.monotonic() + wait_s
        settled = None  # it listens before it opens its window, which fails without a display: wait that out
        while settled is None or time.monotonic() < settled:
            if p.poll() is not None or time.monotonic() > deadline:
                err.seek(0)
                last = [x for x in err.read().decode(errors="replace").splitlines() if x.strip()][-1:]
                raise ViewError(f"rerun's viewer did not come up on 127.0.0.1:{port} "
                                f"({(last or ['no output'])[0][-160:]}); without a display, stream to a viewer "
                                "elsewhere with --view URL, or open the run's run.rrd later with mrslam view RUNDIR")
            if settled is None and listening():
                settled = time.monotonic() + 3.0
            time.sleep(0.1)
    return f"rerun+http://127.0.0.1:{port}/proxy"


def open_view(recording_id: str, robots: int, out: Path | None, record: str | None, view: str | None,
              member: int | None = None):
    """The view of a run, or None: ``out/run.rrd`` whenever rerun is installed (``out`` None: none),
    ``record`` another file, ``view`` "spawn" or a viewer URL. Asking for ``record`` or ``view`` without
    the viz extra is an error; without them a missing extra only means no run.rrd."""
    if not available():
        if record or view:
            _rerun()
        return None
    files = ([Path(out) / "run.rrd"] if out is not None else []) + ([Path(record)] if record else [])
    files = list({p.resolve(): p for p in files}.values())  # one sink per file
    if not files and not view:
        return None
    return FleetView(recording_id, robots, files, view, member)


def rerun_executable() -> str:
    """The rerun CLI of the installed extra (its viewer)."""
    _rerun()
    exe = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
    if not Path(exe).is_file():
        raise ViewError("the rerun viewer executable was not found beside this Python (reinstall the viz extra)")
    return exe


def _chunks(path: Path) -> list:
    _rerun()
    from rerun.chunk import RrdReader

    p = Path(path)
    if not p.is_file():
        raise ViewError(f"{p}: no recording here")
    try:
        return RrdReader(p).stream().to_chunks()
    except Exception as e:  # noqa: BLE001 - rerun's reader raises its own types
        raise ViewError(f"{p}: not a rerun recording ({e})") from None


def summary(path: Path) -> dict[str, int]:
    """Rows per entity path of a recording (rerun's own reader), for ``mrslam view --summary`` and tests."""
    rows: dict[str, int] = {}
    for c in _chunks(path):
        rows[c.entity_path] = rows.get(c.entity_path, 0) + c.num_rows
    return rows


def last_row(path: Path, entity: str, component: str) -> list | None:
    """The value of ``component`` (e.g. "LineStrips3D:strips") in the last row logged to ``entity``."""
    last = None
    for c in _chunks(path):
        if c.entity_path == entity and c.num_rows:
            rb = c.to_record_batch()
            if component in rb.schema.names:
                last = rb.column(component)[c.num_rows - 1].as_py()
    return last
