"""Tests that an accepted pose is the one the matches support, and a covariance that says how well its inliers
agree with each other (issue 36):

- the second hypothesis: RANSAC again on the descriptor matches the pose does not explain; a clearly different
  pose that explains nearly as many of them says the place is ambiguous (repeated texture, two structures);
- the split-half consistency: the pose re-estimated on each half of the inliers (split across a's image);
  halves that disagree beyond what the information predicts mean the inliers are not one rigid motion seen with
  the modelled noise (an aliased patch, biased depths), and the covariance is widened by their disagreement.
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np

from place_recognition.verification.fitting import Correspondences, _ransac, _refit, grid_cells
from place_recognition.verification.records import FrameFeatures, VerificationParams
from place_recognition.verification.sim3 import _information, sim3_refine
from place_recognition.verification.stereo_ba import _disparity_sigmas, stereo_pose_information, stereo_two_view_ba


def pose_difference(T1: np.ndarray, T2: np.ndarray) -> tuple[float, float]:
    """(translation m, rotation deg) of T1^-1 T2 (scale removed)."""
    s1, s2 = (float(np.cbrt(np.linalg.det(T[:3, :3]))) for T in (T1, T2))
    R1, R2 = T1[:3, :3] / s1, T2[:3, :3] / s2
    dt = float(np.linalg.norm(R1.T @ (T2[:3, 3] - T1[:3, 3]) / s1))
    return dt, math.degrees(float(np.linalg.norm(cv2.Rodrigues(R1.T @ R2)[0])))


def second_hypothesis(c0: Correspondences, T: np.ndarray, a: FrameFeatures, b: FrameFeatures, K: np.ndarray,
                      p: VerificationParams) -> str:
    """Why the descriptor matches ``c0`` support a second pose beside T (a rejection reason), or ''.

    The matches T explains are set aside and RANSAC runs on the rest; the second pose counts when it explains
    at least ``p.second_ratio`` x as many of the matches as T does and lies more than ``p.second_min_t_m`` or
    ``p.second_min_deg`` from T (a nearly equal pose is T's own support, gated out by noise)."""
    if p.second_ratio <= 0 or len(c0) == 0:
        return ""
    s = float(np.cbrt(np.linalg.det(T[:3, :3])))
    explained = c0.inliers((T[:3, :3] / s)[None], T[:3, 3][None], np.array([s]), K)[0]
    n1 = int(explained.sum())
    need = max(p.min_initial_inliers, int(math.ceil(p.second_ratio * n1)))
    rest = c0.select(~explained)
    if len(rest) < max(need, 3):
        return ""
    # only a pose with at least ``need`` of the rest counts: as many samples as find one at p.confidence
    w = need / len(rest)
    its = int(math.ceil(math.log(1 - p.confidence) / math.log(max(1e-12, 1 - w**3)))) if w < 1 else 1
    rs = _ransac(rest, a, b, K, dataclasses.replace(p, max_iterations=max(1, min(p.max_iterations, its))))
    if rs.mask is None or rs.n < need:
        return ""
    fit = rs.fit if rs.fit is not None else _refit(rest, rs.mask, a, b, K, p.fix_scale)
    if not fit.ok:
        return ""
    dt, dr = pose_difference(T, fit.T)
    if dt > p.second_min_t_m or dr > p.second_min_deg:
        return (f"ambiguous: a second pose {dt:.2f} m / {dr:.1f} deg away explains {rs.n} of the matches "
                f"(the pose {n1})")
    return ""


def split_inflation(T: np.ndarray, info: np.ndarray, halves: tuple[np.ndarray, np.ndarray], refine,
                    p: VerificationParams) -> tuple[np.ndarray, float]:
    """(information widened by the halves' disagreement, its chi-square) for a pose T with information
    ``info`` (6x6 or 7x7, rotation then translation in a right perturbation T Exp(xi)).

    ``halves``: two disjoint inlier selections; ``refine(T, sel)``: (the pose re-estimated on a selection, its
    information). The difference d of the halves' poses has the covariance C1 + C2 (independent halves; a
    half's information is not half of the whole's: half the image constrains some directions far less), so
    chi2 = d^T (C1 + C2)^-1 d. Over ``p.split_chi2`` the covariance gains d d^T and the information returned
    is its inverse: the whole's pose is not the halves' mean (the fit trades rotation against translation to
    absorb the disagreement; on a synthetic scene whose halves are 2 cm apart it is 2 cm off), so the whole
    disagreement, not the spread about the mean, is what its error can reach."""
    (T1, I1), (T2, I2) = refine(T, halves[0]), refine(T, halves[1])
    E = np.linalg.inv(T1) @ T2
    se = float(np.cbrt(np.linalg.det(E[:3, :3])))
    d = np.zeros(len(info))
    d[:3] = cv2.Rodrigues(E[:3, :3] / se)[0].ravel()
    d[3:6] = E[:3, 3]  # (s1 R1)^-1 (t2 - t1): the right perturbation of T1
    if len(d) == 7:
        d[6] = math.log(se)
    try:
        C = np.linalg.inv(I1) + np.linalg.inv(I2)
        chi2 = float(d @ np.linalg.solve(C, d))
    except np.linalg.LinAlgError:
        return info, float("nan")
    if not math.isfinite(chi2) or chi2 <= p.split_chi2:
        return info, chi2
    try:
        return np.linalg.inv(np.linalg.inv(info) + np.outer(d, d)), chi2
    except np.linalg.LinAlgError:
        return info, chi2


def image_halves(k: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two halves of keypoints ``k`` (N, 2) split at the median along the image axis of their wider spread."""
    ax = int(np.argmax(k.max(0) - k.min(0)))
    order = np.argsort(k[:, ax], kind="stable")
    return order[: len(k) // 2], order[len(k) // 2:]


def split_check(T: np.ndarray, info: np.ndarray, m: Correspondences, a: FrameFeatures, b: FrameFeatures,
                 K: np.ndarray, p: VerificationParams, metric: bool, checks: dict) -> np.ndarray:
    """The information widened by the disagreement of the pose re-estimated on each image half of the inliers
    ``m`` (:func:`split_inflation`): the stereo BA in SE(3), the Sim(3)
    refinement with a monocular side; unchanged otherwise."""
    if not math.isfinite(p.split_chi2) or len(m) < 2 * max(6, p.min_initial_inliers):
        return info
    cap = max(6, p.ba_max_points // 2)

    def pick(sel: np.ndarray) -> Correspondences:
        if len(sel) > cap:  # evenly over depth, as the final BA
            sel = sel[np.argsort(m.Pa[sel, 2], kind="stable")[np.linspace(0, len(sel) - 1, cap).round().astype(int)]]
        return m.select(sel)

    if metric:
        def refine(T0, sel):
            h = pick(sel)
            da, db = _disparity_sigmas(a, b, h.pairs)
            T1 = stereo_two_view_ba(T0, h.Pa, h.ka, h.sa, a.fb, h.Pb, h.kb, h.sb, b.fb, K,
                                    iterations=p.ba_iterations, da=da, db=db)
            return T1, stereo_pose_information(T1, h.Pa, h.ka, h.sa, a.fb, h.Pb, h.kb, h.sb, b.fb, K, da=da, db=db)
    elif not p.fix_scale and p.checks_sim3:
        def refine(T0, sel):
            h = pick(sel)
            T1 = sim3_refine(T0, h.Pa, h.Pb, h.ka, h.kb, h.sa, h.sb, K)
            return T1, _information(T1, h.Pa, h.Pb, h.ka, h.kb, h.sa, h.sb, K, with_scale=True)
    else:
        return info
    out, chi2 = split_inflation(T, info, image_halves(m.ka), refine, p)
    checks["split_chi2"], checks["split_inflated"] = chi2, out is not info
    return out


def _in_view(P: np.ndarray, T: np.ndarray, K: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> int:
    """How many of the points P (frame x) the pose T (x_y = T x_x) puts in front of camera y and inside the
    image box [lo, hi] (px)."""
    Q = P @ T[:3, :3].T + T[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * Q[:, 0] / Q[:, 2] + K[0, 2]
        v = K[1, 1] * Q[:, 1] / Q[:, 2] + K[1, 2]
    ok = (Q[:, 2] > 0.1) & (u >= lo[0]) & (u <= hi[0]) & (v >= lo[1]) & (v <= hi[1])
    return int(ok.sum())


def visibility(T: np.ndarray, a: FrameFeatures, b: FrameFeatures, K: np.ndarray, n_in: int) -> tuple[float, float]:
    """(of a's 3-D points the pose puts inside b's image and in front of it, the share matched as inliers; the
    same for b's points in a's image). The image is the box of the frame's own keypoints (the image size is
    not in the features). A right pose brings every point both frames see onto its match, so most of them are
    inliers; a wrong pose fitting a subset of the scene puts the rest of the shared view in the image too, on
    keypoints that do not match it."""
    out = []
    for x, y, G in ((a, b, np.linalg.inv(T)), (b, a, T)):
        P = x.points[np.isfinite(x.points).all(1)].astype(np.float64)
        ky = y.keypoints.astype(np.float64)
        n = _in_view(P, G, K, ky.min(0), ky.max(0)) if len(P) and len(ky) else 0
        out.append(min(1.0, n_in / n) if n else 1.0)
    return out[0], out[1]


def coverage(k_in: np.ndarray, k_all: np.ndarray, cells: tuple[int, int] = (8, 6)) -> tuple[float, float]:
    """(the share of the grid cells holding any of the frame's keypoints ``k_all`` that hold an inlier
    ``k_in``; the area of the inliers' convex hull over the area of all keypoints' hull)."""
    if len(k_in) < 3 or len(k_all) < 3:
        return 0.0, 0.0
    held = np.unique(grid_cells(k_all, k_all, cells))
    cell = len(np.intersect1d(np.unique(grid_cells(k_in, k_all, cells)), held, assume_unique=True)) / max(1, len(held))
    h_in = cv2.contourArea(cv2.convexHull(k_in.astype(np.float32)))
    h_all = cv2.contourArea(cv2.convexHull(k_all.astype(np.float32)))
    return cell, float(h_in / h_all) if h_all > 0 else 0.0


def floored_information(info: np.ndarray, p: VerificationParams) -> np.ndarray:
    """The information of the covariance plus a systematic floor: ``p.floor_deg`` (rotation, per axis) and
    ``p.floor_t_m`` (translation, per axis) of independent variance, what the measurement model does not
    hold (calibration, the depths' bias, the reference's own error); the scale's entry (7x7) unchanged.
    Symmetric positive definite whenever ``info`` is."""
    if p.floor_t_m <= 0 and p.floor_deg <= 0:
        return info
    F = np.zeros(len(info))
    F[:3], F[3:6] = math.radians(p.floor_deg) ** 2, p.floor_t_m ** 2
    cov = np.linalg.inv(info) + np.diag(F)
    out = np.linalg.inv(cov)
    return 0.5 * (out + out.T)
