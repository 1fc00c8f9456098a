"""Synthetic multi-robot pose-graph problems from a ground-truth trajectory.

Cut a trajectory into robots, give each noisy odometry in its own frame,
make closures from the ground-truth revisits (with noise) and random outlier
closures: the problem behind the back end's tests and benchmark.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from backend.graph import Closure, PoseGraph
from mrslam.splits import find_revisits, split_sequence


def noisy_odometry(gt: np.ndarray, rng, frac_t=0.01, sig_r_deg=0.1) -> np.ndarray:
    """Compose ground-truth steps with noise of RMS magnitude frac_t x step length and sig_r_deg per frame."""
    out = [gt[0].copy()]
    for i in range(1, len(gt)):
        D = np.linalg.inv(gt[i - 1]) @ gt[i]
        step = np.linalg.norm(D[:3, 3])
        N = np.eye(4)
        N[:3, :3] = Rotation.from_rotvec(np.radians(sig_r_deg) * rng.normal(size=3) / np.sqrt(3)).as_matrix()
        N[:3, 3] = frac_t * step * rng.normal(size=3) / np.sqrt(3)
        out.append(out[-1] @ D @ N)
    return np.asarray(out)


def make_problem(poses: np.ndarray, robots: int, seed: int, outlier_frac: float):
    """(chains, closures, outliers): chains [(part, gt poses, odometry from the origin)], Closure lists."""
    rng = np.random.default_rng(seed)
    parts = split_sequence(len(poses), robots)
    chains = []
    for p in parts:
        gt = poses[p.start:p.stop]
        odo = noisy_odometry(gt, rng)
        odo = np.linalg.inv(odo[0]) @ odo  # each robot starts at its own origin
        chains.append((p, gt, odo))
    pairs = find_revisits(poses, 3.0, 30.0, 100)
    # one closure per revisiting frame j: its nearest earlier frame
    best = {}
    for i, j in pairs:
        d = np.linalg.norm(poses[i, :3, 3] - poses[j, :3, 3])
        if j not in best or d < best[j][1]:
            best[j] = (i, d)
    part_of = np.zeros(len(poses), int)
    for p in parts:
        part_of[p.start:p.stop] = p.index
    closures = []
    for j, (i, _d) in sorted(best.items()):
        T = np.linalg.inv(poses[i]) @ poses[j]
        N = np.eye(4)
        N[:3, :3] = Rotation.from_rotvec(np.radians(0.5) * rng.normal(size=3) / np.sqrt(3)).as_matrix()
        N[:3, 3] = 0.05 * rng.normal(size=3) / np.sqrt(3)
        closures.append(Closure(int(part_of[i]), int(i), int(part_of[j]), int(j), T @ N))
    n_out = int(round(outlier_frac * len(closures)))
    outliers = []
    while len(outliers) < n_out:
        a, b = rng.integers(0, len(poses), 2)
        if part_of[a] == part_of[b]:
            continue
        T = np.eye(4)
        T[:3, :3] = Rotation.random(random_state=int(rng.integers(1 << 31))).as_matrix()
        T[:3, 3] = rng.uniform(-20, 20, 3)
        outliers.append(Closure(int(part_of[a]), int(a), int(part_of[b]), int(b), T))
    return chains, closures, outliers


def build(chains, closures, **kw) -> PoseGraph:
    """A PoseGraph over the chains of :func:`make_problem` with the given closures (ids renumbered)."""
    g = PoseGraph(odom_sigma_t=0.02, odom_sigma_r_deg=0.1, closure_sigma_t=0.05, closure_sigma_r_deg=0.5, **kw)
    for r, (p, _gt, odo) in enumerate(chains):
        g.add_chain(r, np.arange(p.start, p.stop), odo)
    for k, c in enumerate(closures):
        c.id = k
        g.add_closure(c)
    return g
