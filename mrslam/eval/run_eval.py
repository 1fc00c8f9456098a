"""``mrslam eval``: a run directory against a reference run (default: centralized, replayed here from the
run's persisted keyframes): relative recall and precision, closures per robot pair, ATE and RPE, bytes."""

from __future__ import annotations

import numpy as np

from mrslam.eval.matches import matches_of, relative_precision, relative_recall
from mrslam.metrics import rotation_angle_deg


def rpe(frames: np.ndarray, est: np.ndarray, gt: np.ndarray, delta: int = 1) -> dict:
    """Relative pose error between lines ``delta`` frames apart (consecutive frame numbers only):
    translation RMSE (m) and rotation RMSE (deg), as evo's RPE with delta in frames."""
    pos = {int(f): i for i, f in enumerate(frames)}
    et, er = [], []
    for i, f in enumerate(frames):
        j = pos.get(int(f) + delta)
        if j is None or j <= i:
            continue
        E = np.linalg.inv(np.linalg.inv(gt[i]) @ gt[j]) @ (np.linalg.inv(est[i]) @ est[j])
        et.append(np.linalg.norm(E[:3, 3]))
        er.append(rotation_angle_deg(E))
    if not et:
        return {"pairs": 0}
    return {"pairs": len(et), "t_rmse_m": float(np.sqrt(np.mean(np.square(et)))),
            "r_rmse_deg": float(np.sqrt(np.mean(np.square(er))))}


def trajectory_errors(frames: np.ndarray, est: np.ndarray, gt_poses: np.ndarray) -> dict:
    from mrslam.metrics import ate

    g = gt_poses[frames]
    if len(frames) < 3:
        return {"frames": int(len(frames))}
    return {"frames": int(len(frames)), "ate_se3_m": ate(g[:, :3, 3], est[:, :3, 3]),
            "ate_sim3_m": ate(g[:, :3, 3], est[:, :3, 3], with_scale=True), "rpe": rpe(frames, est, g)}


def _maps(rd) -> dict:
    """The keyframe maps of the run's robots that are in the directory (a standalone robot's holds its own)."""
    from mrslam.vo.keyframe import MapStore

    return {r: list(MapStore(rd.map_dir(r) / "map")) for r in range(int(rd.run.get("robots", 0)))
            if (rd.map_dir(r) / "map").is_dir()}


def _times(maps: dict) -> dict:
    return {(r, k.index): float(k.t) for r, ks in maps.items() for k in ks}


def evaluate_run(run_dir, reference=None) -> dict:
    """``mrslam eval``: relative precision/recall against a centralized reference (another run, or replayed
    here from the run's persisted keyframes), closures per robot pair, ATE/RPE, bytes per query. Any run
    directory (:func:`mrslam.io.rundir.read_run_dir`): a standalone robot's holds its own map only, so its
    relative recall needs ``reference`` (else it is left out, and said why)."""
    from mrslam.config import load_config
    from mrslam.errors import DatasetError
    from mrslam.eval.report import bytes_summary
    from mrslam.io.recordings import run_sequence
    from mrslam.io.rundir import read_run_dir

    rd = read_run_dir(run_dir)
    run = rd.path
    cfg = load_config(run / "config.toml", []) if (run / "config.toml").is_file() else load_config(None, [])
    seq = run_sequence(rd.run)
    n = int(rd.run.get("robots", 0))
    maps = _maps(rd)
    kf_time = _times(maps)
    queries = rd.queries()
    w = cfg.revisits.match_window_s
    out = {"run": str(run), "kind": rd.kind, "scheme": rd.run.get("scheme"), "robots": n, "window_s": w,
           "headline": rd.report.get("headline"), **bytes_summary(queries)}
    ref_q = ref_time = None
    if reference is not None:
        ref = read_run_dir(reference)
        if any(ref.parts.get(r) != p for r, p in rd.parts.items()):
            raise DatasetError(f"{reference}: its robots drove other frames than {run} ({ref.run.get('parts')})")
        ref_q, out["reference"] = ref.queries(), str(reference)
        ref_time = _times(_maps(ref))  # the reference's own keyframes (a robot may be dead here)
        kf_time = {**ref_time, **kf_time}
    elif len(maps) == n and n:
        from mrslam.query import FULL
        from mrslam.replay import replay

        t0 = {r: float(seq.times_all[a]) for r, (a, _b) in rd.parts.items()}
        c = seq.calib
        cams = seq.robot_cameras(rd.parts) if hasattr(seq, "robot_cameras") else None
        _f, ref_q, _t = replay(maps, t0, "centralized", cfg, c.K, c.fx * c.baseline, payload=FULL, cameras=cams)
        out["reference"], ref_time = "centralized, replayed from the run's keyframes", kf_time
    else:
        out["reference"] = (f"none: the maps of robots {sorted(set(range(n)) - set(maps))} are not in this "
                            "directory (pass --reference)")
    if ref_q is not None:
        _relative(out, queries, kf_time, ref_q, ref_time, rd, w)
    pairs: dict[str, int] = {}
    for row in rd.closures:
        if row["status"] == "accepted":
            k = "-".join(sorted((row["query_robot"], row["candidate_robot"])))
            pairs[k] = pairs.get(k, 0) + 1
    out["accepted_closures_per_pair"] = dict(sorted(pairs.items()))
    if seq.gt is not None:
        traj = {}
        if len(rd.merged_frames):
            traj["merged"] = trajectory_errors(rd.merged_frames, rd.merged_poses, seq.gt.poses)
        for r, lines in sorted(rd.robots.items()):
            traj[f"robot_{r}"] = trajectory_errors(lines.frames, lines.poses, seq.gt.poses)
        out["trajectories"] = traj
    return out


def _relative(out: dict, queries, kf_time, ref_q, ref_time, rd, w: float) -> None:
    """Relative recall and precision of the run's queries against the reference's, robots that died apart."""
    found = matches_of(queries, kf_time)
    ref = matches_of(ref_q, ref_time)
    if rd.kind == "robot":  # a standalone robot's own add-queries: the reference's of the same robot
        me = int(rd.run["robot"])
        ref = [m for m in ref if me in (m.robot_a, m.robot_b)]
    dead = {int(r) for r in rd.report.get("dead_robots", [])}
    of_dead = [m for m in ref if m.robot_a in dead or m.robot_b in dead]
    live = [m for m in ref if m not in of_dead]
    out.update({"matches": len(found), "reference_matches": len(ref),
                "relative_recall": relative_recall(found, ref, w),
                "relative_precision": relative_precision(found, ref, w),
                "dead_robots": sorted(dead), "reference_matches_of_dead_robots": len(of_dead),
                "relative_recall_live_robots": relative_recall(found, live, w) if dead else None})


def print_eval(ev: dict) -> None:
    print(f"{ev['run']}: {ev['kind']}, scheme {ev['scheme']}, {ev['robots']} robots; reference: {ev['reference']}")
    if ev.get("headline"):
        print(f"  {ev['headline']}")
    if "relative_recall" in ev:
        print(f"  relative recall {ev['relative_recall']:.3f}, relative precision {ev['relative_precision']:.3f} "
              f"({ev['matches']} matches vs {ev['reference_matches']} reference, window {ev['window_s']} s)")
    if ev.get("dead_robots"):
        print(f"  robots {ev['dead_robots']} died mid-run: {ev['reference_matches_of_dead_robots']} reference matches "
              f"involve them; relative recall on the others {ev['relative_recall_live_robots']:.3f}")
    b = ev["bytes_per_query"]
    print(f"  bytes per add-query: {b['total'] / 1e3:.1f} kB = " + ", ".join(
        f"{k} {v / 1e3:.2f}" for k, v in b.items() if k != "total") + f" ({ev['queries']} queries)")
    print(f"  accepted closures per robot pair: {ev['accepted_closures_per_pair']}")
    for name, t in ev.get("trajectories", {}).items():
        if "ate_se3_m" in t:
            r = t["rpe"]
            print(f"  {name:<9} {t['frames']:5d} frames  ATE SE(3) {t['ate_se3_m']:.3f} m  "
                  f"Sim(3) {t['ate_sim3_m']:.3f} m"
                  + (f"  RPE {r['t_rmse_m']:.3f} m / {r['r_rmse_deg']:.3f} deg per frame" if r.get("pairs") else ""))
