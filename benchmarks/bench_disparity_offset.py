"""Is there a disparity offset in the real KITTI stereo images, and can the images alone tell (issue 35)?

A constant disparity offset delta (the measured disparity delta px short of f b / Z: a right principal point, or
a right camera turned by delta / f rad) makes depths too long by a share that grows with depth, so the motion a
frame pair implies grows with the depth of the points used. Two estimates per stretch, frames k and k + 2:

- from the images alone: for each delta on a grid, PnP (OpenCV's LM refinement, started from RANSAC at delta 0) of
  frame k's stereo points (depth from disparity + delta) into frame k + 2, and the stereo reprojection error of
  the inliers in k + 2 (left u, v and the disparity + delta), robust (each squared error capped at 4 px^2), summed
  over every pair; the delta with the least error. Points nearer than ``--max-depth`` (comma-separated, one
  estimate each);
- against the reference (01: its ground truth; 00: ORB-SLAM's published estimate, 00's ground truth being a
  constant-speed fill there): the delta at which the median PnP motion over the reference's is 1.

Then the VO itself (bench_vo's stretch, the same code) with every stereo match's disparity moved by each delta of
``--vo-offsets`` (the sub-pixel right column moved by -delta in ``refine_disparity``, for this process only).

    python benchmarks/bench_disparity_offset.py [--data ../shared/data] [--max-depth 40,80] [--vo-offsets 0,0.3,0.6]
"""

from __future__ import annotations

import argparse
import os

import cv2
import numpy as np
from _common import ROOT, save
from bench_two_frame_scale import near_matches

import mrslam.vo.stereo as stereo
from mrslam.io import KittiSequence, read_kitti
from mrslam.io.kitti import read_grey

DELTAS = np.round(np.arange(-2.0, 2.0001, 0.05), 2)


def _pair(a, b, calib, max_depth: float):
    """Per delta of DELTAS: (robust stereo reprojection error in b, distance moved); None without a pose."""
    fb, K = calib.fx * calib.baseline, calib.K
    ia, ib = near_matches(a, b, max_depth)
    ua, ub = a.keypoints[ia].astype(np.float64), b.keypoints[ib].astype(np.float64)
    da = (a.keypoints[ia, 0] - a.right_x[ia]).astype(np.float64)
    db = (b.keypoints[ib, 0] - b.right_x[ib]).astype(np.float64)

    def points(u, d):
        Z = fb / d
        return np.stack([(u[:, 0] - calib.cx) * Z / calib.fx, (u[:, 1] - calib.cy) * Z / calib.fy, Z], 1)

    ok, rv, tv, inl = cv2.solvePnPRansac(points(ua, da), ub, K, None, reprojectionError=1.5, iterationsCount=300)
    if not ok or inl is None or len(inl) < 20:
        return None
    inl = inl.ravel()
    cost, moved = np.full(len(DELTAS), np.nan), np.full(len(DELTAS), np.nan)
    for i, delta in enumerate(DELTAS):
        dA, dB = da[inl] + delta, db[inl] + delta
        if dA.min() <= 0.3 or dB.min() <= 0.3:
            continue
        A = points(ua[inl], dA)
        r2, t2 = cv2.solvePnPRefineLM(A, ub[inl], K, None, rv.copy(), tv.copy())
        R = cv2.Rodrigues(r2)[0]
        X = A @ R.T + t2.ravel()
        e = np.stack([X[:, 0] / X[:, 2] * calib.fx + calib.cx - ub[inl, 0],
                      X[:, 1] / X[:, 2] * calib.fy + calib.cy - ub[inl, 1], fb / X[:, 2] - dB], 1)
        cost[i] = np.minimum((e ** 2).sum(1), 4.0).sum()
        moved[i] = float(np.linalg.norm(R.T @ t2.ravel()))
    return cost, moved


def estimate(root: str, name: str, n: int, reference: np.ndarray, max_depth: float, gap: int = 2) -> dict:
    seq = KittiSequence.open(root, name)
    c = seq.calib
    feats = [stereo.stereo_features(read_grey(seq.left_paths[f]), read_grey(seq.right_paths[f]), c) for f in range(n)]
    total, ratios = np.zeros(len(DELTAS)), []
    for k in range(n - gap):
        r = _pair(feats[k], feats[k + gap], c, max_depth)
        if r is None:
            continue
        total += np.nan_to_num(r[0], nan=np.inf)
        ref = float(np.linalg.norm((np.linalg.inv(reference[k]) @ reference[k + gap])[:3, 3]))
        ratios.append(r[1] / ref)
    med = np.nanmedian(np.array(ratios), axis=0)  # per delta: the median motion over the reference's
    i0 = int(np.flatnonzero(DELTAS == 0.0)[0])
    crossing = np.flatnonzero(np.diff(np.sign(med - 1.0)) != 0)
    return {"pairs": len(ratios), "images_alone_offset_px": float(DELTAS[int(np.argmin(total))]),
            "motion_over_reference_at_0": float(med[i0]),
            "motion_over_reference_at_images_offset": float(med[int(np.argmin(total))]),
            "reference_offset_px": float(DELTAS[crossing[0] + 1]) if len(crossing) else None}


def vo_with_offset(root: str, name: str, n: int, reference: str | None, delta: float) -> dict:
    """bench_vo's stretch with every disparity moved by delta px (this process's refine_disparity wrapped)."""
    import bench_vo

    original = stereo.refine_disparity

    def shifted(left, right, pl, xr, half=5, search=5):
        out, valid = original(left, right, pl, xr, half, search)
        return out - np.float32(delta), valid

    stereo.refine_disparity = shifted
    try:
        r = bench_vo.stretch(root, name, n, reference=reference)
    finally:
        stereo.refine_disparity = original
    return {k: r[k] for k in ("endpoint_pct", "heading_deg", "path_error_pct", "ate_m")}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=os.environ.get("MRSLAM_DATA", str(ROOT.parent / "shared" / "data")))
    ap.add_argument("--max-depth", default="40,80")
    ap.add_argument("--vo-offsets", default="0,0.3,0.6")
    a = ap.parse_args()
    root = os.path.join(a.data, "kitti")
    orb00 = os.path.join(root, "estimates", "00_orbslam.txt")
    stretches = {"01_0_50_vs_ground_truth": ("01", 51, KittiSequence.open(root, "01").gt.poses, None),
                 "00_0_10_vs_orbslam": ("00", 11, read_kitti(orb00).poses, orb00)}
    res: dict = {}
    for key, (name, n, ref, ref_file) in stretches.items():
        depths, offsets = map(float, a.max_depth.split(",")), map(float, a.vo_offsets.split(","))
        res[key] = {f"max_depth_{z:g}_m": estimate(root, name, n, ref, z) for z in depths}
        res[key]["vo"] = {f"{d:g}": vo_with_offset(root, name, n, ref_file, d) for d in offsets}
        for z, e in res[key].items():
            print(key, z, e, flush=True)
    save("disparity_offset", res)


if __name__ == "__main__":
    main()
