"""Rectified stereo: ORB matching along epipolar rows, sub-pixel refinement, triangulation.

For every left ORB keypoint, right keypoints within a row band (scaled by the
pyramid level), a disparity band and one pyramid level are compared by
Hamming distance; the best one wins if it is under the threshold and passes
the ratio test against the second best. Its column is refined to sub-pixel
precision by SAD block matching along the row with a parabola fit (as in
ORB-SLAM), and the point is triangulated in the left camera frame.
"""

from __future__ import annotations

import operator
from dataclasses import dataclass

import cv2
import numpy as np

from mrslam.io.common import StereoCalib
from mrslam.vo.features import detect_orb
from place_recognition.verification import DISPARITY_SIGMA_PX, SCALE_FACTOR  # (the depth noise model)

_OCTAVE = operator.attrgetter("octave")
RIGHT_FEATURES = 1.5  # the right image's features per left feature (its candidates for the stereo matches)


@dataclass
class StereoFeatures:
    """Features of one rectified stereo frame (left camera)."""

    keypoints: np.ndarray  # (N, 2) float32 pixel coordinates in the left image
    octaves: np.ndarray  # (N,) int8 pyramid level
    descriptors: np.ndarray  # (N, 32) uint8
    right_x: np.ndarray  # (N,) float32 matched right column, NaN where unmatched
    points: np.ndarray  # (N, 3) float32 in the left camera frame, NaN where no depth
    depth_sigma: np.ndarray | None = None  # (N,) float32 std of the depth (m), NaN where no depth

    def __len__(self) -> int:
        return len(self.keypoints)

    @property
    def has_depth(self) -> np.ndarray:
        return np.isfinite(self.points[:, 2])

    @property
    def sigma_px(self) -> np.ndarray:
        """Keypoint position uncertainty (px): the pyramid scale of its octave."""
        return SCALE_FACTOR ** self.octaves.astype(np.float32)


def keypoint_arrays(kps: list[cv2.KeyPoint]) -> tuple[np.ndarray, np.ndarray]:
    if not kps:
        return np.zeros((0, 2), np.float32), np.zeros(0, np.int8)
    pts = cv2.KeyPoint_convert(kps).reshape(-1, 2).astype(np.float32, copy=False)
    octs = np.fromiter(map(_OCTAVE, kps), np.int8, len(kps))
    return pts, octs


def match_stereo(pl: np.ndarray, ol: np.ndarray, dl: np.ndarray, pr: np.ndarray, orr: np.ndarray, dr: np.ndarray,
                 min_disp: float, max_disp: float, max_hamming: int = 75, ratio: float = 0.9,
                 row_tol: float = 2.0) -> np.ndarray:
    """Index of the right match of every left keypoint (-1 where none)."""
    n = len(pl)
    out = np.full(n, -1, np.int64)
    if n == 0 or len(pr) == 0:
        return out
    order = np.argsort(pr[:, 1])  # the right keypoints by row; ties between equal distances go to the first
    rank = np.empty(len(pr), np.int64)
    rank[order] = np.arange(len(pr))
    o_l, o_r = ol.astype(np.int8, copy=False), orr.astype(np.int8, copy=False)
    band = row_tol * SCALE_FACTOR ** ol.astype(np.float64)
    xl = np.ascontiguousarray(pl[:, 0])
    # candidates per right octave: its keypoints by row, the left keypoints at most one octave away
    parts_l, parts_r = [], []
    for o in np.unique(o_r):
        grp = order[o_r[order] == o]  # this octave's right keypoints, by row
        left = np.flatnonzero(np.abs(o_l - o) <= 1)
        if len(left) == 0:
            continue
        ry = pr[grp, 1]
        lo = np.searchsorted(ry, pl[left, 1] - band[left], "left")
        hi = np.searchsorted(ry, pl[left, 1] + band[left], "right")
        cnt = hi - lo
        tot = int(cnt.sum())
        if tot == 0:
            continue
        li = np.repeat(left, cnt)
        ri = grp[np.repeat(lo - np.concatenate([[0], np.cumsum(cnt)[:-1]]), cnt) + np.arange(tot)]
        disp = xl[li] - pr[ri, 0]
        ok = (disp >= min_disp) & (disp <= max_disp)
        parts_l.append(li[ok])
        parts_r.append(ri[ok])
    if not parts_l:
        return out
    li, ri = np.concatenate(parts_l), np.concatenate(parts_r)
    if len(li) == 0:
        return out
    c = np.bitwise_count(dl.view(np.uint64)[li] ^ dr.view(np.uint64)[ri])
    d = c[:, 0].astype(np.int64) + c[:, 1] + c[:, 2] + c[:, 3]
    # per left keypoint: the smallest distance, the first in row order among equal ones (a stable sort's pick:
    # the smallest key distance x m + row rank, unique per pair), and the smallest distance among the others
    m = len(pr)
    key = d * m + rank[ri]
    none = np.iinfo(np.int64).max
    best = np.full(n, none, np.int64)
    np.minimum.at(best, li, key)
    second = np.full(n, 1 << 20, np.int64)  # where there is no other candidate
    np.minimum.at(second, li, np.where(key == best[li], 1 << 20, d))
    best_l = np.flatnonzero(best != none)
    best_d, best_r = best[best_l] // m, order[best[best_l] % m]
    second = second[best_l]
    good = (best_d <= max_hamming) & (best_d < ratio * second)
    out[best_l[good]] = best_r[good]
    return out


def refine_disparity(left: np.ndarray, right: np.ndarray, pl: np.ndarray, xr: np.ndarray, half: int = 5,
                     search: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel right column by SAD block matching along the row + parabola fit; (xr_refined, valid)."""
    h, w = left.shape
    m = len(pl)
    if m == 0:
        return xr.astype(np.float32), np.zeros(0, bool)
    ul = np.round(pl[:, 0]).astype(int)
    vl = np.round(pl[:, 1]).astype(int)
    ur = np.round(xr).astype(int)
    valid = ((ul - half >= 0) & (ul + half < w) & (vl - half >= 0) & (vl + half < h)
             & (ur - half - search - 1 >= 0) & (ur + half + search + 1 < w))
    out = xr.astype(np.float32).copy()
    idx = np.flatnonzero(valid)
    if len(idx) == 0:
        return out, valid
    # integer SADs (exact in any order) for 8-bit images. The left patch (centre value subtracted, as
    # ORB-SLAM) and the right row band that holds every shifted patch are gathered once with the points on the
    # LAST axis, so that each shift's difference, absolute value and sum run over long contiguous rows
    exact = left.dtype == np.uint8 and right.dtype == np.uint8
    work = np.int16 if exact else np.float64
    size = 2 * half + 1
    nsh = 2 * search + 3  # the shifts -search-1..search+1: one extra on each side for the parabola at the ends
    reach = half + search + 1
    k = len(idx)
    v0, u0, r0 = vl[idx] - half, ul[idx] - half, ur[idx] - reach
    win = np.lib.stride_tricks.sliding_window_view
    patch_l = np.ascontiguousarray(win(left, (size, size))[v0, u0].transpose(1, 2, 0), dtype=work)  # (11, 11, k)
    patch_l -= patch_l[half, half]
    strip = np.ascontiguousarray(win(right, (size, size + nsh - 1))[v0, r0].transpose(1, 2, 0), dtype=work)
    centre = strip[half, half:half + nsh]  # (nsh, k): each shifted patch's centre value
    buf = np.empty((size, size, k), work)
    # 8-bit: |difference| <= 510, so a patch's SAD (<= 121 x 510 < 2^16) sums exactly in uint16
    flat = buf.reshape(size * size, k)
    acc = np.int32 if exact else np.float64
    if exact and size * size * 510 < 1 << 16:
        flat, acc = flat.view(np.uint16), np.uint16
    sad = np.empty((nsh, k), np.float32)
    for s in range(nsh):
        np.subtract(strip[:, s:s + size], centre[s], out=buf)
        np.subtract(patch_l, buf, out=buf)
        np.abs(buf, out=buf)
        sad[s] = flat.sum(axis=0, dtype=acc)
    sad = sad.T
    shifts = np.arange(-search - 1, search + 2)
    best = sad[:, 1:-1].argmin(axis=1) + 1
    ar = np.arange(k)
    d1, d2, d3 = sad[ar, best - 1], sad[ar, best], sad[ar, best + 1]
    den = 2.0 * (d1 + d3 - 2.0 * d2)
    with np.errstate(divide="ignore", invalid="ignore"):
        delta = np.where(den > 0, (d1 - d3) / den, 0.0)
    good = (np.abs(delta) < 1.0) & (best > 1) & (best < nsh - 2)
    out[idx[good]] = (ur[idx[good]] + shifts[best[good]] + delta[good]).astype(np.float32)
    valid[idx[~good]] = False
    return out, valid


def left_features(left: np.ndarray, n_features: int = 2000, fast_threshold: int = 20) -> StereoFeatures:
    """ORB features of the left image alone, no depth yet (``right_x``, ``points``, ``depth_sigma`` NaN):
    what tracking a frame needs; ``stereo_features(..., features=)`` adds the depth when a keyframe needs it."""
    kl, dl = detect_orb(left, n_features, fast_threshold=fast_threshold)
    pl, ol = keypoint_arrays(kl)
    n = len(pl)
    return StereoFeatures(pl, ol, dl, np.full(n, np.nan, np.float32), np.full((n, 3), np.nan, np.float32),
                          np.full(n, np.nan, np.float32))


def stereo_features(left: np.ndarray, right: np.ndarray, calib: StereoCalib, n_features: int = 2000,
                    min_disp: float = 0.5, max_disp: float | None = None, fast_threshold: int = 20,
                    max_depth_baselines: float = 160.0, features: StereoFeatures | None = None) -> StereoFeatures:
    """ORB features of the left image with stereo depth from the right image (``features``: the left image's
    from :func:`left_features`, with the same ``n_features`` and ``fast_threshold``, not detected again)."""
    if features is None:
        features = left_features(left, n_features, fast_threshold)
    pl, ol, dl = features.keypoints, features.octaves, features.descriptors
    kr, dr = detect_orb(right, int(n_features * RIGHT_FEATURES), fast_threshold=fast_threshold)
    pr, orr = keypoint_arrays(kr)
    if not max_disp:
        max_disp = calib.fx * calib.baseline / 0.3  # nearest point 0.3 m... capped by the image
        max_disp = min(max_disp, calib.width / 2)
    match = match_stereo(pl, ol, dl, pr, orr, dr, min_disp, max_disp)
    right_x = np.full(len(pl), np.nan, np.float32)
    has = match >= 0
    right_x[has] = pr[match[has], 0]
    ref, valid = refine_disparity(left, right, pl[has], right_x[has])
    right_x[has] = np.where(valid, ref, np.nan)
    disp = pl[:, 0] - right_x
    pos = disp > 0  # (NaN where unmatched; a zero disparity is a point at infinity: no depth)
    Z = np.where(pos, calib.fx * calib.baseline / np.where(pos, disp, 1.0), np.nan)
    ok = np.isfinite(Z) & (disp >= min_disp) & (Z > 0) & (Z < max_depth_baselines * calib.baseline)
    points = np.full((len(pl), 3), np.nan, np.float32)
    points[ok, 2] = Z[ok]
    points[ok, 0] = (pl[ok, 0] - calib.cx) * Z[ok] / calib.fx
    points[ok, 1] = (pl[ok, 1] - calib.cy) * Z[ok] / calib.fy
    right_x[~ok] = np.nan
    # depth std from the disparity std (half a pixel, times the octave's scale): sigma_Z = Z^2 sigma_d / (f b)
    sig_d = DISPARITY_SIGMA_PX * SCALE_FACTOR ** ol.astype(np.float32)
    depth_sigma = np.where(ok, points[:, 2] ** 2 * sig_d / (calib.fx * calib.baseline), np.nan).astype(np.float32)
    return StereoFeatures(pl, ol, dl, right_x, points, depth_sigma)
