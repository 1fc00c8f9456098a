"""``mrslam verify``: geometric verification of two frames, against ground truth or a reference."""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from mrslam.cli._common import add_dataset_args, open_dataset
from mrslam.errors import DatasetError


def add(sub, common) -> None:
    ve = sub.add_parser("verify", parents=[common], help="verify frame J against frame I (matching + RANSAC)")
    add_dataset_args(ve)
    ve.add_argument("--frames", nargs=2, type=int, required=True, metavar=("I", "J"))
    ve.add_argument("--json", action="store_true")
    ve.add_argument("--reference", metavar="POSES.txt",
                    help="also compare with this KITTI-format trajectory of the sequence (e.g. a published estimate)")
    ve.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from mrslam.config import load_config
    from mrslam.keyframes import frame_features, verification_params
    from mrslam.metrics import relative_pose_error
    from place_recognition.verification import verify

    cfg = load_config(args.config, args.set)
    seq = open_dataset(args, cfg)
    i, j = args.frames
    for f in (i, j):
        if f not in set(seq.frame_ids.tolist()):
            raise DatasetError(f"frame {f} is not in the sequence ({seq.frame_ids[0]}..{seq.frame_ids[-1]})")
    t0 = time.perf_counter()
    fi, fj = frame_features(seq, i, cfg), frame_features(seq, j, cfg)
    t_feat = time.perf_counter() - t0
    res = verify(fi, fj, seq.calib.K, verification_params(cfg))
    out = {"frames": [i, j], **res.to_dict(), "features_s": t_feat}
    out["T_ij"] = out.pop("T_ab")
    gt = seq.groundtruth(np.array([i, j]))
    if gt is not None and len(gt) == 2 and res.accepted:
        out["groundtruth"] = relative_pose_error(np.linalg.inv(gt.poses[0]) @ gt.poses[1], res.T_ab)
    if args.reference:  # another trajectory of the same frames, e.g. a published estimate
        from mrslam.io import read_kitti

        ref = read_kitti(args.reference)
        if max(i, j) >= len(ref):
            raise DatasetError(f"{args.reference}: {len(ref)} poses, frame {max(i, j)} is not among them")
        if res.accepted:
            out["reference"] = {"file": str(args.reference),
                                **relative_pose_error(np.linalg.inv(ref.poses[i]) @ ref.poses[j], res.T_ab)}
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print(f"frames {i} and {j}: {'ACCEPTED' if res.accepted else 'rejected: ' + res.reason}")
        print(f"  matches {res.matches}, inliers {res.inliers} ({res.inlier_ratio:.0%}), scale {res.scale:.4f}, "
              f"verification {res.time_s * 1e3:.1f} ms (+ features {t_feat * 1e3:.0f} ms for both frames)")
        if res.accepted:
            print("  T_ij (maps points from frame j's camera into frame i's):")
            for row in res.T_ab:
                print("   " + " ".join(f"{v:10.5f}" for v in row))
        if "groundtruth" in out:
            g = out["groundtruth"]
            print(f"  against ground truth: {g['translation_error_m']:.3f} m, {g['rotation_error_deg']:.3f} deg")
        if "reference" in out:
            g = out["reference"]
            print(f"  against {g['file']}: {g['translation_error_m']:.3f} m, {g['rotation_error_deg']:.3f} deg")
    return 0 if res.accepted else 1
