"""The protocol's report: report.md (tables of a :class:`~mrslam.eval.protocol.records.ProtocolSummary`,
the paper's published figures beside ours) and report.html (the same, figures inline)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mrslam.eval.protocol.records import ProtocolSummary
from mrslam.io.atomic import write_text_atomic

#: the paper's published figures (Cieslewski & Scaramuzza 2017), quoted beside ours in the report
PAPER = {
    "relative_recall": "> 0.9 typically, 0.8 in the worst trial (Fig. 7, KITTI 00, n up to 20)",
    "dii_memory": "7-10 MB per robot on KITTI 00, not growing with n",
    "bytes": "DII close to centralized and about one order of magnitude below query_all at n = 20 (Fig. 1)",
    "payloads": "Table II: full query = 2000 features x (32 B descriptor + 3D point + keypoint); partial "
                "queries = the BoW words and weights split over n robots; minimal partial responses = top-1",
}


@dataclass
class TradeoffRow:
    """One scheme or variant over every n: bytes per add-query at each n, relative recall mean (weighted by
    trials) and min over every trial of every n, the accepted verifications' median error (the per-n medians
    weighted by the closures behind each), mean verification time, the back end's wrong acceptances."""

    scheme: str
    bytes_per_query: dict[str, float]
    relative_recall_mean: float | None
    relative_recall_min: float | None
    closure_error_m: float | None
    closure_error_deg: float | None
    t_rgv_ms: float | None
    backend_wrong: int | None


def tradeoff(s: ProtocolSummary) -> list[TradeoffRow]:
    """One row per scheme or variant (:class:`TradeoffRow`; the back end's: verification weighting)."""
    rows = []
    for name, per_n in s.schemes.items():
        rec = [(v.relative_recall_mean, v.relative_recall_min) for v in per_n.values()
               if v.relative_recall_mean is not None]
        tr = [v.trials for v in per_n.values() if v.relative_recall_mean is not None]
        errs = [(v.errors.closure_error_median_m, v.errors.closure_error_median_deg, v.errors.accepted_verifications)
                for v in per_n.values() if v.errors is not None and v.errors.accepted_verifications]
        w = sum(e[2] for e in errs)
        t = [v.t_rgv_ms for v in per_n.values() if v.t_rgv_ms]
        wrong = [v.backend["verification"].accepted_wrong for v in per_n.values() if v.backend.get("verification")]
        rows.append(TradeoffRow(
            scheme=name, bytes_per_query={str(n): v.bytes_per_query for n, v in per_n.items()},
            relative_recall_mean=float(np.average([r[0] for r in rec], weights=tr)) if rec else None,
            relative_recall_min=float(min(r[1] for r in rec)) if rec else None,
            closure_error_m=float(np.average([e[0] for e in errs], weights=[e[2] for e in errs])) if w else None,
            closure_error_deg=float(np.average([e[1] for e in errs], weights=[e[2] for e in errs])) if w else None,
            t_rgv_ms=float(np.mean(t)) if t else None, backend_wrong=int(sum(wrong)) if wrong else None))
    return rows


def tradeoff_md(s: ProtocolSummary) -> list[str]:
    ns = [str(n) for n in s.robots]
    show = [n for n in ("2", "5", "10", "20", "50", "100") if n in ns] or ns
    lines = ["", "## Every scheme and variant: bytes, recall, closure accuracy, verification time", "",
             "Bytes per add-query (all message types at the wire); relative recall against the full-payload "
             "centralized run, mean over every trial (min of any trial); closure error = median error against "
             "ground truth of the accepted verifications (per n, weighted by their number); wrong = accepted by "
             "the back end but over 1 m or 5 deg.", "",
             "| scheme | " + " | ".join(f"n={n} kB" for n in show) + " | recall mean (min) | closure error | "
             "t_rgv ms | wrong |", "|---|" + "---|" * len(show) + "---|---|---|---|"]
    for r in tradeoff(s):
        b = " | ".join(f"{r.bytes_per_query[n] / 1e3:.1f}" if n in r.bytes_per_query else "-" for n in show)
        rec = (f"{r.relative_recall_mean:.3f} ({r.relative_recall_min:.3f})" if r.relative_recall_mean is not None
               else "-")
        err = (f"{100 * r.closure_error_m:.1f} cm {r.closure_error_deg:.2f} deg" if r.closure_error_m is not None
               else "-")
        t = f"{r.t_rgv_ms:.1f}" if r.t_rgv_ms else "-"
        lines.append(f"| {r.scheme} | {b} | {rec} | {err} | {t} | "
                     f"{r.backend_wrong if r.backend_wrong is not None else '-'} |")
    return lines


def per_n_md(s: ProtocolSummary) -> list[str]:
    """Per n, each verified scheme's relative recall mean / min / max over the trials and its accepted
    verifications' median error (Fig. 7 and the accuracy, as numbers)."""
    sch = s.schemes
    names = [x for x in sch if any(v.relative_recall_mean is not None for v in sch[x].values())]
    lines = ["", "## Per n: relative recall mean / min / max, and the accepted verifications' median error", "",
             "| n | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for n in s.robots:
        cells = []
        for x in names:
            v = sch[x].get(n)
            if v is None or v.relative_recall_mean is None:
                cells.append("-")
                continue
            err = (f", {1e3 * v.errors.closure_error_median_m:.1f} mm"
                   if v.errors is not None and v.errors.accepted_verifications else "")
            cells.append(f"{v.relative_recall_mean:.3f} / {v.relative_recall_min:.3f} / "
                         f"{v.relative_recall_max:.3f}{err}")
        lines.append(f"| {n} | " + " | ".join(cells) + " |")
    return lines


def _accepted(v) -> int:
    return v.errors.accepted_verifications if v is not None and v.errors is not None else 0


def accuracy_md(s: ProtocolSummary, ref: str = "centralized") -> list[str]:
    """Per n, each verified scheme's median closure error over ``ref``'s: over the closures each accepted, and
    over the closures both accepted (``matched``, :func:`mrslam.eval.protocol.summary.matched_errors`)."""
    sch = s.schemes
    if ref not in sch:
        return []
    names = [x for x in sch if x != ref and any(v.matched and v.matched.matched_closures for v in sch[x].values())]
    if not names:
        return []
    lines = ["", f"## Per n: median closure error over {ref}'s, all accepted / matched", "",
             f"All: each scheme's accepted verifications against {ref}'s (a scheme that accepts more, harder "
             f"closures pays for them); matched: the closures both accepted, the same keyframe pair in the same "
             f"trial (how many in brackets).", "",
             "| n | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for n in s.robots:
        cells = []
        r = sch[ref].get(n)
        for x in names:
            v = sch[x].get(n)
            if not (v is not None and v.matched and v.matched.matched_closures and _accepted(v) and _accepted(r)):
                cells.append("-")
                continue
            own = v.errors.closure_error_median_m / r.errors.closure_error_median_m
            m = v.matched.closure_error_matched_ratio
            cells.append(f"{own:.3f} / {m:.3f} ({v.matched.matched_closures})" if m is not None else f"{own:.3f} / -")
        lines.append(f"| {n} | " + " | ".join(cells) + " |")
    pool = s.accuracy_pooled
    cells = [f"{pool[x].own_ratio:.3f} / {pool[x].matched_ratio:.3f} ({pool[x].matched_closures}; "
             f"{pool[x].matched_ratio_90[0]:.3f}-{pool[x].matched_ratio_90[1]:.3f})"
             if x in pool and pool[x].own_ratio is not None else "-" for x in names]
    lines.append("| every n pooled | " + " | ".join(cells) + " |")
    lines += ["", "Every n pooled: the distinct draws' closures together (copied draws left out); in brackets the "
              "matched closures and the matched ratio's 90 % interval, a bootstrap over the trials."]
    return lines


def _head_md(s: ProtocolSummary) -> list[str]:
    """The title, the run's times and the bytes per add-query of every scheme with dii's recall and memory."""
    sch = s.schemes
    vo = "monocular" if s.mono else "stereo"
    lines = [f"# Protocol on synthetic KITTI {s.sequence}, {vo} robots: {s.parts} parts, {s.trials} trials, "
             f"n in {s.robots}", "",
             f"Wall time {s.wall_s / 60:.1f} min (this invocation; finished trials are read back); the "
             f"trials' replays took {(s.replay_worker_s or 0) / 60:.1f} min of worker time. Bytes are the "
             "wire's exact message sizes; relative recall is "
             "against centralized (all its verified matches; in brackets only the ones right by ground truth).", "",
             "| n | " + " | ".join(f"{x} kB/query" for x in sch) + " | dii recall mean (min) | dii memory MB/robot |",
             "|---|" + "---|" * len(sch) + "---|---|"]
    for n in s.robots:
        d = sch.get("dii", {}).get(n)
        rec = (f"{d.relative_recall_mean:.3f} ({d.relative_recall_min:.3f}) "
               f"[{d.relative_recall_correct_mean:.3f}]"
               if d is not None and d.relative_recall_mean is not None else "-")
        lines.append(f"| {n} | " + " | ".join(f"{sch[x][n].bytes_per_query / 1e3:.1f}" if n in sch[x] else "-"
                                             for x in sch) + f" | {rec} | {d.memory_per_robot_mb if d else 0:.1f} |")
    return lines


def _backend_md(s: ProtocolSummary) -> list[str]:
    lines = ["", "## The back end on dii's verified closures: the verification's information vs configured sigmas",
             "", "PCM + GNC on each trial's maps and closures; wrong = accepted but over 1 m or 5 deg from ground "
             "truth; lost = right but rejected; robots aligned: the trials' mean share; keyframes aligned: the "
             "keyframes in the world's component, all trials pooled; ATE of the aligned robots' keyframes (mean, "
             "max over trials).", "",
             "| n | weighting | closures | accepted | wrong | lost | robots aligned | keyframes aligned | "
             "ATE mean (max) | ATE after Sim(3) mean (max) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for n in s.robots:
        d = s.schemes.get("dii", {}).get(n)
        for mode, b in (d.backend if d is not None else {}).items():
            ate = (f"{b.ate_aligned_m_mean:.2f} m ({b.ate_aligned_m_max:.2f})"
                   if b.ate_aligned_m_mean is not None else "-")
            sim = (f"{b.ate_aligned_sim3_m_mean:.2f} m ({b.ate_aligned_sim3_m_max:.2f})"
                   if b.ate_aligned_sim3_m_mean is not None else "-")
            kfs = "-" if b.aligned_keyframe_fraction is None else f"{100 * b.aligned_keyframe_fraction:.0f} %"
            lines.append(f"| {n} | {mode} | {b.closures} | {b.accepted} | {b.accepted_wrong} | "
                         f"{b.rejected_right} | {100 * b.aligned_fraction:.0f} % | {kfs} | {ate} | {sim} |")
    return lines


def _angles_md(s: ProtocolSummary) -> list[str]:
    dii = s.schemes.get("dii", {})
    angles = [(n, dii[n].by_viewpoint_angle) for n in s.robots if n in dii and dii[n].by_viewpoint_angle is not None]
    if not angles:
        return []
    lines = ["", "## dii's verifications by viewpoint angle (ground truth, between the keyframes' optical axes)",
             "",
             "Summed over the trials; right = within 1 m and 5 deg of ground truth; error = median over trials of "
             "the trials' median error of the right ones.", "",
             "| n | angle (deg) | verifications | accepted | right | error |", "|---|---|---|---|---|---|"]
    for n, bins in angles:
        for b, x in bins.items():
            err = (f"{100 * x.median_err_m:.1f} cm {x.median_err_deg:.2f} deg" if x.median_err_m is not None else "-")
            lines.append(f"| {n} | {b} | {x.verifications} | {x.accepted} | {x.right} | {err} |")
    return lines


def _scale_md(s: ProtocolSummary) -> list[str]:
    sch = s.schemes
    scale = [(n, x, sch[x][n].closure_scale_error) for n in s.robots for x in sch
             if n in sch[x] and sch[x][n].closure_scale_error is not None]
    if not scale:
        return []
    lines = ["", "## Monocular closures' Sim(3) scale against ground truth", "",
             "Relative error of each accepted closure's scale against the ratio of its two keyframes' local "
             "metres per unit (each map's keyframes within 10 of it aligned to ground truth by Sim(3)).", "",
             "| n | scheme | closures (all trials) | median abs | p90 abs | within 5 % | worst |",
             "|---|---|---|---|---|---|---|"]
    for n, x, e in scale:
        lines.append(f"| {n} | {x} | {e.closures} | {100 * e.median_abs:.1f} % | "
                     f"{100 * e.p90_abs:.1f} % | {100 * e.within_5pct:.0f} % | {100 * e.max_abs:.1f} % |")
    return lines


def _paper_md(s: ProtocolSummary) -> list[str]:
    lines = ["", "## The paper's published figures beside ours", ""]
    for k, v in PAPER.items():
        lines.append(f"- {k}: {v}")
    if s.query_all_over_dii is not None:
        lines.append("- measured query_all / dii bytes: " + ", ".join(
            f"n={n}: {v:.1f}x" for n, v in s.query_all_over_dii.items()))
    lines += ["", "Figures: fig1_bytes_per_query.png, fig7_relative_recall.png, fig8_subroutine_times.png, "
              "fig9_estimated_time.png, fig_memory_per_robot.png"]
    return lines


def report_text(s: ProtocolSummary) -> str:
    """report.md's text."""
    lines = (_head_md(s) + _backend_md(s) + _angles_md(s) + _scale_md(s) + tradeoff_md(s) + per_n_md(s)
             + accuracy_md(s) + _paper_md(s))
    return "\n".join(lines) + "\n"


def report_md(out: Path, s: ProtocolSummary) -> None:
    """report.md and report.html (the same tables, every figure inline) in ``out``."""
    from mrslam.io.html import protocol_html

    text = report_text(s)
    write_text_atomic(Path(out) / "report.md", text)
    write_text_atomic(Path(out) / "report.html", protocol_html(Path(out), text))
