"""Verification on REAL revisits: the EuRoC V1_01 sparse frames' ground-truth revisit pairs (issue 18).

``revisit_pairs.txt`` lists 54 frame pairs more than 15 s apart, < 1.5 m and < 45 deg apart by the Vicon
ground truth (geometry only: not every pair sees the same scene). Every pair is verified as
``mrslam verify --euroc`` does (stereo features of both frames, the configured verification) and its
accepted pose compared with two references, both through cam0's T_BS:

- ``body``: the sparse folder's ``groundtruth_tum.txt`` (EuRoC's state_groundtruth_estimate0, body frame);
- ``evo``: ``V1_01_micro/groundtruth_tum.txt`` (evo's EuRoC V1_01 ground truth, the whole flight at 20 Hz),
  a constant 5.6 deg / 4 cm from ``body`` (and 0.2-0.4 deg of jitter about it);
- ``body_evo``: ``body`` at 200 Hz moved by that constant offset (its mean over the flight, from the two
  files alone, no image involved): evo's frame without its jitter.

Which one the images support is measured, not assumed: the median Sampson distance (px) of every
accepted pair's inlier correspondences under each reference's relative pose (a right relative pose puts
the matches on their epipolar lines, whatever the depth). Prints, per reference, overall and per
optical-axis angle bin: accepted, within 5 cm and 1.5 deg, wrong (over 0.3 m or 3 deg), error
percentiles, the measured error over the predicted sigma (the information matrix); then unrelated places
(pairs > 3 m or > 90 deg apart), which must be rejected, and how many listed pairs share a view at all
(:func:`view_overlap`). The query side goes through the configured full-query payload (the lean one by
default) as the candidate's robot receives it; ``--full``: every feature. The listed pairs are split ONCE
into a tuning half and a test half (``real_revisit_split.txt``, its rule stated there); the figures
against evo are printed per half and overall.

``--all-pairs``: also every other pair of the 50 frames (not listed; any distance and angle, 1171 pairs, the sampled
unrelated ones among them): how many are accepted, how many of those within 5 cm / 1.5 deg and how many wrong
(over 0.3 m or 3 deg) against evo, and every accepted pose beyond 5 cm / 1.5 deg; overall and per half, split once
by a fixed rule: i + j even (where issue 36's ``verification.cell_inliers`` was chosen, with the listed tuning
half) and i + j odd (never tuned on).

``--gates G1,G2,...``: instead, the listed pairs (per half), the unrelated ones and with ``--all-pairs`` the other
pairs (per half) verified again under each translation bound ``verification.max_sigma_t_m`` = G (m), each a whole
verification (its near-point second search and confirmation included), one compact line per bound and set:
the operating curve of the gate, what any bound on the predicted sigma can reach with this estimator.

``--local-map K``: issue 36's candidate local map, before and after in one run: the candidate frame's K
sparse neighbours on either side (about 2.7 s apart), each placed by our own stereo verification of the
candidate against it (never the ground truth; a neighbour that does not verify is left out); every pair (and
every unrelated one) is verified without (``before``) and with it (``after``) and both tables printed.

    .venv/bin/python benchmarks/bench_real_revisits.py [--full] [--verbose] [--local-map K] [--all-pairs]
        [--gates G1,G2,...] [--set SECTION.KEY=VALUE ...] [--tag T]
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np
from _common import ROOT, save

from mrslam.config import load_config
from mrslam.io import EurocSequence
from mrslam.io.euroc import interpolate
from mrslam.io.trajectory import read_tum
from mrslam.keyframes import as_received, frame_features, payload_of, verification_params
from mrslam.metrics import rotation_angle_deg, sampson_distances
from place_recognition.verification import LocalMap, verify

OK_M, OK_DEG = 0.05, 1.5
WRONG_M, WRONG_DEG = 0.3, 3.0
BINS = [(0, 10), (10, 20), (20, 30), (30, 45)]
MIN_OVERLAP = 0.10  # below it a pair shares (almost) no view: unverifiable
SPLIT = Path(__file__).with_name("real_revisit_split.txt")  # the fixed tuning / test halves (rule inside)
HALVES = ("tune", "test", "all")


def read_split(path: Path = SPLIT) -> dict[tuple[int, int], str]:
    """(index_a, index_b) -> 'tune' or 'test', from the committed split file."""
    out = {}
    for line in path.read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            half, a, b = line.split()[:3]
            if half not in ("tune", "test"):
                raise SystemExit(f"{path}: unknown half {half!r} (tune or test)")
            out[(int(a), int(b))] = half
    return out


def read_pairs(path: Path) -> list[tuple[int, int, float, float, float]]:
    rows = []
    for line in path.read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            a, b, d, r, ax = line.split()[:5]
            rows.append((int(a), int(b), float(d), float(r), float(ax)))
    return rows


def predicted_sigma(info: np.ndarray | None) -> tuple[float, float]:
    """(translation m, rotation deg) 1-sigma predicted by a 6x6 (rotation, translation) information."""
    if info is None:
        return float("nan"), float("nan")
    cov = np.linalg.inv(np.asarray(info)[:6, :6])
    return float(np.sqrt(np.trace(cov[3:6, 3:6]))), float(np.degrees(np.sqrt(np.trace(cov[:3, :3]))))


def reference_poses(seq, traj, ids, offset: np.ndarray | None = None) -> dict[int, np.ndarray]:
    """T_world_cam of the frames from a body-frame trajectory (interpolated; ``offset`` on the body; cam0's T_BS)."""
    P, ok = interpolate(traj, seq.times[np.asarray(ids)], max_gap=0.1)
    D = np.eye(4) if offset is None else offset
    return {int(i): p @ D @ seq.T_body_cam for i, p, v in zip(ids, P, ok, strict=True) if v}


def offset_between(a, b) -> np.ndarray:
    """The constant right offset D with b(t) = a(t) D, averaged over b's samples inside a's span."""
    from scipy.spatial.transform import Rotation

    keep = (b.times > a.times[0]) & (b.times < a.times[-1])
    A, _ = interpolate(a, b.times[keep])
    D = np.linalg.inv(A) @ b.poses[keep]
    out = np.eye(4)
    out[:3, :3] = Rotation.from_rotvec(Rotation.from_matrix(D[:, :3, :3]).as_rotvec().mean(0)).as_matrix()
    out[:3, 3] = D[:, :3, 3].mean(0)
    return out


def view_overlap(seq, feats: dict, poses: dict, i: int, j: int) -> float:
    """How much of the scene the two frames share, by ground truth and stereo depth alone (no matching): of
    each frame's points with depth, the share that lands inside the other's image in front of it; the
    smaller of the two (occlusions ignored: an upper bound)."""
    K = seq.calib.K
    shares = []
    for x, y in ((i, j), (j, i)):
        G = np.linalg.inv(poses[y]) @ poses[x]
        P = feats[x].points[np.isfinite(feats[x].points).all(1)].astype(np.float64)
        Q = P @ G[:3, :3].T + G[:3, 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = K[0, 0] * Q[:, 0] / Q[:, 2] + K[0, 2]
            v = K[1, 1] * Q[:, 1] / Q[:, 2] + K[1, 2]
        inside = (Q[:, 2] > 0.2) & (u >= 0) & (u < seq.calib.width) & (v >= 0) & (v < seq.calib.height)
        shares.append(float(inside.mean()) if len(P) else 0.0)
    return min(shares)


def placed(a, n, K, params) -> tuple | None:
    """(T_an, sigma_t m, sigma_r deg) of neighbour frame n in candidate a by our own stereo verification, both
    ways (a against n and n against a) and only when the two agree to 5 cm / 1 deg (a sparse neighbour up to
    2.7 m and 50 deg away is verified wrong now and then; a robot's own VO poses are what the system uses);
    the sigmas: that verification's predicted error (its floored covariance); None otherwise."""
    from place_recognition.verification.checks import pose_difference

    r1, r2 = verify(a, n, K, params), verify(n, a, K, params)
    if not (r1.accepted and r2.accepted):
        return None
    dt, dr = pose_difference(r1.T_ab, np.linalg.inv(r2.T_ab))
    return (r1.T_ab, *predicted_sigma(r1.information)) if dt <= 0.05 and dr <= 1.0 else None


def local_maps(seq, feats: dict, params, k: int) -> tuple[dict[int, LocalMap], dict[int, int]]:
    """Every frame's local map from its ``k`` sparse neighbours on either side, placed by our own stereo
    verification (:func:`placed`); (frame -> its map, frame -> the neighbours used)."""
    ids = sorted(feats)
    maps, used = {}, {}
    for x, i in enumerate(ids):
        views = []
        for y in range(max(0, x - k), min(len(ids), x + k + 1)):
            if y != x:
                got = placed(feats[i], feats[ids[y]], seq.calib.K, params)
                if got is not None:
                    views.append((feats[ids[y]], *got))
        maps[i], used[i] = LocalMap.of(views), len(views)
    return maps, used


def evaluate(seq, feats: dict, pairs, params, refs: dict, sent: dict | None = None, full: dict | None = None,
             second_round: int = 0, maps: dict | None = None) -> list[dict]:
    """Every pair verified as the candidate's robot does: frame i's own features against frame j's as its
    full query arrives (``sent``, the configured payload; None: every feature); a lean rejection with at least
    ``second_round`` inliers is verified again on ``full`` (the second round's query as received: the fleet's
    progressive full query, :func:`place_recognition.schemes.second_round_due`)."""
    from place_recognition.schemes import second_round_due

    rows = []
    sent = sent or feats
    for i, j, dist, rot, axis in pairs:
        q = sent[j]
        lm = None if maps is None else maps.get(i)
        r = verify(feats[i], q, seq.calib.K, params, local_map=lm)
        again = full is not None and second_round_due(r.accepted, r.inliers, second_round)
        if again:
            q = full[j]
            r = verify(feats[i], q, seq.calib.K, params, local_map=lm)
        st, sr = predicted_sigma(r.information) if r.accepted else (float("nan"), float("nan"))
        row = {"pair": [i, j], "distance_m": dist, "rotation_deg": rot, "axis_deg": axis,
               "accepted": r.accepted, "reason": r.reason, "matches": r.matches, "inliers": r.inliers,
               "sigma_m": st, "sigma_deg": sr, "t_est_m": float(np.linalg.norm(r.T_ab[:3, 3])),
               "time_s": r.time_s, "second_round": bool(again),
               "overlap": view_overlap(seq, feats, refs["evo"], i, j), "checks": r.checks}
        for name, poses in refs.items():
            G = np.linalg.inv(poses[i]) @ poses[j]
            E = np.linalg.inv(G) @ r.T_ab
            row[name] = {"err_m": float(np.linalg.norm(E[:3, 3])), "err_deg": rotation_angle_deg(E[:3, :3])}
            if r.accepted:
                xa, xb = feats[i].keypoints[r.pairs[:, 0]], q.keypoints[r.pairs[:, 1]]
                row[name]["sampson_px"] = float(np.median(sampson_distances(G, seq.calib.K, xa, xb)))
        if r.accepted:
            xa, xb = feats[i].keypoints[r.pairs[:, 0]], q.keypoints[r.pairs[:, 1]]
            row["sampson_px"] = float(np.median(sampson_distances(r.T_ab, seq.calib.K, xa, xb)))
        rows.append(row)
    return rows


def table(rows: list[dict], ref: str) -> dict:
    rows = [{**r, **r[ref]} for r in rows]
    acc = [r for r in rows if r["accepted"]]
    ok = [r for r in acc if r["err_m"] < OK_M and r["err_deg"] < OK_DEG]
    wrong = [r for r in acc if r["err_m"] > WRONG_M or r["err_deg"] > WRONG_DEG]
    et = np.array([r["err_m"] for r in acc])
    er = np.array([r["err_deg"] for r in acc])
    zt = np.array([r["err_m"] / r["sigma_m"] for r in acc if np.isfinite(r["sigma_m"]) and r["sigma_m"] > 0])
    out = {"pairs": len(rows), "accepted": len(acc), "within_5cm_1.5deg": len(ok), "wrong": len(wrong),
           "accepted_fraction": len(acc) / max(1, len(rows)),
           "within_fraction_of_accepted": len(ok) / max(1, len(acc))}
    if len(acc):
        out.update({f"err_m_p{q}": float(np.percentile(et, q)) for q in (50, 90)})
        out.update({f"err_deg_p{q}": float(np.percentile(er, q)) for q in (50, 90)})
        out["err_m_max"], out["err_deg_max"] = float(et.max()), float(er.max())
    if len(zt):
        out["measured_over_predicted_t_median"] = float(np.median(zt))
        out["within_3_sigma_t"] = int((zt <= 3).sum())
    sp = [r["sampson_px"] for r in acc if "sampson_px" in r]
    if sp:
        out["reference_sampson_px_median"] = float(np.median(sp))
    return out


def line(name: str, t: dict) -> str:
    s = (f"{name:>10}: {t['pairs']:3d} pairs, {t['accepted']:3d} accepted ({100 * t['accepted_fraction']:.0f} %), "
         f"{t['within_5cm_1.5deg']:3d} within 5 cm/1.5 deg ({100 * t['within_fraction_of_accepted']:.0f} % of "
         f"accepted), {t['wrong']} wrong")
    if t["accepted"]:
        s += (f"; error median {100 * t['err_m_p50']:.1f} cm / {t['err_deg_p50']:.2f} deg, p90 "
              f"{100 * t['err_m_p90']:.1f} cm / {t['err_deg_p90']:.2f} deg, max {100 * t['err_m_max']:.1f} cm / "
              f"{t['err_deg_max']:.2f} deg")
    if "measured_over_predicted_t_median" in t:
        s += (f"; measured/predicted sigma (t) median {t['measured_over_predicted_t_median']:.1f}, "
              f"{t['within_3_sigma_t']} within 3 sigma")
    if "reference_sampson_px_median" in t:
        s += f"; the reference's Sampson on the inliers {t['reference_sampson_px_median']:.2f} px"
    return s


def axis_deg(Ta: np.ndarray, Tb: np.ndarray) -> float:
    """The angle (deg) between two camera poses' optical axes."""
    return float(np.degrees(np.arccos(np.clip(Ta[:3, 2] @ Tb[:3, 2], -1, 1))))


def unrelated_pairs(poses: dict[int, np.ndarray], n: int = 60, seed: int = 0) -> list[tuple]:
    """Frame pairs far apart by ground truth (> 3 m or optical axes > 90 deg): different places."""
    ids = sorted(poses)
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        a, b = sorted(rng.choice(ids, 2, replace=False))
        d = float(np.linalg.norm(poses[a][:3, 3] - poses[b][:3, 3]))
        ax = axis_deg(poses[a], poses[b])
        if d > 3.0 or ax > 90.0:
            out.append((int(a), int(b), d, 0.0, ax))
    return out


def other_pairs(poses: dict[int, np.ndarray], listed) -> list[tuple]:
    """Every frame pair (i < j) not in ``listed``, as rows (i, j, distance m, rotation deg, optical-axis deg)."""
    skip = {(a, b) for a, b, *_ in listed}
    ids = sorted(poses)
    out = []
    for x, i in enumerate(ids):
        for j in ids[x + 1:]:
            if (i, j) in skip:
                continue
            G = np.linalg.inv(poses[i]) @ poses[j]
            ax = axis_deg(poses[i], poses[j])
            out.append((i, j, float(np.linalg.norm(G[:3, 3])), rotation_angle_deg(G[:3, :3]), ax))
    return out


def report_other(seq, feats, pairs, params, refs, sent, full, pay, maps) -> dict:
    """``--all-pairs``: the other pairs' table against evo (overall and per half: i + j even, odd) and the accepted
    poses beyond 5 cm / 1.5 deg, printed."""
    rows = evaluate(seq, feats, other_pairs(refs["evo"], pairs), params, refs, sent, full, pay.second_round, maps)
    t = table(rows, "evo")
    print(line("other", t) + " (every other pair of the frames: " + f"{len(rows)})")
    halves = {}
    for name, parity in (("tune", 0), ("test", 1)):  # the fixed split of the other pairs: i + j even / odd
        halves[name] = table([r for r in rows if sum(r["pair"]) % 2 == parity], "evo")
        print(line(f"other {name}", halves[name]) + f" (i + j {'even' if parity == 0 else 'odd'})")
    off = [r for r in rows if r["accepted"] and (r["evo"]["err_m"] >= OK_M or r["evo"]["err_deg"] >= OK_DEG)]
    for r in sorted(off, key=lambda r: -r["evo"]["err_m"]):
        print(f"  other {r['pair'][0]}/{r['pair'][1]} {r['distance_m']:.2f} m {r['axis_deg']:.0f} deg: "
              f"{r['inliers']}/{r['matches']} inliers, error {100 * r['evo']['err_m']:.1f} cm / "
              f"{r['evo']['err_deg']:.2f} deg, sigma {100 * r['sigma_m']:.1f} cm")
    keep = ("pair", "distance_m", "axis_deg", "matches", "inliers", "sigma_m", "sigma_deg", "evo", "checks")
    return {"table": t, "halves": halves, "beyond_5cm": [{k: r[k] for k in keep} for r in off]}


def sweep(seq, feats, pairs, refs, sent, full, pay, split, args, gates: list[float]) -> dict:
    """``--gates``: every set verified under each translation bound; accepted / within / wrong per set, printed."""
    sets = {"tune": [p for p in pairs if split[(p[0], p[1])] == "tune"],
            "test": [p for p in pairs if split[(p[0], p[1])] == "test"], "unrelated": unrelated_pairs(refs["body"])}
    if args.all_pairs:
        other = other_pairs(refs["evo"], pairs)
        sets["other even"] = [p for p in other if (p[0] + p[1]) % 2 == 0]
        sets["other odd"] = [p for p in other if (p[0] + p[1]) % 2 == 1]
    out = {}
    print(f"the gate's operating curve ({'every feature' if args.full else pay}), against evo: "
          "accepted / pairs, within 5 cm / 1.5 deg (share of accepted), wrong")
    for g in gates:
        params = verification_params(load_config(None, [*args.set, f"verification.max_sigma_t_m={g}"]))
        out[str(g)], cells = {}, []
        for name, ps in sets.items():
            t = table(evaluate(seq, feats, ps, params, refs, sent, full, pay.second_round), "evo")
            out[str(g)][name] = t
            cells.append(f"{name} {t['accepted']}/{t['pairs']} ({100 * t['accepted_fraction']:.0f} %), "
                         f"{t['within_5cm_1.5deg']} ({100 * t['within_fraction_of_accepted']:.0f} %), "
                         f"{t['wrong']}")
        print(f"  sigma_t <= {100 * g:4.1f} cm | " + " | ".join(cells))
    return out


def report(seq, feats, pairs, params, refs, sent, full, pay, split, args, maps) -> dict:
    """One variant's evaluation of the listed and the unrelated pairs, printed; its tables and rows.
    (Over 60 lines: the runs and the printout, in sequence.)"""
    rows = evaluate(seq, feats, pairs, params, refs, sent, full, pay.second_round, maps)
    for r in rows:
        r["half"] = split[tuple(r["pair"])]
    res = {}
    for ref in refs:
        res[ref] = {}
        for half in HALVES:
            hr = [r for r in rows if half in ("all", r["half"])]
            res[ref][half] = {"all": table(hr, ref)}
            for lo, hi in BINS:
                res[ref][half][f"axis_{lo}_{hi}"] = table([r for r in hr if lo <= r["axis_deg"] < hi], ref)
    far = evaluate(seq, feats, unrelated_pairs(refs["body"]), params, refs, sent, full, pay.second_round,
                   maps)
    res["unrelated"] = {"pairs": len(far), "accepted": sum(r["accepted"] for r in far),
                        "second_rounds": sum(r["second_round"] for r in far),
                        "accepted_rows": [{k: r[k] for k in ("pair", "distance_m", "axis_deg", "matches",
                                                             "inliers", "sigma_m", "sigma_deg", "t_est_m", "overlap",
                                                             "evo", "checks")} for r in far if r["accepted"]]}
    res["second_rounds"] = sum(r["second_round"] for r in rows)
    shared = [r for r in rows if r["overlap"] >= MIN_OVERLAP]
    res["sharing_a_view"] = {"pairs": len(shared), "accepted": sum(r["accepted"] for r in shared),
                             "no_view": [r["pair"] for r in rows if r["overlap"] < MIN_OVERLAP]}
    print(f"EuRoC V1_01 sparse, real images, query side {'every feature' if args.full else pay}: "
          f"{len(feats)} frames; verification "
          f"median {1e3 * np.median([r['time_s'] for r in rows]):.1f} ms")
    if args.verbose:
        for r in rows:
            print(f"  {r['half']} {r['pair'][0]:2d}/{r['pair'][1]:2d} {r['axis_deg']:5.1f} deg {r['distance_m']:.2f} m "
                  f"overlap {r['overlap']:.2f}: "
                  + (f"accepted {r['inliers']:3d}/{r['matches']:3d} (Sampson {r['sampson_px']:.2f} px), err body "
                     f"{100 * r['body']['err_m']:6.1f} cm {r['body']['err_deg']:5.2f} deg "
                     f"({r['body']['sampson_px']:.1f} px), "
                     f"evo {100 * r['evo']['err_m']:6.1f} cm {r['evo']['err_deg']:5.2f} deg "
                     f"({r['evo']['sampson_px']:.1f} px), "
                     f"body_evo {100 * r['body_evo']['err_m']:6.1f} cm "
                     f"{r['body_evo']['err_deg']:5.2f} deg ({r['body_evo']['sampson_px']:.1f} px), "
                     f"sigma {100 * r['sigma_m']:.1f} cm"
                     if r["accepted"] else f"rejected ({r['reason']}), {r['matches']} matches"))
    for ref in refs:  # evo's ground truth (what the images support): per half and angle bin; the others overall
        for half in HALVES if ref == "evo" else ("all",):
            note = f" (the committed split: {SPLIT.name})" if half != "all" else ""
            print(f"against {ref}, {half} pairs{note}:")
            for k, t in res[ref][half].items():
                if ref == "evo" or k == "all":
                    print(line(k, t))
    print(f"unrelated places: {res['unrelated']['accepted']} of {res['unrelated']['pairs']} accepted "
          f"({res['unrelated']['second_rounds']} second rounds); second rounds on the listed pairs: "
          f"{res['second_rounds']} ({pay.second} after a lean rejection with >= {pay.second_round} inliers)")
    for r in res["unrelated"]["accepted_rows"]:  # what was let in: a shared view by ground truth, or an alias
        print(f"  unrelated {r['pair'][0]}/{r['pair'][1]} accepted: {r['distance_m']:.2f} m / {r['axis_deg']:.0f} deg "
              f"apart, overlap {r['overlap']:.2f}, {r['inliers']}/{r['matches']} inliers, sigma "
              f"{100 * r['sigma_m']:.1f} cm / {r['sigma_deg']:.2f} deg, error against evo {100 * r['evo']['err_m']:.1f}"
              f" cm / {r['evo']['err_deg']:.2f} deg")
    sv = res["sharing_a_view"]
    print(f"pairs sharing a view (>= {100 * MIN_OVERLAP:.0f} % of either frame's points inside the other's image by "
          f"ground truth): {sv['pairs']}, {sv['accepted']} accepted ({100 * sv['accepted'] / max(1, sv['pairs']):.0f} "
          f"%); no shared view: {' '.join(f'{a}/{b}' for a, b in sv['no_view'])}")
    return {"table": res, "rows": rows,
            "verification_median_ms": 1e3 * float(np.median([r["time_s"] for r in rows]))}


def main() -> None:
    """(Over 60 lines: the arguments, the runs and the printout, in sequence.)"""
    ap = argparse.ArgumentParser()
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    ap.add_argument("--verbose", action="store_true", help="one line per pair")
    ap.add_argument("--full", action="store_true",
                    help="the query side with every feature (default: as the configured full query sends it)")
    ap.add_argument("--tag", default="", help="appended to the output's name (benchmarks/out/real_revisits_TAG.json)")
    ap.add_argument("--all-pairs", action="store_true",
                    help="also every other pair of the frames (accepted, within, wrong against evo; halves by i + j)")
    ap.add_argument("--gates", default="", metavar="G1,G2,...",
                    help="the gate's operating curve: every set verified under each translation bound (m)")
    ap.add_argument("--local-map", type=int, default=0, metavar="K",
                    help="also verify with the candidate's local map of K sparse neighbours a side (before/after)")
    args = ap.parse_args()
    data = Path(os.environ.get("MRSLAM_DATA", str(ROOT.parent / "shared" / "data")))
    d = data / "euroc" / "V1_01_sparse"
    cfg = load_config(None, args.set)
    seq = EurocSequence.open(d)
    pairs = read_pairs(d / "revisit_pairs.txt")
    t0 = time.perf_counter()
    feats = {int(i): frame_features(seq, int(i), cfg) for i in seq.frame_ids}
    t_feat = time.perf_counter() - t0
    params = verification_params(cfg)
    body, evo = seq.groundtruth_body(), read_tum(data / "euroc" / "V1_01_micro" / "groundtruth_tum.txt")
    D = offset_between(body, evo)
    refs = {"body": reference_poses(seq, body, seq.frame_ids), "evo": reference_poses(seq, evo, seq.frame_ids),
            "body_evo": reference_poses(seq, body, seq.frame_ids, D)}
    pay = payload_of(cfg)
    sent = None if args.full else {i: as_received(f, seq.calib.K, pay) for i, f in feats.items()}
    full = None if args.full else {i: as_received(f, seq.calib.K, pay.second) for i, f in feats.items()}
    split = read_split()
    missing = [(a, b) for a, b, *_ in pairs if (a, b) not in split]
    if missing:
        raise SystemExit(f"{SPLIT}: pairs of revisit_pairs.txt in neither half: {missing}")
    if args.gates:
        gates = [float(g) for g in args.gates.split(",")]
        curve = sweep(seq, feats, pairs, refs, sent, full, pay, split, args, gates)
        save("real_revisits_gates" + (f"_{args.tag}" if args.tag else ""),
             {"config_overrides": args.set, "query_payload": "every feature" if args.full else str(pay),
              "gates_m": gates, "curve": curve})
        return
    variants = {"": None}
    if args.local_map:
        maps, used = local_maps(seq, feats, params, args.local_map)
        print(f"local maps: {sum(used.values())} neighbours placed of {2 * args.local_map * len(feats)} tried "
              f"(median {int(np.median([len(m) for m in maps.values()]))} points a frame)")
        variants = {"before (no local map)": None, "after (the candidate's local map)": maps}
    out = {}
    for vname, maps in variants.items():
        if vname:
            print(f"===== {vname}")
        out[vname or "only"] = report(seq, feats, pairs, params, refs, sent, full, pay, split, args, maps)
        if args.all_pairs:
            out[vname or "only"]["other_pairs"] = report_other(seq, feats, pairs, params, refs, sent, full, pay, maps)
    print(f"features {t_feat:.1f} s for {len(feats)} frames")
    only = out.get("only")
    save("real_revisits" + (f"_{args.tag}" if args.tag else ""),
         {"config_overrides": args.set, "query_payload": "every feature" if args.full else str(payload_of(cfg)),
          **(only if only is not None else {"variants": out, "local_map": args.local_map})})


if __name__ == "__main__":
    main()
