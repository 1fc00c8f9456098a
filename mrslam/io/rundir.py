"""The run directory of ``mrslam run``, written by small writers from a computed :class:`RunReport`.

::

    RUN/config.toml              resolved configuration
    RUN/fleet.json               the processes' ports, parts, scheme (what the robots were told)
    RUN/robots/robot_<r>/        each robot's persisted keyframe map (map/), frames.npz, vo.json
    RUN/robot_<c>.kitti.txt      each robot's trajectory (every tracked frame) in the aligned world frame
    RUN/robot_<c>.tum.txt        the same with timestamps (TUM format)
    RUN/merged.kitti.txt         all aligned robots, one pose per input frame, sorted by frame number
    RUN/merged.frames.txt        the frame number of each line of merged.kitti.txt
    RUN/groundtruth.kitti.txt    the ground truth of the same frames, line by line (where it exists)
    RUN/queries.jsonl            every add-query: bytes by message type, verifications, timings
    RUN/closures.csv             every verification: robots, keyframes, frames, transform, inliers, verdict
    RUN/report.json              queries, bytes per query by message type, timings, memory, closures, ATE
    RUN/plots/trajectories.png   top view coloured by robot, closure lines
    RUN/plots/bytes_per_query.png
    RUN/map.ply                  merged landmark map (open3d), coloured by robot
    RUN/compare/<scheme>/        the same queries under another scheme (``--compare``)
    RUN/logs/                    each process's log
"""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import numpy as np

from backend.keys import robot_char
from mrslam.eval.report import CLOSURE_COLUMNS, MESSAGE_TYPES, RunReport, compute_report
from mrslam.io import Trajectory, write_kitti, write_tum
from mrslam.io.atomic import atomic_open, write_bytes_atomic, write_json_atomic
from mrslam.vo.keyframe import MapStore


def load_robot(map_root: Path, r: int) -> dict:
    d = map_root / f"robot_{r}"
    kfs = list(MapStore(d / "map")) if (d / "map").is_dir() else []
    frames = {"frames": np.zeros(0, np.int64), "poses": np.zeros((0, 4, 4)), "keyframe": np.zeros(0, np.int64)}
    if (d / "frames.npz").is_file():
        z = np.load(d / "frames.npz")
        frames = {k: z[k] for k in z.files}
    return {"keyframes": kfs, **frames}


def write_lines(path: Path, values) -> None:
    with atomic_open(path) as fh:
        fh.write("".join(f"{int(x)}\n" for x in values))


def write_trajectories(out: Path, rr: RunReport, times: np.ndarray, gt) -> None:
    """Each robot's frames (aligned world frame, or its own when not aligned), the merged aligned frames
    and the ground truth of the same frames."""
    for r, (fr, P) in rr.trajectories.items():
        t = Trajectory(P, times[fr])
        write_kitti(out / f"robot_{robot_char(r)}.kitti.txt", t)
        write_tum(out / f"robot_{robot_char(r)}.tum.txt", t)
        write_lines(out / f"robot_{robot_char(r)}.frames.txt", fr)
    if rr.merged is not None:
        f, P = rr.merged
        write_kitti(out / "merged.kitti.txt", Trajectory(P))
        write_lines(out / "merged.frames.txt", f)
        if gt is not None:
            write_kitti(out / "groundtruth.kitti.txt", Trajectory(gt.poses[f]))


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


def write_run(out: Path, seq, cfg, opts, parts, runs: dict, wall_s: float) -> dict:
    """Compute the run's report from its maps on disk and the fleet's results, then write every artefact."""
    robots = {r: load_robot(out / "robots", r) for r in range(len(parts))}
    rr = compute_report(robots, seq, cfg, opts, parts, runs, wall_s)
    gt = getattr(seq, "gt", None)
    write_trajectories(out, rr, seq.times_all, gt)
    for s, run in runs.items():
        d = out if s == opts.scheme else out / "compare" / s
        write_queries(d / "queries.jsonl", run.add_results)
        write_closures(d / "closures.csv", rr.rows[s])
    _plots(out, robots, rr.trajectories, rr.accepted, rr.poses_net, rr.per_scheme, rr.aligned)
    _ply(out, robots, rr.poses_net, rr.aligned)
    write_json_atomic(out / "report.json", rr.report)
    return rr.report


def _savefig(fig, path: Path) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    write_bytes_atomic(path, buf.getvalue())


def _plots(out: Path, robots, traj, closures, poses_net, per_scheme, aligned) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    (out / "plots").mkdir(exist_ok=True)
    fig, ax = plt.subplots(figsize=(7, 7))
    cmap = plt.get_cmap("tab20")
    for r, (_fr, P) in traj.items():
        ok = aligned.get(r, False)
        ax.plot(P[:, 0, 3], P[:, 2, 3], "-" if ok else ":", color=cmap(r % 20), lw=1.2 if ok else 0.8,
                label=f"robot {r}" if ok else f"robot {r} (not aligned: own frame)")
    for c in closures:
        pa, pb = poses_net.get(c.robot_a, {}).get(c.kf_a), poses_net.get(c.robot_b, {}).get(c.kf_b)
        if pa is not None and pb is not None:
            ax.plot([pa[0, 3], pb[0, 3]], [pa[2, 3], pb[2, 3]], "k-", lw=0.5, alpha=0.5)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("z [m]")
    ax.set_title(f"aligned trajectories ({len(closures)} accepted closures)")
    if traj:
        ax.legend(fontsize=7, loc="best")
    _savefig(fig, out / "plots" / "trajectories.png")
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(6, 4))
    names = list(per_scheme)
    bottom = np.zeros(len(names))
    for t in MESSAGE_TYPES:
        v = np.array([per_scheme[s]["bytes_per_query"][t] / 1e3 for s in names])
        ax.bar(names, v, bottom=bottom, label=t)
        bottom += v
    ax.set_ylabel("kB per add-query")
    ax.set_title(f"data per query ({len(robots)} robots)")
    ax.legend(fontsize=7)
    _savefig(fig, out / "plots" / "bytes_per_query.png")
    plt.close(fig)


def _ply(out: Path, robots, poses_net, aligned) -> None:
    pts, cols = [], []
    palette = np.array([[0.12, 0.47, 0.71], [1.0, 0.5, 0.05], [0.17, 0.63, 0.17], [0.84, 0.15, 0.16],
                        [0.58, 0.4, 0.74], [0.55, 0.34, 0.29], [0.89, 0.47, 0.76], [0.5, 0.5, 0.5],
                        [0.74, 0.74, 0.13], [0.09, 0.75, 0.81]])
    for r, rob in robots.items():
        if not aligned.get(r):
            continue
        for k in rob["keyframes"]:
            T = poses_net.get(r, {}).get(k.index)
            if T is None:
                continue
            p = k.points_cam[np.isfinite(k.points_cam[:, 2])].astype(np.float64)
            pts.append(p @ T[:3, :3].T + T[:3, 3])
            cols.append(np.repeat(palette[r % len(palette)][None], len(p), 0))
    if not pts:
        return
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.concatenate(pts)))
    pc.colors = o3d.utility.Vector3dVector(np.concatenate(cols))
    tmp = out / ".map.tmp.ply"
    if not o3d.io.write_point_cloud(str(tmp), pc, write_ascii=False):
        raise OSError(f"{out / 'map.ply'}: open3d could not write the point cloud")
    tmp.replace(out / "map.ply")
