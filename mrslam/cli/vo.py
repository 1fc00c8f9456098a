"""``mrslam vo``: stereo or monocular visual odometry over a sequence (the one VO driver, :mod:`mrslam.vo.run`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from mrslam.cli._common import add_dataset_args, open_dataset
from mrslam.progress import ProgressBar


def add(sub, common) -> None:
    vp = sub.add_parser("vo", parents=[common], help="visual odometry (stereo, or --mono): keyframe map + trajectories")
    add_dataset_args(vp)
    vp.add_argument("--frames", metavar="a:b", help="frame range (default all)")
    vp.add_argument("--mono", action="store_true",
                    help="monocular VO on the left camera (chosen automatically when there is no right camera)")
    vp.add_argument("--out", required=True, help="output folder (map/, trajectories, vo.json)")
    vp.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from mrslam.config import load_config
    from mrslam.io import parse_frame_range
    from mrslam.vo.run import run_vo

    cfg = load_config(args.config, args.set)
    seq = open_dataset(args, cfg)
    a, b = parse_frame_range(args.frames, int(seq.frame_ids[-1]) + 1)
    ids = seq.ids_in(a, b)
    if getattr(seq, "monocular", False) and not args.mono:
        print(f"vo: {seq.seq_dir} has no right camera: monocular VO (the map's scale is unknown)")
    bar = ProgressBar("vo", len(ids))

    def on_frame(i: int, _f: int, msg: str | None) -> None:
        if msg:
            print(f"vo: {msg}")
        bar.update(i + 1, len(ids))

    try:
        rep = run_vo(seq, args.out, cfg, ids, on_frame=on_frame, mono=True if args.mono else None)
    finally:
        bar.close()
    cfg.save(Path(args.out) / "config.toml")
    line = (f"{args.out}: {rep['tracked']}/{rep['frames']} frames tracked, {rep['keyframes']} keyframes, "
            f"{rep['segments']} segment(s), {rep['fps']:.1f} frames/s")
    if "ate_rmse_m" in rep:
        line += (f"; ATE {rep['ate_rmse_m']:.3f} m, endpoint {rep['endpoint_error_pct']:.2f}% of "
                 f"{rep['path_length_m']:.1f} m")
        if rep["subsequences"]:
            line += f", t_rel {rep['t_rel_pct']:.2f}%, r_rel {rep['r_rel_deg_per_100m']:.3f} deg/100 m"
    if "ate_sim3_m" in rep:
        line += (f"; monocular: ATE after Sim(3) alignment {rep['ate_sim3_m']:.2f} m = {rep['ate_sim3_pct']:.2f}% of "
                 f"{rep['path_length_m']:.1f} m")
        if "scale_drift" in rep:
            line += f", scale drift {rep['scale_drift']:.3f} (last/first {min(50, rep['frames_compared'] // 3)} frames)"
    print(line)
    return 0
