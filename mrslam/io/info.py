"""What a dataset holds: frames, calibration, ground truth, revisits (``mrslam dataset info``)."""

from __future__ import annotations

import numpy as np


def dataset_info(seq, verify: bool = False, revisit_cfg=None) -> dict:
    from mrslam.config import RevisitConfig
    from mrslam.io import KittiSequence
    from mrslam.progress import progress
    from mrslam.splits import find_revisits, revisit_segments

    rc = revisit_cfg or RevisitConfig()
    c = seq.calib
    times = seq.times
    info: dict = {
        "dataset": "kitti" if isinstance(seq, KittiSequence) else getattr(seq, "kind", "euroc"),
        "path": str(seq.seq_dir if isinstance(seq, KittiSequence) else seq.path),
        "frames": int(len(seq)),
        "first_frame": int(seq.frame_ids[0]),
        "last_frame": int(seq.frame_ids[-1]),
        "duration_s": float(times[-1] - times[0]),
        "image_size": [c.width, c.height],
        **{k: v for k, v in c.to_dict().items() if k not in ("width", "height")},
    }
    gt = seq.gt if isinstance(seq, KittiSequence) else seq.groundtruth()
    info["poses"] = gt is not None
    if gt is not None:
        info["pose_count"] = len(gt)
        info["trajectory_length_m"] = gt.length()
        pairs = find_revisits(gt.poses, rc.max_dist_m, rc.max_angle_deg, rc.min_gap_frames) \
            if isinstance(seq, KittiSequence) else np.zeros((0, 2), int)
        info["revisit_params"] = {"max_dist_m": rc.max_dist_m, "max_angle_deg": rc.max_angle_deg,
                                  "min_gap_frames": rc.min_gap_frames}
        info["revisit_pairs"] = int(len(pairs))
        info["revisit_segments"] = revisit_segments(pairs)
    if verify:
        n = decoded = 0
        for f in progress(seq.frames(), total=len(seq), desc="decoding"):
            n += 1
            decoded += 1 + (f.right is not None)  # (the right image decodes at its first read)
        info["verified"] = {"images_decoded": decoded, "stereo_frames": n}
        if isinstance(seq, KittiSequence):
            info["verified"]["timestamps"] = int(len(seq.times_all))
            if len(seq.times_all) != len(seq):
                info["verified"]["note"] = (f"times.txt has {len(seq.times_all)} entries for {len(seq)} frames "
                                            "(frames are a subset, indexed by file number)")
    return info
