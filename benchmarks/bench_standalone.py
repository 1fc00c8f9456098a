"""A fleet without a runner (issue 16): N ``mrslam robot`` processes over the protocol's trial parts, ``--fast``.

Each robot is its own process (mrslam.fleet.local, as `mrslam run --live`), with its own loopback endpoint; they
find each other, map, add-query as they go and each aligns the fleet itself. Then, in the same run, the
centralized scheme is replayed on the maps the robots wrote (the reference of relative recall), and the
robots' own alignments are compared with each other and with ground truth. Prints: wall time, bytes per
add-query by message type, closures, relative recall against centralized, the merged keyframes' ATE as each
robot aligned them, how far the robots' alignments disagree, and the alignment latency.

    python benchmarks/bench_standalone.py --kitti ROOT --sequence 00 --vocabulary V [--robots 10] [--trial 0]
        [--replicas R] [--kill R@S] [--late R@S] [--set net.drop_rate=0.1 ...] [--alignment online|batch] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np
from _common import save

from mrslam.config import Config
from mrslam.eval.matches import matches_of, relative_recall
from mrslam.fleet.launcher import RunOptions, choose_parts
from mrslam.fleet.local import LocalFleet, run_local_fleet
from mrslam.io import KittiSequence
from mrslam.query import FULL
from mrslam.replay import replay
from mrslam.vo.keyframe import MapStore


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--kitti", required=True)
    ap.add_argument("--sequence", default="00")
    ap.add_argument("--vocabulary", required=True)
    ap.add_argument("--robots", type=int, default=10)
    ap.add_argument("--trial", type=int, default=0)
    ap.add_argument("--linger", type=float, default=15.0)
    ap.add_argument("--replicas", type=int, default=1)
    ap.add_argument("--kill", metavar="R@S", help="SIGKILL robot R S seconds after the start")
    ap.add_argument("--late", metavar="R@S", help="start robot R S seconds after the others (a late join)")
    ap.add_argument("--tag", default="", help="appended to the output's name")
    ap.add_argument("--alignment", choices=("online", "batch"), default="online")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="configuration for every robot, e.g. net.drop_rate=0.1 net.delay_ms=50 (injected faults)")
    ap.add_argument("--out")
    args = ap.parse_args()
    cfg = Config()
    seq = KittiSequence.open(args.kitti, args.sequence)
    parts = choose_parts(seq, cfg, RunOptions(root=args.kitti, sequence=args.sequence, out="", robots=args.robots,
                                              parts=cfg.run.parts, trial=args.trial, seed=cfg.run.seed))
    tmp = tempfile.TemporaryDirectory()
    out = Path(args.out or tmp.name)
    out.mkdir(parents=True, exist_ok=True)
    kill = tuple(int(x) if i == 0 else float(x) for i, x in enumerate(args.kill.split("@"))) if args.kill else None
    late = tuple(int(x) if i == 0 else float(x) for i, x in enumerate(args.late.split("@"))) if args.late else None
    fl = run_local_fleet(LocalFleet(args.kitti, args.sequence, parts, args.vocabulary, str(out), fleet="bench",
                                    linger_s=args.linger, replicas=args.replicas, sets=args.set, late=late,
                                    kill=kill, alignment=args.alignment), log=lambda *_: None)
    wall, dead = fl["wall_s"], set(fl["killed"])
    alive = [r for r in range(len(parts)) if r not in dead]
    reps = [json.loads((out / f"robot_{r}" / "report.json").read_text()) for r in alive]
    queries = [json.loads(x) for r in alive for x in (out / f"robot_{r}" / "queries.jsonl").read_text().splitlines()]
    maps = {r: list(MapStore(out / f"robot_{r}" / f"robot_{r}" / "map")) for r in range(len(parts))}
    kf_time = {(r, k.index): float(k.t) for r, ks in maps.items() for k in ks}
    t_first = {r: float(seq.times_all[parts[r][0]]) for r in maps}
    _fleet, ref, _t = replay(maps, t_first, "centralized", cfg, seq.calib.K, seq.calib.fx * seq.calib.baseline,
                             payload=FULL)  # the reference: the paper's full payload
    # the reference: centralized on every map the robots wrote (a killed robot's, as far as it got), and the
    # survivors' queries only (a dead robot's own queries are gone with it)
    ref = [q for q in ref if q["robot"] not in dead]
    recall = relative_recall(matches_of(queries, kf_time), matches_of(ref, kf_time), cfg.revisits.match_window_s)
    nq = len(queries)
    by_type = {t: sum(q["bytes"].get(t, 0) for q in queries) / max(1, nq) for t in reps[0]["bytes_per_add_query"]
               if t != "total"}
    from mrslam.io.rundir import read_run_dir

    # each survivor's aligned keyframes (keyframes.csv: robot, keyframe -> position in its world)
    kfs = [{(k["robot"], k["keyframe"]): np.array([float(k[f"T{i}3"]) for i in range(3)])
            for k in read_run_dir(out / f"robot_{r}").keyframes if k["aligned"] == "1"} for r in alive]
    same = [i for i in range(len(alive)) if kfs[i].keys() == kfs[0].keys()]
    # every survivor against the first on the keyframes both aligned (one that left earlier has fewer)
    common = [max((np.abs(p - kfs[0][k]).max() for k, p in kfs[i].items() if k in kfs[0]), default=0.0)
              for i in range(len(alive))]
    spread = max(max(np.abs(kfs[i][k] - kfs[0][k]).max() for k in kfs[0]) for i in same) if kfs[0] \
        else float("nan")
    lat = [x for rep in reps for a in rep["alignments"] for x in a["latency_s"]]
    res = {"robots": len(parts), "parts": parts, "set": args.set, "alignment": args.alignment,
           "replicas": args.replicas, "kill": args.kill, "late": args.late,
           "handoff": [rep["handoff"] for rep in reps], "wall_s": wall, "add_queries": nq,
           "bytes_per_add_query": {**by_type, "total": sum(by_type.values())},
           "relative_recall_vs_centralized": recall, "reference_matches": len(matches_of(ref, kf_time)),
           "closures_accepted": [rep["closures"]["accepted"] for rep in reps],
           "aligned_robots": reps[0]["aligned_robots"],
           "ate_merged_keyframes": [rep["ate_merged_keyframes"] for rep in reps],
           "robots_agreeing_on_the_aligned_set": len(same), "alignment_spread_m": spread,
           "alignment_spread_common_keyframes_m": float(max(common)) if common else None,
           "alignment_latency_s_median": float(np.median(lat)) if lat else None}
    ho = res["handoff"]
    print(f"replicas {args.replicas}, kill {args.kill}, late {args.late}; hand-off postings sent "
          f"{sum(h['postings_sent'] for h in ho)} ({sum(h['bytes_sent'] for h in ho) / 1e3:.0f} kB)")
    print(f"{len(parts)} standalone robots, {nq} add-queries in {wall:.1f} s; "
          f"{res['bytes_per_add_query']['total'] / 1e3:.1f} kB per add-query; relative recall vs centralized "
          f"{recall:.3f} ({res['reference_matches']} reference matches)")
    print(f"closures accepted per robot {res['closures_accepted']}; aligned {res['aligned_robots']}; merged "
          f"keyframes ATE (robot 0's alignment) {reps[0]['ate_merged_keyframes']}; {len(same)}/{len(parts)} robots "
          f"align the same set, positions within {spread:.3f} m of the first survivor's (every survivor, on the "
          f"keyframes both aligned: {max(common) if common else float('nan'):.3f} m); alignment latency median "
          f"{res['alignment_latency_s_median']}")
    save("standalone" + (f"_{args.tag}" if args.tag else ""), res)
    tmp.cleanup()


if __name__ == "__main__":
    main()
