"""Multi-robot g2o files (VERTEX_SE3:QUAT / EDGE_SE3:QUAT) with gtsam.Symbol keys.

Vertex ids are full gtsam Symbol keys (character = robot, index = keyframe),
so two robots' keyframes never collide. ``gtsam.writeG2o`` writes a Symbol as
its bare index, so this module writes the file itself. An edge between
consecutive keyframes of one robot is odometry; every other edge is a closure.
g2o stores information in (translation, rotation) order, GTSAM in (rotation,
translation): the reader and writer permute it.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from backend.errors import BackendError
from backend.graph import Closure, PoseGraph
from backend.keys import key, split_key

_PERM = [3, 4, 5, 0, 1, 2]  # g2o (t, r) <-> gtsam (r, t)


def _pose(vals: list[float]) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = vals[0:3]
    q = np.asarray(vals[3:7])
    n = np.linalg.norm(q)
    if not math.isfinite(n) or abs(n - 1) > 1e-3:
        raise ValueError(f"quaternion norm {n:.4g} is not 1")
    T[:3, :3] = Rotation.from_quat(q / n).as_matrix()
    return T


def _info_from_upper(vals: list[float]) -> np.ndarray:
    M = np.zeros((6, 6))
    M[np.triu_indices(6)] = vals
    M = M + M.T - np.diag(np.diag(M))
    return M[np.ix_(_PERM, _PERM)]


def read_g2o(path: str | Path) -> tuple[dict, list[tuple[int, int, np.ndarray, np.ndarray]]]:
    """Vertices {key: T} and edges [(key1, key2, T_12, info_gtsam)]; errors name the line."""
    path = Path(path)
    if not path.is_file():
        raise BackendError(f"{path}: g2o file not found")
    vertices: dict[int, np.ndarray] = {}
    edges = []
    for lineno, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
        parts = line.split()
        if not parts or parts[0].startswith("#"):
            continue
        tag = parts[0]
        try:
            if tag == "VERTEX_SE3:QUAT":
                if len(parts) != 9:
                    raise ValueError(f"expected 9 fields, got {len(parts)}")
                k = int(parts[1])
                vals = [float(v) for v in parts[2:]]
                if not all(map(math.isfinite, vals)):
                    raise ValueError("NaN or infinite value")
                split_key(k)
                vertices[k] = _pose(vals)
            elif tag == "EDGE_SE3:QUAT":
                if len(parts) != 31:
                    raise ValueError(f"expected 31 fields, got {len(parts)}")
                k1, k2 = int(parts[1]), int(parts[2])
                vals = [float(v) for v in parts[3:]]
                if not all(map(math.isfinite, vals)):
                    raise ValueError("NaN or infinite value")
                edges.append((k1, k2, _pose(vals[:7]), _info_from_upper(vals[7:])))
            elif tag in ("FIX", "VERTEX_SE3:QUAT_FIX"):
                continue
            else:
                raise ValueError(f"unsupported record {tag!r} (VERTEX_SE3:QUAT and EDGE_SE3:QUAT only)")
        except (ValueError, BackendError) as e:
            raise BackendError(f"{path}:{lineno}: {e}") from None
    for i, (k1, k2, _T, _I) in enumerate(edges):
        for k in (k1, k2):
            if k not in vertices:
                raise BackendError(f"{path}: edge {i} refers to unknown vertex {k}")
    if not vertices:
        raise BackendError(f"{path}: no vertices")
    return vertices, edges


def graph_from_g2o(path: str | Path, **graph_kw) -> tuple[PoseGraph, dict]:
    """Build a PoseGraph: chains from the vertices, odometry from consecutive edges, closures from the rest."""
    vertices, edges = read_g2o(path)
    by_robot: dict[int, list[tuple[int, np.ndarray]]] = {}
    for k, T in vertices.items():
        r, f = split_key(k)
        by_robot.setdefault(r, []).append((f, T))
    odo: dict[tuple[int, int, int], tuple[np.ndarray, np.ndarray, int]] = {}  # (robot, f_lo, f_hi) -> T, info
    for i, (k1, k2, T, info) in enumerate(edges):
        (r1, f1), (r2, f2) = split_key(k1), split_key(k2)
        if r1 == r2:
            Tlh = T if f1 < f2 else np.linalg.inv(T)
            odo.setdefault((r1, min(f1, f2), max(f1, f2)), (Tlh, info, i))
    g = PoseGraph(**graph_kw)
    used: set[int] = set()
    for r, items in sorted(by_robot.items()):
        items.sort(key=lambda x: x[0])
        frames = np.array([f for f, _ in items])
        poses = np.array([T for _, T in items])
        seg = np.zeros(len(frames), np.int64)
        info = np.tile(g._noise(None, g.odom_sigmas).information(), (max(len(frames) - 1, 0), 1, 1))
        for i in range(1, len(frames)):
            e = odo.get((r, int(frames[i - 1]), int(frames[i])))
            if e is None:  # no odometry edge: a new segment (its own chain) starts here
                seg[i] = seg[i - 1] + 1
                continue
            seg[i] = seg[i - 1]
            poses[i] = poses[i - 1] @ e[0]  # the edge is the measurement; vertices only seed segments
            info[i - 1] = e[1]
            used.add(e[2])
        g.add_chain(r, frames, poses, seg, info if len(frames) > 1 else None)
    n_odo = len(used)
    for i, (k1, k2, T, inf) in enumerate(edges):
        if i in used:
            continue
        (r1, f1), (r2, f2) = split_key(k1), split_key(k2)
        g.add_closure(Closure(r1, f1, r2, f2, T, inf, id=i))
    return g, {"vertices": len(vertices), "edges": len(edges), "odometry_edges": n_odo}


def _fmt_pose(T: np.ndarray) -> str:
    q = Rotation.from_matrix(T[:3, :3]).as_quat()
    return " ".join(f"{v:.9g}" for v in (*T[:3, 3], *q))


def _fmt_info(info: np.ndarray) -> str:
    M = info[np.ix_(_PERM, _PERM)]  # back to g2o's (t, r) order
    return " ".join(f"{v:.9g}" for v in M[np.triu_indices(6)])


def format_g2o(g: PoseGraph, poses: dict[int, tuple[np.ndarray, np.ndarray]] | None = None,
               closure_ids: set[int] | None = None) -> str:
    lines = []
    default_odo = g._noise(None, g.odom_sigmas).information()
    default_cl = g._noise(None, g.closure_sigmas).information()
    for r, ch in sorted(g.chains.items()):
        P = ch["poses"] if poses is None else poses[r][1]
        for f, T in zip(ch["frames"], P):
            lines.append(f"VERTEX_SE3:QUAT {key(r, int(f))} {_fmt_pose(T)}")
    for r, ch in sorted(g.chains.items()):
        fr, P, seg = ch["frames"], ch["poses"], ch["segments"]
        for i in range(1, len(fr)):
            if seg[i] == seg[i - 1]:
                info = default_odo if ch["information"] is None else ch["information"][i - 1]
                D = np.linalg.inv(P[i - 1]) @ P[i]
                lines.append(f"EDGE_SE3:QUAT {key(r, int(fr[i - 1]))} {key(r, int(fr[i]))} {_fmt_pose(D)} "
                             f"{_fmt_info(info)}")
    for c in g.closures:
        if closure_ids is not None and c.id not in closure_ids:
            continue
        info = default_cl if c.information is None else c.information
        lines.append(f"EDGE_SE3:QUAT {key(c.robot_a, c.kf_a)} {key(c.robot_b, c.kf_b)} "
                     f"{_fmt_pose(c.T_ab)} {_fmt_info(info)}")
    return "\n".join(lines) + "\n"


def write_g2o(path: str | Path, g: PoseGraph, poses: dict[int, tuple[np.ndarray, np.ndarray]] | None = None,
              closure_ids: set[int] | None = None) -> None:
    """Write the graph atomically (vertices from ``poses`` if given, else the chains' odometry)."""
    import os
    import tempfile

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = format_g2o(g, poses, closure_ids)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".g2o.tmp")
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
