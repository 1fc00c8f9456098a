"""GTSAM multi-robot pose graph: odometry chains, closure factors, robust
optimization, robot-frame alignment. No networking."""

from backend.errors import BackendError

__all__ = ["BackendError"]
