"""A robot replaying its camera at the camera's rate: how far behind the camera its VO is.

Frame i is due i / rate seconds after the first. After each frame the robot waits when it is ahead; when it
is late it goes on at once. What it does with the frames it had no time for is its drop policy:

- ``none`` (the default): every frame is processed, late ones late, so the lag grows for as long as VO is slower
  than the camera. The lag is the frames the camera has taken that VO has not processed yet; the first time it
  reaches ``warn_s`` seconds of frames the robot says once that it cannot keep up, with its measured rate.
- ``latest``: a camera driver with a queue of one frame (a ROS node's queue_size 1): a frame that a newer one
  has replaced by the time VO is free is dropped, never the part's last, so VO is never more behind than the
  frames the camera takes while it processes one; the first drop is said once, with the measured rate, and
  report.json counts them. The motion model spans the frames left out (``vo.motion_frame_gaps``).
"""

from __future__ import annotations

import math

DROP_POLICIES = ("none", "latest")  # every frame processed, late ones late / the newest frame when VO is free


class CameraPace:
    def __init__(self, rate_hz: float, t0: float, warn_s: float = 1.0, frames: int | None = None,
                 policy: str = "none"):
        """``frames``: how many the camera takes in all (a robot's part): it is never more behind than the
        frames it has left. ``policy``: one of DROP_POLICIES."""
        if policy not in DROP_POLICIES:
            raise ValueError(f"drop policy {policy!r}: one of {', '.join(DROP_POLICIES)}")
        self.rate, self.t0, self.warn_s, self.policy = float(rate_hz), float(t0), float(warn_s), policy
        self.frames = None if frames is None else int(frames)
        self.dropped = 0
        self.processed = 0
        self.done = 0
        self.now = self.t0
        self.behind = 0  # frames behind after the last frame
        self.behind_max = 0
        self.late_frames = 0  # frames finished after the next one was due
        self.warned = False

    def taken(self, now: float) -> int:
        """Frames the camera has taken by ``now`` (at most its part's)."""
        n = math.floor((now - self.t0) * self.rate) + 1
        return min(n, self.frames) if self.frames is not None else n

    def drop(self, i: int, now: float) -> tuple[bool, str | None]:
        """Frame ``i`` (0-based in the part), about to be processed at ``now``: (leave it out, a message the
        first time). With ``latest``: left out when the camera has taken a newer one (not the part's last);
        with ``none``: never."""
        last = self.frames is not None and i >= self.frames - 1
        if self.policy != "latest" or last or self.taken(now) <= i + 1:
            return False, None
        self.dropped += 1
        msg = None
        if not self.warned:
            self.warned = True
            msg = (f"VO cannot keep up with the camera: {self.fps(now):.1f} frames/s against {self.rate:.1f}; "
                   "dropping the frames a newer one replaced (drop policy latest)")
        return True, msg

    def after_frame(self, done: int, now: float) -> tuple[float, str | None]:
        """A frame processed at time ``now``, ``done`` frames of the part reached (processed or dropped):
        (seconds to wait before the next, a message the first time the lag reaches warn_s, else None). One
        message in all: the lag's or the first drop's, whichever comes first."""
        self.done, self.now = int(done), float(now)
        self.processed += 1
        due = self.t0 + self.done / self.rate  # the next frame's time
        if now < due:
            self.behind = 0
            return due - now, None
        taken = self.taken(now)  # (a camera whose part has ended takes no more)
        self.behind = max(0, taken - self.done)
        self.behind_max = max(self.behind_max, self.behind)
        self.late_frames += 1
        msg = None
        if not self.warned and self.behind >= max(1.0, self.warn_s * self.rate):
            self.warned = True
            msg = (f"VO cannot keep up with the camera: {self.fps():.1f} frames/s against {self.rate:.1f}; "
                   f"{self.behind} frames ({self.behind / self.rate:.1f} s) behind, "
                   + ("none dropped" if self.policy == "none" else "dropping the frames a newer one replaced "
                      "(drop policy latest)"))
        return 0.0, msg

    def fps(self, now: float | None = None) -> float:
        """Frames processed per second so far (the dropped ones not counted), at ``now`` (default: the last
        frame's end)."""
        dt = (self.now if now is None else float(now)) - self.t0
        return self.processed / dt if dt > 0 else 0.0

    def note(self) -> str:
        """For the progress line: '' when on time, else 'N frames behind'."""
        parts = ([f"{self.behind} frames behind"] if self.behind else []) + (
            [f"{self.dropped} dropped"] if self.dropped else [])
        return ", ".join(parts)

    def to_dict(self) -> dict:
        """``frames``: the part's frames reached (processed or dropped); ``kept_up``: every frame processed and
        never ``warn_s`` behind."""
        return {"rate_hz": self.rate, "drop_policy": self.policy, "frames": self.done,
                "frames_dropped": self.dropped, "vo_fps": self.fps(),
                "frames_behind": self.behind, "frames_behind_max": self.behind_max,
                "seconds_behind_max": self.behind_max / self.rate, "late_frames": self.late_frames,
                "kept_up": not self.warned}
