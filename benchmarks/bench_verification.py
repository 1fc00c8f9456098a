"""One geometric verification (matching + RANSAC + refinement) on real KITTI features, 2000 per frame.

Target (issue 6): under 15 ms. Also times the stereo front end (features + stereo matching) per frame.
"""

from __future__ import annotations

import os

import numpy as np
from _common import ROOT, save, timeit

from mrslam.io import KittiSequence
from mrslam.vo.stereo import stereo_features
from place_recognition.verification import FrameFeatures, match_descriptors, verify


def main() -> None:
    data = os.environ.get("MRSLAM_DATA", str(ROOT.parent / "shared" / "data"))
    seq = KittiSequence.open(f"{data}/kitti", "00")
    frames = {i: seq.read(i) for i in (0, 5, 10)}
    feat_t = timeit(lambda: stereo_features(frames[0].left, frames[0].right, seq.calib), repeat=10)
    F = {}
    for i, f in frames.items():
        sf = stereo_features(f.left, f.right, seq.calib)
        F[i] = FrameFeatures(sf.keypoints, sf.octaves, sf.descriptors, sf.points, depth_sigma=sf.depth_sigma,
                              fb=seq.calib.fx * seq.calib.baseline)
    rows = {}
    for i, j in ((0, 5), (0, 10)):
        r = verify(F[i], F[j], seq.calib.K)
        t = timeit(lambda i=i, j=j: verify(F[i], F[j], seq.calib.K), repeat=50)
        # the OpenCV descriptor matching alone (knn + ratio + mutual), in the same run: a machine-speed yardstick
        da = np.flatnonzero(np.isfinite(F[i].points[:, 2]))
        db = np.flatnonzero(np.isfinite(F[j].points[:, 2]))
        tm = timeit(lambda da=da, db=db, i=i, j=j: match_descriptors(F[i].descriptors[da], F[j].descriptors[db],
                                                                      0.9, 80), repeat=50)
        rows[f"{i}-{j}"] = {"accepted": r.accepted, "matches": r.matches, "inliers": r.inliers,
                            "verify_ms": t["median_s"] * 1e3, "verify_min_ms": t["min_s"] * 1e3,
                            "matching_ms": tm["median_s"] * 1e3, "ratio_to_matching": t["median_s"] / tm["median_s"]}
        print(f"frames {i}-{j}: {'accepted' if r.accepted else r.reason}, {r.matches} matches, {r.inliers} inliers,"
              f" verification {t['median_s'] * 1e3:.1f} ms median, {t['min_s'] * 1e3:.1f} ms min (target < 15 ms);"
              f" descriptor matching alone {tm['median_s'] * 1e3:.1f} ms (verification = "
              f"{t['median_s'] / tm['median_s']:.2f}x matching)")
    print(f"stereo features (2000 ORB left + right, stereo matching, sub-pixel): {feat_t['median_s'] * 1e3:.1f} ms "
          f"per frame; {int(np.isfinite(F[0].points[:, 2]).sum())} of {len(F[0].keypoints)} with depth")
    save("verification", {"pairs": rows, "stereo_features_ms": feat_t["median_s"] * 1e3})


if __name__ == "__main__":
    main()
