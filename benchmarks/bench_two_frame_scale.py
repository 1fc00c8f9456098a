"""Two-frame motion from near stereo points on real KITTI, independent of the VO (issue 35): how far the camera
moved between frames f and f + 2 by (a) 3-D to 3-D alignment of stereo points matched by descriptor and (b) PnP
(OpenCV's RANSAC + LM refinement) of f's points into f + 2's keypoints, both on points nearer than 20 m, against
the reference: 01 frames 0-50 against its ground truth, 00 frames 0-10 against ORB-SLAM's published estimate
(00's ground truth is a constant-speed fill there). If the VO's scale is wrong on 01 because of the VO (its
tracking, far points, keyframes), these simple estimates agree with the reference; if they run long as the VO
does, the cause is in the images or the reference.

    python benchmarks/bench_two_frame_scale.py [--data ../shared/data] [--max-depth 20,12]
"""

from __future__ import annotations

import argparse
import os

import cv2
import numpy as np
from _common import ROOT, save

from mrslam.io import KittiSequence, read_kitti
from mrslam.io.kitti import read_grey
from mrslam.vo.stereo import stereo_features
from place_recognition.verification.fitting import umeyama_batch


def near_matches(a, b, max_depth: float) -> tuple[np.ndarray, np.ndarray]:
    """Indices (ia, ib) of two frames' stereo features nearer than ``max_depth``, matched by descriptor (mutual
    nearest, OpenCV's cross-checked brute force)."""
    ia = np.flatnonzero(np.isfinite(a.points[:, 2]) & (a.points[:, 2] < max_depth))
    ib = np.flatnonzero(np.isfinite(b.points[:, 2]) & (b.points[:, 2] < max_depth))
    ms = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(a.descriptors[ia], b.descriptors[ib])
    return ia[[m.queryIdx for m in ms]], ib[[m.trainIdx for m in ms]]


def _pair(a, b, K: np.ndarray, max_depth: float, rng) -> tuple[float, float, int]:
    """(3-D to 3-D, PnP) distance moved between two frames' stereo features, and the 3-D inliers."""
    ia, ib = near_matches(a, b, max_depth)
    A, B = a.points[ia].astype(np.float64), b.points[ib].astype(np.float64)
    # 500 minimal samples at once (the verification's batched Umeyama: B = R A + t), the one most points fit
    idx = np.array([rng.choice(len(A), 3, replace=False) for _ in range(500)])
    Rs, ts, _s, ok = umeyama_batch(B[idx], A[idx], with_scale=False)
    res = np.linalg.norm(np.einsum("hij,nj->hni", Rs, A) + ts[:, None] - B[None], axis=2)
    counts = np.where(ok, (res < 0.02 * B[:, 2] + 0.02).sum(1), -1)
    best = res[int(np.argmax(counts))] < 0.02 * B[:, 2] + 0.02
    w = 1.0 / np.maximum(B[best, 2], 1.0) ** 4  # (depth noise grows as z^2)
    R, t = (x[0] for x in umeyama_batch(B[best][None], A[best][None], with_scale=False, w=w[None])[:2])
    moved_3d = float(np.linalg.norm(R.T @ t))
    kb = b.keypoints[ib].astype(np.float64)
    ok, rv, tv, inl = cv2.solvePnPRansac(A, kb, K, None, reprojectionError=2.0, iterationsCount=300)
    moved_pnp = float("nan")
    if ok:
        rv, tv = cv2.solvePnPRefineLM(A[inl.ravel()], kb[inl.ravel()], K, None, rv, tv)
        moved_pnp = float(np.linalg.norm(cv2.Rodrigues(rv)[0].T @ tv.ravel()))
    return moved_3d, moved_pnp, int(best.sum())


def stretch(root: str, name: str, n: int, reference: np.ndarray, max_depth: float, step: int = 2) -> dict:
    seq = KittiSequence.open(root, name)
    feats = {f: stereo_features(read_grey(seq.left_paths[f]), read_grey(seq.right_paths[f]), seq.calib)
             for f in range(0, n, step)}
    rng = np.random.default_rng(0)
    rows = []
    for f in range(0, n - step, step):
        d3, dp, k = _pair(feats[f], feats[f + step], seq.calib.K, max_depth, rng)
        ref = float(np.linalg.norm((np.linalg.inv(reference[f]) @ reference[f + step])[:3, 3]))
        rows.append({"frames": [f, f + step], "reference_m": round(ref, 4), "ratio_3d": round(d3 / ref, 4),
                     "ratio_pnp": round(dp / ref, 4), "inliers_3d": k})
        print(name, rows[-1], flush=True)
    return {"pairs": rows, "median_ratio_3d": float(np.median([r["ratio_3d"] for r in rows])),
            "median_ratio_pnp": float(np.nanmedian([r["ratio_pnp"] for r in rows]))}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=os.environ.get("MRSLAM_DATA", str(ROOT.parent / "shared" / "data")))
    ap.add_argument("--max-depth", default="20,12", help="depth limits (m), comma-separated: one run each")
    a = ap.parse_args()
    root = os.path.join(a.data, "kitti")
    gt01 = KittiSequence.open(root, "01").gt.poses
    orb00 = read_kitti(os.path.join(root, "estimates", "00_orbslam.txt")).poses
    res = {}
    for z in (float(x) for x in a.max_depth.split(",")):
        res[f"max_depth_{z:g}_m"] = {"01_0_50_vs_ground_truth": stretch(root, "01", 51, gt01, z),
                                      "00_0_10_vs_orbslam": stretch(root, "00", 11, orb00, z)}
    for zk, r in res.items():
        for k, v in r.items():
            print(zk, k, f"median moved / reference: 3-D to 3-D {v['median_ratio_3d']:.4f}, "
                         f"PnP {v['median_ratio_pnp']:.4f}")
    save("two_frame_scale", res)


if __name__ == "__main__":
    main()
