"""What ``mrslam run`` shows in its live view (:mod:`mrslam.viz`): the runner's events, as they come.

The runner hears each robot's status events (:mod:`mrslam.fleet.process`): a keyframe is on disk when its
``kf`` event comes, so the feed reads it back (pose, landmarks) with its left image from the dataset; an
``add`` event is an add-query's result (bytes, verified closures). At the end the run's report gives the
back end's poses and verdicts (:meth:`RunViewFeed.final`).
"""

from __future__ import annotations

import time
from pathlib import Path

from mrslam.errors import MrslamError
from mrslam.vo.keyframe import Keyframe, keyframe_path


def left_image(seq, frame: int):
    """A frame's left image for the view: decoded from its file when the sequence has image files (the pose and
    points come from the keyframe), else read from the recording (EuRoC, a bag)."""
    import cv2

    try:
        left, _right = seq.image_paths(int(frame))
        return cv2.imread(str(left), cv2.IMREAD_GRAYSCALE)
    except (AttributeError, MrslamError):  # a recording without image files
        return seq.read(int(frame)).left


class LastLeft:
    """The sequence as a robot's VO reads it, keeping the last frame's left image: the view's image of a keyframe
    made at that frame (a stereo keyframe) without decoding its file a second time on the VO's thread."""

    def __init__(self, seq):
        self._seq, self.frame, self.left = seq, None, None

    def read(self, f: int):
        fr = self._seq.read(f)
        self.frame, self.left = int(f), fr.left
        return fr

    def left_of(self, frame: int):
        """Frame ``frame``'s left image: the one kept when it is the last frame read, else :func:`left_image`
        (a monocular keyframe leaves its BA window later)."""
        return self.left if self.frame == int(frame) else left_image(self._seq, frame)

    def __getattr__(self, name):
        return getattr(self._seq, name)


class RunViewFeed:
    def __init__(self, view, seq, map_root: Path):
        self.view, self.seq, self.map_root = view, seq, Path(map_root)
        self.t0 = time.perf_counter()
        self.dt: dict[tuple[int, int], float] = {}  # (robot, kf) -> data time, for the add-queries' clock

    def start(self) -> None:
        """The robots were told to start: the run's clock begins."""
        self.t0 = time.perf_counter()

    def _clock(self, data_s: float | None = None) -> None:
        self.view.time(time.perf_counter() - self.t0, data_s)

    def on_event(self, r: int, ev: dict) -> None:
        kind = ev.get("ev")
        if kind == "kf":
            self._keyframe(r, int(ev["kf"]), float(ev["dt"]))
        elif kind == "add":
            self._clock(self.dt.get((r, int(ev["kf"]))))
            self.view.add_query(r, ev)
        elif kind in ("warning", "error"):
            self._clock()
            self.view.warning(ev.get("msg", ""))

    def _keyframe(self, r: int, k: int, dt: float) -> None:
        self.dt[(r, k)] = dt
        path = keyframe_path(self.map_root / f"robot_{r}" / "map", k)
        try:  # (the pose and the points only: the descriptors are most of the file)
            meta, kf = Keyframe.read_fields(path, ("T_odom_cam", "points_cam"))
        except (OSError, MrslamError):  # the view must never stop a run (a keyframe not readable)
            return
        img = left_image(self.seq, int(meta["frame"]))
        self._clock(dt)
        self.view.keyframe(r, k, kf["T_odom_cam"], kf["points_cam"], img, self.seq.calib.K)

    def final(self, rr, scheme: str) -> None:
        """The run's report (:class:`mrslam.eval.report.RunReport`): each aligned robot moved to the back
        end's poses, the closures it accepted and rejected."""
        self._clock()
        T = {}
        for r, ok in rr.aligned.items():
            if ok and r in rr.poses_net:  # (its keyframes of aligned segments: a robot may have lost track)
                fit = self.view.optimised(r, rr.world_poses(r))
                if fit is not None:
                    T[r] = fit
        rows = [x for x in rr.rows.get(scheme, []) if int(x["query_robot"]) != int(x["candidate_robot"])]

        def key(x):
            return (int(x["candidate_robot"]), int(x["candidate_keyframe"]), int(x["query_robot"]),
                    int(x["query_keyframe"]))

        self.view.alignment(T, accepted=[key(x) for x in rows if x["status"] == "accepted"],
                            rejected=[key(x) for x in rows if x["status"] == "rejected-backend"])
