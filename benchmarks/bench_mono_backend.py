"""The back end on a finished protocol run's verified closures (issue 36, deliver 4): every trial's verified
runs replayed from the run's verification cache (no verification is made again), then PCM + GNC with each
back-end setting asked for, on the SAME closures. Prints, per setting and run, the closures, accepted, wrong
(over the protocol's 1 m / 5 deg ground-truth gate), right ones rejected and the keyframes aligned; and for
every wrong closure accepted (and, with --detail, every accepted closure of the chain pairs that hold one):
its whitened residual after the optimisation (chi2, its own information), GNC's weight, its predicted
translation sigma in metres (its information's, in the candidate map's unit) and its error by ground truth.

    mrslam bench protocol --kitti ROOT --sequence 05 ... --mono --out DIR     # first (the cache, the trials)
    python benchmarks/bench_mono_backend.py --run DIR [--set backend.KEY=VALUE ...] [--setting NAME:K=V,K=V]
        [--trials 0,2,4] [--detail] [--json FILE]

A setting is a name and backend overrides (``gate:post_chi2=1``); the run's own configuration is ``base``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time
from pathlib import Path

import numpy as np

from mrslam.config import load_config


def _settings(specs: list[str]) -> list[tuple[str, dict]]:
    out = [("base", {})]
    for s in specs:
        name, _, kv = s.partition(":")
        over = {}
        for item in filter(None, kv.split(",")):
            k, _, v = item.partition("=")
            over[k.strip()] = v.strip()
        out.append((name, over))
    return out


def _typed(b, over: dict):
    vals = {}
    for k, v in over.items():
        cur = getattr(b, k)
        vals[k] = (v.lower() in ("1", "true", "yes")) if isinstance(cur, bool) else type(cur)(v)
    return dataclasses.replace(b, **vals)


def replay_trials(run_dir: Path, trials: list[int] | None):
    """(trial file name, run name, the trial's draw, its add-query records) for every verified run."""
    import mrslam.eval.protocol.trials as T
    from mrslam.eval.protocol.store import VerificationStore
    from mrslam.eval.protocol.variants import runs_of
    from mrslam.io import KittiSequence
    from mrslam.replay import VerificationCache, replay
    from place_recognition.dii import SCHEMES

    proto = json.loads((run_dir / "protocol.json").read_text())
    cfg_toml = run_dir / "config.toml"
    cfg = load_config(cfg_toml, [])
    store = VerificationStore(run_dir / "verifications.pkl", cfg_toml)
    T._CACHE = VerificationCache(entries=store.load(print))
    parts_dir = run_dir / "parts"
    n_parts = len(list(parts_dir.glob("part_*")))
    T._worker_state(parts_dir, n_parts)
    seq = KittiSequence.open(proto["root"], proto["sequence"])
    from mrslam.splits import split_sequence

    ids = seq.frame_ids
    ps = split_sequence(len(ids), n_parts, cfg.run.overlap_frames)
    bounds = [(int(ids[p.start]), int(ids[p.stop - 1]) + 1) for p in ps]
    out = []
    for f in sorted((run_dir / "trials").glob("*.json")):
        rec = json.loads(f.read_text())
        if trials is not None and int(rec["trial"]) not in trials:
            continue
        d = T._Draw.of(seq, parts_dir, rec["parts"], bounds)
        runs = [r for r in runs_of(tuple(k for k in rec["schemes"] if k in SCHEMES),
                                   tuple(k for k in rec["schemes"] if k not in SCHEMES), cfg) if r.verified]
        for run in runs:
            m0 = T._CACHE.misses
            _fleet, recs, _t = replay(d.maps, d.t0, run.scheme, cfg, seq.calib.K, seq.calib.fx * seq.calib.baseline,
                                      verify_candidates=True, top_k=run.top_k, payload=run.payload, cache=T._CACHE,
                                      sweep=T._SWEEP, budget=run.budget)
            if T._CACHE.misses != m0:
                print(f"  ({f.name} {run.name}: {T._CACHE.misses - m0} verifications not in the cache, made again)")
            out.append((f.name, run.name, d, recs, rec["schemes"][run.name].get("backend", {})))
    return cfg, seq, out


def diagnose(d, recs, b, seq, detail: bool, verification_floor: float = 0.0) -> tuple[dict, list[dict]]:
    """align_records' counts and, per wrong accepted closure (and its chain pair's with ``detail``), the
    back end's view of it."""
    import mrslam.alignment as AL
    from backend.graph import Closure
    from mrslam.alignment import align_graph
    from mrslam.eval.closures import GT_OK_DEG, GT_OK_M, gt_error, local_unit, metric_units, unit_of
    from mrslam.eval.report import align_records

    counts = align_records(d.maps, recs, b, seq.gt)
    odom = {r: {k.index: (k.frame, k.segment, k.t, k.T_odom_cam) for k in ks} for r, ks in d.maps.items() if ks}
    closures = [Closure(v["cand_robot"], v["cand_kf"], a["robot"], a["kf"], np.asarray(v["T_ab"]),
                        None if v.get("information") is None else np.asarray(v["information"]), inliers=v["inliers"])
                for a in recs for v in a["verifications"] if v["accepted"]]
    mono = {r for r, ks in d.maps.items() if any(bool(k.extra.get("mono", False)) for k in ks)}
    used, res = align_graph(odom, closures, b, mono)
    units = metric_units(d.maps, seq.gt)
    pos = {(r, k.index): i for r, ks in d.maps.items() for i, k in enumerate(ks)}
    rows = []
    steps = {r: AL._median_step(np.array([odom[r][k][3] for k in sorted(odom[r])])) for r in odom} \
        if hasattr(AL, "_median_step") else {}
    for c, rep in zip(used, res.closures, strict=True):
        fa, fb = d.kf_frame[(c.robot_a, c.kf_a)], d.kf_frame[(c.robot_b, c.kf_b)]
        ua = unit_of(units, c.robot_a, c.kf_a)
        e = gt_error(c.T_ab, seq.gt, fa, fb, ua)
        lu = local_unit(d.maps[c.robot_a], pos[(c.robot_a, c.kf_a)], seq.gt)
        e_local = gt_error(c.T_ab, seq.gt, fa, fb, lu) if lu else (math.nan, math.nan)
        lb = local_unit(d.maps[c.robot_b], pos[(c.robot_b, c.kf_b)], seq.gt)
        # the closure's scale (b's unit in a's) against the two maps' local units: a Sim(3) closure whose
        # scale is off has its translation off by as much
        scale_err = float(np.cbrt(np.linalg.det(c.T_ab[:3, :3]))) * lu / lb - 1.0 if lu and lb else math.nan
        dist = float(np.linalg.norm(seq.gt.poses[fa][:3, 3] - seq.gt.poses[fb][:3, 3]))
        sig_t = sig_raw = math.nan
        if c.information is not None:
            cov = np.linalg.inv(np.asarray(c.information, np.float64))
            sig_t = float(math.sqrt(np.trace(cov[3:6, 3:6]) / 3)) * ua
            # without the verification's systematic floor (floor_t_m per axis, in the map's unit)
            raw = np.trace(cov[3:6, 3:6]) / 3 - verification_floor ** 2
            sig_raw = float(math.sqrt(raw)) * ua if raw > 0 else 0.0
        # the translation sigma the graph weighs it by (configured sigmas when it has no information)
        gi = AL.usable_information(c.information) if b.closure_information == "verification" else None
        if getattr(b, "mono_closure_sigma_rel", 0) > 0 and (c.robot_a in mono or c.robot_b in mono):
            gi = AL._mono_closure_information(c.T_ab, gi, b, steps.get(c.robot_a, 0.0))
        sig_graph = float(math.sqrt(np.trace(np.linalg.inv(gi)[3:6, 3:6]) / 3)) * ua if gi is not None else 0.1 * ua
        rows.append({"a": [int(c.robot_a), int(c.kf_a)], "b": [int(c.robot_b), int(c.kf_b)],
                     "frames": [int(fa), int(fb)], "status": rep.status, "reason": rep.reason,
                     "weight": round(rep.weight, 3), "chi2": round(rep.chi2, 2), "inliers": int(c.inliers),
                     "sigma_t_m": round(sig_t, 3), "sigma_t_raw_m": round(sig_raw, 4),
                     "graph_sigma_t_m": round(sig_graph, 4),
                     "err_m": round(e[0], 3), "err_deg": round(e[1], 2),
                     "err_local_unit_m": round(e_local[0], 3), "scale_err": round(scale_err, 3),
                     "dist_m": round(dist, 2),
                     "wrong": not (e[0] < GT_OK_M and e[1] < GT_OK_DEG)})
    wrong_pairs = {tuple(sorted((r["a"][0], r["b"][0]))) for r in rows if r["wrong"] and r["status"] == "accepted"}
    calib = [r["err_m"] / (math.sqrt(3) * r["graph_sigma_t_m"]) for r in rows if r["status"] == "accepted"
             and r["graph_sigma_t_m"] > 0]
    show = [r for r in rows if (r["wrong"] and r["status"] == "accepted")
            or (detail and tuple(sorted((r["a"][0], r["b"][0]))) in wrong_pairs)
            or detail == "all"]
    return counts, show, calib


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True, help="a finished protocol run's --out directory")
    ap.add_argument("--setting", action="append", default=[], help="NAME:KEY=VALUE,KEY=VALUE (backend keys)")
    ap.add_argument("--trials", default="", help="comma-separated trial numbers (default: all)")
    ap.add_argument("--detail", nargs="?", const="pairs", default="",
                    help="every closure of the chain pairs holding a wrong one ('all': every closure)")
    ap.add_argument("--json", default="", help="write the figures here too")
    args = ap.parse_args()
    trials = [int(x) for x in args.trials.split(",")] if args.trials else None
    t0 = time.perf_counter()
    cfg, seq, replays = replay_trials(Path(args.run), trials)
    print(f"{len(replays)} replays in {time.perf_counter() - t0:.0f} s")
    out = {"run": args.run, "settings": {}}
    for name, over in _settings(args.setting):
        b = _typed(cfg.backend, over)
        tot: dict[str, dict] = {}
        per, ates, z = [], {}, {}
        for fname, run, d, recs, _old in replays:
            counts, show, calib = diagnose(d, recs, b, seq, args.detail, cfg.verification.floor_t_m)
            t = tot.setdefault(run, {"closures": 0, "accepted": 0, "accepted_wrong": 0, "rejected_right": 0,
                                     "aligned_keyframes": 0, "keyframes": 0})
            for k in t:
                t[k] += int(counts.get(k, 0))
            if counts.get("ate_aligned_sim3_m") is not None:
                ates.setdefault(run, []).append(float(counts["ate_aligned_sim3_m"]))
            z.setdefault(run, []).extend(calib)
            per.append({"trial": fname, "run": run, "counts": {k: counts.get(k) for k in t}, "closures": show})
            for r in show:
                print(f"  [{name}] {fname} {run}: {r}")
        print(f"{name} {over}:")
        for run, t in tot.items():
            print(f"  {run:12s} closures {t['closures']:4d} accepted {t['accepted']:4d} wrong {t['accepted_wrong']:2d} "
                  f"rejected right {t['rejected_right']:3d} keyframes aligned {t['aligned_keyframes']}/"
                  f"{t['keyframes']} ({t['aligned_keyframes'] / max(1, t['keyframes']):.3f}) ATE after Sim(3) mean "
                  f"{np.mean(ates.get(run, [np.nan])):.3f} m max {np.max(ates.get(run, [np.nan])):.3f} m")
            if z.get(run):  # accepted closures' error against the graph's sigma (per axis): ~1 when honest
                q = np.percentile(z[run], [50, 90])
                t["error_over_sigma_median"], t["error_over_sigma_p90"] = float(q[0]), float(q[1])
                print(f"    accepted closures' error / the graph's translation sigma (per axis): median {q[0]:.2f}, "
                      f"p90 {q[1]:.2f}")
            t["ate_sim3_mean_m"] = float(np.mean(ates[run])) if ates.get(run) else None
            t["ate_sim3_max_m"] = float(np.max(ates[run])) if ates.get(run) else None
        out["settings"][name] = {"backend": over, "totals": tot, "trials": per}
    if args.json:
        from mrslam.io.atomic import write_json_atomic

        write_json_atomic(args.json, out)


if __name__ == "__main__":
    main()
