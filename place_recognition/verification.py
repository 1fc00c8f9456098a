"""Geometric verification of a loop candidate: descriptor matching + Sim(3)/SE(3) RANSAC.

Inputs are two frames' features as plain arrays: keypoints (N, 2) px,
octaves (N,), descriptors (N, 32) uint8, 3-D points (N, 3) in the camera
frame (stereo-triangulated; NaN where no depth), and the camera matrix K.

1. Matching: Hamming nearest neighbours (OpenCV), ratio test, mutual check,
   optionally only between descriptors that share a vocabulary node
   (DBoW2's direct index); only points with depth in both frames take part.
2. RANSAC: minimal 3-point Umeyama hypotheses (batched), inliers by
   reprojection into BOTH images with a threshold from each keypoint's octave
   (chi-square 2 dof at 0.95 times the octave's variance, widened by each
   point's stereo depth uncertainty), adaptive iteration count; each new best
   hypothesis is refit on its inliers while that gains inliers (LO-RANSAC).
3. Refinement: depth-weighted Umeyama on the inliers (then PnP in stereo mode),
   one round of guided matching by projection, then a pose refinement minimising the
   reprojection error: when both frames are stereo (``fb`` known), a two-view
   stereo bundle adjustment (the pose and every inlier's 3-D point, observed
   as (u_left, u_right, v) in both frames, Huber-robust; depth errors of the
   single-frame triangulations would otherwise bias the pose) with its Schur
   complement as the information matrix; in Sim(3) (a monocular side) the
   similarity minimising the reprojection errors in both images with the map
   points fixed (ORB-SLAM's Sim3 optimisation), at least ``min_inliers_sim3``
   inliers, and J^T J of those residuals as the information.
4. A pose whose information predicts an error (1 sigma, the square root of the covariance's trace) over
   ``max_sigma_t_m`` (metric, both frames stereo; ``max_sigma_t_sim3`` in Sim(3)) or ``max_sigma_r_deg``
   is rejected as poorly constrained.

``T_ab`` maps points from frame b's camera into frame a's: x_a = T_ab x_b.
Rejections carry a reason and never raise on degenerate data.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.spatial import cKDTree

CHI2_2_95 = 5.991  # chi-square, 2 dof, 95 % (ORB-SLAM's gate); 99 % (9.21) let aliased poses through
GUIDED_K = 8  # candidates per projected point in guided matching
SCALE_FACTOR = 1.2


@dataclass
class FrameFeatures:
    keypoints: np.ndarray  # (N, 2)
    octaves: np.ndarray  # (N,)
    descriptors: np.ndarray  # (N, 32) uint8
    points: np.ndarray  # (N, 3), NaN where no depth
    nodes: np.ndarray | None = None  # (N,) vocabulary node per descriptor, optional
    depth_sigma: np.ndarray | None = None  # (N,) std of each point's depth (m); None = exact depth
    fb: float | None = None  # stereo constant fx * baseline (px m): disparity = fb / z; None = not stereo
    # a selection of the image's features (a lean full query): descriptors are matched from it into the other
    # frame, whose complete set makes the ratio test meaningful (into a subset, its second neighbour is far)
    subset: bool = False


@dataclass
class VerificationResult:
    accepted: bool
    reason: str = ""
    T_ab: np.ndarray = field(default_factory=lambda: np.eye(4))
    scale: float = 1.0
    matches: int = 0
    inliers: int = 0
    inlier_ratio: float = 0.0
    information: np.ndarray | None = None
    pairs: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.int64))  # inlier (ia, ib)
    iterations: int = 0
    time_s: float = 0.0

    def to_dict(self) -> dict:
        return {"accepted": self.accepted, "reason": self.reason, "T_ab": self.T_ab.tolist(), "scale": self.scale,
                "matches": self.matches, "inliers": self.inliers, "inlier_ratio": self.inlier_ratio,
                "iterations": self.iterations, "time_s": self.time_s}


@dataclass
class VerificationParams:
    ratio: float = 0.9
    max_hamming: int = 80
    mutual: bool = True
    min_matches: int = 12
    min_initial_inliers: int = 8  # RANSAC on descriptor matches, before guided matching
    min_inliers: int = 20  # after guided matching and refinement
    # Sim(3) (a monocular side, scale free: 7 dof that aliased places fit more easily): ORB-SLAM's 40
    min_inliers_sim3: int = 40
    guided_radius_px: float = 4.0  # search radius (times the octave scale) for guided matching
    guided_max_hamming: int = 90
    min_inlier_ratio: float = 0.0
    fix_scale: bool = True  # stereo: SE(3), reject when the free scale is far from 1
    max_scale_deviation: float = 0.05
    confidence: float = 0.999
    max_iterations: int = 300
    batch: int = 64
    min_spread_m: float = 0.05  # inlier points must span more than this in 2 directions
    # reject estimates whose predicted error (sqrt of the covariance's trace, 1 sigma) exceeds these: metric
    # SE(3) (both sides stereo: within a closure's 5 cm tolerance), Sim(3) in frame a's units
    max_sigma_t_m: float = 0.05
    max_sigma_t_sim3: float = 0.5
    max_sigma_r_deg: float = 2.0
    seed: int = 0
    ba_max_points: int = 600  # the final stereo bundle adjustment uses at most this many inliers
    ba_iterations: int = 4


def _hamming16(da: np.ndarray, db: np.ndarray, block: int = 256) -> np.ndarray:
    """(len(da), len(db)) uint16 Hamming distances of 32-byte descriptors, in row blocks that stay in cache
    (about twice OpenCV's brute-force matcher here, which has no vectorised popcount in this build)."""
    A = np.ascontiguousarray(da).view(np.uint64)
    B = np.ascontiguousarray(np.ascontiguousarray(db).view(np.uint64).T)
    out = np.empty((len(A), B.shape[1]), np.uint16)
    for i in range(0, len(A), block):
        a = A[i:i + block]
        d = np.bitwise_count(a[:, 0, None] ^ B[0])  # (two words per uint8 sum: at most 128)
        d += np.bitwise_count(a[:, 1, None] ^ B[1])
        e = np.bitwise_count(a[:, 2, None] ^ B[2])
        e += np.bitwise_count(a[:, 3, None] ^ B[3])
        np.add(d, e, out=out[i:i + block], dtype=np.uint16)
    return out


def match_descriptors(da: np.ndarray, db: np.ndarray, ratio: float = 0.8, max_hamming: int = 64,
                      mutual: bool = True, nodes_a: np.ndarray | None = None,
                      nodes_b: np.ndarray | None = None) -> np.ndarray:
    """(M, 2) index pairs (ia, ib) of matched descriptors: each a's nearest b (the first of equals) within
    ``max_hamming`` and under ``ratio`` x the second nearest; ``mutual``: b's nearest a is it too.
    ``nodes_a``/``nodes_b``: only descriptors of the same vocabulary node match."""
    if len(da) < 2 or len(db) < 2:
        return np.zeros((0, 2), np.int64)
    if nodes_a is not None and nodes_b is not None:
        return _match_masked(da, db, ratio, max_hamming, mutual, nodes_a, nodes_b)
    D = _hamming16(da, db)
    rows = np.arange(len(D))
    i1 = D.argmin(1)
    d1 = D[rows, i1]
    D[rows, i1] = np.iinfo(np.uint16).max
    d2 = D.min(1)
    D[rows, i1] = d1
    d1, d2 = d1.astype(np.float64), d2.astype(np.float64)
    keep = (d1 <= max_hamming) & (d1 < ratio * d2)
    p = np.stack([rows[keep], i1[keep]], 1).astype(np.int64)
    if mutual and len(p):
        cols = np.unique(p[:, 1])  # b's nearest a, only for the b descriptors that were matched
        rev = np.full(len(db), -1, np.int64)
        rev[cols] = D[:, cols].argmin(0)
        p = p[rev[p[:, 1]] == p[:, 0]]
    return p


def _match_masked(da, db, ratio, max_hamming, mutual, nodes_a, nodes_b) -> np.ndarray:
    """match_descriptors restricted to equal vocabulary nodes (OpenCV's matcher with a mask)."""
    bf = cv2.BFMatcher(cv2.NORM_HAMMING)
    mask = (np.asarray(nodes_a)[:, None] == np.asarray(nodes_b)[None, :]).astype(np.uint8)
    knn = bf.knnMatch(da, db, k=2, mask=mask)
    # (one pass over OpenCV's DMatch objects into arrays, then the tests vectorised)
    inf = float("inf")
    rows = np.array([(m[0].queryIdx, m[0].trainIdx, m[0].distance, m[1].distance if len(m) > 1 else inf)
                     for m in knn if m], np.float64).reshape(-1, 4)
    keep = (rows[:, 2] <= max_hamming) & (rows[:, 2] < ratio * rows[:, 3])
    p = rows[keep, :2].astype(np.int64)
    if mutual and len(p):
        cols = np.unique(p[:, 1])
        back = bf.match(np.ascontiguousarray(db[cols]), da, mask=np.ascontiguousarray(mask.T[cols]))
        rev = np.full(len(db), -1, np.int64)
        if back:
            qt = np.array([(m.queryIdx, m.trainIdx) for m in back], np.int64)
            rev[cols[qt[:, 0]]] = qt[:, 1]
        p = p[rev[p[:, 1]] == p[:, 0]]
    return p


def guided_pairs(T: np.ndarray, a: FrameFeatures, b: FrameFeatures, K: np.ndarray, radius_px: float,
                 max_hamming: int, ratio: float, tree_a: cKDTree | None = None) -> np.ndarray:
    """Match by projection: each of b's 3-D points, moved into a by T (x_a = T x_b), takes the best
    descriptor among a's keypoints with depth within ``radius_px`` x octave scale; one-to-one.
    ``tree_a``: a KD-tree of a's keypoints with depth, when the caller has one."""
    ia = np.flatnonzero(np.isfinite(a.points).all(1))
    ib = np.flatnonzero(np.isfinite(b.points).all(1))
    if len(ia) == 0 or len(ib) == 0:
        return np.zeros((0, 2), np.int64)
    Pb = b.points[ib].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    uv, front = _project(K, Pb)
    ib, uv = ib[front], uv[front]
    ka = a.keypoints[ia].astype(np.float64)
    rad = radius_px * SCALE_FACTOR ** b.octaves[ib].astype(np.float64)
    inside = np.isfinite(uv).all(1)
    ib, uv, rad = ib[inside], uv[inside], rad[inside]
    if len(ib) == 0:
        return np.zeros((0, 2), np.int64)
    # the k nearest keypoints within the largest radius, then each point's own radius (vectorised)
    tree = tree_a if tree_a is not None and tree_a.n == len(ka) else cKDTree(ka)
    dist, idx = tree.query(uv, k=min(GUIDED_K, len(ka)), distance_upper_bound=float(rad.max()))
    dist, idx = dist.reshape(len(uv), -1), idx.reshape(len(uv), -1)
    hit = (idx < len(ka)) & (dist <= rad[:, None])
    if not hit.any():
        return np.zeros((0, 2), np.int64)
    near_b, col = np.nonzero(hit)
    near_a = idx[near_b, col]
    oct_ok = np.abs(a.octaves[ia[near_a]].astype(int) - b.octaves[ib[near_b]].astype(int)) <= 2
    near_b, near_a = near_b[oct_ok], near_a[oct_ok]
    if len(near_b) == 0:
        return np.zeros((0, 2), np.int64)
    ham = np.bitwise_count(a.descriptors[ia[near_a]].view(np.uint64)
                           ^ b.descriptors[ib[near_b]].view(np.uint64)).sum(1)
    order = np.lexsort((ham, near_b))
    near_b, near_a, ham = near_b[order], near_a[order], ham[order]
    first = np.flatnonzero(np.r_[True, near_b[1:] != near_b[:-1]])
    second = np.full(len(first), 1 << 20)
    has2 = np.r_[first[1:], len(near_b)] - first > 1
    second[has2] = ham[first[has2] + 1]
    good = (ham[first] <= max_hamming) & (ham[first] < ratio * second)
    pb, pa, hb = near_b[first][good], near_a[first][good], ham[first][good]
    if len(pa) == 0:
        return np.zeros((0, 2), np.int64)
    # one-to-one: a keypoint claimed twice keeps its best match
    o = np.lexsort((hb, pa))
    keep = np.r_[True, pa[o][1:] != pa[o][:-1]]
    pa, pb = pa[o][keep], pb[o][keep]
    return np.stack([ia[pa], ib[pb]], 1)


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


def _inliers(R, t, s, Pa, Pb, ka, kb, va, vb, K, rel_a=None, rel_b=None):
    """Boolean (H, M): b's points reprojected into a and a's into b both within a chi-square bound.

    ``va``/``vb``: keypoint variances (px^2, from the octave); ``rel_a``/``rel_b``: relative depth
    std of the points, whose effect on the transferred projection widens the bound.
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
    return fa & fb & (ea < CHI2_2_95 * bound_a) & (eb < CHI2_2_95 * bound_b)


def _reproj_residuals(T: np.ndarray, Pa, Pb, ka, kb, sa, sb, K) -> np.ndarray:
    s = float(np.cbrt(np.linalg.det(T[:3, :3])))
    R, t = T[:3, :3] / s, T[:3, 3]
    ua, _ = _project(K, s * Pb @ R.T + t)
    ub, _ = _project(K, (Pa - t) @ R / s)
    return np.concatenate([((ua - ka) / sa[:, None]).ravel(), ((ub - kb) / sb[:, None]).ravel()])


def _information(T: np.ndarray, Pa, Pb, ka, kb, sa, sb, K, with_scale: bool) -> np.ndarray:
    """J^T J of the whitened reprojection residuals w.r.t. a right perturbation T Exp(xi), xi = (w, v[, log s])."""
    dim = 7 if with_scale else 6
    eps = 1e-6
    r0 = _reproj_residuals(T, Pa, Pb, ka, kb, sa, sb, K)
    J = np.empty((len(r0), dim))
    for j in range(dim):
        xi = np.zeros(7)
        xi[j] = eps
        D = np.eye(4)
        D[:3, :3] = cv2.Rodrigues(xi[:3])[0] * math.exp(xi[6])
        D[:3, 3] = xi[3:6]
        J[:, j] = (_reproj_residuals(T @ D, Pa, Pb, ka, kb, sa, sb, K) - r0) / eps
    return J.T @ J


def _perturbed(T: np.ndarray, xi: np.ndarray) -> np.ndarray:
    """T Exp(xi), xi = (rotation vector, translation, log scale): a right Sim(3) perturbation."""
    D = np.eye(4)
    D[:3, :3] = cv2.Rodrigues(np.asarray(xi[:3], np.float64).reshape(3, 1))[0] * math.exp(xi[6])
    D[:3, 3] = xi[3:6]
    return T @ D


def sim3_refine(T: np.ndarray, Pa, Pb, ka, kb, sa, sb, K, huber: float = 1.345) -> np.ndarray:
    """The Sim(3) T_ab minimising the reprojection error of b's points in a and a's in b (whitened by the
    keypoints' octave sigmas, Huber-robust), the points held fixed: ORB-SLAM's Sim3 optimisation. 3D-3D
    alignment alone weighs each point by its depth, the worst-known coordinate of a monocular map point;
    the reprojections weigh it by what the images measured. Returns T unchanged when that does not lower
    the cost."""
    from scipy.optimize import least_squares

    def fun(xi):
        return _reproj_residuals(_perturbed(T, xi), Pa, Pb, ka, kb, sa, sb, K)

    r0 = fun(np.zeros(7))
    if not np.all(np.isfinite(r0)):
        return T
    sol = least_squares(fun, np.zeros(7), loss="huber", f_scale=huber, method="trf", max_nfev=20, x_scale=1.0)
    return _perturbed(T, sol.x) if np.all(np.isfinite(sol.x)) and sol.cost < 0.5 * float((r0**2).sum()) else T


def _stereo_project(P: np.ndarray, K: np.ndarray, fb: float) -> tuple[np.ndarray, np.ndarray]:
    """(u_left, u_right, v) of points P (N, 3) and the Jacobian d(u_l, u_r, v)/dP (N, 3, 3)."""
    fx, fy = K[0, 0], K[1, 1]
    x, y, z = P[:, 0], P[:, 1], P[:, 2]
    iz = 1.0 / z
    ul = fx * x * iz + K[0, 2]
    v = fy * y * iz + K[1, 2]
    J = np.zeros((len(P), 3, 3))
    J[:, 0, 0] = J[:, 1, 0] = fx * iz
    J[:, 0, 2] = -fx * x * iz**2
    J[:, 1, 2] = -(fx * x - fb) * iz**2
    J[:, 2, 1] = fy * iz
    J[:, 2, 2] = -fy * y * iz**2
    return np.stack([ul, ul - fb * iz, v], 1), J


def _skew(p: np.ndarray) -> np.ndarray:
    S = np.zeros((len(p), 3, 3))
    S[:, 0, 1], S[:, 0, 2], S[:, 1, 2] = -p[:, 2], p[:, 1], -p[:, 0]
    S[:, 1, 0], S[:, 2, 0], S[:, 2, 1] = p[:, 2], -p[:, 1], p[:, 0]
    return S


def _stereo_setup(T_ab, Pa, ka, fb_a, Pb, kb, fb_b):
    """Both frames' stereo observations (u_l, u_r, v), recovered from keypoint and depth, and T_ba as (R, t)."""
    za = np.stack([ka[:, 0], ka[:, 0] - fb_a / Pa[:, 2], ka[:, 1]], 1)
    zb = np.stack([kb[:, 0], kb[:, 0] - fb_b / Pb[:, 2], kb[:, 1]], 1)
    Rba = T_ab[:3, :3].T.copy()
    return za, zb, Rba, -Rba @ T_ab[:3, 3]


def _stereo_whitening(s: np.ndarray, sd: np.ndarray | None) -> np.ndarray:
    """(N, 3, 3) maps from a stereo residual (u_l, u_r, v) to whitened (u_l / s, disparity / sd, v / s).

    ``s``: the keypoint's std (px, its octave's scale); ``sd``: its disparity's std (px). The left
    keypoint moves with the viewpoint (ORB's detector is repeatable to about its octave's scale) while
    the disparity, matched along one rectified row, is known several times better: two independent
    sigmas s on u_l and u_r (a disparity variance of 2 s^2) would count a stereo depth with the features'
    0.5 s disparity std as an eighth of what it is worth, and let a rotation about a far plane trade
    against a translation. ``sd`` None: u_r as uncertain as u_l,
    independently (the disparity's std is then sqrt(2) s)."""
    s = np.asarray(s, np.float64)
    L = np.zeros((len(s), 3, 3))
    L[:, 0, 0] = L[:, 2, 2] = 1.0 / s
    if sd is None:
        L[:, 1, 1] = 1.0 / s
    else:
        sd = np.asarray(sd, np.float64)
        L[:, 1, 0], L[:, 1, 1] = 1.0 / sd, -1.0 / sd
    return L


def _ba_normal_equations(X, Rba, tba, za, zb, La, Lb, fb_a, fb_b, K, huber):
    """Huber-weighted normal equations of the two-view stereo BA: pose block (6x6), pose-point blocks
    (N, 6, 3), point blocks (N, 3, 3) and the gradients; pose = left perturbation (dtheta, dt) of T_ba.
    ``La``/``Lb``: each observation's whitening (:func:`_stereo_whitening`)."""
    Pbx = X @ Rba.T + tba
    ua, Ja = _stereo_project(X, K, fb_a)
    ub, Jb = _stereo_project(Pbx, K, fb_b)
    ra = (La @ (ua - za)[:, :, None])[:, :, 0]  # whitened residuals
    rb = (Lb @ (ub - zb)[:, :, None])[:, :, 0]
    # Huber weights per observation (on the whitened 3-vector's norm)
    ha = np.minimum(1.0, huber / np.maximum(np.linalg.norm(ra, axis=1), 1e-12))
    hb = np.minimum(1.0, huber / np.maximum(np.linalg.norm(rb, axis=1), 1e-12))
    Ja = La @ Ja
    JbX = Lb @ Jb @ Rba  # d ub / d X
    Jbx = Lb @ np.concatenate([-Jb @ _skew(Pbx), Jb], 2)  # d ub / d (dtheta, dt)
    JbxT = np.transpose(Jbx, (0, 2, 1)) * hb[:, None, None]  # (N, 6, 3), weighted
    JaT = np.transpose(Ja, (0, 2, 1)) * ha[:, None, None]
    JbXT = np.transpose(JbX, (0, 2, 1)) * hb[:, None, None]
    Hxx = (JbxT @ Jbx).sum(0)
    Hxl = JbxT @ JbX
    Hll = JaT @ Ja + JbXT @ JbX
    gx = (JbxT @ rb[:, :, None]).sum(0)[:, 0]
    gl = (JaT @ ra[:, :, None] + JbXT @ rb[:, :, None])[:, :, 0]
    return Hxx, Hxl, Hll, gx, gl


def stereo_pose_information(T_ab, Pa, ka, sa, fb_a, Pb, kb, sb, fb_b, K, huber: float = math.inf,
                            da: np.ndarray | None = None, db: np.ndarray | None = None) -> np.ndarray:
    """Information (6x6, (rotation, translation)) of T_ab from both frames' stereo observations, the
    3-D points marginalised out (Schur complement): unlike J^T J with the points held fixed, it counts
    each point's depth uncertainty. A right perturbation T_ab Exp(xi) is the left perturbation -xi of T_ba,
    so the pose block needs no change of coordinates. Unweighted by default (the inputs are inliers):
    Huber weights evaluated at the single-frame points, not at the BA's, would understate it ~2x.
    ``da``/``db``: disparity stds (px), as in :func:`stereo_two_view_ba`."""
    za, zb, Rba, tba = _stereo_setup(T_ab, Pa, ka, fb_a, Pb, kb, fb_b)
    La, Lb = _stereo_whitening(sa, da), _stereo_whitening(sb, db)
    Hxx, Hxl, Hll, _gx, _gl = _ba_normal_equations(Pa.astype(np.float64), Rba, tba, za, zb, La, Lb, fb_a, fb_b,
                                                   K, huber)
    try:
        W = Hxl @ np.linalg.inv(Hll + 1e-9 * np.eye(3))
    except np.linalg.LinAlgError:
        return np.full((6, 6), np.nan)
    S = Hxx - (W @ np.transpose(Hxl, (0, 2, 1))).sum(0)
    return 0.5 * (S + S.T)


def stereo_two_view_ba(T_ab: np.ndarray, Pa: np.ndarray, ka: np.ndarray, sa: np.ndarray, fb_a: float,
                       Pb: np.ndarray, kb: np.ndarray, sb: np.ndarray, fb_b: float, K: np.ndarray,
                       iterations: int = 3, huber: float = 1.345, rel_tol: float = 1e-3,
                       da: np.ndarray | None = None, db: np.ndarray | None = None) -> np.ndarray:
    """Two-view stereo bundle adjustment: the pose T_ab and one 3-D point per correspondence.

    Each correspondence n is a point X_n (in a's frame) seen by a's rectified stereo pair at
    (u_l, u_r, v) = (ka_n, ka_n.x - fb_a / za_n) and by b's at b's; residuals are whitened by
    the keypoint's octave scale (sa, sb px) and the disparity's std (da, db px; None: u_r as noisy
    as u_l, independently) and Huber-weighted. Levenberg-Marquardt on the pose
    with the points eliminated by the Schur complement (3x3 blocks), vectorised over points.
    Frame a is fixed. Returns the refined T_ab (SE(3)); the input if nothing improves.
    """
    X = Pa.astype(np.float64).copy()
    za, zb, Rba, tba = _stereo_setup(T_ab, Pa, ka, fb_a, Pb, kb, fb_b)
    La, Lb = _stereo_whitening(sa, da), _stereo_whitening(sb, db)

    def cost(X, Rba, tba):
        Pbx = X @ Rba.T + tba
        if np.any(X[:, 2] <= 1e-6) or np.any(Pbx[:, 2] <= 1e-6):
            return np.inf
        ea = np.linalg.norm((La @ (_stereo_project(X, K, fb_a)[0] - za)[:, :, None])[:, :, 0], axis=1)
        eb = np.linalg.norm((Lb @ (_stereo_project(Pbx, K, fb_b)[0] - zb)[:, :, None])[:, :, 0], axis=1)
        e = np.concatenate([ea, eb])
        return float(np.where(e <= huber, 0.5 * e**2, huber * (e - 0.5 * huber)).sum())

    lam = 1e-3
    c0 = cost(X, Rba, tba)
    if not math.isfinite(c0):
        return T_ab
    for _ in range(iterations):
        Hxx, Hxl, Hll, gx, gl = _ba_normal_equations(X, Rba, tba, za, zb, La, Lb, fb_a, fb_b, K, huber)
        improved = False
        for _try in range(5):
            Hll_d = Hll + lam * (Hll * np.eye(3)) + 1e-9 * np.eye(3)
            try:
                Hll_inv = np.linalg.inv(Hll_d)
            except np.linalg.LinAlgError:
                return T_ab
            W = Hxl @ Hll_inv  # (N, 6, 3)
            S = Hxx + lam * np.diag(np.diag(Hxx)) - (W @ np.transpose(Hxl, (0, 2, 1))).sum(0)
            rhs = -gx + (W @ gl[:, :, None]).sum(0)[:, 0]
            try:
                dx = np.linalg.solve(S, rhs)
            except np.linalg.LinAlgError:
                return T_ab
            dl = -(Hll_inv @ (gl + np.transpose(Hxl, (0, 2, 1)) @ dx)[:, :, None])[:, :, 0]
            dR = cv2.Rodrigues(dx[:3].reshape(3, 1))[0]
            R_new, t_new, X_new = dR @ Rba, dR @ tba + dx[3:], X + dl
            c1 = cost(X_new, R_new, t_new)
            if c1 < c0:
                # converged: the cost barely moves, or the pose step is below 1e-5 rad / 1e-4 m
                converged = c0 - c1 < rel_tol * c0 or (np.abs(dx[:3]).max() < 1e-5 and np.abs(dx[3:]).max() < 1e-4)
                Rba, tba, X, c0 = R_new, t_new, X_new, c1
                lam = max(lam / 10.0, 1e-7)
                improved = True
                break
            lam *= 10.0
        if not improved or converged:
            break
    T = np.eye(4)
    T[:3, :3] = Rba.T
    T[:3, 3] = -Rba.T @ tba
    return T


def _refit(Pa, Pb, ka, mask, pairs, a, b, K, fix_scale: bool):
    """One hypothesis from a set of inliers (batched shapes, H = 1): (R, t, s, ok)."""
    R, t, s, ok = umeyama_batch(Pa[mask][None], Pb[mask][None], with_scale=not fix_scale,
                                w=_depth_weights(a, b, pairs[mask])[None])
    if not (fix_scale and ok[0] and mask.sum() >= 6):
        return R, t, s, bool(ok[0])
    rvec, tvec = cv2.solvePnPRefineLM(Pb[mask].reshape(-1, 1, 3), ka[mask].reshape(-1, 1, 2), K, None,
                                      cv2.Rodrigues(R[0])[0], t[0].reshape(3, 1).copy())
    if not (np.all(np.isfinite(rvec)) and np.all(np.isfinite(tvec))):
        return R, t, s, True
    return cv2.Rodrigues(rvec)[0][None], tvec.reshape(1, 3), s, True


def _disparity_sigmas(a: FrameFeatures, b: FrameFeatures, pairs: np.ndarray):
    """The disparity std (px) of each correspondence's point in a and in b, from its depth std:
    sigma_d = sigma_z f b / z^2; (None, None) when a frame carries no depth stds."""
    if a.depth_sigma is None or b.depth_sigma is None:
        return None, None
    za = a.points[pairs[:, 0], 2].astype(np.float64)
    zb = b.points[pairs[:, 1], 2].astype(np.float64)
    da = a.depth_sigma[pairs[:, 0]].astype(np.float64) * a.fb / za**2
    db = b.depth_sigma[pairs[:, 1]].astype(np.float64) * b.fb / zb**2
    return np.maximum(da, 1e-3), np.maximum(db, 1e-3)


def _stereo_finish(T, mask, pairs, arrays, a: FrameFeatures, b: FrameFeatures, K, p: VerificationParams):
    """Both frames stereo: the two-view BA on (at most ``p.ba_max_points`` of) the inliers in ``mask``, each
    disparity weighed by its own std, and the information of the adjusted pose over every inlier (its Schur
    complement). Returns (T, information)."""
    Pa, Pb, ka, kb, sa, sb = (x[mask] for x in arrays)
    da, db = _disparity_sigmas(a, b, pairs[mask])
    sel = np.arange(len(Pa))
    if len(sel) > p.ba_max_points:  # evenly over depth: near points fix the translation, far ones the rotation
        sel = np.argsort(Pa[:, 2], kind="stable")[np.linspace(0, len(sel) - 1, p.ba_max_points).round().astype(int)]
    T = stereo_two_view_ba(T, Pa[sel], ka[sel], sa[sel], a.fb, Pb[sel], kb[sel], sb[sel], b.fb, K,
                           iterations=p.ba_iterations, da=None if da is None else da[sel],
                           db=None if db is None else db[sel])
    return T, stereo_pose_information(T, Pa, ka, sa, a.fb, Pb, kb, sb, b.fb, K, da=da, db=db)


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


def _pair_arrays(a: FrameFeatures, b: FrameFeatures, pairs: np.ndarray):
    """Points, keypoints (float64) and sigmas of the correspondences ``pairs``."""
    Pa = a.points[pairs[:, 0]].astype(np.float64)
    Pb = b.points[pairs[:, 1]].astype(np.float64)
    ka = a.keypoints[pairs[:, 0]].astype(np.float64)
    kb = b.keypoints[pairs[:, 1]].astype(np.float64)
    return (Pa, Pb, ka, kb, *_pair_sigmas(a, b, pairs))


def _pair_sigmas(a: FrameFeatures, b: FrameFeatures, pairs: np.ndarray):
    sa = SCALE_FACTOR ** a.octaves[pairs[:, 0]].astype(np.float64)
    sb = SCALE_FACTOR ** b.octaves[pairs[:, 1]].astype(np.float64)
    rel_a = rel_b = None
    if a.depth_sigma is not None:
        rel_a = a.depth_sigma[pairs[:, 0]].astype(np.float64) / a.points[pairs[:, 0], 2].astype(np.float64)
    if b.depth_sigma is not None:
        rel_b = b.depth_sigma[pairs[:, 1]].astype(np.float64) / b.points[pairs[:, 1], 2].astype(np.float64)
    return sa, sb, sa**2, sb**2, rel_a, rel_b


def _ransac(Pa, Pb, ka, kb, va, vb, rel_a, rel_b, pairs, a: FrameFeatures, b: FrameFeatures, K,
            p: VerificationParams, near_first: bool = False):
    """Batched 3-point RANSAC with local optimisation: (best inlier mask or None, its size, iterations,
    the refit of the best mask when the last local optimisation made one, else None). ``near_first``: samples
    favour near points (see :func:`verify`)."""
    M = len(pairs)
    rng = np.random.default_rng(p.seed)
    best_mask, best_n, it, needed, best_fit = None, 0, 0, p.max_iterations, None
    # near first: each sample drawn with weights 1 / z^2 (z: the farther of the pair's depths), without
    # replacement (Efraimidis-Spirakis keys u^(1/w), the 3 largest): stereo depth errors grow as z^2
    scale = np.maximum(np.maximum(Pa[:, 2], Pb[:, 2]), 1e-3) ** 2 if near_first else None
    while it < needed:
        H = min(p.batch, needed - it)
        if scale is None:
            idx = np.argsort(rng.random((H, M)), axis=1)[:, :3]
        else:
            idx = np.argpartition(np.log(rng.random((H, M))) * scale[None], M - 3, axis=1)[:, M - 3:]
        R, t, s, ok = umeyama_batch(Pa[idx], Pb[idx], with_scale=not p.fix_scale)
        it += H
        if not ok.any():
            continue
        R, t, s = R[ok], t[ok], s[ok]
        inl = _inliers(R, t, s, Pa, Pb, ka, kb, va, vb, K, rel_a, rel_b)
        cnt = inl.sum(1)
        j = int(cnt.argmax())
        if cnt[j] > best_n:
            best_n, best_mask = int(cnt[j]), inl[j]
            # local optimisation (LO-RANSAC): refit on the inliers while that gains inliers. A minimal
            # sample with a far point's noisy depth is only roughly right, and its inliers are mostly far
            # points, which fix the rotation but not the translation: the refit minimises their
            # reprojection error in a (stereo) or their depth-weighted 3-D distances (Sim(3)).
            for _lo in range(4):
                R1, t1, s1, ok1 = _refit(Pa, Pb, ka, best_mask, pairs, a, b, K, p.fix_scale)
                best_fit = (R1, t1, s1, ok1)  # the refit of the current best_mask, reused below
                if not ok1:
                    break
                inl1 = _inliers(R1, t1, s1, Pa, Pb, ka, kb, va, vb, K, rel_a, rel_b)[0]
                if inl1.sum() <= best_n:
                    break
                best_n, best_mask, best_fit = int(inl1.sum()), inl1, None
            w = best_n / M
            needed = min(p.max_iterations, max(it, int(math.ceil(math.log(1 - p.confidence)
                                                                / math.log(max(1e-12, 1 - w**3))))))
    return best_mask, best_n, it, best_fit


def _sim3_finish(T, mask, Pa, Pb, ka, kb, sa, sb, va, vb, rel_a, rel_b, K, rounds: int = 2):
    """Sim(3) after RANSAC: :func:`sim3_refine` on the inliers, the inliers re-gated under the refined pose
    (kept only when that does not lose any), refined again. Returns (T, inlier mask)."""
    for _round in range(rounds):
        T = sim3_refine(T, Pa[mask], Pb[mask], ka[mask], kb[mask], sa[mask], sb[mask], K)
        sc = float(np.cbrt(np.linalg.det(T[:3, :3])))
        m = _inliers((T[:3, :3] / sc)[None], T[:3, 3][None], np.array([sc]), Pa, Pb, ka, kb, va, vb, K,
                     rel_a, rel_b)[0]
        if m.sum() < mask.sum():
            break
        mask = m
    return T, mask


POORLY_CONSTRAINED = "degenerate geometry (poorly constrained"


def _precision_reason(info: np.ndarray, p: VerificationParams, metric: bool) -> str:
    """Why a pose's information rejects it (singular, or a 1-sigma over the configured bounds), or ''."""
    try:
        cov = np.linalg.inv(info) if np.all(np.isfinite(info)) else None
    except np.linalg.LinAlgError:
        cov = None
    if cov is None or not np.all(np.isfinite(cov)) or np.any(np.diag(cov) < 0):
        return "degenerate geometry (singular estimate)"
    # the expected norm of the error (sqrt of the trace), what a tolerance in metres / degrees bounds
    sig_r = math.degrees(math.sqrt(float(np.trace(cov[:3, :3]))))
    sig_t = math.sqrt(float(np.trace(cov[3:6, 3:6])))
    if sig_r > p.max_sigma_r_deg or sig_t > (p.max_sigma_t_m if metric else p.max_sigma_t_sim3):
        return f"{POORLY_CONSTRAINED}: sigma {sig_t:.3f} m, {sig_r:.2f} deg)"
    return ""


def _candidate_pairs(a: FrameFeatures, b: FrameFeatures, p: VerificationParams, da_ok: np.ndarray,
                     pairs: np.ndarray | None) -> np.ndarray:
    """(M, 2) correspondences between points with depth: descriptor matches, or the given ``pairs`` kept
    where both points have depth."""
    if pairs is not None:
        pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
        return pairs[np.isfinite(a.points[pairs[:, 0]]).all(1) & np.isfinite(b.points[pairs[:, 1]]).all(1)]
    db_ok = np.flatnonzero(np.isfinite(b.points).all(1))
    na = None if a.nodes is None else a.nodes[da_ok]
    nb = None if b.nodes is None else b.nodes[db_ok]
    if b.subset and not a.subset:
        m = match_descriptors(b.descriptors[db_ok], a.descriptors[da_ok], p.ratio, p.max_hamming, p.mutual, nb, na)
        m = m[:, ::-1]
    else:
        m = match_descriptors(a.descriptors[da_ok], b.descriptors[db_ok], p.ratio, p.max_hamming, p.mutual, na, nb)
    return np.stack([da_ok[m[:, 0]], db_ok[m[:, 1]]], 1) if len(m) else np.zeros((0, 2), np.int64)


def verify(a: FrameFeatures, b: FrameFeatures, K: np.ndarray, params: VerificationParams | None = None,
           pairs: np.ndarray | None = None) -> VerificationResult:
    """Verify that frames a and b show the same place; estimate T_ab. Never raises on bad geometry."""
    p = params or VerificationParams()
    t0 = time.perf_counter()
    K = np.asarray(K, dtype=np.float64)

    def reject(reason: str, **kw) -> VerificationResult:
        return VerificationResult(False, reason, time_s=time.perf_counter() - t0, **kw)

    da_ok = np.flatnonzero(np.isfinite(a.points).all(1))
    pairs = _candidate_pairs(a, b, p, da_ok, pairs)
    M = len(pairs)
    if M < max(3, p.min_matches):
        return reject(f"too few matches ({M} < {max(3, p.min_matches)})", matches=M)
    res = _estimate(a, b, K, p, pairs, da_ok, t0, near_first=False)
    if not res.accepted and res.reason.startswith(POORLY_CONSTRAINED):
        # a pose whose inliers are nearly all far points: their depths (errors growing as z^2) fix the rotation
        # but hardly the translation, and a minimal sample of three of them makes a wrong translation that
        # most far points still fit, often the most inliers of the first batch, which then ends the search.
        # One more search whose samples favour near points; its pose is taken if it passes every check with
        # more inliers than the first (a trap has less support than the pose; fewer inliers say the first
        # search was no trap but a weak place, and near points alone can be biased: real EuRoC pair 11/28
        # went 13.5 cm / 2.8 deg off on 5 fewer inliers).
        again = _estimate(a, b, K, p, pairs, da_ok, t0, near_first=True)
        if again.accepted and again.inliers > res.inliers:
            again.iterations += res.iterations
            return again
        res.iterations, res.time_s = res.iterations + again.iterations, again.time_s
    return res


def _estimate(a: FrameFeatures, b: FrameFeatures, K: np.ndarray, p: VerificationParams, pairs: np.ndarray,
              da_ok: np.ndarray, t0: float, near_first: bool) -> VerificationResult:
    """:func:`verify` from its descriptor matches ``pairs`` on: RANSAC, guided matching, refinement, checks
    (``t0``: when the verification began, for its time)."""

    def reject(reason: str, **kw) -> VerificationResult:
        return VerificationResult(False, reason, time_s=time.perf_counter() - t0, **kw)

    M = len(pairs)
    Pa, Pb, ka, kb, sa, sb, va, vb, rel_a, rel_b = _pair_arrays(a, b, pairs)
    best_mask, best_n, it, best_fit = _ransac(Pa, Pb, ka, kb, va, vb, rel_a, rel_b, pairs, a, b, K, p, near_first)
    if best_mask is None:
        return reject("degenerate geometry (no non-degenerate sample)", matches=M, iterations=it)
    if best_n < max(3, p.min_initial_inliers):
        return reject(f"too few inliers ({best_n} < {p.min_initial_inliers})", matches=M, inliers=best_n,
                      iterations=it)
    # refine on the inliers (depth-weighted: far points' depth errors, metres, would otherwise dominate),
    # one round of guided matching by projection, then refine again on the new inlier set
    R, t, s, ok = best_fit if best_fit is not None else _refit(Pa, Pb, ka, best_mask, pairs, a, b, K, p.fix_scale)
    if not ok:
        return reject("degenerate geometry (inliers collinear)", matches=M, inliers=best_n, iterations=it)
    T = np.eye(4)
    T[:3, :3] = s[0] * R[0]
    T[:3, 3] = t[0]
    tree_a = cKDTree(a.keypoints[da_ok].astype(np.float64)) if len(da_ok) else None
    g = guided_pairs(T, a, b, K, p.guided_radius_px, p.guided_max_hamming, p.ratio, tree_a)
    cand = (g, _pair_arrays(a, b, g)) if len(g) >= M else (pairs, (Pa, Pb, ka, kb, sa, sb, va, vb, rel_a, rel_b))
    gPa, gPb, gka, gkb, _gsa, _gsb, gva, gvb, grel_a, grel_b = cand[1]
    mask = _inliers(R, t, s, gPa, gPb, gka, gkb, gva, gvb, K, grel_a, grel_b)[0]
    if mask.sum() >= 3:  # (else keep the RANSAC inliers and their pairs)
        pairs, best_mask = cand[0], mask
        M = len(pairs)
        Pa, Pb, ka, kb, sa, sb, va, vb, rel_a, rel_b = cand[1]
    R, t, s, ok = _refit(Pa, Pb, ka, best_mask, pairs, a, b, K, p.fix_scale)
    if not ok:
        return reject("degenerate geometry (inliers collinear)", matches=M, inliers=best_n, iterations=it)
    n_in = int(best_mask.sum())
    need = max(3, p.min_inliers if p.fix_scale else max(p.min_inliers, p.min_inliers_sim3))
    if n_in < need:
        return reject(f"too few inliers ({n_in} < {need})", matches=M, inliers=n_in, iterations=it)
    X = Pb[best_mask] - Pb[best_mask].mean(0)
    sv = np.linalg.svd(X, compute_uv=False)
    if sv[1] / math.sqrt(n_in) < p.min_spread_m:
        return reject("degenerate geometry (inlier points nearly collinear)", matches=M, inliers=n_in, iterations=it)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = s[0] * R[0], t[0]  # (s = 1 in stereo mode: the last refit is already PnP-refined)
    metric = bool(p.fix_scale and a.fb and b.fb)  # both stereo: SE(3), the stereo BA and its information
    if p.fix_scale:
        scale = _symmetric_scale(Pa[best_mask], Pb[best_mask], a, b, pairs[best_mask])
        if not math.isfinite(scale) or abs(scale - 1.0) > p.max_scale_deviation:
            return reject(f"scale {scale:.3f} far from 1 in stereo mode", matches=M, inliers=n_in, scale=scale,
                          iterations=it)
        scale = 1.0
        if metric:
            T, info = _stereo_finish(T, best_mask, pairs, (Pa, Pb, ka, kb, sa, sb), a, b, K, p)
    else:  # Sim(3): refined on the reprojection errors, the inliers re-gated once and refined again
        T, best_mask = _sim3_finish(T, best_mask, Pa, Pb, ka, kb, sa, sb, va, vb, rel_a, rel_b, K)
        n_in = int(best_mask.sum())
        scale = float(np.cbrt(np.linalg.det(T[:3, :3])))
    if not metric:
        info = _information(T, Pa[best_mask], Pb[best_mask], ka[best_mask], kb[best_mask], sa[best_mask],
                            sb[best_mask], K, with_scale=not p.fix_scale)
    why = _precision_reason(info, p, metric)
    if why:
        return reject(why, matches=M, inliers=n_in, iterations=it)
    ratio = n_in / M
    if ratio < p.min_inlier_ratio:
        return reject(f"inlier ratio {ratio:.2f} below {p.min_inlier_ratio}", matches=M, inliers=n_in, iterations=it)
    return VerificationResult(True, "", T, scale, M, n_in, ratio, info, pairs[best_mask], it,
                              time.perf_counter() - t0)
