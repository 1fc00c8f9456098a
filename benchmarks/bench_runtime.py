"""The runtime's figures on synthetic KITTI: n robot processes over zenoh, dii against query_all and
centralized on the same maps and keyframes, in one run.

    python benchmarks/bench_runtime.py --kitti ROOT [--sequence 00] [--robots 10] [--parts 20] [--trial 0]

ROOT is a synthetic KITTI-format root along the real ground truth, e.g. made with
``mrslam simulate --trajectory ../shared/data/kitti/poses/00.txt --out ROOT``. Prints bytes per add-query
by message type and scheme, the query_all / dii ratio, relative recall against centralized (all verified
matches, and only the ones right by ground truth), ATE aligned vs odometry only, and fleet frames/s
(VO and queries together, the dii pass).
"""

from __future__ import annotations

import argparse
import shutil

from _common import OUT, save

from mrslam.config import load_config
from mrslam.fleet import RunOptions, run_fleet


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--kitti", required=True)
    ap.add_argument("--sequence", default="00")
    ap.add_argument("--robots", type=int, default=10)
    ap.add_argument("--parts", type=int, default=20)
    ap.add_argument("--trial", type=int, default=0)
    ap.add_argument("--compare", default="query_all,centralized")
    ap.add_argument("--out", default=str(OUT / "runtime"))
    a = ap.parse_args()
    shutil.rmtree(a.out, ignore_errors=True)  # a fresh run: VO is part of the measured time
    rep = run_fleet(RunOptions(root=a.kitti, sequence=a.sequence, out=a.out, robots=a.robots, parts=a.parts,
                               trial=a.trial, compare=a.compare.split(",")), load_config(None, []))
    print(f"\nsynthetic KITTI {a.sequence}, {a.parts} parts, n = {a.robots}, trial {a.trial}: parts {rep['parts']}")
    for s, v in rep["schemes"].items():
        b = v["bytes_per_query"]
        print(f"  {s:<14} {b['total'] / 1e3:7.1f} kB/add-query  (partial query {b['partial_query'] / 1e3:.1f}, "
              f"partial response {b['partial_response'] / 1e3:.2f}, full query {b['verification_query'] / 1e3:.1f}, "
              f"verification response {b['verification_response'] / 1e3:.2f} kB); {v['verified_matches']} verified "
              f"matches ({v['closures'].get('verified_correct', '?')} right by ground truth); {v['wall_s']:.0f} s")
    for k, v in rep["bytes_ratios"].items():
        print(f"  {k}: {v:.2f}")
    if "relative_recall" in rep:
        print(f"  relative recall of {rep['scheme']} vs centralized: {rep['relative_recall']:.3f} "
              f"({rep['reference_matches']} reference matches); on the right ones: "
              f"{rep.get('relative_recall_correct', float('nan')):.3f} ({rep.get('reference_matches_correct')})")
    acc = rep.get("accuracy", {})
    if "ate_keyframes_aligned_m" in acc:
        print(f"  ATE keyframes: aligned {acc['ate_keyframes_aligned_m']:.2f} m vs odometry only "
              f"{acc['ate_keyframes_odometry_only_m']:.2f} m; robots aligned {acc['robots_aligned']}")
    c = rep["closures"]
    print(f"  closures: {c['accepted']} accepted of {c['verified']} verified, {c.get('accepted_wrong')} wrong accepted")
    print(f"  fleet: {rep['frames']} frames in {rep['wall_s']:.1f} s = {rep['fleet_fps']:.1f} frames/s "
          f"(KITTI's camera rate is 10 frames/s)")
    t = rep["timings"]
    print("  per add-query (mean ms): " + ", ".join(f"{k} {v['mean_ms']:.1f}" for k, v in t.items() if v["mean_ms"]))
    save("runtime", {"report": rep})


if __name__ == "__main__":
    main()
