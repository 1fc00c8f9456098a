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


def _read_queries(d) -> list[dict]:
    import json
    from pathlib import Path

    p = Path(d) / "queries.jsonl"
    if not p.is_file():
        from mrslam.errors import DatasetError

        raise DatasetError(f"{p}: not found (is {d} a run directory of mrslam run?)")
    out = []
    for i, line in enumerate(p.read_text().splitlines(), 1):
        try:
            out.append(json.loads(line))
        except ValueError:
            from mrslam.errors import DatasetError

            raise DatasetError(f"{p}:{i}: not a JSON record") from None
    return out


def _read_spec(run) -> dict:
    import json

    from mrslam.errors import DatasetError

    try:
        return json.loads((run / "fleet.json").read_text())
    except (OSError, ValueError) as e:
        raise DatasetError(f"{run / 'fleet.json'}: cannot read the run's fleet spec ({e})") from None


def _maps(spec: dict, n: int) -> dict:
    from pathlib import Path

    from mrslam.vo.keyframe import MapStore

    root = Path(spec["map_root"])
    return {r: list(MapStore(root / f"robot_{r}" / "map")) if (root / f"robot_{r}" / "map").is_dir() else []
            for r in range(n)}


def _times(maps: dict) -> dict:
    return {(r, k.index): float(k.t) for r, ks in maps.items() for k in ks}


def _dead_robots(run) -> list[int]:
    """Robots that died mid-run (report.json), whose matches the run could not make."""
    import json

    try:
        return [int(r) for r in json.loads((run / "report.json").read_text()).get("dead_robots", [])]
    except (OSError, ValueError):
        return []


def evaluate_run(run_dir, reference=None) -> dict:
    """``mrslam eval``: relative precision/recall against a centralized reference (another run, or replayed
    here from the run's persisted keyframes), closures per robot pair, ATE/RPE, bytes per query."""
    import csv
    from pathlib import Path

    from mrslam.config import load_config
    from mrslam.errors import DatasetError
    from mrslam.eval.report import bytes_summary
    from mrslam.io import KittiSequence, read_kitti

    run = Path(run_dir)
    spec = _read_spec(run)
    cfg = load_config(run / "config.toml", [])
    seq = KittiSequence.open(spec["root"], spec["sequence"])
    parts = [tuple(p) for p in spec["parts"]]
    maps = _maps(spec, len(parts))
    kf_time = _times(maps)
    queries = _read_queries(run)
    found = matches_of(queries, kf_time)
    w = cfg.revisits.match_window_s
    if reference is not None:
        ref_spec = _read_spec(Path(reference))
        if [tuple(p) for p in ref_spec["parts"]] != parts:
            raise DatasetError(f"{reference}: its robots drove other frames than {run} ({ref_spec['parts']})")
        ref_q, ref_src = _read_queries(reference), str(reference)
        ref_time = _times(_maps(ref_spec, len(parts)))  # the reference's own keyframes (a robot may be dead here)
    else:
        from mrslam.net.messages import FULL
        from mrslam.replay import replay

        t0 = {r: float(seq.times_all[a]) for r, (a, _b) in enumerate(parts)}
        c = seq.calib
        _f, ref_q, _t = replay(maps, t0, "centralized", cfg, c.K, c.fx * c.baseline, payload=FULL)
        ref_src, ref_time = "centralized, replayed from the run's keyframes", kf_time
    ref = matches_of(ref_q, ref_time)
    dead = set(_dead_robots(run))
    of_dead = [m for m in ref if m.robot_a in dead or m.robot_b in dead]
    live = [m for m in ref if m not in of_dead]
    out = {"run": str(run), "scheme": spec["scheme"], "robots": len(parts), "reference": ref_src,
           "window_s": w, "matches": len(found), "reference_matches": len(ref),
           "relative_recall": relative_recall(found, ref, w), "relative_precision": relative_precision(found, ref, w),
           "dead_robots": sorted(dead), "reference_matches_of_dead_robots": len(of_dead),
           "relative_recall_live_robots": relative_recall(found, live, w) if dead else None,
           **bytes_summary(queries)}
    pairs: dict[str, int] = {}
    if (run / "closures.csv").is_file():
        with open(run / "closures.csv") as fh:
            for row in csv.DictReader(fh):
                if row["status"] == "accepted":
                    k = "-".join(sorted((row["query_robot"], row["candidate_robot"])))
                    pairs[k] = pairs.get(k, 0) + 1
    out["accepted_closures_per_pair"] = dict(sorted(pairs.items()))
    if seq.gt is not None:
        from backend.keys import robot_char

        traj = {}
        if (run / "merged.kitti.txt").is_file():
            f = np.loadtxt(run / "merged.frames.txt", dtype=np.int64, ndmin=1)
            traj["merged"] = trajectory_errors(f, read_kitti(run / "merged.kitti.txt").poses, seq.gt.poses)
        for r in range(len(parts)):
            p = run / f"robot_{robot_char(r)}.kitti.txt"
            if p.is_file():
                f = np.loadtxt(run / f"robot_{robot_char(r)}.frames.txt", dtype=np.int64, ndmin=1)
                traj[f"robot_{r}"] = trajectory_errors(f, read_kitti(p).poses, seq.gt.poses)
        out["trajectories"] = traj
    return out


def print_eval(ev: dict) -> None:
    print(f"{ev['run']}: scheme {ev['scheme']}, {ev['robots']} robots; reference: {ev['reference']}")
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
