"""Stereo VO per stage (ms per frame, cProfile's cumulative times) on one core, for this code and optionally an
older copy (``--baseline-code DIR``: mrslam, place_recognition, backend), each in a process of its own, the
two alternating (``--repeat``): the machine's load hits both alike; the unprofiled frames/s is the best round.

    python benchmarks/bench_vo_profile.py --kitti ../shared/data/kitti --sequence 01 --frames 51 \\
        --baseline-code /tmp/old

Stages: ORB detection and description (both images), the keypoint arrays, the stereo matching and its
sub-pixel refinement, the projection matching, the descriptor fallback, PnP (RANSAC + LM; or the pose refined
from the motion model's prediction, vo.track_from_prediction) and the translation-from-near-points
refinement, the blank-image check, the keyframe insertion. cProfile inflates the stages written in Python; the
frames/s is measured without it, by the wall clock and by the process's CPU
time (on a machine that other jobs load, the CPU time's ratio is the steadier one). Images are decoded first
(VO time only); the "+decode" rows read each frame inside the loop instead, as `mrslam vo` does (its right
image decoded only when the VO needs depth, where the code decodes it lazily); "poses" is a digest of the
poses' bytes (the same for two copies of the code: bit-identical poses).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

if "--code" in sys.argv:  # a baseline's own copy of the code, before anything imports mrslam
    sys.path.insert(0, sys.argv[sys.argv.index("--code") + 1])
from _common import ROOT, save  # noqa: E402

if "--code" in sys.argv:
    sys.path.insert(0, sys.argv[sys.argv.index("--code") + 1])

STAGES = [  # (label, function name as cProfile records it)
    ("ORB detect", "<method 'detect' of 'cv2.Feature2D' objects>"),
    ("ORB compute", "<method 'compute' of 'cv2.Feature2D' objects>"),
    ("detect_orb (all)", "detect_orb"),
    ("keypoint_arrays", "keypoint_arrays"),
    ("match_stereo", "match_stereo"),
    ("refine_disparity", "refine_disparity"),
    ("stereo (all)", "stereo_features"),
    ("match_by_projection", "match_by_projection"),
    ("match_global", "_match_global"),
    ("PnP RANSAC (pnp_pose)", "pnp_pose"),
    ("pose from the prediction (guided_pose)", "guided_pose"),
    ("near-point refinement", "rotation_all_translation_near"),
    ("blank check (std)", "<method 'std' of 'numpy.ndarray' objects>"),
    ("blank check (meanStdDev)", "_image_std"),
    ("keyframe insertion", "_make_keyframe"),
    ("local BA (vo.local_ba_keyframes)", "local_bundle_adjust"),
    ("frame total", "_process"),
]


def _vo_config(settings: list[str]):
    """Config().vo with ``KEY=VALUE`` settings (``--vo``)."""
    from mrslam.config import Config

    cfg = Config().vo
    for kv in settings:
        k, v = kv.split("=", 1)
        t = type(getattr(cfg, k))
        setattr(cfg, k, v.lower() in ("1", "true") if t is bool else t(v))
    return cfg


def measure(root: str, sequence: str, n: int, settings: list[str] = ()) -> dict:
    import cProfile
    import hashlib
    import pstats
    import time

    import cv2
    import numpy as np

    from mrslam.io import KittiSequence
    from mrslam.vo.tracker import StereoVO

    cv2.setNumThreads(1)
    seq = KittiSequence.open(root, sequence)
    frames = [seq.read(int(i)) for i in seq.frame_ids[:n]]
    for f in frames:  # decode the (lazy) right images too: VO time only, like the old code's
        _ = f.right
    vo = StereoVO(seq.calib, _vo_config(settings))
    t0, c0 = time.perf_counter(), time.process_time()
    poses = [vo.process(f).T_odom_cam for f in frames]
    fps = len(frames) / (time.perf_counter() - t0)
    cpu_fps = len(frames) / (time.process_time() - c0)  # (the process's CPU time: what other load hurts least)
    # the poses' bytes: the same digest for two copies of the code = bit-identical poses
    digest = hashlib.sha256(b"".join(b"lost" if T is None else np.asarray(T).tobytes() for T in poses)).hexdigest()
    # the images decoded inside the loop, as `mrslam vo` reads them (each frame read when it is tracked)
    vo = StereoVO(seq.calib, _vo_config(settings))
    t0, c0 = time.perf_counter(), time.process_time()
    for i in seq.frame_ids[:n]:
        vo.process(seq.read(int(i)))
    read_fps = len(frames) / (time.perf_counter() - t0)
    read_cpu_fps = len(frames) / (time.process_time() - c0)
    vo = StereoVO(seq.calib, _vo_config(settings))
    prof = cProfile.Profile()
    prof.enable()
    for f in frames:
        vo.process(f)
    prof.disable()
    cum: dict[str, float] = {}
    for (_file, _line, func), (_cc, _nc, _tt, ct, _callers) in pstats.Stats(prof).stats.items():
        cum[func] = cum.get(func, 0.0) + ct
    return {"fps": fps, "cpu_fps": cpu_fps, "read_fps": read_fps, "read_cpu_fps": read_cpu_fps,
            "poses_sha256": digest, "frames": len(frames), "keyframes": vo.stats.keyframes,
            "ms_per_frame": {label: 1000 * cum[f] / len(frames) for label, f in STAGES if f in cum}}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--kitti", required=True, help="a KITTI-format root")
    ap.add_argument("--sequence", default="00")
    ap.add_argument("--frames", type=int, default=51)
    ap.add_argument("--baseline-code", help="also profile this copy of the code")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--name", help="results file name (benchmarks/out/<name>.json)")
    ap.add_argument("--vo", action="append", default=[], metavar="KEY=VALUE",
                    help="a vo setting for this code only (e.g. local_ba_keyframes=5 with --baseline-code "
                         "pointing at this same code: the setting on against off in one run)")
    ap.add_argument("--code", help=argparse.SUPPRESS)
    ap.add_argument("--json", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    if args.json:
        print(json.dumps(measure(args.kitti, args.sequence, args.frames, args.vo)))
        return

    def child(code: str, settings: list[str] = ()) -> dict:
        out = subprocess.run([sys.executable, __file__, "--kitti", args.kitti, "--sequence", args.sequence,
                              "--frames", str(args.frames), "--json", "--code", code]
                             + [x for kv in settings for x in ("--vo", kv)],
                             capture_output=True, text=True, check=True)
        return json.loads(out.stdout.strip().splitlines()[-1])

    runs: dict[str, list[dict]] = {"current": [], "baseline": []}
    for _ in range(args.repeat):
        runs["current"].append(child(str(ROOT), args.vo))
        if args.baseline_code:
            runs["baseline"].append(child(args.baseline_code))
    res = {}
    for key, rs in runs.items():
        if rs:  # per stage the smallest of the rounds (the least disturbed), frames/s the best
            res[key] = {"fps": max(r["fps"] for r in rs), "cpu_fps": max(r.get("cpu_fps", 0.0) for r in rs),
                        "read_fps": max(r["read_fps"] for r in rs), "read_cpu_fps": max(r["read_cpu_fps"] for r in rs),
                        "poses_sha256": sorted({r["poses_sha256"] for r in rs}),
                        "frames": rs[0]["frames"], "keyframes": rs[0]["keyframes"],
                        "ms_per_frame": {s: min(r["ms_per_frame"].get(s, 0.0) for r in rs)
                                         for s in rs[0]["ms_per_frame"]}}
    labels = [label for label, _f in STAGES if any(label in r["ms_per_frame"] for r in res.values())]
    head = f"{'stage (ms/frame, profiled)':28s}" + "".join(f"{k:>12s}" for k in res)
    print(f"{args.kitti} sequence {args.sequence}, {args.frames} frames, one core")
    print(head)
    for label in labels:
        print(f"{label:28s}" + "".join(f"{r['ms_per_frame'].get(label, 0.0):12.2f}" for r in res.values()))
    print(f"{'frames/s (unprofiled)':28s}" + "".join(f"{r['fps']:12.1f}" for r in res.values()))
    print(f"{'frames/s (CPU time)':28s}" + "".join(f"{r['cpu_fps']:12.1f}" for r in res.values()))
    print(f"{'+decode frames/s (wall)':28s}" + "".join(f"{r['read_fps']:12.1f}" for r in res.values()))
    print(f"{'+decode frames/s (CPU)':28s}" + "".join(f"{r['read_cpu_fps']:12.1f}" for r in res.values()))
    print(f"{'poses (sha256)':28s}" + "".join(f"{','.join(h[:10] for h in r['poses_sha256']):>12s}"
                                                for r in res.values()))
    if "baseline" in res:
        res["speed_ratio"] = res["current"]["fps"] / res["baseline"]["fps"]
        res["cpu_speed_ratio"] = res["current"]["cpu_fps"] / res["baseline"]["cpu_fps"]
        res["read_speed_ratio"] = res["current"]["read_fps"] / res["baseline"]["read_fps"]
        res["read_cpu_speed_ratio"] = res["current"]["read_cpu_fps"] / res["baseline"]["read_cpu_fps"]
        res["poses_identical"] = res["current"]["poses_sha256"] == res["baseline"]["poses_sha256"]
        print(f"speed current/baseline: {res['speed_ratio']:.2f} (wall), {res['cpu_speed_ratio']:.2f} (CPU time); "
              f"with the decoding: {res['read_speed_ratio']:.2f} (wall), {res['read_cpu_speed_ratio']:.2f} (CPU); "
              f"poses {'bit-identical' if res['poses_identical'] else 'DIFFER'}")
    save(args.name or f"vo_profile_{args.sequence}", {"root": args.kitti, "sequence": args.sequence, "vo": args.vo,
                                                       **res})


if __name__ == "__main__":
    main()
