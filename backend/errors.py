"""Errors of the backend library (no dependency on mrslam)."""


class BackendError(ValueError):
    """Bad input to the pose graph: unknown keyframe, NaN measurement, bad information matrix, ..."""
