"""A robot replaying its camera at the camera's rate: how far behind the camera its VO is.

Frame i is due i / rate seconds after the first. After each frame the robot waits when it is ahead; when it
is late it goes on at once and nothing is dropped (the drop policy is ``none``: every frame is processed,
late), so the lag grows for as long as VO is slower than the camera. The lag is the frames the camera has
taken that VO has not processed yet; the first time it reaches ``warn_s`` seconds of frames the robot says
once that it cannot keep up, with its measured rate.
"""

from __future__ import annotations

import math

DROP_POLICY = "none"  # every frame is processed, late ones late


class CameraPace:
    def __init__(self, rate_hz: float, t0: float, warn_s: float = 1.0, frames: int | None = None):
        """``frames``: how many the camera takes in all (a robot's part): it is never more behind than the
        frames it has left."""
        self.rate, self.t0, self.warn_s = float(rate_hz), float(t0), float(warn_s)
        self.frames = None if frames is None else int(frames)
        self.done = 0
        self.now = self.t0
        self.behind = 0  # frames behind after the last frame
        self.behind_max = 0
        self.late_frames = 0  # frames finished after the next one was due
        self.warned = False

    def after_frame(self, done: int, now: float) -> tuple[float, str | None]:
        """``done`` frames processed at time ``now``: (seconds to wait before the next, a message the first
        time the lag reaches warn_s, else None)."""
        self.done, self.now = int(done), float(now)
        due = self.t0 + self.done / self.rate  # the next frame's time
        if now < due:
            self.behind = 0
            return due - now, None
        taken = math.floor((now - self.t0) * self.rate) + 1  # frames the camera has taken by now
        if self.frames is not None:  # (a camera whose part has ended takes no more)
            taken = min(taken, self.frames)
        self.behind = max(0, taken - self.done)
        self.behind_max = max(self.behind_max, self.behind)
        self.late_frames += 1
        msg = None
        if not self.warned and self.behind >= max(1.0, self.warn_s * self.rate):
            self.warned = True
            msg = (f"VO cannot keep up with the camera: {self.fps():.1f} frames/s against {self.rate:.1f}; "
                   f"{self.behind} frames ({self.behind / self.rate:.1f} s) behind, none dropped")
        return 0.0, msg

    def fps(self) -> float:
        dt = self.now - self.t0
        return self.done / dt if dt > 0 else 0.0

    def note(self) -> str:
        """For the progress line: '' when on time, else 'N frames behind'."""
        return f"{self.behind} frames behind" if self.behind else ""

    def to_dict(self) -> dict:
        return {"rate_hz": self.rate, "drop_policy": DROP_POLICY, "frames": self.done, "vo_fps": self.fps(),
                "frames_behind": self.behind, "frames_behind_max": self.behind_max,
                "seconds_behind_max": self.behind_max / self.rate, "late_frames": self.late_frames,
                "kept_up": not self.warned}
