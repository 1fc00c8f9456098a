"""Synthetic world figures (issue 3) on a KITTI ground-truth trajectory.

* speed: stereo frames per second of one worker process on one core
  (LP_NUM_THREADS=1: Mesa's llvmpipe on one thread), render + PNG encoding;
* texture: ORB (2000 requested) keypoints per image and their spread over an
  8x4 grid, on frames sampled along the whole trajectory;
* geometry: median Sampson error of ORB matches t / t+5 under the true poses,
  and stereo depth of ORB left-right matches against the rendered depth;
* revisits: frame 5 against its revisit among 4440-4470 and against frame 2000.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("LP_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402
from _common import ROOT, save  # noqa: E402

from mrslam.io import read_kitti  # noqa: E402
from mrslam.sim.checks import orb_spread, revisit_inliers, sampson_errors, stereo_depth_ratio  # noqa: E402
from mrslam.sim.render import StereoRenderer  # noqa: E402
from mrslam.sim.simulate import KITTI00  # noqa: E402
from mrslam.sim.world import build_world  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    data = os.environ.get("MRSLAM_DATA", str(ROOT.parent / "shared" / "data"))
    ap.add_argument("--poses", default=f"{data}/kitti/poses/00.txt")
    ap.add_argument("--samples", type=int, default=120)
    args = ap.parse_args()
    poses = read_kitti(args.poses).poses
    t0 = time.perf_counter()
    world = build_world(poses, 0)
    r = StereoRenderer(world, KITTI00, seed=0)
    setup = time.perf_counter() - t0
    # speed: one process, one llvmpipe thread, render + PNG encode of both images
    idx = np.linspace(0, len(poses) - 1, 60).astype(int)
    t0 = time.perf_counter()
    for i in idx:
        left, right, _ = r.render_stereo(poses[i], frame=int(i))
        cv2.imencode(".png", left, [cv2.IMWRITE_PNG_COMPRESSION, 1])
        cv2.imencode(".png", right, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    fps = len(idx) / (time.perf_counter() - t0)
    # texture
    sample = np.linspace(0, len(poses) - 6, args.samples).astype(int)
    counts, spread, sampson, depth = [], [], [], []
    for k, i in enumerate(sample):
        left, right, z = r.render_stereo(poses[i], depth=(k % 4 == 0), frame=int(i))
        n, c = orb_spread(left)
        counts.append(n)
        spread.append(c)
        if k % 4 == 0:
            nxt = r.render(poses[i + 5], noise_key=(int(i) + 5, 0))[0]
            e = sampson_errors(left, nxt, poses[i], poses[i + 5], KITTI00.K)
            if len(e):
                sampson.append(float(np.median(e)))
            d = stereo_depth_ratio(left, right, z, KITTI00)
            if len(d):
                depth.append(float(np.median(d)))
    counts, spread = np.array(counts), np.array(spread)
    near = 4440 + int(np.argmin(np.linalg.norm(poses[4440:4470, :3, 3] - poses[5, :3, 3], axis=1)))
    a = r.render(poses[5], noise_key=(5, 0))[0]
    rev = revisit_inliers(a, r.render(poses[near], noise_key=(near, 0))[0])
    other = revisit_inliers(a, r.render(poses[2000], noise_key=(2000, 0))[0])
    res = {
        "setup_s": setup, "stereo_fps_one_core": fps, "kitti00_minutes_two_workers_est": len(poses) / fps / 2 / 60,
        "orb_min": int(counts.min()), "orb_median": float(np.median(counts)),
        "frac_frames_orb_ge_1500": float((counts >= 1500).mean()),
        "frac_frames_spread_ge_70pct": float((spread >= 0.7).mean()),
        "frac_frames_both": float(((counts >= 1500) & (spread >= 0.7)).mean()),
        "sampson_median_px": float(np.median(sampson)), "sampson_worst_frame_px": float(np.max(sampson)),
        "stereo_depth_ratio_median": float(np.median(depth)),
        "stereo_depth_ratio_worst_frame": float(depth[int(np.argmax(np.abs(np.array(depth) - 1)))]),
        "revisit_frame": near, "revisit_inliers_5": rev, "inliers_5_vs_2000": other,
        "world": {"buildings": world.n_buildings, "clutter": world.n_clutter, "triangles": world.n_triangles},
    }
    print(f"world: {world.n_buildings} buildings, {world.n_clutter} clutter objects, {world.n_triangles} "
          f"triangles; setup {setup:.1f} s")
    print(f"speed: {fps:.1f} stereo frames/s on one core (target >= 10); whole KITTI 00 with 2 workers "
          f"~{res['kitti00_minutes_two_workers_est']:.1f} min (target < 8)")
    print(f"texture over {len(sample)} frames: ORB min {counts.min()}, median {np.median(counts):.0f}; "
          f">=1500 on {res['frac_frames_orb_ge_1500']:.0%}, spread >=70% on {res['frac_frames_spread_ge_70pct']:.0%}"
          f", both on {res['frac_frames_both']:.0%} (target 95%)")
    print(f"geometry: Sampson median {res['sampson_median_px']:.3f} px (worst frame "
          f"{res['sampson_worst_frame_px']:.3f}; target < 0.5); stereo/rendered depth median "
          f"{res['stereo_depth_ratio_median']:.4f} (target within 1%)")
    print(f"revisits: frame 5 vs {near}: {rev} F-RANSAC inliers (target >= 150); 5 vs 2000: {other} (target < 30)")
    save("sim", res)


if __name__ == "__main__":
    main()
