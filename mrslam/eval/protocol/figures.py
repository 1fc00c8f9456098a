"""The protocol's figures (PNG, matplotlib's Agg): the paper's Fig. 1, 7, 8, 9 and the DII memory per robot,
drawn from a :class:`~mrslam.eval.protocol.records.ProtocolSummary`."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mrslam.eval.protocol.records import ProtocolSummary
from mrslam.eval.protocol.summary import BANDWIDTH_MB_S, estimated_time_ms
from mrslam.eval.protocol.variants import SCHEMES
from mrslam.io.atomic import write_bytes_atomic
from place_recognition.schemes import scheme_of


def _finish(fig, ax, ylabel: str, title: str, path: Path) -> None:
    """A figure's common end: axes labelled against n, legend, written as PNG, closed."""
    import matplotlib.pyplot as plt

    ax.set_xlabel("robots n")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend(fontsize=7)
    _png(fig, path)
    plt.close(fig)


def _png(fig, path: Path) -> None:
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    write_bytes_atomic(path, buf.getvalue())


def _fig1_bytes(plt, out: Path, s: ProtocolSummary) -> None:
    sch = s.schemes
    fig, ax = plt.subplots(figsize=(6, 4))
    for name in [x for x in SCHEMES if x in sch] + [x for x in sch if x not in SCHEMES]:
        ns = list(sch[name])
        ax.plot(ns, [sch[name][n].bytes_per_query for n in ns], "o-" if name in SCHEMES else "x--", label=name)
    ax.set_yscale("log")
    _finish(fig, ax, "bytes per add-query", f"Fig. 1: data per query, KITTI {s.sequence} (synthetic)",
            out / "fig1_bytes_per_query.png")


def _fig7_recall(plt, out: Path, s: ProtocolSummary) -> None:
    fig, ax = plt.subplots(figsize=(6, 4))
    for name, rows in s.schemes.items():
        if name in SCHEMES and (scheme_of(name).central or not scheme_of(name).bytes_follow_verification):
            continue  # (the reference itself, and a scheme replayed without verifying: no recall)
        ns = [n for n, v in rows.items() if v.relative_recall_mean is not None]
        if not ns:
            continue
        m = [rows[n].relative_recall_mean for n in ns]
        lo = [rows[n].relative_recall_min for n in ns]
        hi = [rows[n].relative_recall_max for n in ns]
        # (clipped: a mean over equal values may round a hair past them)
        ax.errorbar(ns, m, yerr=np.clip([np.subtract(m, lo), np.subtract(hi, m)], 0, None), capsize=3, marker="o",
                    label=name)
    ax.set_ylim(0, 1.05)
    _finish(fig, ax, "relative recall vs centralized", "Fig. 7: relative recall (mean, min, max over trials)",
            out / "fig7_relative_recall.png")


def _fig8_times(plt, out: Path, s: ProtocolSummary) -> None:
    fig, ax = plt.subplots(figsize=(6, 4))
    if "dii" in s.schemes:
        rows = s.schemes["dii"]
        for k, lab in (("t_ld_ms", "t_ld: DII lookup, summed over shards"), ("t_rcs_ms", "t_rcs: candidate selection"),
                       ("t_rgv_ms", "t_rgv: geometric verification")):
            tn = [n for n in rows if getattr(rows[n], k) is not None]  # (t_ld, t_rcs: timed trials only)
            ax.plot(tn, [getattr(rows[n], k) for n in tn], "o-", label=lab)
    _finish(fig, ax, "ms per add-query (dii)", "Fig. 8: subroutine times", out / "fig8_subroutine_times.png")


def _fig9_estimated(plt, out: Path, s: ProtocolSummary) -> None:
    fig, ax = plt.subplots(figsize=(6, 4))
    for name, rows in s.schemes.items():
        ns = [n for n in rows if estimated_time_ms(name, rows[n], n) is not None]
        if ns:
            ax.plot(ns, [estimated_time_ms(name, rows[n], n) for n in ns], "o-" if name in SCHEMES else "x--",
                    label=name)
    _finish(fig, ax, "ms per add-query",
            f"Fig. 9: estimated execution time per add-query (link {BANDWIDTH_MB_S:g} MB/s)",
            out / "fig9_estimated_time.png")


def _fig_memory(plt, out: Path, s: ProtocolSummary) -> None:
    fig, ax = plt.subplots(figsize=(6, 4))
    for name in ("dii", "query_all"):
        if name in s.schemes:
            rows = s.schemes[name]
            ax.plot(list(rows), [rows[n].memory_per_robot_mb for n in rows], "o-", label=name)
    _finish(fig, ax, "index memory per robot (MB)", "DII memory per robot", out / "fig_memory_per_robot.png")


def figures(out: Path, s: ProtocolSummary) -> None:
    """Every figure of the report, written into ``out``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    for fig in (_fig1_bytes, _fig7_recall, _fig8_times, _fig9_estimated, _fig_memory):
        fig(plt, Path(out), s)
