"""Robust fitting: batched Umeyama, the two-image inlier gate, a hypothesis from inliers (Umeyama then PnP),
and the batched 3-point LO-RANSAC over a set of correspondences."""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from place_recognition.verification.records import CHI2_1_95, CHI2_2_95, SCALE_FACTOR, FrameFeatures, VerificationParams


def umeyama_batch(A: np.ndarray, B: np.ndarray, with_scale: bool, w: np.ndarray | None = None,
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Batched Umeyama: (H, k, 3) points B -> A: R (H,3,3), t (H,3), s (H,), ok (H,) non-degenerate.

    ``w`` (H, k): optional point weights (e.g. inverse depth variances), normalised per batch.
    """
    k = A.shape[1]
    if w is None:
        ma, mb = A.mean(1, keepdims=True), B.mean(1, keepdims=True)
        wk = None
    else:
        wk = np.asarray(w, np.float64) / np.maximum(np.asarray(w, np.float64).sum(1, keepdims=True), 1e-300)
        ma = (wk[..., None] * A).sum(1, keepdims=True)
        mb = (wk[..., None] * B).sum(1, keepdims=True)
    xa, xb = A - ma, B - mb
    if wk is not None:  # weighted second moments: the same formulas with sqrt(w k) folded into the points
        sw = np.sqrt(wk * k)[..., None]
        xa, xb = xa * sw, xb * sw
    C = np.einsum("hki,hkj->hij", xa, xb) / k
    finite = np.isfinite(C).all((1, 2))
    C = np.where(finite[:, None, None], C, 0.0)
    U, D, Vt = np.linalg.svd(C)
    S = np.tile(np.eye(3), (len(A), 1, 1))
    S[np.linalg.det(U) * np.linalg.det(Vt) < 0, 2, 2] = -1
    R = U @ S @ Vt
    var_b = (xb**2).sum((1, 2)) / A.shape[1]
    ok = finite & (D[:, 1] > 1e-6 * np.maximum(D[:, 0], 1e-12)) & (var_b > 1e-12)
    s = np.einsum("hi,hii->h", D, S) / np.where(var_b > 0, var_b, 1) if with_scale else np.ones(len(A))
    ok &= s > 0
    t = ma[:, 0] - s[:, None] * np.einsum("hij,hj->hi", R, mb[:, 0])
    return R, t, s, ok


def _project(K: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    z = P[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * P[..., 0] / z + K[0, 2]
        v = K[1, 1] * P[..., 1] / z + K[1, 2]
    return np.stack([u, v], -1), z > 1e-6


def _transfer_sigma2(P_in: np.ndarray, D: np.ndarray, rel_sigma: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Variance (px^2) of the projection of P_in = D + t caused by a relative depth error along D."""
    z = P_in[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        du = K[0, 0] / z * (D[..., 0] - P_in[..., 0] / z * D[..., 2])
        dv = K[1, 1] / z * (D[..., 1] - P_in[..., 1] / z * D[..., 2])
    return (du**2 + dv**2) * rel_sigma[None] ** 2


def _inliers(R, t, s, Pa, Pb, ka, kb, va, vb, K, rel_a=None, rel_b=None, fb_a=None, fb_b=None):
    """Boolean (H, M): b's points reprojected into a and a's into b both within a chi-square bound.

    ``va``/``vb``: keypoint variances (px^2, from the octave); ``rel_a``/``rel_b``: relative depth
    std of the points, whose effect on the transferred projection widens the bound. ``fb_a``/``fb_b`` (both
    frames stereo, with ``rel_a``/``rel_b``): the transferred point's disparity must agree with the frame's own
    as well (:func:`_disparity_agrees`).
    """
    Rt = np.transpose(R, (0, 2, 1))
    # (batched matrix products: the same as einsum "hij,mj->hmi", several times faster)
    Db = s[:, None, None] * np.matmul(Pb[None], Rt)
    Pb_in_a = Db + t[:, None, :]
    ua, fa = _project(K, Pb_in_a)
    Pa_in_b = np.matmul(Pa[None] - t[:, None, :], R) / s[:, None, None]
    ub, fb = _project(K, Pa_in_b)
    ea = ((ua - ka[None]) ** 2).sum(-1)
    eb = ((ub - kb[None]) ** 2).sum(-1)
    bound_a = va[None] + (0 if rel_b is None else _transfer_sigma2(Pb_in_a, Db, rel_b, K))
    if rel_a is None:
        bound_b = vb[None]
    else:
        Da = np.matmul(Pa[None], R) / s[:, None, None]
        bound_b = vb[None] + _transfer_sigma2(Pa_in_b, Da, rel_a, K)
    ok = fa & fb & (ea < CHI2_2_95 * bound_a) & (eb < CHI2_2_95 * bound_b)
    if fb_a and fb_b:  # (Correspondences.of sets them only with both depth stds: Da was computed above)
        ok &= _disparity_agrees(Pb_in_a, Db, Pa[:, 2], rel_a, rel_b, fb_a)
        ok &= _disparity_agrees(Pa_in_b, Da, Pb[:, 2], rel_b, rel_a, fb_b)
    return ok


def _disparity_agrees(P_in: np.ndarray, D: np.ndarray, z_own: np.ndarray, rel_own: np.ndarray,
                      rel_other: np.ndarray, fb: float) -> np.ndarray:
    """(H, M): the other frame's points moved into this one (``P_in`` = ``D`` + t) have the disparity this
    frame measured (fb / ``z_own``) within a 1-dof chi-square bound (95 %). Its variance: this frame's
    disparity variance plus the other depth's error moved in (a depth error along the other camera's ray changes
    the depth here by D_z times its relative error). The keypoints' gate alone never compares depths: a match whose two
    stereo depths disagree under the pose counts as its inlier when the keypoints fit (along a ray, a depth
    error barely moves the reprojection when the cameras are close). Measured on real EuRoC pairs (issue 36,
    benchmarks/results/README.md): fewer accepted poses off by more than 5 cm, one wrong pose (39 cm) fewer."""
    z_in = P_in[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        d_pred = fb / z_in
        d_own = fb / z_own[None]
        s_own = rel_own[None] * d_own  # sigma_d = sigma_z fb / z^2 = rel fb / z
        s_in = d_pred / z_in * np.abs(D[..., 2]) * rel_other[None]
        return (d_pred - d_own) ** 2 < CHI2_1_95 * (s_own**2 + s_in**2)


def grid_cells(k: np.ndarray, k_all: np.ndarray, cells: tuple[int, int] = (8, 6)) -> np.ndarray:
    """The flat index of the grid cell holding each keypoint of ``k``: ``cells`` (columns, rows) over the box of the
    frame's keypoints ``k_all`` (the grid of the coverage check and of the cell cap)."""
    lo, hi = k_all.min(0), k_all.max(0)
    g = np.clip(((k - lo) / np.maximum(hi - lo, 1e-9) * np.array(cells)).astype(int), 0, np.array(cells) - 1)
    return g[:, 0] * cells[1] + g[:, 1]


def _depth_weights(a: FrameFeatures, b: FrameFeatures, pairs: np.ndarray) -> np.ndarray:
    """Inverse variance of each correspondence's 3-D difference along depth (ones without depth stds)."""
    if a.depth_sigma is None or b.depth_sigma is None:
        return np.ones(len(pairs))
    v = a.depth_sigma[pairs[:, 0]].astype(np.float64) ** 2 + b.depth_sigma[pairs[:, 1]].astype(np.float64) ** 2
    return 1.0 / (v + 1e-6)


def _symmetric_scale(Pa: np.ndarray, Pb: np.ndarray, a: FrameFeatures, b: FrameFeatures, pairs: np.ndarray) -> float:
    """Scale between two point sets, weighted by depth precision and symmetric in a and b.

    Umeyama's least-squares scale is biased low when b's points are noisy (the
    noise inflates b's spread); the ratio of the weighted spreads is not.
    """
    w = _depth_weights(a, b, pairs)
    w = w / w.sum()
    xa = Pa - (w[:, None] * Pa).sum(0)
    xb = Pb - (w[:, None] * Pb).sum(0)
    vb = float((w * (xb**2).sum(1)).sum())
    return math.sqrt(float((w * (xa**2).sum(1)).sum()) / vb) if vb > 0 else float("nan")



@dataclass
class Correspondences:
    """Correspondences ``pairs`` (ia, ib) between points with depth and their arrays (float64): points,
    keypoints, keypoint sigmas (px, the octave's scale) and variances, relative depth stds (or None)."""

    pairs: np.ndarray
    Pa: np.ndarray
    Pb: np.ndarray
    ka: np.ndarray
    kb: np.ndarray
    sa: np.ndarray
    sb: np.ndarray
    va: np.ndarray
    vb: np.ndarray
    rel_a: np.ndarray | None
    rel_b: np.ndarray | None
    # both frames stereo, their constants fx * baseline: the inlier gate checks the disparity too (None: not)
    fb_a: float | None = None
    fb_b: float | None = None

    @classmethod
    def of(cls, a: FrameFeatures, b: FrameFeatures, pairs: np.ndarray, disparity: bool = False) -> Correspondences:
        """``disparity``: gate on the disparity too when both frames are stereo with depth stds."""
        Pa = a.points[pairs[:, 0]].astype(np.float64)
        Pb = b.points[pairs[:, 1]].astype(np.float64)
        ka = a.keypoints[pairs[:, 0]].astype(np.float64)
        kb = b.keypoints[pairs[:, 1]].astype(np.float64)
        sa = SCALE_FACTOR ** a.octaves[pairs[:, 0]].astype(np.float64)
        sb = SCALE_FACTOR ** b.octaves[pairs[:, 1]].astype(np.float64)
        if a.px_scale != 1.0:  # (a frame re-expressed in another camera: its pixel noise scaled)
            sa = sa * a.px_scale
        if a.kp_sigma is not None:  # (per keypoint: a local map's placement error)
            sa = sa * a.kp_sigma[pairs[:, 0]]
        if b.px_scale != 1.0:
            sb = sb * b.px_scale
        rel_a = rel_b = None
        if a.depth_sigma is not None:
            rel_a = a.depth_sigma[pairs[:, 0]].astype(np.float64) / a.points[pairs[:, 0], 2].astype(np.float64)
        if b.depth_sigma is not None:
            rel_b = b.depth_sigma[pairs[:, 1]].astype(np.float64) / b.points[pairs[:, 1], 2].astype(np.float64)
        stereo = disparity and bool(a.fb) and bool(b.fb) and rel_a is not None and rel_b is not None
        return cls(pairs, Pa, Pb, ka, kb, sa, sb, sa**2, sb**2, rel_a, rel_b, a.fb if stereo else None,
                   b.fb if stereo else None)

    def __len__(self) -> int:
        return len(self.pairs)

    def select(self, mask: np.ndarray) -> Correspondences:
        """The correspondences where ``mask`` (boolean or indices)."""
        return Correspondences(*(None if x is None else x[mask] for x in (
            self.pairs, self.Pa, self.Pb, self.ka, self.kb, self.sa, self.sb, self.va, self.vb, self.rel_a,
            self.rel_b)), self.fb_a, self.fb_b)

    def inliers(self, R: np.ndarray, t: np.ndarray, s: np.ndarray, K: np.ndarray) -> np.ndarray:
        """(H, M) inlier masks of the hypotheses (R, t, s) batched: :func:`_inliers`."""
        return _inliers(R, t, s, self.Pa, self.Pb, self.ka, self.kb, self.va, self.vb, K, self.rel_a, self.rel_b,
                        self.fb_a, self.fb_b)


@dataclass
class Fit:
    """One hypothesis in batched shapes (H = 1): R (1, 3, 3), t (1, 3), s (1,), ok (non-degenerate)."""

    R: np.ndarray
    t: np.ndarray
    s: np.ndarray
    ok: bool

    @property
    def T(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.s[0] * self.R[0], self.t[0]
        return T


@dataclass
class RansacResult:
    """The best inlier mask (None: no non-degenerate sample), its size, the iterations, and the refit of
    that mask when the last local optimisation made one (else None)."""

    mask: np.ndarray | None
    n: int
    iterations: int
    fit: Fit | None


def _refit(c: Correspondences, mask: np.ndarray, a: FrameFeatures, b: FrameFeatures, K: np.ndarray,
           fix_scale: bool) -> Fit:
    """One hypothesis from a set of inliers: depth-weighted Umeyama, then (SE(3), >= 6 inliers) PnP refined."""
    R, t, s, ok = umeyama_batch(c.Pa[mask][None], c.Pb[mask][None], with_scale=not fix_scale,
                                w=_depth_weights(a, b, c.pairs[mask])[None])
    if not (fix_scale and ok[0] and mask.sum() >= 6):
        return Fit(R, t, s, bool(ok[0]))
    rvec, tvec = cv2.solvePnPRefineLM(c.Pb[mask].reshape(-1, 1, 3), c.ka[mask].reshape(-1, 1, 2), K, None,
                                      cv2.Rodrigues(R[0])[0], t[0].reshape(3, 1).copy())
    if not (np.all(np.isfinite(rvec)) and np.all(np.isfinite(tvec))):
        return Fit(R, t, s, True)
    return Fit(cv2.Rodrigues(rvec)[0][None], tvec.reshape(1, 3), s, True)


def _samples(rng: np.random.Generator, H: int, M: int, weight_scale: np.ndarray | None) -> np.ndarray:
    """(H, 3) minimal samples: uniform, or (``weight_scale`` = 1 / weight) without replacement by
    Efraimidis-Spirakis keys u^(1/w), the 3 largest."""
    if weight_scale is None:
        return np.argsort(rng.random((H, M)), axis=1)[:, :3]
    return np.argpartition(np.log(rng.random((H, M))) * weight_scale[None], M - 3, axis=1)[:, M - 3:]


def _ransac(c: Correspondences, a: FrameFeatures, b: FrameFeatures, K: np.ndarray, p: VerificationParams, *,
            near_first: bool = False) -> RansacResult:
    """Batched 3-point RANSAC with local optimisation. ``near_first``: samples favour near points (see
    :func:`place_recognition.verification.verify`)."""
    M = len(c)
    rng = np.random.default_rng(p.seed)
    best_mask, best_n, it, needed, best_fit = None, 0, 0, p.max_iterations, None
    # near first: each sample drawn with weights 1 / z^2 (z: the farther of the pair's depths): stereo depth
    # errors grow as z^2
    scale = np.maximum(np.maximum(c.Pa[:, 2], c.Pb[:, 2]), 1e-3) ** 2 if near_first else None
    while it < needed:
        H = min(p.batch, needed - it)
        idx = _samples(rng, H, M, scale)
        R, t, s, ok = umeyama_batch(c.Pa[idx], c.Pb[idx], with_scale=not p.fix_scale)
        it += H
        if not ok.any():
            continue
        inl = c.inliers(R[ok], t[ok], s[ok], K)
        cnt = inl.sum(1)
        j = int(cnt.argmax())
        if cnt[j] > best_n:
            best_n, best_mask = int(cnt[j]), inl[j]
            # local optimisation (LO-RANSAC): refit on the inliers while that gains inliers. A minimal
            # sample with a far point's noisy depth is only roughly right, and its inliers are mostly far
            # points, which fix the rotation but not the translation: the refit minimises their
            # reprojection error in a (stereo) or their depth-weighted 3-D distances (Sim(3)).
            for _lo in range(4):
                best_fit = _refit(c, best_mask, a, b, K, p.fix_scale)  # the refit of the current best_mask
                if not best_fit.ok:
                    break
                inl1 = c.inliers(best_fit.R, best_fit.t, best_fit.s, K)[0]
                if inl1.sum() <= best_n:
                    break
                best_n, best_mask, best_fit = int(inl1.sum()), inl1, None
            w = best_n / M
            needed = min(p.max_iterations, max(it, int(math.ceil(math.log(1 - p.confidence)
                                                                / math.log(max(1e-12, 1 - w**3))))))
    return RansacResult(best_mask, best_n, it, best_fit)
