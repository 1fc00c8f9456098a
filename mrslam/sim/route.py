"""Generated routes through a street grid, with revisits, as KITTI camera poses.

The vehicle drives a random walk over the nodes of a square street grid (no
U-turns), turning on circular arcs at intersections, at constant speed and
10 Hz. Poses are T_world_cam0 in the KITTI convention (x right, y down, z
forward; world = the first camera frame), the camera at a constant height
above flat ground. Deterministic from the seed.
"""

from __future__ import annotations

import numpy as np

from mrslam.errors import SplitError
from mrslam.io.trajectory import Trajectory


def grid_route(
    blocks: int = 3,
    block_m: float = 60.0,
    legs: int = 24,
    speed_mps: float = 8.0,
    rate_hz: float = 10.0,
    turn_radius_m: float = 8.0,
    seed: int = 0,
) -> Trajectory:
    """A route of ``legs`` street segments on a (blocks+1)^2 node grid."""
    if blocks < 1 or legs < 1 or block_m <= 2 * turn_radius_m or speed_mps <= 0 or rate_hz <= 0:
        raise SplitError("grid route: need blocks >= 1, legs >= 1, block_m > 2 * turn radius, positive speed and rate")
    pts = _walk(blocks, legs, np.random.default_rng(seed)) * block_m  # (x, z) in the ground plane
    return _poses_along(_rounded(pts, block_m, turn_radius_m), speed_mps, rate_hz)


def _walk(blocks: int, legs: int, rng: np.random.Generator) -> np.ndarray:
    """The grid nodes of a random walk of ``legs`` steps (straight, left or right, never a U-turn)."""
    dirs = np.array([(1, 0), (0, 1), (-1, 0), (0, -1)])
    node = np.array([0, 0])
    heading = 1  # +z (forward of the first camera)
    nodes = [node.copy()]
    for _ in range(legs):
        options = []
        for turn in (0, 1, -1):  # straight, left, right (no U-turn)
            h = (heading + turn) % 4
            nxt = node + dirs[h]
            if 0 <= nxt[0] <= blocks and 0 <= nxt[1] <= blocks:
                options.append(h)
        heading = int(rng.choice(options))
        node = node + dirs[heading]
        nodes.append(node.copy())
    return np.asarray(nodes, dtype=np.float64)


def _rounded(pts: np.ndarray, block_m: float, turn_radius_m: float) -> np.ndarray:
    """A dense polyline through ``pts`` with rounded corners (quarter arcs of radius R at turns)."""
    step, R = 0.05, turn_radius_m
    path: list[np.ndarray] = [pts[0]]
    cur = pts[0]
    for k in range(1, len(pts)):
        b = pts[k]
        d_in = (b - pts[k - 1]) / block_m
        d_out = (pts[k + 1] - b) / block_m if k + 1 < len(pts) else d_in
        turning = not np.allclose(d_out, d_in)
        end = b - d_in * R if turning else b
        n = max(2, int(np.linalg.norm(end - cur) / step))
        path.extend(cur + (end - cur) * t for t in np.linspace(0, 1, n)[1:])
        cur = end
        if turning:
            centre = b - d_in * R + d_out * R
            v0, v1 = cur - centre, (b + d_out * R) - centre
            a0 = np.arctan2(v0[1], v0[0])
            da = (np.arctan2(v1[1], v1[0]) - a0 + np.pi) % (2 * np.pi) - np.pi
            m = max(4, int(abs(da) * R / step))
            path.extend(centre + R * np.array([np.cos(a0 + da * t), np.sin(a0 + da * t)])
                        for t in np.linspace(0, 1, m)[1:])
            cur = b + d_out * R
    return np.asarray(path)


def _poses_along(P: np.ndarray, speed_mps: float, rate_hz: float) -> Trajectory:
    """Camera poses along the polyline at ``speed_mps``, ``rate_hz`` frames a second, in the first one's frame."""
    seg = np.linalg.norm(np.diff(P, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    keep = np.concatenate([[True], seg > 1e-9])
    P, s = P[keep], s[keep]
    ds = speed_mps / rate_hz
    si = np.arange(0.0, s[-1], ds)
    x = np.interp(si, s, P[:, 0])
    z = np.interp(si, s, P[:, 1])
    # heading from a central difference, smoothed
    xa = np.interp(np.clip(si + ds, 0, s[-1]), s, P[:, 0]) - np.interp(np.clip(si - ds, 0, s[-1]), s, P[:, 0])
    za = np.interp(np.clip(si + ds, 0, s[-1]), s, P[:, 1]) - np.interp(np.clip(si - ds, 0, s[-1]), s, P[:, 1])
    yaw = np.arctan2(xa, za)  # forward = (sin yaw, 0, cos yaw)
    poses = np.tile(np.eye(4), (len(si), 1, 1))
    c, sn = np.cos(yaw), np.sin(yaw)
    poses[:, 0, 0], poses[:, 0, 2], poses[:, 2, 0], poses[:, 2, 2] = c, sn, -sn, c
    poses[:, 0, 3], poses[:, 2, 3] = x, z
    poses = np.linalg.inv(poses[0]) @ poses  # world = first camera frame
    return Trajectory(poses, np.arange(len(si)) / rate_hz)
