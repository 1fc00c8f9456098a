"""ORB features with a good spread over the image (OpenCV FAST + ORB on a pyramid, grid bucketing)."""

from __future__ import annotations

import functools
import operator

import cv2
import numpy as np

from place_recognition.verification import SCALE_FACTOR

_RESPONSE = operator.attrgetter("response")
# candidates detected per feature kept (the grid's bucketing picks among them), and how OpenCV ranks them
OVERSAMPLE = 3
SCORE_TYPE = cv2.ORB_HARRIS_SCORE


@functools.lru_cache(maxsize=16)
def _orb(n_candidates: int, fast_threshold: int) -> cv2.ORB:
    """The detector (one per setting and process: its parameters never change, it holds no per-image state)."""
    return cv2.ORB_create(nfeatures=n_candidates, scaleFactor=SCALE_FACTOR, nlevels=8, edgeThreshold=19,
                          scoreType=SCORE_TYPE, fastThreshold=fast_threshold, patchSize=31)


def bucket(pts: np.ndarray, resp: np.ndarray, width: int, height: int, n_features: int,
           grid: tuple[int, int] = (8, 4)) -> np.ndarray:
    """Indices (ascending) of ``n_features`` of the keypoints at ``pts`` with responses ``resp``: each grid cell's
    strongest, a fair share each, the rest of the count to the strongest left anywhere; equal responses are
    taken in index order."""
    gx, gy = grid
    cell = (np.minimum((pts[:, 0] * gx / width).astype(np.int16), gx - 1)
            + gx * np.minimum((pts[:, 1] * gy / height).astype(np.int16), gy - 1))
    by_resp = np.argsort(-resp, kind="stable")  # strongest first, equals by index
    order = by_resp[np.argsort(cell[by_resp], kind="stable")]  # by cell, strongest first
    sorted_cells = cell[order]
    rank = np.empty(len(pts), np.int64)
    rank[order] = np.arange(len(pts)) - np.searchsorted(sorted_cells, sorted_cells, side="left")
    chosen = rank < n_features // (gx * gy)
    extra = n_features - int(np.count_nonzero(chosen))
    if extra > 0:
        chosen[by_resp[~chosen[by_resp]][:extra]] = True
    return np.flatnonzero(chosen)


def detect_orb(img: np.ndarray, n_features: int = 2000, grid: tuple[int, int] = (8, 4),
               fast_threshold: int = 20) -> tuple[list[cv2.KeyPoint], np.ndarray]:
    """Detect up to ``n_features`` ORB keypoints spread over a grid of cells; returns (keypoints, descriptors).

    Keypoints are over-detected, then the strongest are kept per cell (a fair
    share each, leftovers to the strongest anywhere, :func:`bucket`), so that texture-rich
    areas do not take every feature.
    """
    orb = _orb(int(n_features * OVERSAMPLE), fast_threshold)
    kps = orb.detect(img, None)
    if not kps:
        orb_low = cv2.ORB_create(nfeatures=n_features, fastThreshold=max(1, fast_threshold // 3))
        kps = orb_low.detect(img, None)
    if len(kps) > n_features:
        h, w = img.shape[:2]
        pts = cv2.KeyPoint_convert(kps).astype(np.float64)  # the float32 coordinates, as k.pt holds them
        resp = np.fromiter(map(_RESPONSE, kps), np.float64, len(kps))  # (a C getter: a third faster than a loop)
        kps = [kps[i] for i in bucket(pts, resp, w, h, n_features, grid).tolist()]
    kps, desc = orb.compute(img, kps)
    if desc is None:
        return [], np.zeros((0, 32), np.uint8)
    return list(kps), desc
