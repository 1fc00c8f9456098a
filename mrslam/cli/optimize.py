"""``mrslam optimize``: a multi-robot g2o pose graph through the GTSAM back end."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def add(sub, common) -> None:
    op = sub.add_parser("optimize", parents=[common], help="optimise a multi-robot g2o pose graph")
    op.add_argument("graph", metavar="GRAPH.g2o", help="VERTEX_SE3:QUAT / EDGE_SE3:QUAT, gtsam.Symbol keys")
    op.add_argument("--out", required=True, help="output folder")
    op.add_argument("--robust", choices=["gnc", "huber", "cauchy", "none"], help="default: backend.robust (gnc)")
    op.add_argument("--no-pcm", action="store_true", help="skip the pairwise consistency check")
    op.add_argument("--min-support", type=int, default=2,
                    help="consistent closures needed to link two chains (default 2)")
    op.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from backend.g2o import graph_from_g2o, write_g2o
    from backend.keys import robot_char
    from mrslam.config import load_config
    from mrslam.io import Trajectory, write_kitti, write_tum
    from mrslam.io.atomic import write_json_atomic

    cfg = load_config(args.config, args.set)
    b = cfg.backend
    g, counts = graph_from_g2o(args.graph, odom_sigma_t=b.odometry_sigma_t, odom_sigma_r_deg=b.odometry_sigma_r_deg,
                               min_support=args.min_support)
    res = g.optimize(robust=args.robust or b.robust, pcm=b.pcm and not args.no_pcm)
    out = Path(args.out)
    accepted = {c.id for c in res.closures if c.status == "accepted"}
    write_g2o(out / "optimized.g2o", g, res.poses, accepted)
    merged = []
    for r, (frames, P) in sorted(res.poses.items()):
        t = Trajectory(P, frames.astype(np.float64))
        write_kitti(out / f"robot_{robot_char(r)}.kitti.txt", t)
        write_tum(out / f"robot_{robot_char(r)}.tum.txt", t)
        if res.aligned(r):
            merged.append(t)
    if merged:
        write_kitti(out / "merged.kitti.txt", Trajectory(np.concatenate([t.poses for t in merged])))
    summary = {**counts, **res.summary(), "robust": args.robust or b.robust,
               "robots": {robot_char(r): {"keyframes": int(len(f)), "aligned": res.aligned(r)}
                          for r, (f, _P) in sorted(res.poses.items())},
               "closure_reports": [c.__dict__ for c in res.closures]}
    write_json_atomic(out / "summary.json", summary)
    print(f"{args.graph}: {counts['vertices']} keyframes of {len(res.poses)} robots, "
          f"{summary['closures']} closures: {summary['accepted']} kept, {summary['rejected']} rejected "
          f"{summary['rejected_by']}; {len(res.components)} component(s); error {res.initial_error:.4g} -> "
          f"{res.final_error:.4g} in {res.time_s:.2f} s; wrote {out}")
    return 0
