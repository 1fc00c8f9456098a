"""Stereo VO on rendered or real KITTI-format stretches, every frame and every N-th frame, per variant (issue 38).

A robot that falls behind its camera processes every second or third frame (``mrslam robot --drop-policy
latest``): a car 2-3 m further on each time, at a turn 5-15 deg. Each stretch is run through ``run_vo`` (the
robots' own VO loop, frames left out through its ``skip``) once per variant and step; printed and written per run:
keyframes, tracking losses, ATE (m, after an SE(3) alignment, the VO report's), end point (% of the path) and
frames/s of the frames processed (one run each: the speed is a rough figure, the machine's load moves it).

    python benchmarks/bench_vo_gaps.py --stretch ROOT,SEQ,A:B [--stretch ...] [--steps 1,3]
        [--variant NAME:KEY=VALUE,...] [--name vo_gaps]

``--variant``: vo settings (``on:`` the defaults, ``off:predict_octave=false``); default: those two.
"""

from __future__ import annotations

import argparse
import tempfile

import cv2
from _common import save

from mrslam.config import load_config
from mrslam.io import KittiSequence
from mrslam.vo.run import run_vo


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--stretch", action="append", required=True, metavar="ROOT,SEQ,A:B")
    ap.add_argument("--steps", default="1,3", help="process every N-th frame, for each N")
    ap.add_argument("--variant", action="append", default=[], metavar="NAME:KEY=VALUE,...")
    ap.add_argument("--name", default="vo_gaps")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    variants = []
    for spec in args.variant or ["on:", "off:predict_octave=false"]:
        name, _, kv = spec.partition(":")
        variants.append((name or "default", [f"vo.{item}" for item in kv.split(",") if item]))
    steps = [int(s) for s in args.steps.split(",")]
    rows = []
    for spec in args.stretch:
        root, seq_name, span = spec.split(",")
        a, b = (int(x) for x in span.split(":"))
        seq = KittiSequence.open(root, seq_name)
        for step in steps:
            for name, overrides in variants:
                with tempfile.TemporaryDirectory() as d:
                    r = run_vo(seq, d, load_config(None, overrides), frames=range(a, b),
                               skip=(lambda i, n=step: i % n != 0) if step > 1 else None)
                row = {"stretch": spec, "step": step, "variant": name, "overrides": overrides,
                       **{k: r[k] for k in ("frames", "dropped", "keyframes", "tracking_losses", "ate_rmse_m",
                                            "endpoint_error_pct", "fps")}}
                rows.append(row)
                print(f"{seq_name} {a}-{b - 1} every {step}: {name:>4} {row['keyframes']:4d} keyframes, "
                      f"{row['tracking_losses']} losses, ATE {row['ate_rmse_m']:.3f} m, end point "
                      f"{row['endpoint_error_pct']:.2f} %, {row['fps']:.1f} frames/s", flush=True)
    save(args.name, {"variants": dict(variants), "steps": steps, "runs": rows})


if __name__ == "__main__":
    main()
