"""The one VO driver: stereo VO over a range of frames, writing the map and ``vo.json`` (used by
``mrslam vo``, by every robot process and by the protocol's cached parts).

A VO folder holds::

    map/                 the keyframes (one file each, written atomically as they are made)
    frames.npz           every tracked frame: frames, poses (T_odom_cam), keyframe (its reference), segments
    frames.kitti.txt, frames.tum.txt, keyframes.kitti.txt, keyframes.tum.txt, frames.ids.txt
    vo.json              {"done", "frames", "tracked", "keyframes", "segments" (a count), "tracking_losses",
                          "relocalisations" (losses after which tracking went on in the same segment), "events",
                          "vo_s", "fps"} and, with ground truth, the trajectory's errors

``done`` is false when the run was stopped before its last frame: such a map is redone from its start.
"""

from __future__ import annotations

import io
import json
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from mrslam.config import Config
from mrslam.errors import DatasetError
from mrslam.io import Trajectory, write_kitti, write_tum
from mrslam.io.atomic import write_bytes_atomic, write_json_atomic, write_text_atomic
from mrslam.metrics import ate, kitti_odometry_error, rotation_angle_deg
from mrslam.vo.keyframe import Keyframe, MapStore
from mrslam.vo.tracker import StereoVO


def _save_frames(out: Path, frames, poses, ref, segs) -> None:
    buf = io.BytesIO()
    np.savez(buf, frames=np.array(frames, np.int64), poses=np.array(poses).reshape(-1, 4, 4),
             keyframe=np.array(ref, np.int64), segments=np.array(segs, np.int64))
    write_bytes_atomic(out / "frames.npz", buf.getvalue())


def _write_trajectories(out: Path, frames, poses, segs, times, keyframes: list[Keyframe]) -> None:
    tr = Trajectory(np.asarray(poses).reshape(-1, 4, 4), np.asarray(times))
    write_kitti(out / "frames.kitti.txt", tr)
    write_tum(out / "frames.tum.txt", tr)
    ktr = Trajectory(np.asarray([k.T_odom_cam for k in keyframes]).reshape(-1, 4, 4),
                     np.asarray([k.t for k in keyframes]))
    write_kitti(out / "keyframes.kitti.txt", ktr)
    write_tum(out / "keyframes.tum.txt", ktr)
    lines = ["# frame segment"] + [f"{f} {s}" for f, s in zip(frames, segs, strict=True)]
    write_text_atomic(out / "frames.ids.txt", "\n".join(lines) + "\n")


def _mono_trajectory(vo) -> tuple[list, list, list, list]:
    """A monocular run's frames on their keyframes' refined poses (frames, poses, segments, keyframe)."""
    fr, P, seg = vo.trajectory()
    kf_of = {k.frame: k.index for k in vo.keyframes}
    ref, last = [], -1
    for f in fr.tolist():
        last = kf_of.get(f, last)
        ref.append(last)
    return fr.tolist(), list(P), seg.tolist(), ref


def mono_report(seq, frames, poses, segs, window: int = 50) -> dict:
    """A monocular trajectory's first segment against ground truth after Sim(3) alignment: ATE (and its
    share of the path), and the scale drift: the scale (ground-truth over estimated step length) over the
    last ``window`` frames divided by that over the first."""
    from backend.align import umeyama

    gt = seq.groundtruth(np.asarray(frames)) if len(frames) else None
    if gt is None or len(gt) != len(frames) or len(frames) <= 2:
        return {}
    P, segs_a = np.asarray(poses), np.asarray(segs)
    main = segs_a == segs_a[0]
    if main.sum() <= 2:  # (a first segment of one or two frames: nothing to align)
        return {}
    G, E = gt.poses[main, :3, 3], P[main, :3, 3]
    R, t, s = umeyama(E, G, with_scale=True)
    err = np.linalg.norm(E @ R.T * s + t - G, axis=1)
    path = float(np.linalg.norm(np.diff(G, axis=0), axis=1).sum())
    rep = {"ate_sim3_m": float(np.sqrt(np.mean(err ** 2))), "path_length_m": path, "sim3_scale": float(s),
           "frames_compared": int(main.sum())}
    rep["ate_sim3_pct"] = 100 * rep["ate_sim3_m"] / path if path > 0 else float("nan")
    w = min(window, len(G) // 3)
    if w >= 5:
        def scale(a: int, b: int) -> float:
            ge = np.linalg.norm(np.diff(G[a:b], axis=0), axis=1).sum()
            ee = np.linalg.norm(np.diff(E[a:b], axis=0), axis=1).sum()
            return float(ge / ee) if ee > 0 else float("nan")

        rep["scale_first"], rep["scale_last"] = scale(0, w), scale(len(G) - w, len(G))
        rep["scale_drift"] = rep["scale_last"] / rep["scale_first"]
    return rep


def trajectory_report(seq, frames, poses, segs) -> dict:
    """Errors of the first segment against the sequence's ground truth (empty without one)."""
    gt = seq.groundtruth(np.asarray(frames)) if len(frames) else None
    if gt is None or len(gt) != len(frames) or len(frames) <= 2:
        return {}
    P, segs_a = np.asarray(poses), np.asarray(segs)
    main = segs_a == segs_a[0]
    if main.sum() <= 2:  # (a first segment of one or two frames: nothing to align)
        return {}
    G = np.linalg.inv(gt.poses[0]) @ gt.poses
    rep = {"ate_rmse_m": ate(G[main, :3, 3], P[main, :3, 3]), **kitti_odometry_error(G[main], P[main])}
    e = np.linalg.inv(G[main][-1]) @ P[main][-1]
    path = float(np.linalg.norm(np.diff(G[main, :3, 3], axis=0), axis=1).sum())
    rep["endpoint_error_m"] = float(np.linalg.norm(e[:3, 3]))
    rep["endpoint_error_pct"] = 100 * rep["endpoint_error_m"] / path if path > 0 else float("nan")
    Gm, Pm = G[main], P[main]
    rot = [rotation_angle_deg(np.linalg.inv(np.linalg.inv(Gm[k - 1]) @ Gm[k]) @ (np.linalg.inv(Pm[k - 1]) @ Pm[k]))
           for k in range(1, len(Gm))]
    rep["per_frame_rotation_error_deg_max"] = float(max(rot)) if rot else 0.0
    rep["path_length_m"] = path
    return rep


class _Track:
    """Every tracked frame of a run: frame ids, poses, reference keyframes, segments, times."""

    def __init__(self) -> None:
        self.frames, self.poses, self.ref, self.segs, self.times = [], [], [], [], []
        self.frame_time: dict[int, float] = {}

    def step(self, vo, seq, f: int):
        """Read and track frame f; (result or None, message or None). A frame that cannot be read or
        processed is reported and skipped."""
        try:
            frame = seq.read(f)
            t = self.frame_time[f] = float(frame.t)
            r = vo.process(frame)
        except Exception as e:  # noqa: BLE001 - a corrupt image: report, count it lost, go on
            return None, f"frame {f}: {e}"
        if r.T_odom_cam is not None:
            self.frames.append(f)
            self.poses.append(r.T_odom_cam)
            self.ref.append(len(vo.keyframes) - 1)
            self.segs.append(r.segment)
            self.times.append(t)
        return r, r.message or None

    def save(self, out: Path) -> None:
        _save_frames(out, self.frames, self.poses, self.ref, self.segs)


def _open_store(out: Path, fresh: bool) -> MapStore:
    out.mkdir(parents=True, exist_ok=True)
    store = MapStore(out / "map")
    if len(store):
        if fresh:
            raise DatasetError(f"{out / 'map'}: already holds a map of {len(store)} keyframes; choose another --out")
        import shutil

        shutil.rmtree(out / "map", ignore_errors=True)  # an unfinished map is redone from its start
        store = MapStore(out / "map")
    return store


def _keyframe_hook(voc, new: list):
    """Each new keyframe gets its words and BoW vector (when there is a vocabulary), then waits in ``new``."""
    from mrslam.keyframes import bow_hook

    hook = bow_hook(voc) if voc is not None else None

    def on_kf(kf: Keyframe) -> None:
        if hook is not None:
            t = time.perf_counter()
            hook(kf)
            kf.extra["t_bow"] = np.float64(time.perf_counter() - t)
        new.append(kf)

    return on_kf


def make_vo(seq, cfg: Config, robot: int, on_kf, mono: bool | None = None):
    """Stereo VO, or monocular VO when asked (``mono``) or when the sequence has no right camera (None:
    automatic). Returns (vo, mono, a message saying why mono was chosen or None)."""
    from mrslam.vo.mono import MonoVO

    auto = mono is None
    if auto:
        mono = bool(getattr(seq, "monocular", False))
    elif not mono and getattr(seq, "monocular", False):
        raise DatasetError(f"{getattr(seq, 'seq_dir', seq)}: no right camera (image_1): stereo VO is impossible; "
                           "use --mono")
    if not mono:
        return StereoVO(seq.calib, cfg.vo, robot=robot, on_keyframe=on_kf), False, None
    c = seq.calib
    msg = "no right camera: monocular VO (scale unknown)" if auto else None
    return MonoVO(c.K, c.width, c.height, cfg.vo, robot=robot, on_keyframe=on_kf), True, msg


def finished_map(out: str | Path) -> tuple[dict, list[Keyframe]] | None:
    """A robot folder's map when its VO finished (vo.json says done): (vo.json's dict, its keyframes); else
    None (no map, or an unfinished one, which :func:`run_vo` redoes)."""
    out = Path(out)
    try:
        info = json.loads((out / "vo.json").read_text())
    except (OSError, ValueError):
        return None
    if not info.get("done"):
        return None
    return info, list(MapStore(out / "map"))


def run_vo(seq, out: str | Path, cfg: Config, frames=None, robot: int = 0, voc=None,
           on_keyframe: Callable[[Keyframe], None] | None = None,
           on_frame: Callable[[int, int, str | None], None] | None = None,
           should_stop: Callable[[], bool] | None = None, fresh: bool = True, mono: bool | None = None,
           skip: Callable[[int], bool] | None = None) -> dict:
    """VO over ``frames`` (frame ids; default every frame of ``seq``) into ``out``; returns vo.json's dict.

    ``voc``: a vocabulary: each keyframe gets its words and BoW vector (``extra``: words, bow_words,
    bow_weights, t_bow). ``on_keyframe(kf)`` after the keyframe is on disk; ``on_frame(i, frame, message)``
    after each frame; ``should_stop()`` ends the run early (vo.json then says done: false); ``skip(i)``: leave
    the i-th frame out, unread (a robot dropping frames to keep up with its camera: vo.json's ``dropped``). A
    frame that cannot be read or processed is reported in ``events`` and skipped. ``fresh``: refuse a folder
    that already holds a map (else an unfinished map is redone from its start)."""
    out = Path(out)
    store = _open_store(out, fresh)
    new: list[Keyframe] = []
    vo, mono, why = make_vo(seq, cfg, robot, _keyframe_hook(voc, new), mono)
    ids = seq.ids_in(None, None) if frames is None else [int(f) for f in frames]
    tr = _Track()
    events = [why] if why else []

    def hand_out() -> None:
        for kf in new:
            store.append(kf)
            if on_keyframe is not None:
                on_keyframe(kf)
        new.clear()

    t0 = time.perf_counter()
    stopped = False
    dropped = 0
    for i, f in enumerate(ids):
        if should_stop is not None and should_stop():
            stopped = True
            break
        if skip is not None and skip(i):
            dropped += 1
            continue
        r, msg = tr.step(vo, seq, int(f))
        if msg:
            events.append(msg)
        hand_out()
        if on_frame is not None:
            on_frame(i, int(f), msg)
        if i % 100 == 99:
            tr.save(out)
    if mono:  # the keyframes still in the BA window, then every frame on its keyframe's final pose
        vo.finish()
        hand_out()
        tr.frames, tr.poses, tr.segs, tr.ref = _mono_trajectory(vo)
        tr.times = [tr.frame_time.get(f, float("nan")) for f in tr.frames]
    vo_s = time.perf_counter() - t0
    tr.save(out)
    _write_trajectories(out, tr.frames, tr.poses, tr.segs, tr.times, vo.keyframes)
    st = vo.stats
    errors = (mono_report if mono else trajectory_report)(seq, tr.frames, tr.poses, tr.segs)
    report = {"done": not stopped, "mono": mono, "frames": len(ids), "dropped": dropped, "tracked": len(tr.frames),
              "keyframes": len(store), "segments": st.segments + 1 if len(store) else 0, "tracking_losses": st.lost,
              "relocalisations": st.relocalisations,
              "events": events, "vo_s": vo_s, "fps": (len(ids) - dropped) / vo_s if vo_s > 0 else 0.0, **errors}
    write_json_atomic(out / "vo.json", report)
    return report
