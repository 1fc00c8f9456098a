"""Stereo VO speed per robot process on one core (OpenCV limited to one thread), and accuracy.

Run on a KITTI-format root, e.g. the synthetic KITTI 00 from
``mrslam simulate --trajectory KITTI/poses/00.txt --out ROOT``. Target (issue 4): >= 10 frames/s.
"""

from __future__ import annotations

import argparse

import cv2
from _common import save

from mrslam.config import Config
from mrslam.io import KittiSequence
from mrslam.vo.tracker import StereoVO


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--kitti", required=True)
    ap.add_argument("--sequence", default="00")
    ap.add_argument("--frames", type=int, default=300)
    args = ap.parse_args()
    cv2.setNumThreads(1)
    seq = KittiSequence.open(args.kitti, args.sequence)
    frames = [seq.read(int(i)) for i in seq.frame_ids[: args.frames]]  # decode first: VO time only
    vo = StereoVO(seq.calib, Config().vo)
    for f in frames:
        vo.process(f)
    fps = len(frames) / vo.stats.seconds
    print(f"VO on one core: {fps:.1f} frames/s over {len(frames)} frames ({vo.stats.keyframes} keyframes, "
          f"{vo.stats.lost} losses); target >= 10")
    save("vo", {"frames": len(frames), "fps_one_core": fps, "keyframes": vo.stats.keyframes})


if __name__ == "__main__":
    main()
