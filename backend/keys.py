"""Keyframe keys: gtsam.Symbol with one character per robot ('a'..'z', then 'A'..'Z')."""

from __future__ import annotations

import gtsam

from backend.errors import BackendError

_CHARS = "abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ"
MAX_ROBOTS = len(_CHARS)


def robot_char(robot: int) -> str:
    if not 0 <= robot < MAX_ROBOTS:
        raise BackendError(f"robot id {robot}: keys hold robots 0..{MAX_ROBOTS - 1} (one character each)")
    return _CHARS[robot]


def key(robot: int, frame: int) -> int:
    if frame < 0 or frame >= 1 << 56:
        raise BackendError(f"keyframe index {frame} of robot {robot} does not fit a gtsam.Symbol")
    return gtsam.Symbol(robot_char(robot), int(frame)).key()


def split_key(k: int) -> tuple[int, int]:
    s = gtsam.Symbol(int(k))
    c = chr(s.chr())
    if c not in _CHARS:
        raise BackendError(f"key {k}: character {c!r} is not a robot ('a'-'z', 'A'-'Z')")
    return _CHARS.index(c), int(s.index())
