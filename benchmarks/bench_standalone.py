"""A fleet without a runner (issue 16): N ``mrslam robot`` processes over the protocol's trial parts, ``--fast``.

Each robot is its own process with its own endpoint (loopback ports here), connecting to the lower ids; they
find each other, map, add-query as they go and each aligns the fleet itself. Then, in the same run, the
centralized scheme is replayed on the maps the robots wrote (the reference of relative recall), and the
robots' own alignments are compared with each other and with ground truth. Prints: wall time, bytes per
add-query by message type, closures, relative recall against centralized, the merged keyframes' ATE as each
robot aligned them, how far the robots' alignments disagree, and the alignment latency.

    python benchmarks/bench_standalone.py --kitti ROOT --sequence 00 --vocabulary V [--robots 10] [--trial 0]
        [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _common import save

from mrslam.config import Config
from mrslam.eval.matches import matches_of, relative_recall
from mrslam.fleet.launcher import RunOptions, choose_parts
from mrslam.io import KittiSequence
from mrslam.net.transport import free_port, write_auth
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
    secret = out / "secret"
    write_auth(secret)
    ports = [free_port() for _ in parts]
    kill = tuple(int(x) if i == 0 else float(x) for i, x in enumerate(args.kill.split("@"))) if args.kill else None
    late = tuple(int(x) if i == 0 else float(x) for i, x in enumerate(args.late.split("@"))) if args.late else None
    t0 = time.perf_counter()
    procs: dict[int, subprocess.Popen] = {}
    order = [r for r in range(len(parts)) if not late or r != late[0]] + ([late[0]] if late else [])
    killed = False
    for r in order:
        a, b = parts[r]
        if late and r == late[0]:
            while time.perf_counter() - t0 < late[1]:
                time.sleep(0.2)
        cmd = [sys.executable, "-m", "mrslam", "robot", "--id", str(r), "--robots", str(len(parts)), "--kitti",
               args.kitti, "--sequence", args.sequence, "--frames", f"{a}:{b}", "--vocabulary", args.vocabulary,
               "--fleet", "bench", "--secret", str(secret), "--listen", f"127.0.0.1:{ports[r]}", "--fast",
               "--linger", str(args.linger), "--out", str(out / f"r{r}"), "--replicas", str(args.replicas),
               "--startup-timeout", "10" if late else "60", *[x for kv in args.set for x in ("--set", kv)]]
        up = order[: order.index(r)]
        if up:
            cmd += ["--connect", ",".join(f"127.0.0.1:{ports[x]}" for x in up)]
        procs[r] = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    while kill and not killed:
        if time.perf_counter() - t0 >= kill[1]:
            procs[kill[0]].kill()
            killed = True
        time.sleep(0.1)
    logs = {r: p.communicate()[0] for r, p in procs.items()}
    wall = time.perf_counter() - t0
    dead = {kill[0]} if kill else set()
    bad = [r for r, p in procs.items() if p.returncode != 0 and r not in dead]
    if bad:
        raise SystemExit(f"robots {bad} failed:\n" + "\n".join(logs[r] for r in bad))
    alive = [r for r in range(len(parts)) if r not in dead]
    reps = [json.loads((out / f"r{r}" / "report.json").read_text()) for r in alive]
    queries = [json.loads(x) for r in alive for x in (out / f"r{r}" / "queries.jsonl").read_text().splitlines()]
    maps = {r: list(MapStore(out / f"r{r}" / f"robot_{r}" / "map")) for r in range(len(parts))}
    kf_time = {(r, k.index): float(k.t) for r, ks in maps.items() for k in ks}
    t_first = {r: float(seq.times_all[parts[r][0]]) for r in maps}
    _fleet, ref, _t = replay(maps, t_first, "centralized", cfg, seq.calib.K, seq.calib.fx * seq.calib.baseline)
    # the reference: centralized on every map the robots wrote (a killed robot's, as far as it got), and the
    # survivors' queries only (a dead robot's own queries are gone with it)
    ref = [q for q in ref if q["robot"] not in dead]
    recall = relative_recall(matches_of(queries, kf_time), matches_of(ref, kf_time), cfg.revisits.match_window_s)
    nq = len(queries)
    by_type = {t: sum(q["bytes"].get(t, 0) for q in queries) / max(1, nq) for t in reps[0]["bytes_per_add_query"]
               if t != "total"}
    merged = [np.loadtxt(out / f"r{r}" / "merged.kitti.txt").reshape(-1, 12) for r in alive]
    frames = [(out / f"r{r}" / "merged.frames.txt").read_text().split("\n") for r in alive]
    same = [i for i in range(len(alive)) if frames[i] == frames[0]]
    spread = max(np.abs(merged[i][:, [3, 7, 11]] - merged[0][:, [3, 7, 11]]).max() for i in same) if merged[0].size \
        else float("nan")
    lat = [x for rep in reps for a in rep["alignments"] for x in a["latency_s"]]
    res = {"robots": len(parts), "parts": parts, "set": args.set, "replicas": args.replicas, "kill": args.kill, "late": args.late,
           "handoff": [rep["handoff"] for rep in reps], "wall_s": wall, "add_queries": nq,
           "bytes_per_add_query": {**by_type, "total": sum(by_type.values())},
           "relative_recall_vs_centralized": recall, "reference_matches": len(matches_of(ref, kf_time)),
           "closures_accepted": [rep["closures"]["accepted"] for rep in reps],
           "aligned_robots": reps[0]["aligned_robots"],
           "ate_merged_keyframes": [rep["ate_merged_keyframes"] for rep in reps],
           "robots_agreeing_on_the_aligned_set": len(same), "alignment_spread_m": spread,
           "alignment_latency_s_median": float(np.median(lat)) if lat else None}
    ho = res["handoff"]
    print(f"replicas {args.replicas}, kill {args.kill}, late {args.late}; hand-off postings sent "
          f"{sum(h['postings_sent'] for h in ho)} ({sum(h['bytes_sent'] for h in ho) / 1e3:.0f} kB)")
    print(f"{len(parts)} standalone robots, {nq} add-queries in {wall:.1f} s; "
          f"{res['bytes_per_add_query']['total'] / 1e3:.1f} kB per add-query; relative recall vs centralized "
          f"{recall:.3f} ({res['reference_matches']} reference matches)")
    print(f"closures accepted per robot {res['closures_accepted']}; aligned {res['aligned_robots']}; merged "
          f"keyframes ATE (robot 0's alignment) {reps[0]['ate_merged_keyframes']}; {len(same)}/{len(parts)} robots "
          f"align the same set, positions within {spread:.3f} m of the first survivor's; alignment latency median "
          f"{res['alignment_latency_s_median']}")
    save("standalone" + (f"_{args.tag}" if args.tag else ""), res)
    tmp.cleanup()


if __name__ == "__main__":
    main()
