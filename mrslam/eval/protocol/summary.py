"""The protocol's statistics: the trials' results summarised per scheme and n
(:class:`~mrslam.eval.protocol.records.ProtocolSummary`), the accuracy on the closures two schemes both
accepted, and the estimated time per add-query (Fig. 9)."""

from __future__ import annotations

import numpy as np

from mrslam.eval.protocol.records import (
    AngleBin,
    BackendSummary,
    ClosureErrorSummary,
    Matched,
    PooledAccuracy,
    ProtocolSummary,
    ScaleErrorSummary,
    SchemeTrial,
    SummaryRow,
    TrialRecord,
)
from place_recognition.dii import SCHEMES
from place_recognition.schemes import scheme_of


def _backend_summary(vs: list[SchemeTrial]) -> dict[str, BackendSummary]:
    """Per closure weighting: the back end's decisions summed over the trials, the aligned ATE averaged."""
    out = {}
    for mode in ("verification", "sigmas"):
        bs = [v.backend[mode] for v in vs if v.backend.get(mode)]
        if not bs:
            continue
        ates = [b["ate_aligned_m"] for b in bs if b.get("ate_aligned_m") is not None]
        sims = [b["ate_aligned_sim3_m"] for b in bs if b.get("ate_aligned_sim3_m") is not None]
        n = {k: int(sum(b.get(k, 0) for b in bs)) for k in ("closures", "accepted", "accepted_wrong",
                                                             "rejected_right")}
        out[mode] = BackendSummary(**n, aligned_fraction=float(np.mean([b["aligned_robots"] / b["robots"]
                                                                         for b in bs])),
                                   ate_aligned_m_mean=float(np.mean(ates)) if ates else None,
                                   ate_aligned_m_max=float(np.max(ates)) if ates else None,
                                   ate_aligned_sim3_m_mean=float(np.mean(sims)) if sims else None,
                                   ate_aligned_sim3_m_max=float(np.max(sims)) if sims else None,
                                   aligned_keyframe_fraction=_pooled_share(bs, "aligned_keyframes", "keyframes"))
    return out


def _pooled_share(bs: list[dict], part: str, whole: str) -> float | None:
    """sum of ``part`` over sum of ``whole`` over the trials' records that have both (None if none has)."""
    have = [b for b in bs if part in b and whole in b]
    total = sum(b[whole] for b in have)
    return float(sum(b[part] for b in have) / total) if have and total else None


def _error_summary(vs: list[SchemeTrial]) -> ClosureErrorSummary | None:
    """Accepted verifications of all trials pooled: their median error against ground truth (m, deg)."""
    m = [e for v in vs for e in (v.closure_errors or {}).get("m", [])]
    d = [e for v in vs for e in (v.closure_errors or {}).get("deg", [])]
    if not m:
        return None
    return ClosureErrorSummary(len(m), float(np.median(m)), float(np.median(d)))


def _median_of(xs) -> float | None:
    v = [x for x in xs if x is not None]
    return float(np.median(v)) if v else None


def _mean_or_none(xs) -> float | None:
    xs = [x for x in xs if x is not None]
    return float(np.mean(xs)) if xs else None


def _angle_bins(vs: list[SchemeTrial]) -> dict[str, AngleBin] | None:
    """Verifications by viewpoint angle, summed over the trials."""
    bins = [v.by_viewpoint_angle for v in vs if v.by_viewpoint_angle]
    if not bins:
        return None
    return {b: AngleBin(**{k: int(sum(x[b][k] for x in bins)) for k in ("verifications", "accepted", "right")},
                        median_err_m=_median_of(x[b]["median_err_m"] for x in bins),
                        median_err_deg=_median_of(x[b]["median_err_deg"] for x in bins))
            for b in bins[0]}


def _scale_errors(vs: list[SchemeTrial]) -> ScaleErrorSummary | None:
    """Monocular robots: |scale error| of every trial's closures pooled."""
    sc = [v.closure_scale_error for v in vs if (v.closure_scale_error or {}).get("closures")]
    if not sc:
        return None
    e = np.concatenate([x["abs_errors"] for x in sc])
    return ScaleErrorSummary(len(e), float(np.median(e)), float(np.percentile(e, 90)), float(np.mean(e < 0.05)),
                             float(e.max()))


def _finite(xs) -> list[float]:
    return [x for x in xs if x is not None and np.isfinite(x)]


def summary_row(vs: list[SchemeTrial]) -> SummaryRow:
    """One scheme at one n: its trials' results summarised."""
    rec = _finite(v.relative_recall for v in vs)
    rok = _finite(v.relative_recall_correct for v in vs)
    return SummaryRow(
        trials=len(vs),
        bytes_per_query=float(np.mean([v.bytes_per_query["total"] for v in vs])),
        bytes_by_type={t: float(np.mean([v.bytes_per_query[t] for v in vs]))
                       for t in vs[0].bytes_per_query if t != "total"},
        relative_recall_mean=float(np.mean(rec)) if rec else None,
        relative_recall_min=float(np.min(rec)) if rec else None,
        relative_recall_max=float(np.max(rec)) if rec else None,
        relative_recall_correct_mean=float(np.mean(rok)) if rok else None,
        relative_recall_correct_min=float(np.min(rok)) if rok else None,
        memory_per_robot_mb=float(np.mean([v.memory_mean_bytes for v in vs])) / 1e6,
        t_rgv_ms=float(np.mean([v.t_rgv_mean_ms for v in vs if v.t_rgv_mean_ms]))
        if any(v.t_rgv_mean_ms for v in vs) else None,
        # (older runs' files lack these two: counted as 0)
        t_lp_ms=float(np.mean([0.0 if v.t_lp_ms is None else v.t_lp_ms for v in vs])),
        verifications_per_query=float(np.mean([0.0 if v.verifications_per_query is None
                                               else v.verifications_per_query for v in vs])),
        # (the timed trials': the others' scores came from the sweep, see trials._trial)
        t_ld_ms=_mean_or_none(v.t_ld_ms for v in vs), t_rcs_ms=_mean_or_none(v.t_rcs_ms for v in vs),
        timed_trials=sum(1 for v in vs if v.t_rcs_ms is not None),
        backend=_backend_summary(vs), errors=_error_summary(vs), by_viewpoint_angle=_angle_bins(vs),
        closure_scale_error=_scale_errors(vs))


def _matched_pairs(c: dict, ref: dict) -> list[tuple[float, float]]:
    """(error, the reference's error) of each closure in ``c`` that ``ref`` accepted too (``closure_errors``
    of one trial: the same keyframe pair)."""
    at = {tuple(k): e for k, e in zip(ref["keys"], ref["m"], strict=True)}
    return [(e, at[tuple(k)]) for k, e in zip(c.get("keys", []), c.get("m", []), strict=True) if tuple(k) in at]


def _closure_errors(r: TrialRecord, s: str) -> dict:
    v = r.schemes.get(s)
    return (v.closure_errors or {}) if v is not None else {}


def matched_errors(results: list[TrialRecord], schemes: dict[str, dict[int, SummaryRow]],
                   ref: str = "centralized") -> None:
    """Each scheme's accuracy on the closures it and ``ref`` both accepted (the same keyframe pair in the same
    trial), per n: their number and the ratio of the two medians (this scheme's over ``ref``'s), set as the
    rows' :class:`Matched`. Unlike the medians over each scheme's own closures, a scheme that accepts more
    (harder) closures is not penalised for them. Trials without closure keys (older runs) add nothing."""
    pooled: dict = {}
    for r in results:
        ce = _closure_errors(r, ref)
        if "keys" not in ce:
            continue
        for s in r.schemes:
            pairs = _matched_pairs(_closure_errors(r, s), ce)
            pooled.setdefault(s, {}).setdefault(r.n, []).extend(pairs)
    for s, per_n in pooled.items():
        for n, pairs in per_n.items():
            if pairs and n in schemes.get(s, {}):
                e = np.asarray(pairs, np.float64)
                ref_med = float(np.median(e[:, 1]))
                schemes[s][n].matched = Matched(len(e), float(np.median(e[:, 0])) / ref_med if ref_med > 0 else None)


def pooled_accuracy(results: list[TrialRecord], ref: str = "centralized", resamples: int = 1000,
                    seed: int = 0) -> dict[str, PooledAccuracy]:
    """Each scheme's median closure error over ``ref``'s with every n's distinct draws pooled (a copied draw
    adds nothing), over its own closures and over the closures both accepted, and the matched ratio's 90 %
    interval from a bootstrap over the trials (closures of one trial share their parts: resampled together).
    The per-n medians rest on a few hundred closures at small n; pooled they rest on every trial's."""
    trials: dict = {}
    for r in results:
        ce = _closure_errors(r, ref)
        if r.copied or "keys" not in ce:
            continue
        for s in r.schemes:
            c = _closure_errors(r, s)
            if "keys" not in c:
                continue
            m = _matched_pairs(c, ce)
            trials.setdefault(s, []).append((np.asarray(c["m"], np.float64), np.asarray(ce["m"], np.float64),
                                             np.asarray(m, np.float64).reshape(-1, 2)))
    rng = np.random.default_rng(seed)
    out = {}
    for s, ts in trials.items():
        own, refs, m = (np.concatenate([t[i] for t in ts]) for i in range(3))
        if not len(m) or not len(refs) or np.median(refs) <= 0:
            continue
        boot = []
        for _ in range(resamples):
            pick = rng.integers(0, len(ts), len(ts))
            mm = np.concatenate([ts[i][2] for i in pick])
            if len(mm):
                boot.append(np.median(mm[:, 0]) / np.median(mm[:, 1]))
        out[s] = PooledAccuracy(trials=len(ts), closures=len(own), ref_closures=len(refs),
                                own_ratio=float(np.median(own) / np.median(refs)) if len(own) else None,
                                matched_closures=len(m), matched_ratio=float(np.median(m[:, 0]) / np.median(m[:, 1])),
                                matched_ratio_90=[float(np.percentile(boot, 5)), float(np.percentile(boot, 95))])
    return out


def summarise(results: list[TrialRecord], robots: list[int]) -> ProtocolSummary:
    """Every scheme's :class:`SummaryRow` per n, the matched and pooled accuracy, query_all over dii."""
    by: dict = {}
    for r in results:
        for s, v in r.schemes.items():
            by.setdefault(s, {}).setdefault(r.n, []).append(v)
    schemes = {s: {n: summary_row(vs) for n, vs in sorted(per_n.items())} for s, per_n in by.items()}
    matched_errors(results, schemes)
    out = ProtocolSummary(robots=sorted({r.n for r in results}), schemes=schemes,
                          accuracy_pooled=pooled_accuracy(results))
    if "dii" in schemes and "query_all" in schemes:
        out.query_all_over_dii = {n: schemes["query_all"][n].bytes_per_query / schemes["dii"][n].bytes_per_query
                                  for n in schemes["dii"]}
    return out


BANDWIDTH_MB_S = 1.0  # Fig. 9's link


def estimated_time_ms(name: str, row: SummaryRow, n: int, bandwidth_mb_s: float = BANDWIDTH_MB_S) -> float | None:
    """One add-query's time from its measured subroutines, along its critical path: the querier's BoW
    (t_lp), the partial lookups on the n shards in parallel (t_ld summed over shards / n), candidate selection
    and verification at the receiver (t_rcs + verifications x t_rgv), and the add-query's bytes over one link
    at ``bandwidth_mb_s`` (our model: sequential steps summed). None for what was not verified (query_all is
    replayed without verifying) or without a timed trial."""
    if row.t_rgv_ms is None or row.t_rcs_ms is None or (name in SCHEMES and
                                                         not scheme_of(name).bytes_follow_verification):
        return None  # (t_rcs None: no timed trial at this n)
    t_ld = (row.t_ld_ms or 0.0) / max(1, n) if name.startswith("dii") else 0.0
    per_ver = row.t_rgv_ms or 0.0
    ver = row.verifications_per_query
    return (row.t_lp_ms or 0.0) + t_ld + (row.t_rcs_ms or 0.0) + ver * per_ver \
        + row.bytes_per_query / (bandwidth_mb_s * 1e3)
