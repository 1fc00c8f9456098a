"""``mrslam export RUNDIR --rosbag2 OUT``: a finished run as a ROS 2 bag (the ``rosbags`` library; MCAP
storage, or sqlite3), so that ROS users open it in Foxglove or RViz; any run directory (``mrslam run``'s or
``mrslam robot``'s, :func:`mrslam.io.rundir.read_run_dir`). Topics, frame ``world`` (the aligned frame of the
run; a robot none of whose segments was aligned stays in its own frame, ``robot_<r>/odom``)::

    /robot_<r>/pose                    geometry_msgs/PoseStamped, every frame of its aligned segments, at its time
    /robot_<r>/path                    nav_msgs/Path, the whole trajectory (one message, at its last frame)
    /robot_<r>/keyframe/image/compressed   sensor_msgs/CompressedImage, each keyframe's left image (JPEG,
                                       downscaled to at most 640 px wide)
    /closures                          visualization_msgs/MarkerArray: accepted closures as green lines,
                                       rejected by the back end as red ones, between the two frames
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from mrslam.errors import MrslamError


class ExportError(MrslamError):
    """A run directory cannot be exported."""


def _quat(R: np.ndarray) -> tuple[float, float, float, float]:
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return float(x), float(y), float(z), float(w)


class _Bag:
    """The bag being written: its typestore's message classes and the writer (one method per topic group)."""

    def __init__(self, w, ts):
        self.w, self.ts, self.T = w, ts, ts.types
        self.counts: dict[str, int] = {}

    def connection(self, topic: str, msgtype: str):
        return self.w.add_connection(topic, msgtype, typestore=self.ts)

    def put(self, conn, t: float, msg) -> None:
        self.w.write(conn, int(round(t * 1e9)), self.ts.serialize_cdr(msg, msg.__msgtype__))
        self.counts[conn.topic] = self.counts.get(conn.topic, 0) + 1

    def header(self, t: float, frame_id: str):
        T = self.T
        stamp = T["builtin_interfaces/msg/Time"](sec=int(t), nanosec=int(round((t - int(t)) * 1e9)) % 1_000_000_000)
        return T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)

    def point(self, p):
        return self.T["geometry_msgs/msg/Point"](x=float(p[0]), y=float(p[1]), z=float(p[2]))

    def pose(self, M):
        x, y, z, w = _quat(M[:3, :3])
        return self.T["geometry_msgs/msg/Pose"](position=self.point(M[:3, 3]),
                                                orientation=self.T["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w))

    def trajectory(self, r: int, d: dict) -> None:
        """/robot_<r>/pose at every tracked frame, /robot_<r>/path once at its last."""
        PoseStamped, Path_ = self.T["geometry_msgs/msg/PoseStamped"], self.T["nav_msgs/msg/Path"]
        frame_id = "world" if d["aligned"] else f"robot_{r}/odom"
        cp = self.connection(f"/robot_{r}/pose", PoseStamped.__msgtype__)
        stamped = []
        for t, M in zip(d["times"], d["poses"], strict=True):
            stamped.append(PoseStamped(header=self.header(float(t), frame_id), pose=self.pose(M)))
            self.put(cp, float(t), stamped[-1])
        t_last = float(d["times"][-1]) if len(d["times"]) else 0.0
        self.put(self.connection(f"/robot_{r}/path", Path_.__msgtype__), t_last,
                 Path_(header=self.header(t_last, frame_id), poses=stamped))

    def images(self, r: int, d: dict, seq, keyframes) -> None:
        """/robot_<r>/keyframe/image/compressed: each keyframe's left image, JPEG, at most 640 px wide
        (``keyframes``: the robot's keyframe map, anything with a ``frame`` and a time ``t`` each)."""
        import cv2

        Image = self.T["sensor_msgs/msg/CompressedImage"]
        ci = self.connection(f"/robot_{r}/keyframe/image/compressed", Image.__msgtype__)
        times = dict(zip(d["frames"].tolist(), d["times"].tolist(), strict=True))
        for kf in keyframes:
            img = seq.read(int(kf.frame)).left
            if img.shape[1] > 640:
                img = cv2.resize(img, (640, int(img.shape[0] * 640 / img.shape[1])), interpolation=cv2.INTER_AREA)
            _ok, jpg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 85])
            t = times.get(int(kf.frame), float(kf.t))
            self.put(ci, t, Image(header=self.header(t, f"robot_{r}/camera"), format="jpeg",
                                  data=np.frombuffer(jpg.tobytes(), np.uint8)))

    def closures(self, rows: list[dict], where: dict, t_end: float) -> None:
        """/closures: a MarkerArray of lines between the two frames, accepted green, rejected by the back end red."""
        T = self.T
        Marker, Image = T["visualization_msgs/msg/Marker"], T["sensor_msgs/msg/CompressedImage"]
        markers = []
        for i, row in enumerate(rows):
            a = where.get((int(row["query_robot"]), int(row["query_frame"])))
            b = where.get((int(row["candidate_robot"]), int(row["candidate_frame"])))
            if row["status"] not in ("accepted", "rejected-backend") or a is None or b is None:
                continue
            ok = row["status"] == "accepted"
            markers.append(Marker(
                header=self.header(t_end, "world"), ns="accepted" if ok else "rejected", id=i,
                type=Marker.LINE_LIST, action=Marker.ADD, pose=self.pose(np.eye(4)),
                scale=T["geometry_msgs/msg/Vector3"](x=0.3, y=0.0, z=0.0),
                color=T["std_msgs/msg/ColorRGBA"](r=0.0 if ok else 0.9, g=0.8 if ok else 0.1, b=0.1, a=1.0),
                lifetime=T["builtin_interfaces/msg/Duration"](sec=0, nanosec=0), frame_locked=False,
                points=[self.point(a), self.point(b)], colors=[], texture_resource="",
                texture=Image(header=self.header(0.0, ""), format="", data=np.zeros(0, np.uint8)),
                uv_coordinates=[], text="", mesh_resource="",
                mesh_file=T["visualization_msgs/msg/MeshFile"](filename="", data=np.zeros(0, np.uint8)),
                mesh_use_embedded_materials=False))
        MarkerArray = T["visualization_msgs/msg/MarkerArray"]
        self.put(self.connection("/closures", MarkerArray.__msgtype__), t_end, MarkerArray(markers=markers))


def _sequence(rep: dict):
    """The run's dataset, for the keyframe images; None where it is not on this machine."""
    from mrslam.io.recordings import run_sequence

    try:
        return run_sequence(rep)
    except Exception:  # noqa: BLE001 - images are optional
        return None


def export_rosbag2(run, out, storage: str = "mcap", keyframes=None) -> dict:
    """Write the run directory ``run`` as a ROS 2 bag ``out`` (a new directory); returns message counts.
    ``keyframes``: a reader of a robot's keyframe map folder (:class:`mrslam.vo.keyframe.MapStore`; the caller's,
    io/ imports nothing above it) for the keyframes' images; None: no images."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    from mrslam.io.rundir import read_run_dir

    run, out = Path(run), Path(out)
    if not (run / "report.json").is_file():
        raise ExportError(f"{run}: not a finished run directory (no report.json)")
    if out.exists():
        raise ExportError(f"{out} exists; a bag is written to a new directory")
    rd = read_run_dir(run)  # (either kind: mrslam run's or mrslam robot's)
    robots = {r: {"poses": x.poses, "frames": x.frames, "times": x.times, "aligned": x.aligned}
              for r, x in rd.robots.items()}
    if not robots:
        raise ExportError(f"{run}: no robot trajectory (robot_<c>.kitti.txt) to export")
    seq = _sequence(rd.run)
    stage = out.with_name(f".{out.name}.tmp")  # written there under its final name, then moved in place
    shutil.rmtree(stage, ignore_errors=True)
    stage.mkdir(parents=True)
    tmp = stage / out.name
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    with Writer(tmp, version=9, storage_plugin=plugin) as w:
        bag = _Bag(w, get_typestore(Stores.ROS2_HUMBLE))
        where: dict[tuple[int, int], np.ndarray] = {}
        for r, d in robots.items():
            bag.trajectory(r, d)
            where.update({(r, int(f)): M[:3, 3] for f, M in zip(d["frames"], d["poses"], strict=True)})
            kdir = rd.map_dir(r) / "map"
            if seq is not None and keyframes is not None and kdir.is_dir():
                bag.images(r, d, seq, keyframes(kdir))
        rows = rd.closures
        t_end = max((float(d["times"][-1]) for d in robots.values() if len(d["times"])), default=0.0)
        bag.closures(rows, where, t_end)
    tmp.rename(out)
    stage.rmdir()
    return bag.counts
