"""The run directory of ``mrslam run``: trajectories, closures, report, plots, landmark map.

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

from backend.graph import Closure
from backend.keys import robot_char
from mrslam.evaluation import matches_of, relative_precision, relative_recall
from mrslam.io import Trajectory, write_kitti, write_tum
from mrslam.io.atomic import atomic_open, write_bytes_atomic, write_json_atomic
from mrslam.metrics import ate, rotation_angle_deg
from mrslam.vo.keyframe import MapStore

MESSAGE_TYPES = ("partial_query", "partial_response", "verification_query", "verification_response")
TIMINGS = ("t_lp", "t_ld", "t_rd", "t_rcs", "t_rgv", "t_total")


def load_robot(map_root: Path, r: int) -> dict:
    d = map_root / f"robot_{r}"
    kfs = list(MapStore(d / "map")) if (d / "map").is_dir() else []
    frames = {"frames": np.zeros(0, np.int64), "poses": np.zeros((0, 4, 4)), "keyframe": np.zeros(0, np.int64)}
    if (d / "frames.npz").is_file():
        z = np.load(d / "frames.npz")
        frames = {k: z[k] for k in z.files}
    return {"keyframes": kfs, **frames}


def alignment_poses(msg) -> tuple[dict[int, dict[int, np.ndarray]], dict[int, bool], list[dict]]:
    if msg is None:
        return {}, {}, []
    poses: dict[int, dict[int, np.ndarray]] = {}
    for r, k, T in zip(msg["kf_robot"], msg["kf_index"], msg["poses"], strict=True):
        poses.setdefault(int(r), {})[int(k)] = T
    aligned = {int(r): bool(a) for r, a in zip(msg["robots"], msg["aligned"], strict=True)}
    reasons = bytes(msg["cl_reasons"]).decode("utf-8", errors="replace").split("\n")
    verdicts = []
    for i in range(len(msg["cl_robot_a"])):
        verdicts.append({"key": (int(msg["cl_robot_a"][i]), int(msg["cl_frame_a"][i]), int(msg["cl_robot_b"][i]),
                                 int(msg["cl_frame_b"][i])), "accepted": bool(msg["cl_accepted"][i]),
                         "reason": reasons[i] if i < len(reasons) else ""})
    return poses, aligned, verdicts


def frame_trajectory(rob: dict, kf_poses: dict[int, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Every tracked frame in the aligned frame: its VO pose relative to its keyframe, on the keyframe's
    optimised pose."""
    kfs = rob["keyframes"]
    out_f, out_P = [], []
    for f, T, ki in zip(rob["frames"], rob["poses"], rob["keyframe"], strict=True):
        if ki < 0 or ki >= len(kfs) or kfs[ki].index not in kf_poses:
            continue
        k = kfs[ki]
        out_f.append(int(f))
        out_P.append(kf_poses[k.index] @ np.linalg.inv(k.T_odom_cam) @ T)
    return np.asarray(out_f, np.int64), np.asarray(out_P).reshape(-1, 4, 4)


def _mean(xs) -> float:
    xs = [x for x in xs if x is not None]
    return float(np.mean(xs)) if xs else 0.0


def bytes_summary(add_results: list[dict]) -> dict:
    q = len(add_results)
    by = {t: _mean([a["bytes"].get(t, 0) for a in add_results]) if q else 0.0 for t in MESSAGE_TYPES}
    return {"queries": q, "bytes_per_query": {**by, "total": float(sum(by.values()))},
            "full_queries_per_query": _mean([a["messages"].get("verification_query", 0) for a in add_results])}


def timing_summary(add_results: list[dict], stats: dict) -> dict:
    out = {}
    for t in TIMINGS:
        xs = [a["times"][t] for a in add_results if t in a["times"]]
        out[t] = {"mean_ms": 1e3 * float(np.mean(xs)) if xs else None,
                  "median_ms": 1e3 * float(np.median(xs)) if xs else None, "count": len(xs)}
    remote = [s.get("t_ld_mean") for s in stats.values() if s.get("t_ld_mean")]
    out["t_ld"]["remote_mean_ms"] = 1e3 * float(np.mean(remote)) if remote else None
    return out


def batch_check(robots: dict[int, dict], closures: list[Closure], cfg, poses_net) -> dict:
    """Re-optimise the same odometry and closures in this process: the backend robot's alignment must match."""
    from mrslam.alignment import align_graph

    odom = {r: {k.index: (k.frame, k.segment, k.t, k.T_odom_cam) for k in rob["keyframes"]}
            for r, rob in robots.items()}
    _used, res = align_graph(odom, closures, cfg.backend)
    diffs = []
    for r, (fr, P) in res.poses.items():
        for k, T in zip(fr, P, strict=True):
            if int(k) in poses_net.get(r, {}):
                diffs.append(np.linalg.norm(T[:3, 3] - poses_net[r][int(k)][:3, 3]))
    acc = sum(1 for c in res.closures if c.status == "accepted")
    return {"max_position_difference_m": float(max(diffs)) if diffs else None, "accepted": acc,
            "keyframes_compared": len(diffs)}


#: a verified closure is correct when its transform is within this of ground truth
GT_OK_M, GT_OK_DEG = 1.0, 5.0
CLOSURE_COLUMNS = ["query_robot", "query_keyframe", "query_frame", "candidate_robot", "candidate_keyframe",
                   "candidate_frame", "status", "reason", "inliers", "matches", "gt_error_m", "gt_error_deg",
                   *[f"T{i}{j}" for i in range(3) for j in range(4)]]


def gt_error(T_ab: np.ndarray, gt, frame_a: int, frame_b: int) -> tuple[float, float]:
    G = np.linalg.inv(gt.poses[frame_a]) @ gt.poses[frame_b]
    E = np.linalg.inv(G) @ T_ab
    return float(np.linalg.norm(T_ab[:3, 3] - G[:3, 3])), rotation_angle_deg(E)


def closure_rows(add_results: list[dict], kf_frame: dict, verdict: dict, gt) -> tuple[list[dict], list[Closure]]:
    """One row per verification (accepted or not); the verified closures for the back end."""
    rows, closures = [], []
    for a in add_results:
        for v in a["verifications"]:
            key = (v["cand_robot"], v["cand_frame"], a["robot"], a["kf"])
            T = np.asarray(v["T_ab"])
            if v["accepted"]:
                vd = verdict.get(key)
                status = ("accepted" if vd["accepted"] else "rejected-backend") if vd else "verified"
                reason = vd["reason"] if vd and not vd["accepted"] else ""
                info = v.get("information")
                closures.append(Closure(*key, T, None if info is None else np.asarray(info), inliers=v["inliers"]))
            else:
                status, reason = "rejected-verification", v["reason"]
            fa, fb = kf_frame.get(key[:2], -1), kf_frame.get(key[2:], -1)
            et, er = gt_error(T, gt, fa, fb) if gt is not None and fa >= 0 and fb >= 0 else (float("nan"),) * 2
            rows.append({"query_robot": a["robot"], "query_keyframe": a["kf"], "query_frame": fb,
                         "candidate_robot": key[0], "candidate_keyframe": key[1], "candidate_frame": fa,
                         "status": status, "reason": reason, "inliers": v["inliers"], "matches": v["matches"],
                         "gt_error_m": et, "gt_error_deg": er,
                         **{f"T{i}{j}": T[i, j] for i in range(3) for j in range(4)}})
    return rows, closures


def correct_matches(add_results: list[dict], kf_time: dict, kf_frame: dict, gt) -> list:
    keep = []
    for a in add_results:
        vs = [v for v in a["verifications"] if v["accepted"] and all(
            x < y for x, y in zip(gt_error(np.asarray(v["T_ab"]), gt, kf_frame[(v["cand_robot"], v["cand_frame"])],
                                           kf_frame[(a["robot"], a["kf"])]), (GT_OK_M, GT_OK_DEG), strict=True))]
        keep.append({**a, "verifications": vs})
    return matches_of(keep, kf_time)


def write_closures(path: Path, rows: list[dict]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_open(path) as fh:
        w = csv.DictWriter(fh, CLOSURE_COLUMNS)
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.6f}" if isinstance(v, float) else v) for k, v in r.items()})


def closure_counts(rows: list[dict]) -> dict:
    ver = [r for r in rows if r["status"] != "rejected-verification"]
    out = {"verifications": len(rows), "verified": len(ver),
           "accepted": sum(1 for r in ver if r["status"] == "accepted"),
           "rejected_backend": sum(1 for r in ver if r["status"] == "rejected-backend"),
           "robot_pairs": sorted({tuple(sorted((r["query_robot"], r["candidate_robot"]))) for r in ver})}
    if ver and np.isfinite(ver[0]["gt_error_m"]):
        ok = [r["gt_error_m"] < GT_OK_M and r["gt_error_deg"] < GT_OK_DEG for r in ver]
        out["verified_correct"] = int(sum(ok))
        out["accepted_wrong"] = int(sum(1 for r, o in zip(ver, ok, strict=True) if r["status"] == "accepted"
                                        and not o))
        acc = [r for r, o in zip(ver, ok, strict=True) if r["status"] == "accepted" and o]
        out["accepted_gt_error_median_m"] = float(np.median([r["gt_error_m"] for r in acc])) if acc else None
    return out


def write_run(out: Path, seq, cfg, opts, parts, runs: dict, wall_s: float) -> dict:
    primary = runs[opts.scheme]
    map_root = out / "robots"
    n = len(parts)
    robots = {r: load_robot(map_root, r) for r in range(n)}
    kf_time = {(r, k.index): float(k.t) for r, rob in robots.items() for k in rob["keyframes"]}
    kf_frame = {(r, k.index): int(k.frame) for r, rob in robots.items() for k in rob["keyframes"]}
    poses_net, aligned, verdicts = alignment_poses(primary.alignment)
    verdict = {v["key"]: v for v in verdicts}
    gt = getattr(seq, "gt", None)
    times = seq.times_all

    # ------------------------------------------------------------------ trajectories
    merged_f, merged_P, traj = [], [], {}
    for r, rob in robots.items():
        if r not in poses_net:
            continue
        fr, P = frame_trajectory(rob, poses_net[r])
        if not len(fr):
            continue
        t = Trajectory(P, times[fr])
        write_kitti(out / f"robot_{robot_char(r)}.kitti.txt", t)
        write_tum(out / f"robot_{robot_char(r)}.tum.txt", t)
        with atomic_open(out / f"robot_{robot_char(r)}.frames.txt") as fh:
            fh.write("".join(f"{int(x)}\n" for x in fr))
        traj[r] = (fr, P)
        if aligned.get(r):
            merged_f.append(fr)
            merged_P.append(P)
    if merged_f:
        f = np.concatenate(merged_f)
        P = np.concatenate(merged_P)
        o = np.argsort(f, kind="stable")
        write_kitti(out / "merged.kitti.txt", Trajectory(P[o]))
        with atomic_open(out / "merged.frames.txt") as fh:
            fh.write("".join(f"{int(x)}\n" for x in f[o]))
        if gt is not None:
            write_kitti(out / "groundtruth.kitti.txt", Trajectory(gt.poses[f[o]]))

    # ------------------------------------------------------------------ every add-query, for mrslam eval
    for s, run in runs.items():
        d = out if s == opts.scheme else out / "compare" / s
        d.mkdir(parents=True, exist_ok=True)
        with atomic_open(d / "queries.jsonl") as fh:
            fh.write("".join(json.dumps(a) + "\n" for a in run.add_results))

    # ------------------------------------------------------------------ closures
    rows, closures = closure_rows(primary.add_results, kf_frame, verdict, gt)
    write_closures(out / "closures.csv", rows)
    scheme_rows = {opts.scheme: rows}
    for s, run in runs.items():
        if s != opts.scheme:
            scheme_rows[s] = closure_rows(run.add_results, kf_frame, {}, gt)[0]
            write_closures(out / "compare" / s / "closures.csv", scheme_rows[s])

    # ------------------------------------------------------------------ accuracy
    acc: dict = {}
    if gt is not None:
        al = [r for r in robots if aligned.get(r) and r in poses_net and robots[r]["keyframes"]]
        if al:
            G, E, O = [], [], []
            for r in al:
                kfs = [k for k in robots[r]["keyframes"] if k.index in poses_net[r]]
                G.append(gt.poses[[k.frame for k in kfs], :3, 3])
                E.append(np.array([poses_net[r][k.index][:3, 3] for k in kfs]))
                O.append(np.array([k.T_odom_cam[:3, 3] for k in kfs]))
            G = np.concatenate(G)
            acc = {"robots_aligned": al, "ate_keyframes_aligned_m": ate(G, np.concatenate(E)),
                   "ate_keyframes_odometry_only_m": ate(G, np.concatenate(O))}
            if merged_f:
                f = np.concatenate(merged_f)
                acc["ate_merged_frames_m"] = ate(gt.poses[f, :3, 3], np.concatenate(merged_P)[:, :3, 3])
        else:
            acc = {"robots_aligned": []}
        acc["ate_per_robot_m"] = {str(r): ate(gt.poses[fr, :3, 3], P[:, :3, 3])
                                  for r, (fr, P) in traj.items() if len(fr) >= 3}

    # ------------------------------------------------------------------ report
    frames_total = sum(b - a for a, b in parts)
    per_scheme = {}
    for s, run in runs.items():
        per_scheme[s] = {**bytes_summary(run.add_results), "wall_s": run.wall_s,
                         "closures": closure_counts(scheme_rows[s]),
                         "verified_matches": len(matches_of(run.add_results, kf_time)),
                         "timings": timing_summary(run.add_results, run.stats)}
    found = matches_of(primary.add_results, kf_time)
    rel = {}
    if "centralized" in runs and opts.scheme != "centralized":
        ref = matches_of(runs["centralized"].add_results, kf_time)
        w = cfg.revisits.match_window_s
        rel = {"relative_recall": relative_recall(found, ref, w), "relative_precision": relative_precision(
            found, ref, w), "reference_matches": len(ref), "window_s": w}
        if gt is not None:  # the same on the matches that are right (ground truth), aliasing left out
            good = correct_matches(runs["centralized"].add_results, kf_time, kf_frame, gt)
            rel.update(relative_recall_correct=relative_recall(found, good, w), reference_matches_correct=len(good))
    bq = per_scheme[opts.scheme]["bytes_per_query"]["total"]
    ratios = {f"{s}_over_{opts.scheme}": per_scheme[s]["bytes_per_query"]["total"] / bq
              for s in per_scheme if s != opts.scheme and bq > 0}
    stats = primary.stats
    report = {
        "sequence": str(seq.sequence), "root": str(seq.root), "scheme": opts.scheme, "robots": n, "parts": parts,
        "trial": opts.trial, "seed": opts.seed, "realtime": opts.realtime, "interrupted": primary.interrupted,
        "frames": frames_total, "keyframes": sum(len(r["keyframes"]) for r in robots.values()),
        "wall_s": primary.wall_s, "fleet_fps": frames_total / max(primary.wall_s, 1e-9), "total_wall_s": wall_s,
        "vo": {str(r): s.vo for r, s in primary.robots.items()},
        **per_scheme[opts.scheme],
        "schemes": per_scheme, "bytes_ratios": ratios, **rel,
        "closures": closure_counts(rows),
        "backend": primary.aligned_summary.get("summary") if primary.aligned_summary else None,
        "dii_memory_bytes": {r: s.get("dii_memory_bytes") for r, s in stats.items() if r != "server"},
        "network": {r: {"sent": s.get("sent"), "received": s.get("received")} for r, s in stats.items()},
        "accuracy": acc, "warnings": primary.warnings, "dead_robots": primary.dead,
        "query_timeouts": sum(len(a["timeouts"]) for a in primary.add_results) + primary.timeouts,
        "faults": {"killed": primary.killed, "liveliness_gone_at_s": primary.gone_at,
                   "drop_rate": cfg.net.drop_rate, "delay_ms": cfg.net.delay_ms,
                   "retries": sum(a.get("retries", 0) for a in primary.add_results),
                   "queries_affected": sum(1 for a in primary.add_results if a["timeouts"] or a.get("unreachable")),
                   "affected_robots": sorted({r for a in primary.add_results
                                              for r in a["timeouts"] + a.get("unreachable", [])}),
                   "transport": {r: s.get("net") for r, s in stats.items()}},
    }
    if primary.alignment is not None:
        report["backend_batch_check"] = batch_check(robots, closures, cfg, poses_net)
    accepted = [c for c in closures if verdict.get((c.robot_a, c.frame_a, c.robot_b, c.frame_b), {}).get("accepted")]
    _plots(out, robots, traj, accepted, poses_net, per_scheme, aligned)
    _ply(out, robots, poses_net, aligned)
    write_json_atomic(out / "report.json", report)
    return report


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
        pa, pb = poses_net.get(c.robot_a, {}).get(c.frame_a), poses_net.get(c.robot_b, {}).get(c.frame_b)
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
