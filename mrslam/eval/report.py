"""A run's report, computed (no file is written here): trajectories in the aligned frame, closures with their
verdicts and ground-truth errors, bytes and timings per add-query, relative recall, accuracy.

:func:`compute_report` takes the run's loaded maps and the fleet's results and returns a :class:`RunReport`;
the writers of the run directory (:mod:`mrslam.io.rundir`) put its parts on disk.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from backend.graph import Closure
from mrslam.eval.closures import (  # (re-exported: the report's closure figures)
    GT_OK_DEG,
    GT_OK_M,
    closure_counts,
    closure_rows,
    correct_matches,
    gt_error,
    metric_units,
    segment_units,
    unit_of,
)
from mrslam.eval.matches import matches_of, relative_precision, relative_recall
from mrslam.eval.segments import alignment_summary, frame_tracks, segments_of, world_chains
from mrslam.io.rundir import Track, merged_of
from mrslam.metrics import ate
from place_recognition.schemes import scheme_of

MESSAGE_TYPES = ("partial_query", "partial_response", "verification_query", "verification_response")
TIMINGS = ("t_lp", "t_ld", "t_rd", "t_rcs", "t_rgv", "t_total")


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
        verdicts.append({"key": (int(msg["cl_robot_a"][i]), int(msg["cl_kf_a"][i]), int(msg["cl_robot_b"][i]),
                                 int(msg["cl_kf_b"][i])), "accepted": bool(msg["cl_accepted"][i]),
                         "reason": reasons[i] if i < len(reasons) else ""})
    return poses, aligned, verdicts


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


def _mono_robots(robots: dict[int, dict]) -> set[int]:
    return {r for r, rob in robots.items() if any(bool(k.extra.get("mono", False)) for k in rob["keyframes"])}


def batch_check(robots: dict[int, dict], closures: list[Closure], cfg, poses_net) -> dict:
    """Re-optimise the same odometry and closures in this process: the backend robot's alignment must match."""
    from mrslam.alignment import align_graph

    odom = {r: {k.index: (k.frame, k.segment, k.t, k.T_odom_cam) for k in rob["keyframes"]}
            for r, rob in robots.items()}
    _used, res = align_graph(odom, closures, cfg.backend, _mono_robots(robots))
    diffs = []
    for r, (fr, P) in res.poses.items():
        for k, T in zip(fr, P, strict=True):
            if int(k) in poses_net.get(r, {}):
                diffs.append(np.linalg.norm(T[:3, 3] - poses_net[r][int(k)][:3, 3]))
    acc = sum(1 for c in res.closures if c.status == "accepted")
    return {"max_position_difference_m": float(max(diffs)) if diffs else None, "accepted": acc,
            "keyframes_compared": len(diffs)}


#: a verified closure is correct when its transform is within this of ground truth


@dataclass
class RunReport:
    report: dict  # report.json
    tracks: dict[int, Track]  # robot -> its frames on the optimised keyframes (aligned per segment)
    merged: tuple[np.ndarray, np.ndarray, np.ndarray]  # every aligned frame: (robots, frames, T_world_cam)
    rows: dict[str, list[dict]]  # closures.csv rows per scheme
    accepted: list[Closure]  # closures the back end accepted (for the plots)
    poses_net: dict[int, dict[int, np.ndarray]] = field(default_factory=dict)  # optimised keyframe poses
    aligned: dict[int, bool] = field(default_factory=dict)  # robot -> some segment of it is aligned
    per_scheme: dict[str, dict] = field(default_factory=dict)
    segments: list = field(default_factory=list)  # mrslam.io.rundir.Segment, every robot's
    components: list = field(default_factory=list)  # the back end's components [[robot, segment], ...]

    @property
    def world(self) -> set[tuple[int, int]]:
        return world_chains(self.components)

    def world_poses(self, r: int) -> dict[int, np.ndarray]:
        """Robot r's optimised keyframe poses in its aligned segments only."""
        seg = self.keyframe_segments.get(r, {})
        return {k: T for k, T in self.poses_net.get(r, {}).items() if (r, seg.get(k, -1)) in self.world}

    keyframe_segments: dict[int, dict[int, int]] = field(default_factory=dict)  # robot -> keyframe -> segment


def accuracy(robots: dict[int, dict], poses_net, world: set, tracks: dict[int, Track], merged, gt) -> dict:
    """ATE of the keyframes of every aligned segment (aligned and odometry only), of the merged frames (every
    aligned frame) and per robot (its output lines); each only where there are at least 3 positions to align
    (a run interrupted at its start may have fewer)."""
    if gt is None:
        return {}
    al = sorted({r for r, s in world if r in poses_net and robots.get(r, {}).get("keyframes")})
    acc: dict = {"robots_aligned": al, "segments_aligned": sorted([list(c) for c in world if c[0] in al])}
    if al:
        G, E, O = [], [], []
        for r in al:
            kfs = [k for k in robots[r]["keyframes"] if k.index in poses_net[r] and (r, int(k.segment)) in world]
            G.append(gt.poses[[k.frame for k in kfs], :3, 3].reshape(-1, 3))
            E.append(np.array([poses_net[r][k.index][:3, 3] for k in kfs]).reshape(-1, 3))
            O.append(np.array([k.T_odom_cam[:3, 3] for k in kfs]).reshape(-1, 3))
        G = np.concatenate(G)
        if len(G) >= 3:
            acc.update(ate_keyframes_aligned_m=ate(G, np.concatenate(E)), ate_keyframes_odometry_only_m=ate(
                G, np.concatenate(O)), ate_keyframes_aligned_sim3_m=ate(G, np.concatenate(E), with_scale=True),
                keyframes_compared=len(G))
        _r, f, P = merged
        if len(f) >= 3:
            acc["ate_merged_frames_m"] = ate(gt.poses[f, :3, 3], P[:, :3, 3])
            acc["ate_merged_frames_sim3_m"] = ate(gt.poses[f, :3, 3], P[:, :3, 3], with_scale=True)
            acc["merged_frames_compared"] = int(len(f))
    acc["ate_per_robot_m"] = {str(r): ate(gt.poses[t.frames[t.output()], :3, 3], t.poses[t.output(), :3, 3])
                              for r, t in tracks.items() if t.output().sum() >= 3}
    return acc


def relative(runs: dict, scheme: str, kf_time, kf_frame, gt, window_s: float, units: dict | None = None) -> dict:
    """Relative recall and precision of ``scheme`` against the centralized run, when there is one."""
    if "centralized" not in runs or scheme_of(scheme).central:  # (the reference itself)
        return {}
    found = matches_of(runs[scheme].add_results, kf_time)
    ref = matches_of(runs["centralized"].add_results, kf_time)
    rel = {"relative_recall": relative_recall(found, ref, window_s),
           "relative_precision": relative_precision(found, ref, window_s), "reference_matches": len(ref),
           "window_s": window_s}
    if gt is not None:  # the same on the matches that are right (ground truth), aliasing left out
        good = correct_matches(runs["centralized"].add_results, kf_time, kf_frame, gt, units)
        rel.update(relative_recall_correct=relative_recall(found, good, window_s), reference_matches_correct=len(good))
    return rel


def fleet_cpu(stats: dict, frames: int) -> dict:
    """The fleet's CPU seconds by role, from each process's own accounting (its stats reply's "cpu"; the
    runner's CPU up to this report): the sums over the robots per role, each robot's, and the fleet's CPU per
    frame (on 2 cores, 40 frames/s, 4 cameras at 10 Hz, leaves 50 ms of CPU per frame)."""
    robots = {r: s["cpu"] for r, s in stats.items() if isinstance(s.get("cpu"), dict)}
    roles: dict[str, float] = {}
    for c in robots.values():
        for k in ("startup_s", "vo_s", "add_query_s", "align_s", "other_s"):
            roles[k] = roles.get(k, 0.0) + float(c.get(k, 0.0))
        for t, v in (c.get("served") or {}).items():
            roles[f"served_{t}_s"] = roles.get(f"served_{t}_s", 0.0) + float(v)
    runner = time.process_time()
    total = runner + sum(float(c.get("process_s", 0.0)) for c in robots.values())
    return {"total_s": round(total, 3), "per_frame_ms": round(1e3 * total / max(frames, 1), 2),
            "runner_s": round(runner, 3), "robots_by_role_s": {k: round(v, 3) for k, v in roles.items()},
            "robots": robots}


def _rejected(stats) -> dict:
    """The messages (or their contents) the fleet's members rejected, by reason, summed over the members."""
    out: dict[str, int] = {}
    for s in stats.values():
        for why, n in s.get("received", {}).get("rejected", {}).items():
            out[why] = out.get(why, 0) + n
    return dict(sorted(out.items()))


def _faults(primary, cfg, stats) -> dict:
    adds = primary.add_results
    return {"killed": primary.killed, "liveliness_gone_at_s": primary.gone_at, "drop_rate": cfg.net.drop_rate,
            "delay_ms": cfg.net.delay_ms, "retries": sum(a.get("retries", 0) for a in adds),
            "queries_affected": sum(1 for a in adds if a["timeouts"] or a.get("unreachable")),
            "affected_robots": sorted({r for a in adds for r in a["timeouts"] + a.get("unreachable", [])}),
            "handler_errors": sum(s.get("net", {}).get("handler_errors", 0) for s in stats.values()),
            "rejected": _rejected(stats),
            "query_errors": [e for a in adds for e in a.get("errors", [])][:20],
            "transport": {r: s.get("net") for r, s in stats.items()}}


def _per_scheme(runs: dict, scheme: str, kf_time: dict, kf_frame: dict, verdict: dict, gt, units: dict):
    """Each scheme's closures.csv rows and figures (bytes, closures, verified matches, timings), and the primary
    ``scheme``'s closures (with the back end's ``verdict``)."""
    rows_primary, closures = closure_rows(runs[scheme].add_results, kf_frame, verdict, gt, units)
    rows = {s: rows_primary if s == scheme else closure_rows(run.add_results, kf_frame, {}, gt, units)[0]
            for s, run in runs.items()}
    per_scheme = {s: {**bytes_summary(run.add_results), "wall_s": run.wall_s, "closures": closure_counts(rows[s]),
                      "verified_matches": len(matches_of(run.add_results, kf_time)),
                      "verified_intra_matches": len(matches_of(run.add_results, kf_time, intra=True)),
                      "timings": timing_summary(run.add_results, run.stats)} for s, run in runs.items()}
    return rows, closures, per_scheme


def _own_accuracy(seq, own, parts, tracks: dict) -> dict:
    """The accuracy of recordings whose ground truth is in frames of their own: per robot only."""
    mine = {r for r, (a, _b) in enumerate(parts) if seq.recording_of(a) in seq.gt_recordings}
    return {"ate_per_robot_m": {str(r): ate(own.poses[t.frames[t.output()], :3, 3], t.poses[t.output(), :3, 3])
                                for r, t in tracks.items() if r in mine and t.output().sum() >= 3},
            "note": f"per robot only: {seq.gt_note}"}


def compute_report(robots: dict[int, dict], seq, cfg, opts, parts, runs: dict, wall_s: float) -> RunReport:
    """Everything the run directory holds, from the loaded maps (``robots``: r -> load_robot(...)) and the
    fleet's results per scheme (``runs``: scheme -> SchemeRun; ``opts.scheme`` is the primary)."""
    primary = runs[opts.scheme]
    kf_time = {(r, k.index): float(k.t) for r, rob in robots.items() for k in rob["keyframes"]}
    kf_frame = {(r, k.index): int(k.frame) for r, rob in robots.items() for k in rob["keyframes"]}
    poses_net, aligned, verdicts = alignment_poses(primary.alignment)
    verdict = {v["key"]: v for v in verdicts}
    gt = getattr(seq, "gt", None)
    components = run_components(primary, robots, aligned)
    tracks = frame_tracks(robots, poses_net, components, getattr(seq, "times_all", None))
    merged = merged_of(tracks)
    segments = segments_of(robots, components)
    world = world_chains(components)
    maps = {r: rob["keyframes"] for r, rob in robots.items()}
    units = segment_units(maps, gt)  # (per segment: a tracking loss starts a map of another unit)
    rows, closures, per_scheme = _per_scheme(runs, opts.scheme, kf_time, kf_frame, verdict, gt, units)
    rows_primary = rows[opts.scheme]
    bq = per_scheme[opts.scheme]["bytes_per_query"]["total"]
    ratios = {f"{s}_over_{opts.scheme}": per_scheme[s]["bytes_per_query"]["total"] / bq
              for s in per_scheme if s != opts.scheme and bq > 0}
    stats, frames_total = primary.stats, sum(b - a for a, b in parts)
    given = frames_given(seq, parts, getattr(opts, "drop_frames", ()))
    report = {
        "sequence": str(seq.sequence), "root": str(seq.root), "scheme": opts.scheme, "robots": len(parts),
        "parts": parts, "trial": opts.trial, "seed": opts.seed, "realtime": opts.realtime,
        "interrupted": primary.interrupted, "frames": frames_total,
        "keyframes": sum(len(r["keyframes"]) for r in robots.values()), "wall_s": primary.wall_s,
        "fleet_fps": frames_total / max(primary.wall_s, 1e-9), "total_wall_s": wall_s,
        "vo": {str(r): s.vo for r, s in primary.robots.items()}, **per_scheme[opts.scheme],
        "schemes": per_scheme, "bytes_ratios": ratios,
        **relative(runs, opts.scheme, kf_time, kf_frame, gt, cfg.revisits.match_window_s, units),
        "monocular_robots": sorted(_mono_robots(robots)),
        "metres_per_unit": {str(r): u for r, u in metric_units(maps, gt).items()},
        "closures": closure_counts(rows_primary),
        "closure_information": cfg.backend.closure_information,
        "backend": primary.aligned_summary.get("summary") if primary.aligned_summary else None,
        "dii_memory_bytes": {r: s.get("dii_memory_bytes") for r, s in stats.items() if r != "server"},
        "network": {r: {"sent": s.get("sent"), "received": s.get("received")} for r, s in stats.items()},
        "segments": [x.to_dict() for x in segments], "aligned": alignment_summary(tracks, segments, given),
        "accuracy": accuracy(robots, poses_net, world, tracks, merged, gt), "warnings": primary.warnings,
        "dead_robots": primary.dead,
        "query_timeouts": sum(len(a["timeouts"]) for a in primary.add_results) + primary.timeouts,
        "faults": _faults(primary, cfg, stats),
        "cpu_s": fleet_cpu(stats, frames_total),
    }
    own = getattr(seq, "gt_own", None)  # recordings' ground truth in frames of their own (no shared world)
    if gt is None and own is not None:
        report["accuracy"] = _own_accuracy(seq, own, parts, tracks)
    if primary.alignment is not None:
        report["backend_batch_check"] = batch_check(robots, closures, cfg, poses_net)
    report["headline"] = report["aligned"]["headline"]
    accepted = [c for c in closures if verdict.get((c.robot_a, c.kf_a, c.robot_b, c.kf_b), {}).get("accepted")]
    return RunReport(report, tracks, merged, rows, accepted, poses_net, {r: any(c[0] == r for c in world)
                                                                         for r in robots}, per_scheme, segments,
                     components, {r: {k.index: int(k.segment) for k in ks} for r, ks in maps.items()})


def frames_given(seq, parts, drop=()) -> int:
    """The frames the robots' VO was given: their parts' frames in the sequence, less those dropped
    (``drop``: (robot, a, b), robot -1 for all)."""
    n = 0
    for r, (a, b) in enumerate(parts):
        ids = seq.ids_in(a, b) if hasattr(seq, "ids_in") else np.arange(a, b)
        gone = np.zeros(len(ids), bool)
        for rr, x, y in drop:
            if rr in (-1, r):
                gone |= (ids >= x) & (ids < y)
        n += int((~gone).sum())
    return n


def run_components(primary, robots: dict[int, dict], aligned: dict[int, bool]) -> list:
    """The back end's components ([[robot, segment], ...], the world first) from the backend robot's summary; a
    run whose summary is missing: every segment of a robot the alignment calls aligned in the world."""
    summ = (primary.aligned_summary or {}).get("summary") or {}
    if summ.get("components") is not None:
        return [[(int(r), int(s)) for r, s in comp] for comp in summ["components"]]
    world = [(r, int(s)) for r, rob in sorted(robots.items()) if aligned.get(r)
             for s in sorted({k.segment for k in rob["keyframes"]})]
    return [world] if world else []


def align_records(maps: dict[int, list], records: list[dict], backend_cfg, gt) -> dict:
    """The back end on a replay's verified closures (the protocol's trials): PCM's decisions, wrong closures
    it let through (by ground truth), robots aligned and the ATE of their keyframes."""
    from mrslam.alignment import align_graph

    odom = {r: {k.index: (k.frame, k.segment, k.t, k.T_odom_cam) for k in ks} for r, ks in maps.items() if ks}
    kf_frame = {(r, k.index): k.frame for r, ks in maps.items() for k in ks}
    closures = [Closure(v["cand_robot"], v["cand_kf"], a["robot"], a["kf"], np.asarray(v["T_ab"]),
                        None if v.get("information") is None else np.asarray(v["information"]), inliers=v["inliers"])
                for a in records for v in a["verifications"] if v["accepted"]]
    if not odom:
        return {}
    mono = {r for r, ks in maps.items() if any(bool(k.extra.get("mono", False)) for k in ks)}
    used, res = align_graph(odom, closures, backend_cfg, mono)
    acc = [c for c, rep in zip(used, res.closures, strict=True) if rep.status == "accepted"]

    units = metric_units(maps, gt)

    def right(c) -> bool:
        e = gt_error(c.T_ab, gt, kf_frame[(c.robot_a, c.kf_a)], kf_frame[(c.robot_b, c.kf_b)],
                     unit_of(units, c.robot_a, c.kf_a))
        return e[0] < GT_OK_M and e[1] < GT_OK_DEG

    root = set(res.components[0]) if res.components else set()  # the world's chains (robot, segment)
    out = {"closures": len(used), "accepted": len(acc), "rejected": len(used) - len(acc),
           "aligned_robots": sum(1 for r in odom if res.aligned(r)), "robots": len(odom),
           "aligned_keyframes": sum(1 for r in odom for v in odom[r].values() if (r, int(v[1])) in root),
           "keyframes": sum(len(v) for v in odom.values())}
    if gt is not None:
        wrong = [c for c in acc if not right(c)]
        out["accepted_wrong"] = len(wrong)
        # (robot_a, kf_a, robot_b, kf_b) of each: which closure went through, to replay it
        out["accepted_wrong_keys"] = [[int(c.robot_a), int(c.kf_a), int(c.robot_b), int(c.kf_b)] for c in wrong]
        out["rejected_right"] = sum(1 for c, rep in zip(used, res.closures, strict=True)
                                    if rep.status != "accepted" and right(c))
        G, E = [], []
        for r in odom:
            if res.aligned(r) and r in res.poses:
                fr, P = res.poses[r]
                G.append(gt.poses[[odom[r][int(k)][0] for k in fr], :3, 3])
                E.append(P[:, :3, 3])
        out["ate_aligned_m"] = ate(np.concatenate(G), np.concatenate(E)) if G else None
        out["ate_aligned_sim3_m"] = ate(np.concatenate(G), np.concatenate(E), with_scale=True) if G else None
        O = [(gt.poses[[v[0] for _k, v in sorted(odom[r].items())], :3, 3],
              np.array([v[3][:3, 3] for _k, v in sorted(odom[r].items())])) for r in odom]
        out["ate_odometry_sim3_m"] = {str(r): ate(g, e, with_scale=True) for r, (g, e) in zip(odom, O, strict=True)
                                      if len(g) >= 3}
    return out
