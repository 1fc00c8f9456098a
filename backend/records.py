"""The pose graph's records (a closure, its report, the optimisation's result) and the checks and small
SE(3) / Sim(3) helpers :mod:`backend.graph` builds on."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from backend.errors import BackendError


@dataclass
class Closure:
    robot_a: int
    kf_a: int
    robot_b: int
    kf_b: int
    T_ab: np.ndarray  # 4x4; for Sim(3) the top-left block is s R
    information: np.ndarray | None = None  # 6x6 (Pose3) or 7x7 (Sim(3)); None = configured sigmas
    id: int = -1
    inliers: int = 0

    @property
    def inter(self) -> bool:
        return self.robot_a != self.robot_b


@dataclass
class ClosureReport:
    id: int
    robot_a: int
    kf_a: int
    robot_b: int
    kf_b: int
    status: str  # accepted | rejected
    reason: str = ""
    weight: float = 1.0
    residual_t: float = float("nan")  # metres, after optimisation
    residual_r_deg: float = float("nan")
    chi2: float = float("nan")  # its whitened squared residual at the solution (its own information)


@dataclass
class GraphResult:
    poses: dict[int, tuple[np.ndarray, np.ndarray]]  # robot -> (frames, (N,4,4) T_world_cam)
    T_world_odom: dict[tuple[int, int], np.ndarray]  # (robot, segment) -> 4x4
    components: list[list[tuple[int, int]]]  # chains per component; components[0] is the world (the most keyframes)
    closures: list[ClosureReport]
    iterations: int
    initial_error: float
    final_error: float
    time_s: float
    scales: dict[int, np.ndarray] = field(default_factory=dict)  # Sim(3): robot -> per-keyframe scale
    world_scale: str = "metric"  # what one unit of the world frame is (set by the caller of a Sim(3) graph)

    def aligned(self, robot: int) -> bool:
        """Whether all of the robot's chains are in the root component (the world frame)."""
        root = set(self.components[0]) if self.components else set()
        chains = [c for c in self.T_world_odom if c[0] == robot]
        return bool(chains) and all(c in root for c in chains)

    def summary(self) -> dict:
        acc = [c for c in self.closures if c.status == "accepted"]
        return {
            "closures": len(self.closures), "accepted": len(acc), "rejected": len(self.closures) - len(acc),
            "rejected_by": dict(sorted({r: sum(1 for c in self.closures if c.reason == r)
                                        for r in {c.reason for c in self.closures if c.status != "accepted"}}.items())),
            "components": [[list(c) for c in comp] for comp in self.components],
            "iterations": self.iterations, "initial_error": self.initial_error, "final_error": self.final_error,
            "time_s": self.time_s, "world_scale": self.world_scale,
        }


def _check_pose(T: np.ndarray, what: str, sim: bool = False) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise BackendError(f"{what}: expected a 4x4 matrix, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise BackendError(f"{what}: NaN or infinite value in the measurement")
    A = T[:3, :3]
    s = float(np.cbrt(np.linalg.det(A))) if sim else 1.0
    if sim and s <= 0:
        raise BackendError(f"{what}: non-positive scale")
    R = A / s
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-6 or np.linalg.det(R) <= 0:
        raise BackendError(f"{what}: rotation part is not a rotation")
    return T


def _check_info(info: np.ndarray, dim: int, what: str) -> np.ndarray:
    info = np.asarray(info, dtype=np.float64)
    if info.shape != (dim, dim):
        raise BackendError(f"{what}: information matrix must be {dim}x{dim}, got {info.shape}")
    if not np.all(np.isfinite(info)):
        raise BackendError(f"{what}: NaN or infinite value in the information matrix")
    if np.abs(info - info.T).max() > 1e-9 * max(1.0, np.abs(info).max()):
        raise BackendError(f"{what}: information matrix is not symmetric")
    try:
        np.linalg.cholesky(info)
    except np.linalg.LinAlgError:
        raise BackendError(f"{what}: information matrix is not positive definite") from None
    return info


def _rot_angle(R: np.ndarray) -> float:
    return math.acos(max(-1.0, min(1.0, (np.trace(R) - 1) / 2)))


def _inv(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    A = T[:3, :3]
    s2 = (np.linalg.det(A)) ** (2 / 3)
    out[:3, :3] = A.T / s2
    out[:3, 3] = -out[:3, :3] @ T[:3, 3]
    return out


def max_clique(adj: dict[int, set[int]]) -> set[int]:
    """Largest clique (Bron-Kerbosch with pivoting; exact for the sizes PCM meets)."""
    best: set[int] = set()

    def expand(R: set[int], P: set[int], X: set[int]) -> None:
        nonlocal best
        if len(R) + len(P) <= len(best):
            return
        if not P and not X:
            best = set(R)
            return
        pivot = max(P | X, key=lambda u: len(adj[u] & P))
        for v in list(P - adj[pivot]):
            expand(R | {v}, P & adj[v], X & adj[v])
            P = P - {v}
            X = X | {v}

    expand(set(), set(adj), set())
    return best
