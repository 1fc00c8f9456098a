"""Back end on real trajectories: KITTI 00 ground truth cut into 10 robots.

Odometry: ground-truth relative motion plus noise (1% of the step in
translation, 0.1 deg in rotation, per frame). Closures: one per ground-truth
revisiting frame (nearest earlier frame within 3 m, same heading), with noise
5 cm / 0.5 deg, plus 20% random outliers (random pose between random
keyframes of different robots). Reports ATE RMSE of the merged trajectory
(SE(3)-aligned) for odometry only, the outlier-free solution and the solution
with outliers; rejected outliers; batch time; one iSAM2 update with a new
closure. Targets (issue 7): ATE with outliers <= 1.5x outlier-free, all
outliers rejected, batch < 2 s, iSAM2 update < 50 ms.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np
from _common import ROOT, save

from backend.align import ate_rmse
from backend.graph import Closure
from backend.incremental import IncrementalPoseGraph
from mrslam.io import read_kitti
from mrslam.sim.posegraph import build, make_problem


def merged_ate(res, chains, robots_aligned) -> float:
    est, gt = [], []
    for r, (_p, g, _odo) in enumerate(chains):
        if r in robots_aligned:
            est.append(res.poses[r][1][:, :3, 3])
            gt.append(g[:, :3, 3])
    return ate_rmse(np.concatenate(est), np.concatenate(gt))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--poses", default=os.environ.get("MRSLAM_DATA", str(ROOT.parent / "shared" / "data"))
                    + "/kitti/poses/00.txt")
    ap.add_argument("--robots", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    poses = read_kitti(Path(args.poses)).poses
    chains, closures, outliers = make_problem(poses, args.robots, args.seed, 0.2)
    print(f"{len(poses)} poses, {args.robots} robots, {len(closures)} closures + {len(outliers)} outliers")

    # odometry only: every robot in its own frame from the origin (what the fleet has without closures);
    # and an oracle: every robot's odometry anchored at its true first pose (knowledge no robot has)
    odo_ate = ate_rmse(np.concatenate([odo[:, :3, 3] for _p, _g, odo in chains]), poses[:, :3, 3])
    oracle_ate = ate_rmse(np.concatenate([(g[0] @ odo)[:, :3, 3] for _p, g, odo in chains]), poses[:, :3, 3])

    clean = build(chains, [Closure(c.robot_a, c.kf_a, c.robot_b, c.kf_b, c.T_ab) for c in closures])
    res_clean = clean.optimize("gnc")
    aligned = {r for r in range(args.robots) if res_clean.aligned(r)}
    dirty = build(chains, [Closure(c.robot_a, c.kf_a, c.robot_b, c.kf_b, c.T_ab)
                           for c in closures + outliers])
    t0 = time.perf_counter()
    res = dirty.optimize("gnc")
    batch_s = time.perf_counter() - t0
    out_ids = set(range(len(closures), len(closures) + len(outliers)))
    gnc_only = build(chains, [Closure(c.robot_a, c.kf_a, c.robot_b, c.kf_b, c.T_ab)
                              for c in closures + outliers], min_support=1)
    t0 = time.perf_counter()
    res_gnc = gnc_only.optimize("gnc", pcm=False)
    gnc_s = time.perf_counter() - t0
    rej_gnc = {c.id for c in res_gnc.closures if c.status != "accepted"}
    rejected = {c.id for c in res.closures if c.status != "accepted"}
    ate_clean = merged_ate(res_clean, chains, aligned)
    ate_dirty = merged_ate(res, chains, aligned)
    aligned_dirty = {r for r in range(args.robots) if res.aligned(r)}

    # iSAM2: the whole clean graph incrementally, then time one more closure
    inc = IncrementalPoseGraph(odom_sigma_t=0.02, odom_sigma_r_deg=0.1, closure_sigma_t=0.05,
                               closure_sigma_r_deg=0.5)
    for r, (p, _g, odo) in enumerate(chains):
        inc.add_chain(r, np.arange(p.start, p.stop), odo)
    for c in closures[:-30]:
        inc.add_closure(Closure(c.robot_a, c.kf_a, c.robot_b, c.kf_b, c.T_ab))
    upd = []
    for c in closures[-30:]:  # the last 30 closures, one update each (relinearisation every 10th)
        t0 = time.perf_counter()
        inc.add_closure(Closure(c.robot_a, c.kf_a, c.robot_b, c.kf_b, c.T_ab))
        upd.append((time.perf_counter() - t0) * 1e3)
    isam_ms, isam_max_ms = float(np.median(upd)), float(np.max(upd))
    inc_W = inc.T_world_odom()
    isam_vs_batch = max(float(np.linalg.norm(inc_W[k][:3, 3] - res_clean.T_world_odom[k][:3, 3]))
                        for k in inc_W)

    res_d = {
        "poses": len(poses), "robots": args.robots, "closures": len(closures), "outliers": len(outliers),
        "robots_aligned_clean": sorted(aligned), "robots_aligned_with_outliers": sorted(aligned_dirty),
        "outliers_rejected": len(out_ids & rejected), "inliers_rejected": len(rejected - out_ids),
        "ate_odometry_only_m": odo_ate, "ate_odometry_anchored_at_true_starts_m": oracle_ate,
        "ate_outlier_free_m": ate_clean, "ate_with_outliers_m": ate_dirty, "ate_ratio": ate_dirty / ate_clean,
        "batch_s": batch_s, "isam2_update_ms": isam_ms, "isam2_update_max_ms": isam_max_ms,
        "isam2_vs_batch_alignment_m": isam_vs_batch,
        "rejected_by": res.summary()["rejected_by"],
        "gnc_only": {"outliers_rejected": len(out_ids & rej_gnc), "inliers_rejected": len(rej_gnc - out_ids),
                     "ate_m": merged_ate(res_gnc, chains, aligned), "time_s": gnc_s},
    }
    print(f"robots aligned: {sorted(aligned_dirty)} (outlier-free: {sorted(aligned)})")
    print(f"outliers rejected {res_d['outliers_rejected']}/{len(outliers)}, inliers rejected "
          f"{res_d['inliers_rejected']}/{len(closures)}  {res_d['rejected_by']}")
    print(f"ATE RMSE merged: odometry only {odo_ate:.1f} m (oracle: anchored at true starts {oracle_ate:.2f} m), "
          f"outlier-free {ate_clean:.3f} m, with outliers "
          f"{ate_dirty:.3f} m (ratio {res_d['ate_ratio']:.3f}, target <= 1.5)")
    g = res_d["gnc_only"]
    print(f"GNC alone (no PCM): outliers rejected {g['outliers_rejected']}/{len(outliers)}, inliers rejected "
          f"{g['inliers_rejected']}, ATE {g['ate_m']:.3f} m, {g['time_s']:.2f} s")
    print(f"batch optimisation {batch_s:.2f} s (target < 2 s); one iSAM2 update with a new closure: median "
          f"{isam_ms:.1f} ms, max {isam_max_ms:.1f} ms (relinearising; target < 50 ms)")
    print(f"iSAM2 alignment vs batch: max |t_world_odom difference| {isam_vs_batch:.3f} m")
    save("backend_kitti00", res_d)


if __name__ == "__main__":
    main()
