"""A run's closures against ground truth: each closure's error (in its segments' metric unit), closures.csv's rows
with their verdicts, the counts, errors and scale errors per closure and per viewing-angle bin.
(:mod:`mrslam.eval.report` computes the rest of the report.)"""

from __future__ import annotations

import numpy as np

from backend.graph import Closure
from mrslam.eval.matches import matches_of
from mrslam.metrics import rotation_angle_deg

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
