"""A fixed, textured city built around a trajectory.

Buildings (boxes with facade textures) line both sides of the path, parked
cars, poles and trees stand at the kerb, and textured ground covers
everything near the path. Placement walks along the WHOLE trajectory once,
keeping every object clear of every part of the path (so streets driven at
other times stay free) and away from objects already placed: a revisit, in
either direction, sees the same surfaces. Deterministic from the seed and the
trajectory.

Coordinates are the trajectory's world frame, KITTI convention: y points
down, the camera rides ``camera_height`` above the ground.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mrslam.sim.textures import FACADE_M, GROUND_M

N_GROUND, N_CLUTTER, N_FACADES = 4, 32, 192
SUN = np.array([0.5, -0.75, 0.43]) / np.linalg.norm([0.5, -0.75, 0.43])  # towards the sun (y down)


@dataclass
class WorldParams:
    camera_height: float = 1.65
    road_clearance: float = 5.5  # no building closer than this to any path point
    kerb_clearance: float = 2.6  # no clutter closer than this
    setback: tuple[float, float] = (6.5, 10.0)  # facade distance from the path
    width: tuple[float, float] = (8.0, 22.0)
    depth: tuple[float, float] = (8.0, 16.0)
    height: tuple[float, float] = (8.0, 30.0)
    gap: tuple[float, float] = (0.5, 5.0)
    ground_radius: float = 45.0
    ground_cell: float = 8.0


@dataclass
class World:
    vertices: np.ndarray  # (V, 7) float32: x y z u v layer shade
    indices: np.ndarray  # (T*3,) uint32
    n_buildings: int
    n_clutter: int

    @property
    def n_triangles(self) -> int:
        return len(self.indices) // 3


class _Builder:
    def __init__(self):
        self.v: list[np.ndarray] = []
        self.i: list[np.ndarray] = []
        self.n = 0

    def quad(self, corners: np.ndarray, uv: np.ndarray, layer: int, shade: float) -> None:
        """corners (4, 3) in order bottom-left, bottom-right, top-right, top-left (seen from outside)."""
        attrs = np.c_[corners, uv, np.full(4, layer), np.full(4, shade)].astype(np.float32)
        self.v.append(attrs)
        b = self.n
        self.i.append(np.array([b, b + 1, b + 2, b, b + 2, b + 3], np.uint32))
        self.n += 4

    def box(self, center_xz: np.ndarray, ground_y: float, fwd: np.ndarray, width: float, depth: float,
            height: float, layers: list[int], rng: np.random.Generator, tex_m: float = FACADE_M) -> None:
        """A box standing on the ground; ``fwd`` (x, z unit) is the direction of its width."""
        right = np.array([fwd[1], -fwd[0]])  # perpendicular in the ground plane
        hw, hd = width / 2, depth / 2
        c2 = [center_xz + fwd * -hw + right * -hd, center_xz + fwd * hw + right * -hd,
              center_xz + fwd * hw + right * hd, center_xz + fwd * -hw + right * hd]
        for k in range(4):
            a, b = c2[k], c2[(k + 1) % 4]
            edge = b - a
            L = float(np.linalg.norm(edge))
            # outward normal of this face in the ground plane
            n2 = np.array([edge[1], -edge[0]]) / max(L, 1e-9)
            if np.dot(n2, (a + b) / 2 - center_xz) < 0:
                a, b = b, a
                n2 = -n2
            normal = np.array([n2[0], 0.0, n2[1]])
            shade = 0.55 + 0.45 * max(0.0, float(normal @ SUN)) + 0.1 * rng.uniform(-1, 1)
            P = np.array([[a[0], ground_y, a[1]], [b[0], ground_y, b[1]], [b[0], ground_y - height, b[1]],
                          [a[0], ground_y - height, a[1]]])
            # every face its own texel scale (log-uniform 0.75..1.33) and a random mirror: a texture reused on
            # two faces is then not the same planar pattern at the same scale, which stereo verification would
            # accept as a (wrong) closure; the bank is finite, the city is not
            tm = tex_m * float(np.exp(rng.uniform(np.log(0.75), np.log(1.0 / 0.75))))
            u0, v0 = rng.uniform(0, 1), rng.uniform(0, 0.2)
            du = L / tm if rng.random() < 0.5 else -L / tm
            uv = np.array([[u0, 1 + v0], [u0 + du, 1 + v0], [u0 + du, 1 + v0 - height / tm],
                           [u0, 1 + v0 - height / tm]])
            self.quad(P, uv, layers[k % len(layers)], shade)

    def build(self, nb: int, nc: int) -> World:
        return World(np.concatenate(self.v) if self.v else np.zeros((0, 7), np.float32),
                     np.concatenate(self.i) if self.i else np.zeros(0, np.uint32), nb, nc)


def _resample(poses: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Path points every ``step`` m in the ground plane: positions (x, z), unit tangents, camera y."""
    xz = poses[:, [0, 2], 3]
    y = poses[:, 1, 3]
    seg = np.linalg.norm(np.diff(xz, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] < step:
        fwd = poses[0][[0, 2], 2]
        return xz[:1], (fwd / np.linalg.norm(fwd))[None], y[:1]
    si = np.arange(0.0, s[-1], step)
    P = np.c_[np.interp(si, s, xz[:, 0]), np.interp(si, s, xz[:, 1])]
    Y = np.interp(si, s, y)
    T = np.gradient(P, axis=0)
    T /= np.maximum(np.linalg.norm(T, axis=1, keepdims=True), 1e-9)
    return P, T, Y


def build_world(poses: np.ndarray, seed: int = 0, params: WorldParams | None = None) -> World:
    """The city around a trajectory of KITTI camera poses (N, 4, 4): buildings along both sides of the street,
    a far row of tall blocks, clutter at the kerb, the ground (each step draws from generators seeded by the
    place, and the ground from the clutter's last one: the city of a seed stays the same)."""
    from scipy.spatial import cKDTree  # (here: simulate's workers get the world built and never import scipy)

    p = params or WorldParams()
    path, tang, cam_y = _resample(np.asarray(poses, np.float64), 1.0)
    tree = cKDTree(path)
    street = _Street(path, tang, cam_y + p.camera_height, tree, seed, p)
    B = _Builder()
    nb = _street_buildings(B, street) + _far_row(B, street)
    nc, rng = _kerb_clutter(B, street)
    _ground(B, street, rng)
    return B.build(nb, nc)


class _Street:
    """The path, its tangents and ground heights, and the lots taken so far (no two boxes overlap, none on the
    road)."""

    def __init__(self, path, tang, ground_y, tree, seed: int, p: WorldParams):
        self.path, self.tang, self.ground_y, self.tree, self.seed, self.p = path, tang, ground_y, tree, seed, p
        self.occ: set[tuple[int, int]] = set()

    def clear(self, center: np.ndarray, fwd: np.ndarray, w: float, d: float, clearance: float) -> bool:
        right = np.array([fwd[1], -fwd[0]])
        us = np.linspace(-w / 2, w / 2, max(2, int(w) + 1))
        vs = np.linspace(-d / 2, d / 2, max(2, int(d) + 1))
        pts = center + us[:, None, None] * fwd + vs[None, :, None] * right
        pts = pts.reshape(-1, 2)
        if np.any(self.tree.query(pts, distance_upper_bound=clearance)[0] < clearance):
            return False
        cells = {(int(np.floor(q[0])), int(np.floor(q[1]))) for q in pts}
        if cells & self.occ:
            return False
        self.occ.update(cells)
        return True


def _street_buildings(B: _Builder, st: _Street) -> int:
    """Buildings along both sides; returns how many."""
    p, path, tang, ground_y, seed = st.p, st.path, st.tang, st.ground_y, st.seed
    total = len(path)
    nb = 0
    for side in (1, -1):
        s = 0.0
        k = 0
        while s < total - 1:
            i = int(s)
            rng = np.random.default_rng([seed, 1 if side > 0 else 2, i, k])
            k += 1
            P, t = path[i], tang[i]
            nrm = side * np.array([-t[1], t[0]])
            w, d = rng.uniform(*p.width), rng.uniform(*p.depth)
            h, sb = rng.uniform(*p.height), rng.uniform(*p.setback)
            placed = False
            # the street front first; where it is taken (junctions, open squares), a building set further
            # back, so that open areas still have facades in view
            for sb_try, w_try in ((sb, w), (rng.uniform(13.0, 22.0), w * 0.7), (rng.uniform(24.0, 40.0), w * 1.5)):
                center = P + nrm * (sb_try + d / 2) + t * (w_try / 2)
                if st.clear(center, t, w_try, d, p.road_clearance):
                    front = N_GROUND + N_CLUTTER + int(rng.integers(N_FACADES))
                    sides = [N_GROUND + N_CLUTTER + int(rng.integers(N_FACADES)) for _ in range(3)]
                    B.box(center, float(ground_y[i]), t, w_try, d, h * (1.0 if sb_try == sb else 1.3),
                          [front, *sides], rng)
                    nb += 1
                    s += w_try + rng.uniform(*p.gap)
                    placed = True
                    break
            if not placed:
                s += 2.0
    return nb


def _far_row(B: _Builder, st: _Street) -> int:
    """A far row: tall blocks 30-55 m from the path where nothing stands yet, so that open squares and
    junctions still have a skyline (and the upper image rows keypoints); returns how many."""
    p, path, tang, ground_y, seed = st.p, st.path, st.tang, st.ground_y, st.seed
    nb = 0
    for side in (1, -1):
        for i in range(0, len(path) - 1, 12):
            rng = np.random.default_rng([seed, 5 if side > 0 else 6, i])
            P, t = path[i], tang[i]
            nrm = side * np.array([-t[1], t[0]])
            w, d, h = rng.uniform(15.0, 35.0), rng.uniform(12.0, 20.0), rng.uniform(15.0, 40.0)
            center = P + nrm * (rng.uniform(30.0, 55.0) + d / 2) + t * (w / 2)
            if st.clear(center, t, w, d, p.road_clearance):
                layers = [N_GROUND + N_CLUTTER + int(rng.integers(N_FACADES)) for _ in range(4)]
                B.box(center, float(ground_y[i]), t, w, d, h, layers, rng)
                nb += 1
    return nb


def _kerb_clutter(B: _Builder, st: _Street):
    """Clutter at the kerb: parked cars, poles, trees; returns how many, and the last generator drawn from
    (the ground's)."""
    p, path, tang, ground_y, seed = st.p, st.path, st.tang, st.ground_y, st.seed
    total = len(path)
    nc = 0
    rng = None
    for side in (1, -1):
        s = 0.0
        k = 0
        while s < total - 1:
            i = int(s)
            rng = np.random.default_rng([seed, 3 if side > 0 else 4, i, k])
            k += 1
            P, t = path[i], tang[i]
            nrm = side * np.array([-t[1], t[0]])
            kind = rng.choice(["car", "car", "pole", "tree", "none"])
            if kind == "car":
                w, d, h, off = rng.uniform(3.8, 4.8), rng.uniform(1.6, 1.9), rng.uniform(1.3, 1.8), 4.0
            elif kind == "pole":
                w, d, h, off = 0.25, 0.25, rng.uniform(3, 6), 5.2
            elif kind == "tree":
                w, d, h, off = 0.5, 0.5, rng.uniform(2.5, 4), 5.6
            else:
                s += rng.uniform(3, 10)
                continue
            center = P + nrm * (off + d / 2) + t * (w / 2)
            if st.clear(center, t, w, d, p.kerb_clearance):
                layer = N_GROUND + int(rng.integers(N_CLUTTER))
                B.box(center, float(ground_y[i]), t, w, d, h, [layer], rng, tex_m=4.0)
                if kind == "tree":  # a crown
                    B.box(center, float(ground_y[i]) - h, t, 3.0, 3.0, 2.5, [layer], rng, tex_m=3.0)
                nc += 1
            s += w + rng.uniform(1.0, 12.0)
    return nc, rng


def _ground(B: _Builder, st: _Street, rng: np.random.Generator) -> None:
    """The ground: a grid of cells near the path, heights from the nearest path point."""
    p, path, ground_y, tree = st.p, st.path, st.ground_y, st.tree
    c = p.ground_cell
    lo, hi = path.min(0) - p.ground_radius, path.max(0) + p.ground_radius
    gx = np.arange(np.floor(lo[0] / c) * c, hi[0] + c, c)
    gz = np.arange(np.floor(lo[1] / c) * c, hi[1] + c, c)
    X, Z = np.meshgrid(gx, gz, indexing="ij")
    dist, near = tree.query(np.c_[X.ravel(), Z.ravel()])
    Yv = ground_y[near].reshape(X.shape)
    keep = (dist.reshape(X.shape) < p.ground_radius + c)
    for a in range(len(gx) - 1):
        for b in range(len(gz) - 1):
            if not (keep[a, b] or keep[a + 1, b] or keep[a, b + 1] or keep[a + 1, b + 1]):
                continue
            P = np.array([[X[a, b], Yv[a, b], Z[a, b]], [X[a + 1, b], Yv[a + 1, b], Z[a + 1, b]],
                          [X[a + 1, b + 1], Yv[a + 1, b + 1], Z[a + 1, b + 1]],
                          [X[a, b + 1], Yv[a, b + 1], Z[a, b + 1]]])
            # each cell a random window of one of the ground textures, rotated and mirrored at random: a
            # ground tiled with one periodic texture would look the same every GROUND_M metres everywhere
            q = (P[:, [0, 2]] - P[0, [0, 2]]) / GROUND_M
            rot = int(rng.integers(4))
            q = q @ np.linalg.matrix_power(np.array([[0.0, -1.0], [1.0, 0.0]]), rot).T
            if rng.random() < 0.5:
                q[:, 0] = -q[:, 0]
            B.quad(P, q + rng.uniform(0, 1, 2), int(rng.integers(N_GROUND)), 1.0)
