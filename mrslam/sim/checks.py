"""Physical checks of rendered sequences: texture (ORB count and spread), epipolar geometry,
stereo depth against rendered depth, and revisit similarity. Used by tests and benchmarks."""

from __future__ import annotations

import cv2
import numpy as np

from mrslam.io.common import StereoCalib


def orb_spread(img: np.ndarray, n: int = 2000, grid: tuple[int, int] = (8, 4)) -> tuple[int, float]:
    """(keypoints found by plain ORB, fraction of grid cells holding at least one)."""
    kps = cv2.ORB_create(n).detect(img, None)
    h, w = img.shape
    cells = {(min(int(k.pt[0] * grid[0] / w), grid[0] - 1), min(int(k.pt[1] * grid[1] / h), grid[1] - 1))
             for k in kps}
    return len(kps), len(cells) / (grid[0] * grid[1])


def _matches(a: np.ndarray, b: np.ndarray, n: int = 2000, ratio: float = 0.8):
    orb = cv2.ORB_create(n)
    ka, da = orb.detectAndCompute(a, None)
    kb, db = orb.detectAndCompute(b, None)
    if da is None or db is None or len(ka) < 2 or len(kb) < 2:
        return np.zeros((0, 2)), np.zeros((0, 2))
    knn = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(da, db, k=2)
    good = [m[0] for m in knn if len(m) == 2 and m[0].distance < ratio * m[1].distance]
    pa = np.array([ka[m.queryIdx].pt for m in good]).reshape(-1, 2)
    pb = np.array([kb[m.trainIdx].pt for m in good]).reshape(-1, 2)
    return pa, pb


def sampson_errors(img_a: np.ndarray, img_b: np.ndarray, T_w_a: np.ndarray, T_w_b: np.ndarray,
                   K: np.ndarray) -> np.ndarray:
    """Sampson distances (px) of ORB matches a-b under the fundamental matrix of the true poses."""
    pa, pb = _matches(img_a, img_b)
    if len(pa) == 0:
        return np.zeros(0)
    T = np.linalg.inv(T_w_b) @ T_w_a  # a -> b
    R, t = T[:3, :3], T[:3, 3]
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    Ki = np.linalg.inv(K)
    F = Ki.T @ tx @ R @ Ki
    xa = np.c_[pa, np.ones(len(pa))]
    xb = np.c_[pb, np.ones(len(pb))]
    Fxa = xa @ F.T
    Ftxb = xb @ F
    num = np.einsum("ij,ij->i", xb, Fxa) ** 2
    den = Fxa[:, 0] ** 2 + Fxa[:, 1] ** 2 + Ftxb[:, 0] ** 2 + Ftxb[:, 1] ** 2
    return np.sqrt(num / den)


def stereo_depth_ratio(left: np.ndarray, right: np.ndarray, depth: np.ndarray, calib: StereoCalib) -> np.ndarray:
    """Stereo depth of ORB left-right matches divided by the rendered depth at the same pixel."""
    from mrslam.vo.stereo import stereo_features

    sf = stereo_features(left, right, calib)
    ok = sf.has_depth
    u = np.round(sf.keypoints[ok]).astype(int)
    z_true = depth[u[:, 1], u[:, 0]]
    good = np.isfinite(z_true) & (z_true > 0)
    return sf.points[ok, 2][good] / z_true[good]


def revisit_inliers(a: np.ndarray, b: np.ndarray) -> int:
    """ORB matches between two images that pass fundamental-matrix RANSAC."""
    pa, pb = _matches(a, b)
    if len(pa) < 8:
        return 0
    _F, mask = cv2.findFundamentalMat(pa, pb, cv2.FM_RANSAC, 1.0, 0.999)
    return 0 if mask is None else int(mask.sum())
