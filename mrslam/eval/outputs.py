"""What goes in a run directory (:class:`mrslam.io.rundir.RunOutputs`), built from a run's maps and its back
end's result: :func:`write_run` for ``mrslam run`` (the runner, every robot's map on disk) and
:func:`robot_outputs` for ``mrslam robot`` (one standalone robot: its own map, the others' keyframes as heard).
Both go through the same per-segment alignment (:mod:`mrslam.eval.segments`) and the one writer."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace
from typing import TYPE_CHECKING

import numpy as np

from mrslam.eval.report import (
    accuracy,
    closure_counts,
    closure_rows,
    compute_report,
    gt_error,
    segment_units,
    unit_of,
)
from mrslam.eval.segments import alignment_summary, frame_tracks, segments_of, world_chains
from mrslam.io.rundir import RunOutputs, merged_of, write_run_dir

if TYPE_CHECKING:
    from mrslam.alignment import FleetAlignment


def load_robot(map_root: Path, r: int, keyframes: bool = True) -> dict:
    """Robot r's VO folder under ``map_root``: its keyframes (map/; not read without ``keyframes``) and every
    tracked frame (frames.npz)."""
    from mrslam.vo.keyframe import MapStore

    d = Path(map_root) / f"robot_{r}"
    kfs = list(MapStore(d / "map")) if keyframes and (d / "map").is_dir() else []
    frames = {"frames": np.zeros(0, np.int64), "poses": np.zeros((0, 4, 4)), "keyframe": np.zeros(0, np.int64)}
    if (d / "frames.npz").is_file():
        z = np.load(d / "frames.npz")
        frames = {k: z[k] for k in z.files}
    return {"keyframes": kfs, **frames}


def run_meta(kind: str, seq, robots: int, parts: dict[int, tuple[int, int]], scheme: str, map_root: str,
             **extra) -> dict:
    """run.json: what ran, where its data and maps are."""
    if hasattr(seq, "describe"):  # a recording per robot (mrslam.io.recordings.MultiSequence)
        extra = {"recordings": seq.describe(), "ground_truth": seq.gt_note or "shared world frame", **extra}
    return {"kind": kind, "root": str(seq.root), "sequence": str(seq.sequence), "robots": int(robots),
            "parts": {str(r): [int(a), int(b)] for r, (a, b) in sorted(parts.items())}, "scheme": scheme,
            "map_root": map_root, **extra}


def odometry_of(robots: dict[int, dict]) -> dict[int, np.ndarray]:
    """Each robot's positions in its own odometry frames (the "before" plot), NaN where a new segment starts
    (its frame is another)."""
    out = {}
    for r, rob in robots.items():
        X = np.asarray(rob["poses"]).reshape(-1, 4, 4)[:, :3, 3]
        seg = rob.get("segments")
        if len(X):
            cut = np.flatnonzero(np.diff(seg) != 0) + 1 if seg is not None and len(seg) == len(X) else []
            out[r] = np.insert(X, cut, np.nan, axis=0)
    return out


def world_unit(world_scale: str | None) -> tuple[bool, str]:
    """(the world is metric, its unit for the plots' axes) from the back end's ``world_scale``."""
    if not world_scale or world_scale.startswith("metric"):
        return True, "m"
    return False, world_scale.replace(" (monocular)", ", monocular")


def _drawn(robots: dict[int, dict], world_poses, accepted) -> tuple[list, dict]:
    """The accepted closures as lines and every aligned keyframe's landmarks, in the world frame."""
    lines = []
    for c in accepted:
        pa, pb = world_poses(c.robot_a).get(c.kf_a), world_poses(c.robot_b).get(c.kf_b)
        if pa is not None and pb is not None:
            lines.append((pa[:3, 3], pb[:3, 3]))
    points = {}
    for r, rob in robots.items():
        wp, pts = world_poses(r), []
        for k in rob["keyframes"]:
            T = wp.get(k.index)
            pc = getattr(k, "points_cam", None)
            if T is not None and pc is not None and len(pc):
                p = pc[np.isfinite(pc[:, 2])].astype(np.float64)
                pts.append(p @ T[:3, :3].T + T[:3, 3])
        if pts:
            points[r] = np.concatenate(pts)
    return lines, points


def write_run(out: Path, seq, cfg, opts, parts, runs: dict, wall_s: float, feed=None) -> dict:
    """``mrslam run``: compute the run's report from its maps on disk and the fleet's results, then write every
    artefact (``feed``: the live view's, :class:`mrslam.fleet.viewfeed.RunViewFeed`, shown the back end's result)."""
    out = Path(out)
    robots = {r: load_robot(out / "robots", r) for r in range(len(parts))}
    rr = compute_report(robots, seq, cfg, opts, parts, runs, wall_s)
    if feed is not None:
        feed.final(rr, opts.scheme)
    gt = getattr(seq, "gt", None)
    metric, unit = world_unit((rr.report.get("backend") or {}).get("world_scale"))
    lines, points = _drawn(robots, rr.world_poses, rr.accepted)
    o = RunOutputs(run=run_meta("fleet", seq, len(parts), dict(enumerate(parts)), opts.scheme, "robots",
                                drop_frames=[list(x) for x in getattr(opts, "drop_frames", [])]),
                   tracks=rr.tracks, segments=rr.segments, closures=rr.rows[opts.scheme],
                   queries=runs[opts.scheme].add_results, report=rr.report, components=rr.components,
                   gt_poses=None if gt is None else gt.poses, metric=metric, unit=unit,
                   odometry=odometry_of(robots),
                   closure_lines=lines, points=points,
                   bytes_per_scheme={s: v["bytes_per_query"] for s, v in rr.per_scheme.items()},
                   compare={s: (run.add_results, rr.rows[s]) for s, run in runs.items() if s != opts.scheme})
    return write_run_dir(out, o)


# ----------------------------------------------------------------------------- mrslam robot
def heard_robot(odom: dict[int, tuple], mono: bool) -> dict:
    """Another member as a standalone robot knows it, its keyframes (frame, segment, t, T_odom_cam) heard on the
    wire, in the shape of :func:`load_robot` (each keyframe its own tracked frame)."""
    ks = sorted(odom)
    kfs = [SimpleNamespace(robot=-1, index=k, frame=int(odom[k][0]), segment=int(odom[k][1]), t=float(odom[k][2]),
                           T_odom_cam=np.asarray(odom[k][3]), points_cam=None, extra={"mono": mono}) for k in ks]
    return {"keyframes": kfs, "frames": np.array([k.frame for k in kfs], np.int64),
            "poses": np.array([k.T_odom_cam for k in kfs]).reshape(-1, 4, 4), "keyframe": np.arange(len(kfs)),
            "segments": np.array([k.segment for k in kfs], np.int64), "times": np.array([k.t for k in kfs])}


def with_keyframes(own: dict, kfs: list) -> dict:
    """A robot's VO folder while it maps (frames.npz is saved every 100 frames): its keyframes ``kfs`` made since
    the last frame saved join its frames as frames of their own."""
    fr = np.asarray(own["frames"], np.int64)
    last = int(fr.max()) if len(fr) else -1
    new = [(i, k) for i, k in enumerate(kfs) if int(k.frame) > last]
    out = {**own, "keyframes": kfs}
    if new:
        seg = own.get("segments", None if len(fr) else np.zeros(0, np.int64))
        out.update(frames=np.concatenate([fr, [int(k.frame) for _i, k in new]]),
                   poses=np.concatenate([np.asarray(own["poses"]).reshape(-1, 4, 4),
                                         np.array([k.T_odom_cam for _i, k in new]).reshape(-1, 4, 4)]),
                   keyframe=np.concatenate([np.asarray(own["keyframe"], np.int64), [i for i, _k in new]]))
        if seg is not None:
            out["segments"] = np.concatenate([np.asarray(seg, np.int64), [int(k.segment) for _i, k in new]])
    return out


def robot_outputs(me: int, own: dict, odom: dict, mono: set, al: FleetAlignment, heard: dict, queries: list[dict],
                  seq, meta: dict, report: dict, frames_given: int, final: bool) -> RunOutputs:
    """``mrslam robot``'s run directory: ``own`` its own VO folder (:func:`load_robot`, or its keyframes while
    mapping), ``odom`` every robot's keyframes heard, ``al`` the alignment (GraphCollector.align),
    ``heard`` the closures heard (key -> Closure), ``queries`` its add-queries; ``report`` its own figures, to
    which the segments, the headline and the accuracy are added. Plots and map.ply only when ``final``."""
    robots = {r: (own if r == me else heard_robot(d, r in mono)) for r, d in sorted(odom.items())}
    res = al.result
    poses = al.keyframe_poses()
    components = [[(int(r), int(s)) for r, s in comp] for comp in res.components]
    world = world_chains(components)
    tracks = frame_tracks(robots, poses, components, getattr(seq, "times_all", None))
    merged = merged_of(tracks)
    segments = segments_of(robots, components)
    gt = getattr(seq, "gt", None)
    maps = {r: rob["keyframes"] for r, rob in robots.items()}
    units = segment_units(maps, gt)
    kf_frame = {(r, k.index): int(k.frame) for r, ks in maps.items() for k in ks}
    verdict = {}
    for key, rep in al.verdicts():  # the closures the back end used, in its order
        verdict[key] = {"accepted": rep.status == "accepted", "reason": rep.reason}
    rows, _c = closure_rows(queries, kf_frame, verdict, gt, units)
    mine = {(v["cand_robot"], v["cand_kf"], a["robot"], a["kf"]) for a in queries for v in a["verifications"]}
    for key, c in sorted(heard.items()):
        if key not in mine:  # found by another member's add-query
            rows.append(_heard_row(key, c, verdict.get(key), kf_frame, gt, units))
    summ = alignment_summary(tracks, segments, frames_given)
    acc = accuracy(robots, poses, world, tracks, merged, gt)
    world_poses = _world_poses(poses, maps, world)
    accepted = [c for k, c in heard.items() if (verdict.get(k) or {}).get("accepted")]
    lines, points = _drawn(robots, world_poses, accepted) if final else ([], {})
    metric, unit = world_unit(res.world_scale)
    report = {**report, "headline": summ["headline"], "aligned": summ, "segments": [s.to_dict() for s in segments],
              "accuracy": acc, "closure_rows": closure_counts(rows),
              "aligned_robots": summ["robots"], "monocular_robots": sorted(mono),
              "ate_merged_keyframes": {"se3_m": acc["ate_keyframes_aligned_m"],
                                       "sim3_m": acc["ate_keyframes_aligned_sim3_m"]}
              if "ate_keyframes_aligned_m" in acc else None}
    return RunOutputs(run=meta, tracks=tracks, segments=segments, closures=rows, queries=queries, report=report,
                      components=components, gt_poses=None if gt is None else gt.poses, metric=metric, unit=unit,
                      odometry=odometry_of(robots),
                      closure_lines=lines, points=points, plots=final, ply=final)


def _world_poses(poses, maps, world):
    seg = {(r, k.index): int(k.segment) for r, ks in maps.items() for k in ks}
    return lambda r: {k: T for k, T in poses.get(r, {}).items() if (r, seg.get((r, k), -1)) in world}


def _heard_row(key: tuple, c, vd: dict | None, kf_frame: dict, gt, units: dict) -> dict:
    """closures.csv's row of a closure another member verified (its add-query's details are that member's)."""
    T = np.asarray(c.T_ab)
    fa, fb = kf_frame.get(key[:2], -1), kf_frame.get(key[2:], -1)
    et, er = gt_error(T, gt, fa, fb, unit_of(units, key[0], key[1])) if gt is not None and fa >= 0 and fb >= 0 \
        else (float("nan"),) * 2
    status = ("accepted" if vd["accepted"] else "rejected-backend") if vd else "verified"
    return {"query_robot": key[2], "query_keyframe": key[3], "query_frame": fb, "candidate_robot": key[0],
            "candidate_keyframe": key[1], "candidate_frame": fa, "status": status,
            "reason": vd["reason"] if vd and not vd["accepted"] else "", "inliers": c.inliers, "matches": "",
            "gt_error_m": et, "gt_error_deg": er, **{f"T{i}{j}": T[i, j] for i in range(3) for j in range(4)}}
