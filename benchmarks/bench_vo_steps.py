"""Stereo VO variants frame by frame: each step's error against a reference, and the speed ratio in one process.

    python benchmarks/bench_vo_steps.py                                   # PnP RANSAC against the default
    python benchmarks/bench_vo_steps.py --render ROOT00                    # ... and a render of KITTI 00 (300 frames)
    python benchmarks/bench_vo_steps.py --variant ransac:track_from_prediction=false --variant default:
    python benchmarks/bench_vo_steps.py --stretch DEMO/data,00,0:142 --stretch DEMO/data,00,285:428  # demo robots

An end point or a heading after 50 frames is one number that errors of opposite sign cancel in (real KITTI 01's
0.58 deg heading with PnP RANSAC held a 1.16 deg wrong step at frame 25); the step between consecutive frames
against the reference's step says how well each frame was tracked. References: real KITTI 01 0-50 (its ground
truth), real KITTI 00 0-10 (ORB-SLAM's published estimate: 00's ground truth is a constant-speed fill there), and
a render's ground truth (``--render``, a ``mrslam simulate`` root of 00; ``--stretch ROOT,SEQ,A:B``: any rendered
stretch, e.g. the frames of ``mrslam demo``'s robots 0 and 2, whose ends turn 2.3-5.7 deg per frame after a straight
road). Speed: the variants' trackers are fed the
same frames in one process, frame by frame in alternating order, so that the machine's load hits them alike
(images decoded first; OpenCV on one thread): frames/s of each (the best of ``--repeat`` rounds) and the ratio
to the first variant.
"""

from __future__ import annotations

import argparse
import os
import time

import cv2
import numpy as np
from _common import ROOT, save

from mrslam.config import load_config
from mrslam.io import KittiSequence, read_kitti
from mrslam.vo.tracker import StereoVO


def variant(spec: str):
    """``NAME:KEY=VALUE,...`` -> (name, the vo section with those settings: ``load_config``'s typed, checked
    ``vo.KEY=VALUE`` overrides)."""
    name, _, kv = spec.partition(":")
    return name or "default", load_config(overrides=[f"vo.{item}" for item in kv.split(",") if item]).vo


def step_errors(P: np.ndarray, G: np.ndarray) -> dict:
    """Each consecutive step of P against G's: translation (cm) and rotation (deg) of the difference."""
    D = np.linalg.inv(np.linalg.inv(G[:-1]) @ G[1:]) @ (np.linalg.inv(P[:-1]) @ P[1:])
    t = np.linalg.norm(D[:, :3, 3], axis=1) * 100
    r = np.degrees(np.arccos(np.clip((np.trace(D[:, :3, :3], axis1=1, axis2=2) - 1) / 2, -1, 1)))
    worst = int(np.nanargmax(t))
    return {"t_cm_mean": float(np.nanmean(t)), "t_cm_median": float(np.nanmedian(t)), "t_cm_max": float(np.nanmax(t)),
            "worst_step_to_frame": worst + 1, "r_deg_mean": float(np.nanmean(r)), "r_deg_max": float(np.nanmax(r))}


def stretch(label: str, seq, n: int, G: np.ndarray, variants: list, repeat: int, start: int = 0) -> dict:
    frames = [seq.read(int(i)) for i in seq.frame_ids[start:start + n]]
    for f in frames:
        _ = f.right
    secs = {name: [] for name, _ in variants}
    out = {}
    for rnd in range(repeat):
        vos = {name: StereoVO(seq.calib, cfg) for name, cfg in variants}
        t = dict.fromkeys(vos, 0.0)
        poses = {name: [] for name in vos}
        for i, f in enumerate(frames):
            for name in (list(vos) if i % 2 == 0 else list(vos)[::-1]):
                t0 = time.perf_counter()
                r = vos[name].process(f)
                t[name] += time.perf_counter() - t0
                poses[name].append(r.T_odom_cam if r.T_odom_cam is not None else np.full((4, 4), np.nan))
        for name in vos:
            secs[name].append(t[name])
            if rnd == 0:
                out[name] = {**step_errors(np.array(poses[name]), G), "keyframes": vos[name].stats.keyframes,
                             "lost": vos[name].stats.lost, "from_prediction": vos[name].stats.guided}
    first = variants[0][0]
    for name in out:
        out[name]["fps"] = n / min(secs[name])
        out[name]["speed_ratio_to_" + first] = min(secs[first]) / min(secs[name])
        s = out[name]
        print(f"{label:10s} {name:>10s}: step error mean {s['t_cm_mean']:.2f} cm (median {s['t_cm_median']:.2f}, max "
              f"{s['t_cm_max']:.2f} at frame {s['worst_step_to_frame']}), {s['r_deg_mean']:.4f} deg (max "
              f"{s['r_deg_max']:.3f}); {s['keyframes']} keyframes, {s['lost']} lost, {s['from_prediction']} from the "
              f"prediction; {s['fps']:.1f} frames/s, x{s['speed_ratio_to_' + first]:.3f} against {first}", flush=True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", default=os.environ.get("MRSLAM_DATA", str(ROOT.parent / "shared" / "data")))
    ap.add_argument("--variant", action="append", default=[], metavar="NAME:KEY=VALUE,...")
    ap.add_argument("--render", help="a KITTI-format render root of sequence 00 (its first 300 frames)")
    ap.add_argument("--stretch", action="append", default=[], metavar="ROOT,SEQ,A:B",
                    help="also frames A..B-1 of a KITTI-format render (its ground truth)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--name", default="vo_steps")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    variants = [variant(v) for v in (args.variant or ["ransac:track_from_prediction=false", "default:"])]
    k = os.path.join(args.data, "kitti")
    res = {"variants": {name: {key: getattr(cfg, key) for key in ("track_from_prediction",)} for name, cfg in variants}}
    s01 = KittiSequence.open(k, "01")
    res["kitti01_0_50"] = stretch("real 01", s01, 51, s01.groundtruth(np.arange(51)).poses, variants, args.repeat)
    s00 = KittiSequence.open(k, "00")
    orb = read_kitti(os.path.join(k, "estimates", "00_orbslam.txt")).poses[:11]
    res["kitti00_0_10"] = stretch("real 00", s00, 11, orb, variants, args.repeat)
    if args.render:
        r = KittiSequence.open(args.render, "00")
        res["render00_0_299"] = stretch("render 00", r, 300, r.groundtruth(np.arange(300)).poses, variants, args.repeat)
        res["render"] = args.render
    for spec in args.stretch:
        root, name, span = spec.split(",")
        a, b = (int(x) for x in span.split(":"))
        r = KittiSequence.open(root, name)
        G = r.groundtruth(np.arange(a, b)).poses
        res[f"{os.path.basename(os.path.normpath(root))}_{name}_{a}_{b - 1}"] = stretch(
            f"{name} {a}-{b - 1}", r, b - a, G, variants, args.repeat, start=a)
    save(args.name, res)


if __name__ == "__main__":
    main()
