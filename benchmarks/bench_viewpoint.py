"""Verification accuracy against the viewpoint change (issue 6's 40-degree figure).

The 95 real EuRoC frames barely move (0.3 deg, 3 mm), so this renders stereo loop pairs
seen from two directions 0-40 degrees apart through the REAL EuRoC V1_01 cameras (their
intrinsics, radial-tangential distortion and T_BS; 11 cm baseline), writes them as a raw
ASL folder and verifies them through the same rectification as real EuRoC data. It
prints, per angle, how many pairs were accepted, how many of those are within 5 cm and
1.5 deg of the ground truth, and the error percentiles; then the real EuRoC micro pairs
with the widest baseline.

Issue 36's local map: each pair's candidate (its first view) also gets neighbour views ``--neighbours`` m
along the street (its robot's adjacent keyframes); their poses relative to the candidate come from our own
stereo verification (candidate against neighbour, not the ground truth), and every pair is verified twice in
the same run: ``before`` without the local map, ``after`` with it (``FrameFeatures.local_map``).

    .venv/bin/python benchmarks/bench_viewpoint.py [--pairs 12] [--seeds 1,2] [--angles 0,10,20,30,40]
        [--neighbours -0.5,0.5] [--out DIR] [--set S.K=V] [--tag T]
"""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

import numpy as np
from _common import ROOT, save

from mrslam.config import load_config
from mrslam.io import EurocSequence
from mrslam.keyframes import frame_features, verification_params
from mrslam.metrics import rotation_angle_deg
from mrslam.sim.viewpoint import load_pairs, render_viewpoint_pairs
from place_recognition.verification import LocalMap, verify

ANGLES = [0.0, 10.0, 20.0, 30.0, 40.0]


def local_map_of(seq, cfg, a, neighbours: list[int]) -> tuple[LocalMap, int]:
    """The candidate ``a``'s local map from its neighbour frames, each placed by our own stereo verification
    (both ways, agreeing: bench_real_revisits.placed; a neighbour that does not verify is left out); (the map,
    the neighbours used)."""
    from bench_real_revisits import placed

    views = []
    for n in neighbours:
        fn = frame_features(seq, n, cfg)
        got = placed(a, fn, seq.calib.K, verification_params(cfg))
        if got is not None:
            views.append((fn, *got))
    return LocalMap.of(views), len(views)


def pair_error(seq, cfg, i: int, j: int, local_map: LocalMap | None = None):
    gt = seq.groundtruth(np.array([i, j]))
    G = np.linalg.inv(gt.poses[0]) @ gt.poses[1]
    r = verify(frame_features(seq, i, cfg), frame_features(seq, j, cfg), seq.calib.K, verification_params(cfg),
               local_map=local_map)
    E = np.linalg.inv(G) @ r.T_ab
    return r, float(np.linalg.norm(E[:3, 3])), rotation_angle_deg(E[:3, :3]), rotation_angle_deg(G[:3, :3]), \
        float(np.linalg.norm(G[:3, 3]))


def table(rows: dict[float, list]) -> dict:
    """Print and return the per-angle figures of one run."""
    print("viewpoint  pairs  accepted  within 5cm+1.5deg  wrong  median err (accepted)   max err (accepted)   "
          "gt distance  within 3 sigma (t)  err/sigma median  sigma median")
    summary = {}
    for a, rs in rows.items():
        acc = [r for r in rs if r["accepted"]]
        good = [r for r in acc if r["err_t_m"] < 0.05 and r["err_r_deg"] < 1.5]
        wrong = [r for r in acc if r["err_t_m"] > 0.3 or r["err_r_deg"] > 3.0]
        et = [r["err_t_m"] for r in acc]
        er = [r["err_r_deg"] for r in acc]
        med = f"{np.median(et) * 100:5.1f} cm {np.median(er):4.2f} deg" if acc else "-"
        mx = f"{np.max(et) * 100:5.1f} cm {np.max(er):4.2f} deg" if acc else "-"
        dist = np.median([r["gt_dist_m"] for r in rs])
        z = np.array([r["err_t_m"] / r["sigma_m"] for r in acc])
        z3 = int((z <= 3).sum())
        zm = f"{np.median(z):.2f}" if len(z) else "-"
        sm = f"{100 * np.median([r['sigma_m'] for r in acc]):.1f} cm" if acc else "-"
        print(f"{a:6.0f} deg  {len(rs):5d}  {len(acc):8d}  {len(good):17d}  {len(wrong):5d}  {med:>22}  {mx:>20}  "
              f"{dist:8.2f} m  {z3:17d}  {zm:>16}  {sm:>12}")
        summary[f"{a:.0f}"] = {"pairs": len(rs), "accepted": len(acc), "within_5cm_1.5deg": len(good),
                               "wrong": len(wrong), "within_3_sigma_t": z3, "rows": rs}
    t = [r["time_s"] for rs in rows.values() for r in rs]
    print(f"verification median {1e3 * np.median(t):.1f} ms")
    return summary


def time_ratio(base: Path, args, angles, offsets, cfg, repeat: int = 2) -> dict:
    """Every rendered pair's verification under ``cfg`` against ``cfg`` with ``args.time_against``, interleaved
    (the features computed once, outside the timing); printed."""
    import time

    other = verification_params(load_config(None, args.set + args.time_against))
    params = verification_params(cfg)
    jobs = []
    for seed in (int(s) for s in args.seeds.split(",")):
        out = base / f"viewpoint_seed{seed}_p{args.pairs}_a{'_'.join(f'{a:g}' for a in angles)}_n{args.neighbours}"
        seq = EurocSequence.open(out)
        jobs += [(frame_features(seq, p["frames"][0], cfg), frame_features(seq, p["frames"][1], cfg), seq.calib.K)
                 for p in load_pairs(out)]
    ts = {"this": 0.0, "against": 0.0}
    for _ in range(repeat):
        for a, b, K in jobs:
            for name, p in (("against", other), ("this", params)):
                t0 = time.perf_counter()
                verify(a, b, K, p)
                ts[name] += time.perf_counter() - t0
    ratio = ts["this"] / ts["against"]
    print(f"verification time, {len(jobs)} pairs x {repeat}: {1e3 * ts['this']:.0f} ms against "
          f"{1e3 * ts['against']:.0f} ms with {' '.join(args.time_against)} (ratio {ratio:.2f})")
    return {"this_ms": 1e3 * ts["this"], "against_ms": 1e3 * ts["against"], "ratio": ratio,
            "against": args.time_against, "verifications": len(jobs) * repeat}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--pairs", type=int, default=12, help="pairs per angle and seed (2 seeds: 24 per angle)")
    ap.add_argument("--seeds", default="1,2")
    ap.add_argument("--angles", default=",".join(f"{a:g}" for a in ANGLES))
    ap.add_argument("--neighbours", default="-0.5,0.5", help="the candidate's neighbour views, m along the street")
    ap.add_argument("--out", help="keep the rendered ASL folders here (and reuse them)")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    ap.add_argument("--tag", default="", help="appended to the output's name (benchmarks/out/viewpoint_TAG.json)")
    ap.add_argument("--time-against", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="also time every pair's verification (no local map) under the configuration against it "
                         "with these overrides, interleaved (issue 36, deliver 3: the relative gate against none)")
    args = ap.parse_args()
    data = os.environ.get("MRSLAM_DATA", str(ROOT.parent / "shared" / "data"))
    cam_dir = Path(data) / "euroc" / "V1_01_micro"
    cfg = load_config(None, args.set)
    tmp = tempfile.TemporaryDirectory()
    base = Path(args.out or tmp.name)
    angles = [float(a) for a in args.angles.split(",")]
    offsets = tuple(float(x) for x in args.neighbours.split(",")) if args.neighbours else ()
    runs = {"before": {a: [] for a in angles}, "after": {a: [] for a in angles}}
    for seed in (int(s) for s in args.seeds.split(",")):
        out = base / f"viewpoint_seed{seed}_p{args.pairs}_a{'_'.join(f'{a:g}' for a in angles)}_n{args.neighbours}"
        if not (out / "pairs.json").is_file():
            render_viewpoint_pairs(out, cam_dir, angles, seed=seed, pairs_per_angle=args.pairs, neighbours=offsets)
        seq = EurocSequence.open(out)
        for p in load_pairs(out):
            i, j = p["frames"]
            lm, used = local_map_of(seq, cfg, frame_features(seq, i, cfg), p.get("neighbours", []))
            for name, m in (("before", None), ("after", lm)):
                r, et, er, ga, gd = pair_error(seq, cfg, i, j, m)
                cov = np.linalg.inv(r.information) if r.accepted else np.full((6, 6), np.nan)
                st, sr = float(np.sqrt(np.trace(cov[3:6, 3:6]))), float(np.degrees(np.sqrt(np.trace(cov[:3, :3]))))
                runs[name][p["angle_deg"]].append({"accepted": r.accepted, "reason": r.reason, "inliers": r.inliers,
                                                   "err_t_m": et, "err_r_deg": er, "gt_angle_deg": ga,
                                                   "gt_dist_m": gd, "sigma_m": st, "sigma_deg": sr,
                                                   "t_est_m": float(np.linalg.norm(r.T_ab[:3, 3])), "seed": seed,
                                                   "time_s": r.time_s, "neighbours_used": used,
                                                   "checks": r.checks})
    timing = time_ratio(base, args, angles, offsets, cfg) if args.time_against else None
    summary = {}
    for name, rows in runs.items():
        print(f"{name} ({'with' if name == 'after' else 'without'} the candidate's local map):")
        summary[name] = table(rows)
    # the real frames: the widest-baseline pairs the 95 EuRoC micro frames offer
    seq = EurocSequence.open(cam_dir)
    gt = seq.groundtruth()
    P = gt.poses
    rel = [(rotation_angle_deg((np.linalg.inv(P[i]) @ P[j])[:3, :3]), float(np.linalg.norm(P[j][:3, 3] - P[i][:3, 3])),
            i, j) for i in range(len(P)) for j in range(i + 1, len(P))]
    real = {}
    for name, (ga, gd, i, j) in (("widest rotation", max(rel)), ("widest translation", max(rel, key=lambda x: x[1]))):
        r, et, er, _, _ = pair_error(seq, cfg, i, j)
        print(f"real EuRoC micro, {name}: frames {i}/{j} ({ga:.2f} deg, {gd * 100:.2f} cm apart): "
              f"{'accepted' if r.accepted else r.reason}, {r.inliers} inliers, error {et * 100:.2f} cm {er:.3f} deg")
        real[name] = {"frames": [i, j], "gt_angle_deg": ga, "gt_dist_m": gd, "accepted": r.accepted,
                      "err_t_m": et, "err_r_deg": er}
    save("viewpoint" + (f"_{args.tag}" if args.tag else ""),
         {"config_overrides": args.set, "angles": summary, "real_euroc_micro": real, "time_against": timing})
    tmp.cleanup()


if __name__ == "__main__":
    main()
