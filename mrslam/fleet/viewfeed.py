"""What ``mrslam run`` shows in its live view (:mod:`mrslam.viz`): the runner's events, as they come.

The runner hears each robot's status events (:mod:`mrslam.fleet.process`): a keyframe is on disk when its
``kf`` event comes, so the feed reads it back (pose, landmarks) with its image: the thumbnail the robot wrote
from the image its VO read (:func:`write_thumbnail`), else decoded from the dataset here; an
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


def thumbnail_path(robot_dir: str | Path, k: int) -> Path:
    """Where a robot of ``mrslam run`` leaves keyframe ``k``'s view image (:func:`mrslam.viz.thumbnail`) for the
    runner's feed, which logs it and removes it (``FleetSpec.view_thumbnails``)."""
    return Path(robot_dir) / "view" / f"kf_{int(k):06d}.jpg"


def write_thumbnail(robot_dir: str | Path, k: int, image) -> float | None:
    """Keyframe ``k``'s view image written for the runner (:func:`thumbnail_path`; complete under its name: written
    beside it, then renamed; not synced to disk, a hand-off that lives milliseconds); its scale, or None when it
    could not be written (the runner then decodes the image itself: the view never stops a robot)."""
    import os

    from mrslam.viz import ViewError, thumbnail

    path = thumbnail_path(robot_dir, k)
    part = path.with_name(path.name + ".part")
    try:
        jpg, s = thumbnail(image)
        path.parent.mkdir(parents=True, exist_ok=True)
        part.write_bytes(jpg)
        os.replace(part, path)
    except (OSError, ViewError):
        return None
    return s


class LastLeft:
    """The sequence as a robot's VO reads it, keeping the last frame's left image: the view's image of a keyframe
    made at that frame (a stereo keyframe) without decoding its file a second time on the VO's thread."""

    def __init__(self, seq):
        self._seq, self.frame, self.left = seq, None, None

    def read(self, f: int):
        fr = self._seq.read(f)
        self.frame, self.left = int(f), fr.left
        return fr

    def kept(self, frame: int):
        """Frame ``frame``'s left image when it is the last frame read, else None."""
        return self.left if self.frame == int(frame) else None

    def left_of(self, frame: int):
        """Frame ``frame``'s left image: the one kept when it is the last frame read, else :func:`left_image`
        (a monocular keyframe leaves its BA window later)."""
        img = self.kept(frame)
        return img if img is not None else left_image(self._seq, frame)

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
            self._keyframe(r, int(ev["kf"]), float(ev["dt"]), ev.get("view"))
        elif kind == "add":
            self._clock(self.dt.get((r, int(ev["kf"]))))
            self.view.add_query(r, ev)
        elif kind in ("warning", "error"):
            self._clock()
            self.view.warning(ev.get("msg", ""))

    def _keyframe(self, r: int, k: int, dt: float, view_scale: float | None = None) -> None:
        """Robot r's keyframe k, read back from its map; its image the thumbnail the robot wrote (``view_scale``:
        its scale, the event's "view"), else decoded here from the dataset."""
        self.dt[(r, k)] = dt
        path = keyframe_path(self.map_root / f"robot_{r}" / "map", k)
        try:  # (the pose and the points only: the descriptors are most of the file)
            meta, kf = Keyframe.read_fields(path, ("T_odom_cam", "points_cam"))
        except (OSError, MrslamError):  # the view must never stop a run (a keyframe not readable)
            return
        jpeg = None
        if view_scale is not None:
            thumb = thumbnail_path(self.map_root / f"robot_{r}", k)
            try:
                jpeg = (thumb.read_bytes(), float(view_scale))
                thumb.unlink()
            except OSError:
                pass
        img = left_image(self.seq, int(meta["frame"])) if jpeg is None else None
        self._clock(dt)
        self.view.keyframe(r, k, kf["T_odom_cam"], kf["points_cam"], img, self.seq.calib.K, jpeg=jpeg)

    def close(self) -> list[Path]:
        """End the recording (its files get their final names; returned) and remove the robots' thumbnail
        folders (a hand-off only: whatever a robot wrote that never reached the view)."""
        import shutil

        try:
            return self.view.close()
        finally:
            for d in self.map_root.glob("robot_*/view"):
                shutil.rmtree(d, ignore_errors=True)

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
