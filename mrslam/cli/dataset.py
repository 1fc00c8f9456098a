"""``mrslam dataset info`` and ``mrslam dataset split``."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from mrslam.cli._common import add_dataset_args, open_dataset


def add(sub, common) -> None:
    ds = sub.add_parser("dataset", help="inspect datasets and make splits")
    dsub = ds.add_subparsers(dest="dataset_command", required=True)
    ip = dsub.add_parser("info", parents=[common], help="frames, calibration, ground truth, revisits")
    add_dataset_args(ip)
    ip.add_argument("--json", action="store_true", help="machine-readable output")
    ip.add_argument("--verify", action="store_true", help="decode every image and check counts")
    ip.set_defaults(func=info)
    sp = dsub.add_parser("split", parents=[common], help="write a split definition file (frame ranges)")
    sp.add_argument("--poses", required=True, help="KITTI ground-truth pose file")
    sp.add_argument("--sequence", help="sequence name written into the file (default: the file stem)")
    sp.add_argument("--parts", type=int, default=20)
    sp.add_argument("--overlap", type=int, default=0, help="frames each part extends into the next")
    sp.add_argument("--out", required=True, help="output JSON")
    sp.set_defaults(func=split)


def _print_info(info: dict) -> None:
    rows = [
        ("dataset", info["dataset"]), ("path", info["path"]),
        ("frames", f"{info['frames']} ({info['first_frame']}..{info['last_frame']})"),
        ("duration", f"{info['duration_s']:.2f} s"),
        ("image size", f"{info['image_size'][0]}x{info['image_size'][1]}"),
        ("fx fy", f"{info['fx']:.4f} {info['fy']:.4f}"), ("cx cy", f"{info['cx']:.4f} {info['cy']:.4f}"),
        ("baseline", f"{info['baseline_m']:.4f} m"), ("poses", "yes" if info["poses"] else "no"),
    ]
    if info["poses"]:
        rows += [("pose count", info["pose_count"]), ("trajectory length", f"{info['trajectory_length_m']:.1f} m"),
                 ("revisit pairs", info["revisit_pairs"])]
        for s in info["revisit_segments"]:
            rows.append(("  revisit", f"frames {s['frames'][0]}-{s['frames'][1]} revisit "
                                      f"{s['revisits'][0]}-{s['revisits'][1]} ({s['pairs']} pairs)"))
    if "verified" in info:
        rows.append(("verified", f"{info['verified']['images_decoded']} images decoded"))
    w = max(len(k) for k, _ in rows)
    for k, v in rows:
        print(f"{k:<{w}}  {v}")


def info(args: argparse.Namespace) -> int:
    from mrslam.config import load_config
    from mrslam.io.info import dataset_info

    cfg = load_config(args.config, args.set)
    seq = open_dataset(args, cfg)
    info = dataset_info(seq, verify=args.verify, revisit_cfg=cfg.revisits)
    if args.json:
        print(json.dumps(info, indent=2))
    else:
        _print_info(info)
    return 0


def split(args: argparse.Namespace) -> int:
    from mrslam.config import load_config
    from mrslam.io import read_kitti
    from mrslam.splits import find_revisits, part_links, save_split_file, split_sequence

    cfg = load_config(args.config, args.set)
    rc = cfg.revisits
    traj = read_kitti(args.poses)
    parts = split_sequence(len(traj), args.parts, args.overlap)
    pairs = find_revisits(traj.poses, rc.max_dist_m, rc.max_angle_deg, rc.min_gap_frames)
    seq = args.sequence or Path(args.poses).stem
    save_split_file(args.out, seq, len(traj), parts, pairs,
                    {"max_dist_m": rc.max_dist_m, "max_angle_deg": rc.max_angle_deg,
                     "min_gap_frames": rc.min_gap_frames, "overlap": args.overlap})
    links = part_links(pairs, parts)
    print(f"{args.out}: {len(parts)} parts of {len(traj)} frames, "
          f"{int((np.triu(links) > 0).sum())} part pairs linked by revisits")
    return 0
