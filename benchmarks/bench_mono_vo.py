"""Monocular VO speed on one core (OpenCV one thread, the process pinned to one CPU where the OS allows) and
accuracy on the real KITTI 00 left images 500-799 (../shared/data/kitti_mono, or MRSLAM_DATA).

Target (issue 20): >= 10 frames/s at 1241x376; every frame tracked or the loss said; ATE after Sim(3)
alignment <= 1 % of the 198 m travelled. Images are decoded before timing: VO time only.
"""

from __future__ import annotations

import argparse
import os

import cv2
from _common import ROOT, save

from mrslam.config import Config
from mrslam.io import KittiSequence
from mrslam.vo.mono import MonoVO
from mrslam.vo.run import mono_report


def main() -> None:
    ap = argparse.ArgumentParser()
    default = os.environ.get("MRSLAM_DATA", str(ROOT.parent / "shared" / "data")) + "/kitti_mono"
    ap.add_argument("--kitti", default=default)
    ap.add_argument("--sequence", default="00")
    ap.add_argument("--frames", default="500:800")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    seq = KittiSequence.open(args.kitti, args.sequence)
    a, b = (int(x) for x in args.frames.split(":"))
    frames = [seq.read(int(i)) for i in seq.ids_in(a, b)]
    c = seq.calib
    vo = MonoVO(c.K, c.width, c.height, Config().vo)
    lost = []
    for f in frames:
        r = vo.process(f)
        if r.status == "lost":
            lost.append(r.message)
    vo.finish()
    fps = len(frames) / vo.stats.seconds
    fr, P, seg = vo.trajectory()
    rep = mono_report(seq, list(fr), list(P), list(seg))
    print(f"mono VO on one core: {fps:.1f} frames/s over {len(frames)} frames at {c.width}x{c.height} "
          f"(bundle adjustment {vo.t_ba:.1f} s of {vo.stats.seconds:.1f} s); {len(fr)} tracked, "
          f"{vo.stats.keyframes} keyframes, {len(lost)} losses {lost}")
    print(f"ATE after Sim(3) alignment {rep['ate_sim3_m']:.2f} m = {rep['ate_sim3_pct']:.2f} % of "
          f"{rep['path_length_m']:.1f} m; scale drift {rep['scale_drift']:.3f}; targets >= 10 frames/s, <= 1 %")
    save("mono_vo", {"frames": len(frames), "fps_one_core": fps, "tracked": len(fr), "losses": lost,
                     "keyframes": vo.stats.keyframes, "ba_s": vo.t_ba, **rep})


if __name__ == "__main__":
    main()
