"""Run stereo VO over a sequence and write the map, trajectories and vo.json (``mrslam vo``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mrslam.config import Config
from mrslam.io import Trajectory, write_kitti, write_tum
from mrslam.io.atomic import write_json_atomic
from mrslam.metrics import ate, kitti_odometry_error
from mrslam.vo.keyframe import MapStore
from mrslam.vo.tracker import StereoVO


def run_vo(seq, out: str | Path, cfg: Config, start: int | None = None, stop: int | None = None,
           robot: int = 0, on_frame=None) -> dict:
    out = Path(out)
    store = MapStore(out / "map")
    if len(store):
        from mrslam.errors import DatasetError

        raise DatasetError(f"{out / 'map'}: already holds a map of {len(store)} keyframes; choose another --out")
    vo = StereoVO(seq.calib, cfg.vo, robot=robot, on_keyframe=store.append)
    frames, poses, segs, times = [], [], [], []
    ids = seq.ids_in(start, stop)
    for k, i in enumerate(ids):
        f = seq.read(int(i))
        r = vo.process(f)
        if r.message:
            print(f"vo: {r.message}")
        if r.T_odom_cam is not None:
            frames.append(int(i))
            poses.append(r.T_odom_cam)
            segs.append(r.segment)
            times.append(f.t)
        if on_frame:
            on_frame(k + 1, len(ids))
    P = np.asarray(poses) if poses else np.zeros((0, 4, 4))
    tr = Trajectory(P, np.asarray(times))
    write_kitti(out / "frames.kitti.txt", tr)
    write_tum(out / "frames.tum.txt", tr)
    kf = vo.keyframes
    ktr = Trajectory(np.asarray([k.T_odom_cam for k in kf]), np.asarray([k.t for k in kf]))
    write_kitti(out / "keyframes.kitti.txt", ktr)
    write_tum(out / "keyframes.tum.txt", ktr)
    np.savetxt(out / "frames.ids.txt", np.c_[frames, segs], fmt="%d", header="frame segment")
    st = vo.stats
    report = {"frames": len(ids), "tracked_frames": len(frames), "keyframes": st.keyframes,
              "segments": st.segments + 1, "tracking_losses": st.lost, "events": st.events,
              "fps": len(ids) / st.seconds if st.seconds else 0.0, "seconds": st.seconds}
    gt = seq.groundtruth(np.asarray(frames)) if frames else None
    if gt is not None and len(gt) == len(frames) and len(frames) > 2:
        segs_a = np.asarray(segs)
        main = segs_a == segs_a[0]
        G = np.linalg.inv(gt.poses[0]) @ gt.poses
        report["ate_rmse_m"] = ate(G[main, :3, 3], P[main, :3, 3])
        report.update(kitti_odometry_error(G[main], P[main]))
        e = np.linalg.inv(G[main][-1]) @ P[main][-1]
        path = float(np.linalg.norm(np.diff(G[main, :3, 3], axis=0), axis=1).sum())
        report["endpoint_error_m"] = float(np.linalg.norm(e[:3, 3]))
        report["endpoint_error_pct"] = 100 * report["endpoint_error_m"] / path if path > 0 else float("nan")
        steps = [np.linalg.inv(P[k - 1]) @ P[k] for k in range(1, int(main.sum()))]
        gsteps = [np.linalg.inv(G[k - 1]) @ G[k] for k in range(1, int(main.sum()))]
        rot = [np.degrees(np.arccos(np.clip((np.trace((np.linalg.inv(a) @ b)[:3, :3]) - 1) / 2, -1, 1)))
               for a, b in zip(gsteps, steps)]
        report["per_frame_rotation_error_deg_max"] = float(max(rot)) if rot else 0.0
        report["path_length_m"] = path
    write_json_atomic(out / "vo.json", report)
    return report
