"""A run's report, computed (no file is written here): trajectories in the aligned frame, closures with their
verdicts and ground-truth errors, bytes and timings per add-query, relative recall, accuracy.

:func:`compute_report` takes the run's loaded maps and the fleet's results and returns a :class:`RunReport`;
the writers of the run directory (:mod:`mrslam.io.rundir`) put its parts on disk.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from backend.graph import Closure
from mrslam.eval.matches import matches_of, relative_precision, relative_recall
from mrslam.eval.segments import alignment_summary, frame_tracks, segments_of, world_chains
from mrslam.io.rundir import Track, merged_of
from mrslam.metrics import ate, rotation_angle_deg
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
GT_OK_M, GT_OK_DEG = 1.0, 5.0


def gt_error(T_ab: np.ndarray, gt, image_a: int, image_b: int, unit_a: float = 1.0) -> tuple[float, float]:
    """Translation (m) and rotation (deg) error of T_ab against ground truth (``image_*``: dataset frames).
    A Sim(3) T_ab (a monocular robot a) is in a's unit: ``unit_a`` metres each (see :func:`metric_units`)."""
    T = np.array(T_ab, np.float64)
    T[:3, :3] /= np.cbrt(np.linalg.det(T[:3, :3]))
    T[:3, 3] *= unit_a
    G = np.linalg.inv(gt.poses[image_a]) @ gt.poses[image_b]
    E = np.linalg.inv(G) @ T
    return float(np.linalg.norm(T[:3, 3] - G[:3, 3])), rotation_angle_deg(E)


def metric_units(maps: dict[int, list], gt) -> dict[int, float]:
    """Metres per unit of each monocular robot's map (evaluation only: its keyframes' positions aligned to
    ground truth by Sim(3)); stereo robots are metric (1)."""
    from backend.align import umeyama

    out = {}
    for r, ks in maps.items():
        mono = [k for k in ks if bool(k.extra.get("mono", False))]
        if gt is None or len(mono) < 3:
            continue
        seg = [k for k in mono if k.segment == mono[0].segment]
        if len(seg) >= 3:
            out[r] = float(umeyama(np.array([k.T_odom_cam[:3, 3] for k in seg]),
                                   gt.poses[[k.frame for k in seg], :3, 3], with_scale=True)[2])
    return out


def segment_units(maps: dict[int, list], gt) -> dict:
    """Metres per unit of each monocular segment's map (evaluation only: its keyframes aligned to ground truth
    by Sim(3); a new segment after a tracking loss has a unit of its own): keyed by (robot, keyframe) for
    every keyframe of a segment of at least 3 keyframes, and by robot for its first segment (as
    :func:`metric_units`). Read it through :func:`unit_of`."""
    from backend.align import umeyama

    out: dict = dict(metric_units(maps, gt))
    if gt is None:
        return out
    for r, ks in maps.items():
        for s in sorted({k.segment for k in ks if bool(k.extra.get("mono", False))}):
            seg = [k for k in ks if k.segment == s and bool(k.extra.get("mono", False))]
            if len(seg) >= 3:
                u = float(umeyama(np.array([k.T_odom_cam[:3, 3] for k in seg]),
                                  gt.poses[[k.frame for k in seg], :3, 3], with_scale=True)[2])
                out.update({(r, k.index): u for k in seg})
    return out


def unit_of(units: dict, robot: int, kf: int) -> float:
    """Metres per unit of robot's keyframe kf: its segment's (:func:`segment_units`), else its robot's, else 1."""
    return units.get((int(robot), int(kf)), units.get(int(robot), 1.0))


def local_unit(ks: list, i: int, gt, window: int = 10) -> float | None:
    """Metres per unit of a monocular map around its keyframe ``ks[i]``: the Sim(3) scale of the keyframes
    of its segment within ``window`` of it against ground truth (its scale drifts: a whole-map unit is not
    the closure's); 1 for a stereo keyframe; None when fewer than 3 keyframes or they barely move."""
    from backend.align import umeyama

    k = ks[i]
    if not bool(k.extra.get("mono", False)):
        return 1.0
    near = [x for x in ks[max(0, i - window):i + window + 1] if x.segment == k.segment]
    P = np.array([x.T_odom_cam[:3, 3] for x in near])
    G = gt.poses[[x.frame for x in near], :3, 3]
    if len(near) < 3 or np.linalg.norm(G - G.mean(0), axis=1).max() < 1.0:
        return None
    return float(umeyama(P, G, with_scale=True)[2])


def closure_scale_errors(maps: dict[int, list], records: list[dict], gt) -> dict:
    """Accepted closures with a monocular side: their Sim(3) scale s (b's unit in a's) against ground truth
    (the two keyframes' local units, :func:`local_unit`): relative error s * unit_a / unit_b - 1."""
    pos = {(r, k.index): (r, i) for r, ks in maps.items() for i, k in enumerate(ks)}
    errs = []
    for a in records:
        for v in a["verifications"]:
            ra, ia = pos[(v["cand_robot"], v["cand_kf"])]
            rb, ib = pos[(a["robot"], a["kf"])]
            if not v["accepted"] or not (maps[ra][ia].extra.get("mono") or maps[rb][ib].extra.get("mono")):
                continue
            ua, ub = local_unit(maps[ra], ia, gt), local_unit(maps[rb], ib, gt)
            if ua is None or ub is None:
                continue
            s = float(np.cbrt(np.linalg.det(np.asarray(v["T_ab"], np.float64)[:3, :3])))
            errs.append(s * ua / ub - 1.0)
    e = np.abs(errs)
    return {"closures": len(errs), "median_abs": float(np.median(e)) if len(e) else None,
            "p90_abs": float(np.percentile(e, 90)) if len(e) else None,
            "max_abs": float(e.max()) if len(e) else None, "abs_errors": [round(float(x), 5) for x in e]}


#: viewpoint-angle bins (deg, between the two keyframes' optical axes by ground truth) of the closure statistics
ANGLE_BINS = ((0, 10), (10, 20), (20, 30), (30, 45), (45, 180))


def closure_angle_bins(maps: dict[int, list], records: list[dict], gt, units: dict | None = None) -> dict:
    """Verifications by the ground-truth angle between the two keyframes' optical axes: how many were
    verified, how many of those are right (< 1 m and 5 deg) and their median error."""
    units = units or {}
    kf = {(r, k.index): k for r, ks in maps.items() for k in ks}
    rows = []
    for a in records:
        for v in a["verifications"]:
            ka, kb = kf[(v["cand_robot"], v["cand_kf"])], kf[(a["robot"], a["kf"])]
            za, zb = gt.poses[ka.frame][:3, 2], gt.poses[kb.frame][:3, 2]
            ang = float(np.degrees(np.arccos(np.clip(za @ zb, -1.0, 1.0))))
            e = gt_error(np.asarray(v["T_ab"]), gt, ka.frame, kb.frame, unit_of(units, v["cand_robot"], v["cand_kf"])) \
                if v["accepted"] else (np.nan, np.nan)
            rows.append((ang, bool(v["accepted"]), *e))
    out = {}
    for lo, hi in ANGLE_BINS:
        b = [r for r in rows if lo <= r[0] < hi]
        acc = [r for r in b if r[1]]
        ok = [r for r in acc if r[2] < GT_OK_M and r[3] < GT_OK_DEG]
        out[f"{lo}-{hi}"] = {"verifications": len(b), "accepted": len(acc), "right": len(ok),
                             "median_err_m": float(np.median([r[2] for r in ok])) if ok else None,
                             "median_err_deg": float(np.median([r[3] for r in ok])) if ok else None}
    return out


def closure_errors(maps: dict[int, list], records: list[dict], gt, units: dict | None = None) -> dict:
    """Every accepted verification's error against ground truth: translation (m) and rotation (deg) lists, and
    its keyframes (candidate robot, candidate keyframe, query robot, query keyframe), so that schemes can be
    compared on the closures both accepted."""
    units = units or {}
    kf = {(r, k.index): k for r, ks in maps.items() for k in ks}
    et, er, keys = [], [], []
    for a in records:
        for v in a["verifications"]:
            if v["accepted"]:
                ka, kb = kf[(v["cand_robot"], v["cand_kf"])], kf[(a["robot"], a["kf"])]
                e = gt_error(np.asarray(v["T_ab"]), gt, ka.frame, kb.frame,
                             unit_of(units, v["cand_robot"], v["cand_kf"]))
                et.append(round(float(e[0]), 5))
                er.append(round(float(e[1]), 4))
                keys.append([int(v["cand_robot"]), int(v["cand_kf"]), int(a["robot"]), int(a["kf"])])
    return {"m": et, "deg": er, "keys": keys}


def closure_rows(add_results: list[dict], kf_frame: dict, verdict: dict, gt, units: dict | None = None
                 ) -> tuple[list[dict], list[Closure]]:
    """One row per verification (accepted or not); the verified closures for the back end. ``units``:
    metres per unit of monocular robots (:func:`metric_units`)."""
    units = units or {}
    rows, closures = [], []
    for a in add_results:
        for v in a["verifications"]:
            key = (v["cand_robot"], v["cand_kf"], a["robot"], a["kf"])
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
            et, er = gt_error(T, gt, fa, fb, unit_of(units, key[0], key[1])) if gt is not None and fa >= 0 and fb >= 0 \
                else (float("nan"),) * 2
            rows.append({"query_robot": a["robot"], "query_keyframe": a["kf"], "query_frame": fb,
                         "candidate_robot": key[0], "candidate_keyframe": key[1], "candidate_frame": fa,
                         "status": status, "reason": reason, "inliers": v["inliers"], "matches": v["matches"],
                         "gt_error_m": et, "gt_error_deg": er,
                         **{f"T{i}{j}": T[i, j] for i in range(3) for j in range(4)}})
    return rows, closures


def correct_matches(add_results: list[dict], kf_time: dict, kf_frame: dict, gt, units: dict | None = None) -> list:
    units = units or {}
    keep = []
    for a in add_results:
        vs = [v for v in a["verifications"] if v["accepted"] and all(
            x < y for x, y in zip(gt_error(np.asarray(v["T_ab"]), gt, kf_frame[(v["cand_robot"], v["cand_kf"])],
                                           kf_frame[(a["robot"], a["kf"])],
                                           unit_of(units, v["cand_robot"], v["cand_kf"])),
                                  (GT_OK_M, GT_OK_DEG), strict=True))]
        keep.append({**a, "verifications": vs})
    return matches_of(keep, kf_time)


def closure_counts(rows: list[dict]) -> dict:
    ver = [r for r in rows if r["status"] != "rejected-verification"]
    out = {"verifications": len(rows), "verified": len(ver),
           "accepted": sum(1 for r in ver if r["status"] == "accepted"),
           "rejected_backend": sum(1 for r in ver if r["status"] == "rejected-backend"),
           "robot_pairs": sorted({tuple(sorted((r["query_robot"], r["candidate_robot"]))) for r in ver
                                  if r["query_robot"] != r["candidate_robot"]}),
           "intra_robot": {"verified": sum(1 for r in ver if r["query_robot"] == r["candidate_robot"]),
                           "accepted": sum(1 for r in ver if r["query_robot"] == r["candidate_robot"]
                                           and r["status"] == "accepted")}}
    if ver and np.isfinite(ver[0]["gt_error_m"]):
        ok = [r["gt_error_m"] < GT_OK_M and r["gt_error_deg"] < GT_OK_DEG for r in ver]
        out["verified_correct"] = int(sum(ok))
        out["accepted_wrong"] = int(sum(1 for r, o in zip(ver, ok, strict=True) if r["status"] == "accepted"
                                        and not o))
        acc = [r for r, o in zip(ver, ok, strict=True) if r["status"] == "accepted" and o]
        out["accepted_gt_error_median_m"] = float(np.median([r["gt_error_m"] for r in acc])) if acc else None
    return out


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
    rows_primary, closures = closure_rows(primary.add_results, kf_frame, verdict, gt, units)
    rows = {s: rows_primary if s == opts.scheme else closure_rows(run.add_results, kf_frame, {}, gt, units)[0]
            for s, run in runs.items()}
    per_scheme = {s: {**bytes_summary(run.add_results), "wall_s": run.wall_s, "closures": closure_counts(rows[s]),
                      "verified_matches": len(matches_of(run.add_results, kf_time)),
                      "verified_intra_matches": len(matches_of(run.add_results, kf_time, intra=True)),
                      "timings": timing_summary(run.add_results, run.stats)} for s, run in runs.items()}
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
    }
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

    out = {"closures": len(used), "accepted": len(acc), "rejected": len(used) - len(acc),
           "aligned_robots": sum(1 for r in odom if res.aligned(r)), "robots": len(odom)}
    if gt is not None:
        out["accepted_wrong"] = sum(1 for c in acc if not right(c))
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
