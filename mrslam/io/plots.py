"""The run directory's static plots (matplotlib, imported when drawing): the trajectories before and after
alignment, in the world's unit, and the bytes per add-query. They take a :class:`mrslam.io.rundir.RunOutputs`."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from mrslam.io.atomic import write_bytes_atomic


def robot_colours(n: int) -> list:
    """n clearly distinct colours (robots 0/1, 2/3 ... no longer near-identical): tab10's for up to 10
    robots, else evenly spaced hues alternating in lightness, so neighbours differ at n = 20 and beyond."""
    import colorsys

    import matplotlib

    if n <= 10:
        return [matplotlib.colormaps["tab10"](i) for i in range(n)]
    return [(*colorsys.hls_to_rgb((i * 0.618034) % 1.0, 0.38 if i % 2 else 0.55, 0.85), 1.0) for i in range(n)]


def _savefig(fig, path: Path) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    write_bytes_atomic(path, buf.getvalue())


def gt_in_world(o) -> np.ndarray | None:
    """The ground truth of the aligned frames in the world frame: fitted to the aligned keyframes (Umeyama;
    with scale, Sim(3), when the world is in a monocular unit, as the ATE is), NaN between frames nobody aligned."""
    from backend.align import umeyama

    if o.gt_poses is None:
        return None
    F, P, K = [], [], []
    for t in o.tracks.values():
        F.append(t.frames[t.aligned])
        P.append(t.poses[t.aligned, :3, 3])
        K.append(t.keyframe[t.aligned] >= 0)
    if not F:
        return None
    F, P, K = np.concatenate(F), np.concatenate(P), np.concatenate(K)
    ok = F < len(o.gt_poses)
    fit = ok & K if (ok & K).sum() >= 3 else ok
    if fit.sum() < 3:
        return None
    R, t, s = umeyama(o.gt_poses[F[fit], :3, 3], P[fit], with_scale=not o.metric)
    f = np.unique(F[ok])
    W = o.gt_poses[f, :3, 3] @ (s * R).T + t
    gap = np.flatnonzero(np.diff(f) > 1) + 1
    return np.insert(W, gap, np.nan, axis=0)


def _pieces(t, sel: np.ndarray) -> np.ndarray:
    """The positions of the frames ``sel``, NaN where the segment changes (no line across a tracking loss)."""
    X = t.poses[sel, :3, 3]
    cut = np.flatnonzero(np.diff(t.segments[sel]) != 0) + 1
    return np.insert(X, cut, np.nan, axis=0)


def trajectory_plot(path: Path, o) -> None:
    """Left, each robot in its own odometry frame (before alignment); right, the alignment in the world's unit,
    the ground truth grey and dashed beneath it, accepted closures as black lines, segments that could not be
    aligned dotted and marked in their own frame; one distinct colour per robot; the headline as the title."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ids = sorted(set(o.tracks) | set(o.odometry))
    col = dict(zip(ids, robot_colours(max(max(ids, default=0) + 1, 1)), strict=False))
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(14, 7))
    for r in ids:
        X = o.odometry.get(r)
        if X is not None and len(X):
            ax0.plot(X[:, 0], X[:, 2], "-", color=col[r], lw=1.0, label=f"robot {r}")
            ax0.plot(X[0, 0], X[0, 2], "o", color=col[r], ms=4)
    mono = set(o.report.get("monocular_robots") or [])
    ax0.set_title("before: each robot in its own odometry frame")
    G = gt_in_world(o)
    if G is not None:
        ax1.plot(G[:, 0], G[:, 2], "--", color="0.6", lw=1.0, label="ground truth" + ("" if o.metric else
                                                                                     " (Sim(3)-fitted)"), zorder=1)
    for pa, pb in o.closure_lines:
        ax1.plot([pa[0], pb[0]], [pa[2], pb[2]], "k-", lw=0.7, alpha=0.6, zorder=3)
    for r, t in sorted(o.tracks.items()):
        if t.aligned.any():
            X = _pieces(t, t.aligned)
            ax1.plot(X[:, 0], X[:, 2], "-", color=col[r], lw=1.4, zorder=2, label=f"robot {r}")
        for s in np.unique(t.segments[~t.aligned]):
            X = _pieces(t, ~t.aligned & (t.segments == s))
            ax1.plot(X[:, 0], X[:, 2], ":", color=col[r], lw=1.0, zorder=2,
                     label=f"robot {r} segment {s} NOT ALIGNED (own frame)")
            ax1.plot(X[-1, 0], X[-1, 2], "x", color=col[r], ms=8, mew=2)
    n_acc = len(o.closure_lines)
    ax1.set_title(f"after: {o.report.get('headline', '')}, {n_acc} accepted closures", fontsize=9)
    ax0.set_xlabel("x [m]" if not mono else "x [each robot's own unit]")
    ax0.set_ylabel("z [m]" if not mono else "z [each robot's own unit]")
    ax1.set_xlabel(f"x [{o.unit}]")
    ax1.set_ylabel(f"z [{o.unit}]")
    for ax in (ax0, ax1):
        ax.set_aspect("equal", adjustable="datalim")
        if ax.lines:
            ax.legend(fontsize=7 if len(ids) <= 10 else 6, loc="best", ncol=1 if len(ids) <= 10 else 2)
    _savefig(fig, path)
    plt.close(fig)


def bytes_plot(path: Path, per_scheme: dict[str, dict], robots: int) -> None:
    """Bytes per add-query by message type, one stacked bar per scheme."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    names = list(per_scheme)
    types = [t for t in next(iter(per_scheme.values())) if t != "total"]
    bottom = np.zeros(len(names))
    for t in types:
        v = np.array([per_scheme[s].get(t, 0.0) / 1e3 for s in names])
        ax.bar(names, v, bottom=bottom, label=t)
        bottom += v
    ax.set_ylabel("kB per add-query")
    ax.set_title(f"data per query ({robots} robots)")
    ax.legend(fontsize=7)
    _savefig(fig, path)
    plt.close(fig)
