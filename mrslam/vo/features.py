"""ORB features with a good spread over the image (OpenCV FAST + ORB on a pyramid, grid bucketing)."""

from __future__ import annotations

import operator

import cv2
import numpy as np

from place_recognition.verification import SCALE_FACTOR

_RESPONSE = operator.attrgetter("response")
# candidates detected per feature kept (the grid's bucketing picks among them), and how OpenCV ranks them
OVERSAMPLE = 3
SCORE_TYPE = cv2.ORB_HARRIS_SCORE


def detect_orb(img: np.ndarray, n_features: int = 2000, grid: tuple[int, int] = (8, 4),
               fast_threshold: int = 20) -> tuple[list[cv2.KeyPoint], np.ndarray]:
    """Detect up to ``n_features`` ORB keypoints spread over a grid of cells; returns (keypoints, descriptors).

    Keypoints are over-detected, then the strongest are kept per cell (a fair
    share each, leftovers to the strongest anywhere), so that texture-rich
    areas do not take every feature.
    """
    orb = cv2.ORB_create(nfeatures=int(n_features * OVERSAMPLE), scaleFactor=SCALE_FACTOR, nlevels=8,
                         edgeThreshold=19, scoreType=SCORE_TYPE, fastThreshold=fast_threshold, patchSize=31)
    kps = orb.detect(img, None)
    if not kps:
        orb_low = cv2.ORB_create(nfeatures=n_features, fastThreshold=max(1, fast_threshold // 3))
        kps = orb_low.detect(img, None)
    if len(kps) > n_features:
        h, w = img.shape[:2]
        gx, gy = grid
        pts = cv2.KeyPoint_convert(kps).astype(np.float64)  # the float32 coordinates, as k.pt holds them
        resp = np.fromiter(map(_RESPONSE, kps), np.float64, len(kps))  # (a C getter: a third faster than a loop)
        cell = (np.minimum((pts[:, 0] * gx / w).astype(int), gx - 1)
                + gx * np.minimum((pts[:, 1] * gy / h).astype(int), gy - 1))
        order = np.lexsort((-resp, cell))  # by cell, strongest first
        rank = np.empty(len(kps), int)
        sorted_cells = cell[order]
        first = np.searchsorted(sorted_cells, sorted_cells, side="left")
        rank[order] = np.arange(len(kps)) - first
        share = n_features // (gx * gy)
        chosen = rank < share
        rest = np.flatnonzero(~chosen)
        extra = n_features - int(chosen.sum())
        if extra > 0 and len(rest):
            chosen[rest[np.argsort(-resp[rest])[:extra]]] = True
        kps = [kps[i] for i in np.flatnonzero(chosen).tolist()]
    kps, desc = orb.compute(img, kps)
    if desc is None:
        return [], np.zeros((0, 32), np.uint8)
    return list(kps), desc
