"""A ground-truth-free check of the stereo scale on real KITTI (issue 35): the camera's height above the road,
from dense stereo (OpenCV's SGBM) and from the VO's own stereo features, on 01 frames 0-50 and 00 frames 0-10.
KITTI's cameras are mounted about 1.65 m above the road. The height checks the stereo SCALE (f x baseline);
it does not see a disparity OFFSET: a plane's disparities are linear in (u, v), an offset adds a constant to
them, and the result is a plane at nearly the same height, pitched (0.2-0.3 deg per pixel here). With
``--offsets 0,1`` every frame is also measured with the dense disparities moved by 1 px, to show it.

    python benchmarks/bench_road_height.py [--data ../shared/data] [--offsets 0,1]

Per frame: the points below the horizon (v > cy + 40 px) 4-25 m away, a RANSAC plane (normal within 25 deg of
the camera's y axis, 5 cm), refitted on its inliers; the height is the camera's distance to it.
"""

from __future__ import annotations

import argparse
import os

import cv2
import numpy as np
from _common import ROOT, save

from mrslam.io import KittiSequence
from mrslam.io.kitti import read_grey
from mrslam.vo.stereo import stereo_features


def plane_fit(P: np.ndarray, iters: int = 400, thr: float = 0.05, seed: int = 0) -> tuple[float, int, np.ndarray]:
    """The distance of the origin to the dominant near-horizontal plane of ``P`` (N, 3), its inliers, and its unit
    normal (pointing down the camera's y axis; NaN when there is no plane)."""
    rng = np.random.default_rng(seed)
    best = None
    for _ in range(iters):
        s = P[rng.choice(len(P), 3, replace=False)]
        n = np.cross(s[1] - s[0], s[2] - s[0])
        if np.linalg.norm(n) < 1e-9:
            continue
        n /= np.linalg.norm(n)
        if abs(n[1]) < 0.9:
            continue
        inl = np.abs(P @ n - n @ s[0]) < thr
        if best is None or inl.sum() > best.sum():
            best = inl
    if best is None:
        return float("nan"), 0, np.full(3, np.nan)
    Q = P[best]
    c = Q.mean(0)
    n = np.linalg.svd(Q - c)[2][2]
    n = n if n[1] >= 0 else -n
    return float(abs(n @ c)), int(best.sum()), n


def pitch_deg(n: np.ndarray) -> float:
    """The road plane's normal tilted forward from the camera's y axis (deg)."""
    return float(np.degrees(np.arctan2(n[2], n[1])))


def road_points(u, v, Z, calib) -> np.ndarray:
    P = np.stack([(u - calib.cx) * Z / calib.fx, (v - calib.cy) * Z / calib.fy, Z], 1)
    return P[(v > calib.cy + 40) & (Z > 4) & (Z < 25)]


def heights(root: str, name: str, frames, offsets=(0.0,)) -> dict:
    seq = KittiSequence.open(root, name)
    c = seq.calib
    sgbm = cv2.StereoSGBM_create(minDisparity=0, numDisparities=128, blockSize=5, P1=8 * 25, P2=32 * 25,
                                 uniquenessRatio=10, mode=cv2.STEREO_SGBM_MODE_HH)
    rows = []
    for f in frames:
        L, R = read_grey(seq.left_paths[f]), read_grey(seq.right_paths[f])
        disp = sgbm.compute(L, R).astype(np.float32) / 16.0
        v, u = np.mgrid[0:disp.shape[0], 0:disp.shape[1]]
        sel = (disp > 10) & (u > 200) & (u < disp.shape[1] - 200)
        dense = {}
        for off in offsets:
            P = road_points(u[sel].astype(float), v[sel].astype(float), c.fx * c.baseline / (disp[sel] + off), c)
            P = P[np.random.default_rng(1).choice(len(P), min(5000, len(P)), replace=False)]
            dense[off] = plane_fit(P)
        h_dense, n_dense, normal = dense[offsets[0]]
        sf = stereo_features(L, R, c)
        ok = np.isfinite(sf.points[:, 2])
        kp, Z = sf.keypoints[ok].astype(float), sf.points[ok, 2].astype(float)
        Pf = road_points(kp[:, 0], kp[:, 1], Z, c)
        h_feat, n_feat = plane_fit(Pf)[:2] if len(Pf) >= 20 else (float("nan"), 0)
        rows.append({"frame": int(f), "sgbm_m": round(h_dense, 3), "sgbm_inliers": n_dense,
                     "sgbm_pitch_deg": round(pitch_deg(normal), 3),
                     "features_m": round(h_feat, 3), "features_inliers": n_feat})
        for off in offsets[1:]:
            rows[-1][f"sgbm_offset_{off:g}px_m"] = round(dense[off][0], 3)
            rows[-1][f"sgbm_offset_{off:g}px_pitch_deg"] = round(pitch_deg(dense[off][2]), 3)
        print(name, rows[-1], flush=True)
    return {"frames": rows, "sgbm_median_m": float(np.nanmedian([r["sgbm_m"] for r in rows])),
            "features_median_m": float(np.nanmedian([r["features_m"] for r in rows]))}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=os.environ.get("MRSLAM_DATA", str(ROOT.parent / "shared" / "data")))
    ap.add_argument("--offsets", default="0", help="disparity offsets (px) added to the dense disparities, "
                                                     "comma-separated, the first the reported one (e.g. 0,1)")
    a = ap.parse_args()
    root = os.path.join(a.data, "kitti")
    offs = tuple(float(x) for x in a.offsets.split(","))
    res = {"01_0_50": heights(root, "01", range(0, 51, 5), offs), "00_0_10": heights(root, "00", range(0, 11, 2), offs)}
    for k, v in res.items():
        print(k, f"median camera height: dense stereo {v['sgbm_median_m']:.3f} m, "
                 f"the VO's features {v['features_median_m']:.3f} m")
    save("road_height", res)


if __name__ == "__main__":
    main()
