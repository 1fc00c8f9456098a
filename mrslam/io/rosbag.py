"""``mrslam export RUNDIR --rosbag2 OUT``: a finished run as a ROS 2 bag (the ``rosbags`` library; MCAP
storage, or sqlite3), so that ROS users open it in Foxglove or RViz. Topics, frame ``world`` (the aligned
frame of the run; a robot that was not aligned stays in its own frame, ``robot_<r>/odom``)::

    /robot_<r>/pose                    geometry_msgs/PoseStamped, every tracked frame, at its time
    /robot_<r>/path                    nav_msgs/Path, the whole trajectory (one message, at its last frame)
    /robot_<r>/keyframe/image/compressed   sensor_msgs/CompressedImage, each keyframe's left image (JPEG,
                                       downscaled to at most 640 px wide)
    /closures                          visualization_msgs/MarkerArray: accepted closures as green lines,
                                       rejected by the back end as red ones, between the two frames
"""

from __future__ import annotations

import csv
import json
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


def _robots(run: Path) -> dict[int, dict]:
    from backend.keys import robot_char
    from mrslam.io import read_kitti

    rep = json.loads((run / "report.json").read_text())
    aligned = set((rep.get("accuracy") or {}).get("robots_aligned", []))
    out = {}
    for r in range(int(rep.get("robots", 0))):
        c = robot_char(r)
        kt, ft, tt = run / f"robot_{c}.kitti.txt", run / f"robot_{c}.frames.txt", run / f"robot_{c}.tum.txt"
        if not kt.is_file():
            continue
        P = read_kitti(kt).poses
        fr = np.loadtxt(ft, dtype=np.int64, ndmin=1) if ft.is_file() else np.zeros(0, np.int64)
        t = np.loadtxt(tt, ndmin=2)[:, 0] if tt.is_file() else np.zeros(0)
        if not len(fr) == len(t) == len(P):
            raise ExportError(f"{kt}: {len(P)} poses but {len(fr)} frames and {len(t)} times beside it")
        out[r] = {"poses": P, "frames": fr, "times": t, "aligned": r in aligned if aligned else True}
    return out


def export_rosbag2(run, out, storage: str = "mcap") -> dict:
    """Write the run directory ``run`` as a ROS 2 bag ``out`` (a new directory); returns message counts."""
    import cv2
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    run, out = Path(run), Path(out)
    if not (run / "report.json").is_file():
        raise ExportError(f"{run}: not a finished run directory (no report.json)")
    if out.exists():
        raise ExportError(f"{out} exists; a bag is written to a new directory")
    rep = json.loads((run / "report.json").read_text())
    robots = _robots(run)
    if not robots:
        raise ExportError(f"{run}: no robot trajectory (robot_<c>.kitti.txt) to export")
    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    Time, Header = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"]
    Point, Quat, Pose = T["geometry_msgs/msg/Point"], T["geometry_msgs/msg/Quaternion"], T["geometry_msgs/msg/Pose"]
    PoseStamped, Path_ = T["geometry_msgs/msg/PoseStamped"], T["nav_msgs/msg/Path"]
    Image, Marker, MarkerArray = (T["sensor_msgs/msg/CompressedImage"], T["visualization_msgs/msg/Marker"],
                                  T["visualization_msgs/msg/MarkerArray"])
    Vec, Color, Dur = T["geometry_msgs/msg/Vector3"], T["std_msgs/msg/ColorRGBA"], T["builtin_interfaces/msg/Duration"]

    def stamp(t: float):
        return Time(sec=int(t), nanosec=int(round((t - int(t)) * 1e9)) % 1_000_000_000)

    def pose(M):
        x, y, z, w = _quat(M[:3, :3])
        return Pose(position=Point(x=float(M[0, 3]), y=float(M[1, 3]), z=float(M[2, 3])),
                    orientation=Quat(x=x, y=y, z=z, w=w))

    stage = out.with_name(f".{out.name}.tmp")  # written there under its final name, then moved in place
    shutil.rmtree(stage, ignore_errors=True)
    stage.mkdir(parents=True)
    tmp = stage / out.name
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    counts: dict[str, int] = {}
    seq = None
    try:
        from mrslam.io import KittiSequence

        seq = KittiSequence.open(rep["root"], rep["sequence"])
    except Exception:  # noqa: BLE001 - images are optional: the dataset may not be on this machine
        seq = None
    with Writer(tmp, version=9, storage_plugin=plugin) as w:
        def put(conn, t: float, msg) -> None:
            w.write(conn, int(round(t * 1e9)), ts.serialize_cdr(msg, msg.__msgtype__))
            counts[conn.topic] = counts.get(conn.topic, 0) + 1

        where: dict[tuple[int, int], np.ndarray] = {}
        t_end = 0.0
        for r, d in robots.items():
            frame_id = "world" if d["aligned"] else f"robot_{r}/odom"
            cp = w.add_connection(f"/robot_{r}/pose", PoseStamped.__msgtype__, typestore=ts)
            stamped = []
            for f, t, M in zip(d["frames"], d["times"], d["poses"], strict=True):
                ps = PoseStamped(header=Header(stamp=stamp(float(t)), frame_id=frame_id), pose=pose(M))
                put(cp, float(t), ps)
                stamped.append(ps)
                where[(r, int(f))] = M[:3, 3]
            t_last = float(d["times"][-1]) if len(d["times"]) else 0.0
            t_end = max(t_end, t_last)
            put(w.add_connection(f"/robot_{r}/path", Path_.__msgtype__, typestore=ts), t_last,
                Path_(header=Header(stamp=stamp(t_last), frame_id=frame_id), poses=stamped))
            kdir = run / "robots" / f"robot_{r}" / "map"
            if seq is not None and kdir.is_dir():
                from mrslam.vo.keyframe import MapStore

                ci = w.add_connection(f"/robot_{r}/keyframe/image/compressed", Image.__msgtype__, typestore=ts)
                times = dict(zip(d["frames"].tolist(), d["times"].tolist(), strict=True))
                for kf in MapStore(kdir):
                    img = seq.read(int(kf.frame)).left
                    if img.shape[1] > 640:
                        img = cv2.resize(img, (640, int(img.shape[0] * 640 / img.shape[1])),
                                         interpolation=cv2.INTER_AREA)
                    ok, jpg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 85])
                    t = times.get(int(kf.frame), float(kf.t))
                    put(ci, t, Image(header=Header(stamp=stamp(t), frame_id=f"robot_{r}/camera"), format="jpeg",
                                     data=np.frombuffer(jpg.tobytes(), np.uint8)))
        markers = []
        cl = run / "closures.csv"
        rows = list(csv.DictReader(cl.open())) if cl.is_file() else []
        for i, row in enumerate(rows):
            if row["status"] not in ("accepted", "rejected-backend"):
                continue
            a = where.get((int(row["query_robot"]), int(row["query_frame"])))
            b = where.get((int(row["candidate_robot"]), int(row["candidate_frame"])))
            if a is None or b is None:
                continue
            ok = row["status"] == "accepted"
            markers.append(Marker(
                header=Header(stamp=stamp(t_end), frame_id="world"), ns="accepted" if ok else "rejected", id=i,
                type=Marker.LINE_LIST, action=Marker.ADD, pose=pose(np.eye(4)), scale=Vec(x=0.3, y=0.0, z=0.0),
                color=Color(r=0.0 if ok else 0.9, g=0.8 if ok else 0.1, b=0.1, a=1.0), lifetime=Dur(sec=0, nanosec=0),
                frame_locked=False, points=[Point(x=float(p[0]), y=float(p[1]), z=float(p[2])) for p in (a, b)],
                colors=[], texture_resource="", texture=Image(header=Header(stamp=stamp(0.0), frame_id=""),
                                                               format="", data=np.zeros(0, np.uint8)),
                uv_coordinates=[], text="", mesh_resource="",
                mesh_file=T["visualization_msgs/msg/MeshFile"](filename="", data=np.zeros(0, np.uint8)),
                mesh_use_embedded_materials=False))
        put(w.add_connection("/closures", MarkerArray.__msgtype__, typestore=ts), t_end,
            MarkerArray(markers=markers))
    tmp.rename(out)
    stage.rmdir()
    return counts
