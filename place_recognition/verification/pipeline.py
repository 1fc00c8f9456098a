"""The verification pipeline: matches, RANSAC, guided matching, refinement, the checks (see the package's
docstring); :func:`verify` is the entry point."""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
from scipy.spatial import cKDTree

from place_recognition.verification.checks import (
    _in_view,
    coverage,
    floored_information,
    pose_difference,
    second_hypothesis,
    split_check,
    visibility,
)
from place_recognition.verification.fitting import Correspondences, Fit, _ransac, _refit, _symmetric_scale
from place_recognition.verification.matching import _candidate_pairs, guided_pairs
from place_recognition.verification.records import (
    DISPARITY_SIGMA_PX,
    MONO_DEPTH_SIGMA_REL,
    SCALE_FACTOR,
    FrameFeatures,
    LocalMap,
    VerificationParams,
    VerificationResult,
    in_camera,
    same_camera,
)
from place_recognition.verification.sim3 import _information, _sim3_finish
from place_recognition.verification.stereo_ba import _stereo_finish

POORLY_CONSTRAINED = "degenerate geometry (poorly constrained"


class _Rejected(Exception):
    """A verification's rejection inside the pipeline: its reason and the result's counts."""

    def __init__(self, reason: str, **kw):
        super().__init__(reason)
        self.reason, self.kw = reason, kw


def max_sigma_t(p: VerificationParams, metric: bool, t_norm: float) -> float:
    """The largest predicted translation error (1 sigma) the gate accepts for a pose whose translation is
    ``t_norm`` long: in Sim(3) ``p.max_sigma_t_sim3``; metric SE(3) ``p.max_sigma_t_m`` or, when larger,
    ``p.max_sigma_t_rel`` of the translation (a wide-baseline pose's error grows with the distance between the
    cameras: what its geometry determines, measured by its own covariance; issue 36, deliver 3)."""
    if not metric:
        return p.max_sigma_t_sim3
    return max(p.max_sigma_t_m, p.max_sigma_t_rel * t_norm) if math.isfinite(t_norm) else p.max_sigma_t_m


def _precision_reason(info: np.ndarray, p: VerificationParams, metric: bool, t_norm: float = 0.0,
                      checks: dict | None = None) -> str:
    """Why a pose's information rejects it (singular, or a 1-sigma over the configured bounds: ``t_norm``, the
    pose's translation length, for the relative bound :func:`max_sigma_t`), or ''. A metric pose's predicted
    translation error goes into ``checks["sigma_t_m"]`` (what decides whether it needs confirming)."""
    try:
        cov = np.linalg.inv(info) if np.all(np.isfinite(info)) else None
    except np.linalg.LinAlgError:
        cov = None
    if cov is None or not np.all(np.isfinite(cov)) or np.any(np.diag(cov) < 0):
        return "degenerate geometry (singular estimate)"
    # the expected norm of the error (sqrt of the trace), what a tolerance in metres / degrees bounds
    sig_r = math.degrees(math.sqrt(float(np.trace(cov[:3, :3]))))
    sig_t = math.sqrt(float(np.trace(cov[3:6, 3:6])))
    if metric and checks is not None:
        checks["sigma_t_m"] = sig_t
    if sig_r > p.max_sigma_r_deg or sig_t > max_sigma_t(p, metric, t_norm):
        return f"{POORLY_CONSTRAINED}: sigma {sig_t:.3f} m, {sig_r:.2f} deg)"
    return ""


def verify(a: FrameFeatures, b: FrameFeatures, K: np.ndarray, params: VerificationParams | None = None,
           pairs: np.ndarray | None = None, local_map: LocalMap | None = None) -> VerificationResult:
    """Verify that frames a and b show the same place; estimate T_ab. Never raises on bad geometry.
    ``local_map``: the candidate's local map (default: ``a.local_map``), matched by projection after the
    first pose and refined on with a's own inliers (:func:`with_local_map`)."""
    p = params or VerificationParams()
    t0 = time.perf_counter()
    K = np.asarray(K, dtype=np.float64)
    a, b, K = _one_camera(a, b, K)
    lm = a.local_map if local_map is None else local_map
    if lm is not None and len(lm) == 0:
        lm = None
    if lm is not None:
        a = with_local_map(a, lm, K, p)
    elif a.local_map is not None:
        a = dataclasses.replace(a, local_map=None)
    a_own = _own_frame(a)
    da_ok = np.flatnonzero(np.isfinite(a_own.points).all(1))
    pairs = _candidate_pairs(a_own, b, p, da_ok, pairs)
    M = len(pairs)
    if M < max(3, p.min_matches):
        return VerificationResult(False, f"too few matches ({M} < {max(3, p.min_matches)})", matches=M,
                                  time_s=time.perf_counter() - t0)
    res = _estimate(a, b, K, p, pairs, da_ok, t0, near_first=False)
    if res.accepted and res.checks.get("sigma_t_m", 0.0) > p.max_sigma_t_m:
        return _confirmed(res, _estimate(a, b, K, p, pairs, da_ok, t0, near_first=True), p)
    if not res.accepted and res.reason.startswith(POORLY_CONSTRAINED):
        # a pose whose inliers are nearly all far points: their depths (errors growing as z^2) fix the rotation
        # but hardly the translation, and a minimal sample of three of them makes a wrong translation that
        # most far points still fit, often the most inliers of the first batch, which then ends the search.
        # One more search whose samples favour near points; its pose is taken if it passes every check with
        # more inliers than the first (a trap has less support than the pose; fewer inliers say the first
        # search was no trap but a weak place, and near points alone can be biased).
        again = _estimate(a, b, K, p, pairs, da_ok, t0, near_first=True)
        if again.accepted and again.inliers > res.inliers:
            again.iterations += res.iterations
            return again
        res.iterations, res.time_s = res.iterations + again.iterations, again.time_s
    return res


def _confirmed(res: VerificationResult, again: VerificationResult, p: VerificationParams) -> VerificationResult:
    """A pose accepted beyond the absolute bound (``max_sigma_t_rel``) stands only when the second search (samples
    near points first) finds it too: an accepted pose within ``p.second_min_t_m`` / ``p.second_min_deg`` of it;
    else rejected as unstable (a wide-baseline pose fitted to one depth band, trading a rotation against a
    translation, is one of several that its matches support; the covariance at it does not say so)."""
    res.iterations += again.iterations
    res.time_s = again.time_s
    if again.accepted:
        dt, dr = pose_difference(res.T_ab, again.T_ab)
        if dt <= p.second_min_t_m and dr <= p.second_min_deg:
            res.checks["confirmed_t_m"], res.checks["confirmed_deg"] = dt, dr
            return res
        why = f"unstable: a second search's pose is {dt:.2f} m / {dr:.1f} deg away"
    else:
        why = f"unstable: a second search does not find the pose ({again.reason})"
    return VerificationResult(False, why, matches=res.matches, inliers=res.inliers, iterations=res.iterations,
                              time_s=res.time_s, checks=res.checks)


def with_local_map(a: FrameFeatures, lm: LocalMap, K: np.ndarray, p: VerificationParams) -> FrameFeatures:
    """Frame a with its local map's points appended as if a saw them: each point (in a's coordinates) at its
    projection into a's camera (inside the image or not, in front of it), with its descriptor, octave and
    depth std; points that are one of a's own again (within ``p.local_map_dedup_px`` of a keypoint of a with
    depth, at a depth within 10 %) left out. a's own features keep their indices (the first ``len(a)``);
    ``local_map`` holds the appended points' count as a LocalMap of them (for the alias test)."""
    P = np.asarray(lm.points, np.float64)
    uv, front = _project_px(K, P)
    keep = front & (P[:, 2] > 0.1) & np.isfinite(uv).all(1)
    own = np.flatnonzero(np.isfinite(a.points).all(1))
    if keep.any() and len(own) and p.local_map_dedup_px > 0:
        d, j = cKDTree(a.keypoints[own].astype(np.float64)).query(uv[keep], k=1)
        z_own = a.points[own[np.minimum(j, len(own) - 1)], 2].astype(np.float64)
        dup = (d <= p.local_map_dedup_px) & (np.abs(z_own - P[keep, 2]) <= 0.1 * P[keep, 2])
        keep[np.flatnonzero(keep)[dup]] = False
    P, uv = P[keep], uv[keep]
    octv = np.asarray(lm.octaves)[keep]
    place = None if lm.placement_sigma is None else np.asarray(lm.placement_sigma, np.float64)[keep]
    sub = LocalMap(P, np.asarray(lm.descriptors)[keep], octv,
                   None if lm.depth_sigma is None else np.asarray(lm.depth_sigma, np.float64)[keep], place)
    sig = None
    if a.depth_sigma is not None:
        if sub.depth_sigma is not None:
            sl = sub.depth_sigma
        elif a.fb:  # a stereo point's depth std from its disparity's
            sl = DISPARITY_SIGMA_PX * SCALE_FACTOR ** octv.astype(np.float64) * P[:, 2] ** 2 / a.fb
        else:
            sl = MONO_DEPTH_SIGMA_REL * P[:, 2]
        if place is not None:
            sl = np.sqrt(sl**2 + place**2)
        sig = np.concatenate([a.depth_sigma, sl.astype(a.depth_sigma.dtype)])
    kps = None
    if place is not None:  # the placement's error across the ray, in a's pixels, over the octave's std
        s_oct = SCALE_FACTOR ** octv.astype(np.float64) * a.px_scale
        s_pl = K[0, 0] * place / P[:, 2]
        own = np.ones(len(a.keypoints)) if a.kp_sigma is None else a.kp_sigma
        kps = np.concatenate([own, np.sqrt(1.0 + (s_pl / s_oct) ** 2)])
    elif a.kp_sigma is not None:
        kps = np.concatenate([a.kp_sigma, np.ones(len(P))])
    return dataclasses.replace(
        a, keypoints=np.concatenate([a.keypoints, uv.astype(a.keypoints.dtype)]),
        octaves=np.concatenate([a.octaves, octv.astype(a.octaves.dtype)]),
        descriptors=np.concatenate([a.descriptors, sub.descriptors.astype(a.descriptors.dtype)]),
        points=np.concatenate([a.points, P.astype(a.points.dtype)]), nodes=None, depth_sigma=sig, local_map=sub,
        kp_sigma=kps)


def _project_px(K: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.stack([K[0, 0] * P[:, 0] / P[:, 2] + K[0, 2], K[1, 1] * P[:, 1] / P[:, 2] + K[1, 2]], 1)
    return uv, P[:, 2] > 1e-6


def _own(a: FrameFeatures) -> int:
    """How many of a's features are its own (the rest: its local map's, :func:`with_local_map`)."""
    return len(a.keypoints) - (len(a.local_map) if a.local_map is not None else 0)


def _own_frame(a: FrameFeatures) -> FrameFeatures:
    """Frame a without its appended local map."""
    if a.local_map is None:
        return a
    n = _own(a)
    return dataclasses.replace(a, keypoints=a.keypoints[:n], octaves=a.octaves[:n], descriptors=a.descriptors[:n],
                               points=a.points[:n], depth_sigma=None if a.depth_sigma is None else a.depth_sigma[:n],
                               local_map=None, kp_sigma=None if a.kp_sigma is None else a.kp_sigma[:n])


def _one_camera(a: FrameFeatures, b: FrameFeatures, K: np.ndarray) -> tuple[FrameFeatures, FrameFeatures, np.ndarray]:
    """Both frames in one camera: a's own (``K`` when it has none), b re-expressed in it when b's differs
    (robots with different cameras); a frame without a camera is in ``K``."""
    Ka = K if a.camera is None else np.asarray(a.camera, np.float64)
    Kb = K if b.camera is None else b.camera
    if not same_camera(Ka, Kb):
        b = in_camera(dataclasses.replace(b, camera=Kb), Ka)
    return a, b, Ka


def _gated(p: VerificationParams) -> bool:
    """Whether the inlier gate checks the disparity (both frames stereo decides per pair)."""
    return p.disparity_gate and p.fix_scale


def _estimate(a: FrameFeatures, b: FrameFeatures, K: np.ndarray, p: VerificationParams, pairs: np.ndarray,
              da_ok: np.ndarray, t0: float, near_first: bool) -> VerificationResult:
    """:func:`verify` from its descriptor matches ``pairs`` on (``t0``: when the verification began)."""
    try:
        return _estimate_or_raise(a, b, K, p, Correspondences.of(a, b, pairs, _gated(p)), da_ok, t0, near_first)
    except _Rejected as r:
        return VerificationResult(False, r.reason, time_s=time.perf_counter() - t0, **r.kw)


def _guided(fit: Fit, c: Correspondences, mask: np.ndarray, a: FrameFeatures, b: FrameFeatures, K: np.ndarray,
            p: VerificationParams, da_ok: np.ndarray) -> tuple[Correspondences, np.ndarray]:
    """One round of guided matching by projection under ``fit``: its matches and inliers when there are at
    least as many matches as ``c`` has and at least 3 inliers, else (c, mask) unchanged."""
    tree_a = cKDTree(a.keypoints[da_ok].astype(np.float64)) if len(da_ok) else None
    g = guided_pairs(fit.T, a, b, K, p.guided_radius_px, p.guided_max_hamming, p.ratio, tree_a)
    cand = Correspondences.of(a, b, g, _gated(p)) if len(g) >= len(c) else c
    m = cand.inliers(fit.R, fit.t, fit.s, K)[0]
    return (cand, m) if m.sum() >= 3 else (c, mask)


def _guided_local_map(fit: Fit, c: Correspondences, mask: np.ndarray, a: FrameFeatures, b: FrameFeatures,
                      K: np.ndarray, p: VerificationParams) -> tuple[Correspondences, np.ndarray]:
    """The local map's points (a's features from ``_own(a)`` on) matched by projection under ``fit`` into b's
    points that are not yet inliers, added to the correspondences ``c`` (a correspondence of c that is no
    inlier and shares a b point with one of them gives way); (the correspondences, their inliers under fit)."""
    n_own = _own(a)
    lm = dataclasses.replace(a, keypoints=a.keypoints[n_own:], octaves=a.octaves[n_own:],
                             descriptors=a.descriptors[n_own:], points=a.points[n_own:], depth_sigma=None,
                             local_map=None, kp_sigma=None)
    free_b = b.points.copy()
    free_b[c.pairs[mask, 1]] = np.nan
    g = guided_pairs(fit.T, lm, dataclasses.replace(b, points=free_b), K, p.guided_radius_px, p.guided_max_hamming,
                     p.ratio)
    if len(g) == 0:
        return c, mask
    g = g + np.array([n_own, 0])
    keep = mask | ~np.isin(c.pairs[:, 1], g[:, 1])
    cand = Correspondences.of(a, b, np.concatenate([c.pairs[keep], g]), _gated(p))
    m = cand.inliers(fit.R, fit.t, fit.s, K)[0]
    return cand, m


def _estimate_or_raise(a: FrameFeatures, b: FrameFeatures, K: np.ndarray, p: VerificationParams,
                       c: Correspondences, da_ok: np.ndarray, t0: float, near_first: bool) -> VerificationResult:
    """RANSAC, guided matching, refinement and the checks; a rejection raises :class:`_Rejected`."""
    c0 = c  # the descriptor matches, for the second hypothesis
    rs = _ransac(c, a, b, K, p, near_first=near_first)
    it = rs.iterations
    if rs.mask is None:
        raise _Rejected("degenerate geometry (no non-degenerate sample)", matches=len(c), iterations=it)
    if rs.n < max(3, p.min_initial_inliers):
        raise _Rejected(f"too few inliers ({rs.n} < {p.min_initial_inliers})", matches=len(c), inliers=rs.n,
                        iterations=it)
    # refine on the inliers (depth-weighted: far points' depth errors, metres, would otherwise dominate),
    # one round of guided matching by projection, then refine again on the new inlier set
    fit = rs.fit if rs.fit is not None else _refit(c, rs.mask, a, b, K, p.fix_scale)
    if not fit.ok:
        raise _Rejected("degenerate geometry (inliers collinear)", matches=len(c), inliers=rs.n, iterations=it)
    c, mask = _guided(fit, c, rs.mask, a, b, K, p, da_ok)
    M = len(c)
    fit = _refit(c, mask, a, b, K, p.fix_scale)
    if not fit.ok:
        raise _Rejected("degenerate geometry (inliers collinear)", matches=M, inliers=rs.n, iterations=it)
    c, mask, fit, lm_dropped = _with_local_map(fit, c, mask, a, b, K, p)
    M = len(c)
    n_in = int(mask.sum())
    need = max(3, p.min_inliers if p.fix_scale else max(p.min_inliers, p.min_inliers_sim3))
    if n_in < need:
        raise _Rejected(f"too few inliers ({n_in} < {need})", matches=M, inliers=n_in, iterations=it)
    X = c.Pb[mask] - c.Pb[mask].mean(0)
    if np.linalg.svd(X, compute_uv=False)[1] / math.sqrt(n_in) < p.min_spread_m:
        raise _Rejected("degenerate geometry (inlier points nearly collinear)", matches=M, inliers=n_in,
                        iterations=it)
    T, mask, scale, info, metric = _final_pose(fit.T, c, mask, a, b, K, p, it)
    n_in = int(mask.sum())
    checks: dict = {}
    info = split_check(T, info, c.select(mask), a, b, K, p, metric, checks)
    why = _precision_reason(info, p, metric, float(np.linalg.norm(T[:3, 3])), checks)
    if why:
        raise _Rejected(why, matches=M, inliers=n_in, iterations=it, checks=checks)
    ratio = n_in / M
    if ratio < p.min_inlier_ratio:
        raise _Rejected(f"inlier ratio {ratio:.2f} below {p.min_inlier_ratio}", matches=M, inliers=n_in,
                        iterations=it)
    why = second_hypothesis(c0, T, a, b, K, p) if metric or p.checks_sim3 else ""
    if why:
        raise _Rejected(why, matches=M, inliers=n_in, iterations=it, checks=checks)
    n_own = _own(a)
    own_in = mask & (c.pairs[:, 0] < n_own)
    why = _view_reason(T, c.select(own_in), _own_frame(a), b, K, p, checks) if metric or p.checks_sim3 else ""
    if why:
        raise _Rejected(why, matches=M, inliers=n_in, iterations=it, checks=checks)
    if lm_dropped:
        checks["local_map_dropped"] = True
    why = _local_map_reason(T, a, b, K, p, int(own_in.sum()), n_in - int(own_in.sum()), checks)
    if why:
        raise _Rejected(why, matches=M, inliers=n_in, iterations=it, checks=checks)
    return VerificationResult(True, "", T, scale, M, n_in, ratio, floored_information(info, p), c.pairs[own_in], it,
                              time.perf_counter() - t0, checks)


def _with_local_map(fit: Fit, c: Correspondences, mask: np.ndarray, a: FrameFeatures, b: FrameFeatures,
                    K: np.ndarray, p: VerificationParams) -> tuple[Correspondences, np.ndarray, Fit, bool]:
    """The candidate's local map projected under ``fit`` (the pose refit on the frame's own inliers) and the pose
    refit on both: (matches, inliers, fit, dropped). Unchanged when a has no local map, or ``dropped`` when the
    local map pulls the pose away (misplaced by its robot, or matched to an alias: more than the second
    hypothesis's distance)."""
    if a.local_map is None:
        return c, mask, fit, False
    c1, mask1 = _guided_local_map(fit, c, mask, a, b, K, p)
    fit_lm = _refit(c1, mask1, a, b, K, p.fix_scale)
    moved = pose_difference(fit.T, fit_lm.T) if fit_lm.ok else (math.inf, math.inf)
    if moved[0] <= p.second_min_t_m and moved[1] <= p.second_min_deg:
        return c1, mask1, fit_lm, False
    return c, mask, fit, True


def _local_map_reason(T: np.ndarray, a: FrameFeatures, b: FrameFeatures, K: np.ndarray, p: VerificationParams,
                      n_own_in: int, n_lm_in: int, checks: dict) -> str:
    """The alias test of the candidate's local map (diagnostics into ``checks``): why it rejects the pose, or ''.
    A right pose brings the neighbours' points that b sees onto b's keypoints about as often as a's own; an
    alias fitting a's frame leaves the neighbours' points it puts in b's image unmatched."""
    if a.local_map is None:
        return ""
    n_own = _own(a)
    Tba = np.linalg.inv(T)
    kb = b.keypoints.astype(np.float64)
    lo, hi = kb.min(0), kb.max(0)
    P = a.points[:n_own]
    v_own = _in_view(P[np.isfinite(P).all(1)].astype(np.float64), Tba, K, lo, hi)
    v_lm = _in_view(np.asarray(a.local_map.points, np.float64), Tba, K, lo, hi)
    s_own = min(1.0, n_own_in / v_own) if v_own else 1.0
    s_lm = min(1.0, n_lm_in / v_lm) if v_lm else float("nan")
    checks.update(local_map_points=len(a.local_map), local_map_in_view=v_lm, local_map_inliers=n_lm_in,
                  local_map_share=s_lm, own_share=s_own)
    if p.local_map_min_share > 0 and v_lm >= p.local_map_min_view and s_lm < p.local_map_min_share * s_own:
        return (f"alias: of the local map's {v_lm} points in view {s_lm:.2f} match (the frame's own "
                f"{s_own:.2f}, < {p.local_map_min_share} x)")
    return ""


def _view_reason(T: np.ndarray, m: Correspondences, a: FrameFeatures, b: FrameFeatures, K: np.ndarray,
                 p: VerificationParams, checks: dict) -> str:
    """The visibility and coverage checks on the inliers ``m`` (diagnostics into ``checks``): why they reject
    the pose, or ''."""
    vis_a, vis_b = visibility(T, a, b, K, len(m))
    ka = a.keypoints[np.isfinite(a.points).all(1)].astype(np.float64)
    cell, hull = coverage(m.ka, ka)
    checks.update(visibility_a=vis_a, visibility_b=vis_b, coverage_cells=cell, coverage_hull=hull)
    if max(vis_a, vis_b) < p.min_visibility:
        return (f"not visible: of the points the pose puts in view {max(vis_a, vis_b):.2f} are inliers "
                f"(< {p.min_visibility})")
    if cell < p.min_coverage:
        return f"inliers cover {cell:.2f} of the image's cells (< {p.min_coverage})"
    return ""


def _final_pose(T: np.ndarray, c: Correspondences, mask: np.ndarray, a: FrameFeatures, b: FrameFeatures,
                K: np.ndarray, p: VerificationParams, it: int):
    """The refined pose on the inliers ``mask``: (T, mask, scale, information, metric). SE(3) with the free
    scale checked near 1, then (both frames stereo: ``metric``) the stereo BA; Sim(3): the reprojection
    refinement. (T: the last refit, already PnP-refined in SE(3).)"""
    metric = bool(p.fix_scale and a.fb and b.fb)
    if p.fix_scale:
        scale = _symmetric_scale(c.Pa[mask], c.Pb[mask], a, b, c.pairs[mask])
        if not math.isfinite(scale) or abs(scale - 1.0) > p.max_scale_deviation:
            raise _Rejected(f"scale {scale:.3f} far from 1 in stereo mode", matches=len(c), inliers=int(mask.sum()),
                            scale=scale, iterations=it)
        scale = 1.0
        if metric:
            T, info = _stereo_finish(T, c.select(mask), a, b, K, p)
            return T, mask, scale, info, metric
    else:
        T, mask = _sim3_finish(T, mask, c, K)
        scale = float(np.cbrt(np.linalg.det(T[:3, :3])))
    m = c.select(mask)
    info = _information(T, m.Pa, m.Pb, m.ka, m.kb, m.sa, m.sb, K, with_scale=not p.fix_scale)
    return T, mask, scale, info, metric
