"""The back end's weights against a finished fleet run: the same keyframes and accepted closures, re-aligned.

A fleet run directory (``mrslam run ... --out RUN``) holds every robot's keyframe map (RUN/robots/robot_<r>/map)
and every add-query's verifications (RUN/queries.jsonl). This re-runs the batch alignment
(:func:`mrslam.alignment.align_graph`) on them with each setting of ``--grid`` (backend config keys) and
prints, per setting: closures accepted, accepted closures wrong by ground truth (over 0.3 m or 3 deg), the
merged keyframe ATE (the keyframes of the world component's segments, one SE(3) alignment; report.json's
``ate_keyframes_aligned_m`` for the run's own setting) and each robot's (its world keyframes, aligned on their
own). The first row is the run's own configuration, so every other row compares with it in the same process.
Before the back end, each robot's odometry: its relative error over 1, 10 and 30 keyframes per axis of the first
keyframe's camera (x right, y down, z forward; RMS, cm) and per rotation axis (deg), across VO segment breaks.

    python benchmarks/bench_backend_weights.py --run RUN [--run RUN2 ...]
        [--grid "odometry_sigma_t=0.01,0.02,0.05" --grid "odometry_sigma_r_deg=0.1,0.5"] [--name NAME]
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
from pathlib import Path

import numpy as np
from _common import save

from backend.graph import Closure
from mrslam.alignment import align_graph
from mrslam.config import load_config
from mrslam.eval.closures import gt_error
from mrslam.eval.outputs import load_robot
from mrslam.io import open_sequence
from mrslam.metrics import ate


def load_run(run: Path):
    meta = json.loads((run / "run.json").read_text())
    if meta.get("kind") != "fleet":
        raise SystemExit(f"{run / 'run.json'}: kind {meta.get('kind')!r}, not a fleet run (mrslam run)")
    maps = {}
    for r in range(int(meta["robots"])):
        ks = load_robot(run / meta["map_root"], r)["keyframes"]
        if ks:
            maps[r] = ks
    records = [json.loads(line) for line in (run / "queries.jsonl").read_text().splitlines() if line.strip()]
    seq = open_sequence(kitti=meta["root"], sequence=meta["sequence"])
    cfg = load_config(run / "config.toml") if (run / "config.toml").is_file() else load_config()
    return maps, records, seq, cfg


def evaluate(maps, records, gt, backend_cfg) -> dict:
    odom = {r: {k.index: (k.frame, k.segment, k.t, k.T_odom_cam) for k in ks} for r, ks in maps.items()}
    kf_frame = {(r, k.index): k.frame for r, ks in maps.items() for k in ks}
    closures = [Closure(v["cand_robot"], v["cand_kf"], a["robot"], a["kf"], np.asarray(v["T_ab"]),
                        None if v.get("information") is None else np.asarray(v["information"]), inliers=v["inliers"])
                for a in records for v in a["verifications"] if v["accepted"]]
    used, res = align_graph(odom, closures, backend_cfg)
    acc = [c for c, rep in zip(used, res.closures, strict=True) if rep.status == "accepted"]
    wrong = 0
    for c in acc:
        e = gt_error(c.T_ab, gt, kf_frame[(c.robot_a, c.kf_a)], kf_frame[(c.robot_b, c.kf_b)])
        wrong += not (e[0] < 0.3 and e[1] < 3.0)
    world = set(res.components[0]) if res.components else set()  # the world's chains (robot, segment)
    G, E, per = [], [], {}
    for r in sorted(odom):
        if r in res.poses:
            fr, P = res.poses[r]
            sel = np.array([(r, int(odom[r][int(k)][1])) in world for k in fr], bool)
            if sel.sum() < 3:
                continue
            g = gt.poses[[odom[r][int(k)][0] for k in fr[sel]], :3, 3]
            per[str(r)] = ate(g, P[sel, :3, 3])
            G.append(g)
            E.append(P[sel, :3, 3])
    return {"accepted": len(acc), "closures": len(used), "accepted_wrong": wrong,
            "ate_merged_m": ate(np.concatenate(G), np.concatenate(E)) if G else None,
            "ate_per_robot_m": per, "aligned_robots": sum(1 for r in odom if res.aligned(r)),
            "world_keyframes": sum(len(x) for x in G)}


def _value(v: str):
    try:
        return float(v)
    except ValueError:
        return v.strip()


def odometry_relative_errors(maps, gt, steps=(1, 10, 30)) -> dict:
    """Per robot and step d: the RMS of (odometry - ground truth) relative motion from keyframe i to i + d, in
    keyframe i's camera frame: translation per axis (cm) and rotation vector per axis (deg)."""
    from scipy.spatial.transform import Rotation

    out = {}
    for r, ks in sorted(maps.items()):
        ks = sorted(ks, key=lambda k: k.index)
        G = gt.poses[[k.frame for k in ks]]
        O = np.array([k.T_odom_cam for k in ks])
        per = {}
        for d in steps:
            if len(ks) <= d:
                continue
            g = np.linalg.inv(G[:-d]) @ G[d:]
            o = np.linalg.inv(O[:-d]) @ O[d:]
            dt = o[:, :3, 3] - g[:, :3, 3]
            rv = Rotation.from_matrix(np.transpose(g[:, :3, :3], (0, 2, 1)) @ o[:, :3, :3]).as_rotvec()
            per[str(d)] = {"t_cm": [round(float(x), 3) for x in 100 * np.sqrt(np.mean(dt**2, axis=0))],
                           "r_deg": [round(float(x), 4) for x in np.degrees(np.sqrt(np.mean(rv**2, axis=0)))]}
        out[str(r)] = per
    return out


def grid_settings(grids: list[str]) -> list[dict]:
    axes = []
    for g in grids:
        key, vals = g.split("=", 1)
        axes.append([(key.strip(), _value(v)) for v in vals.split(",")])
    return [dict(c) for c in itertools.product(*axes)] if axes else []


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", action="append", required=True, help="a fleet run directory (repeatable)")
    ap.add_argument("--grid", action="append", default=[], help="backend KEY=V1,V2,... (repeatable: a product)")
    ap.add_argument("--name", default="backend_weights")
    a = ap.parse_args()
    settings = [{}] + grid_settings(a.grid)
    out = {"runs": {}}
    for run in a.run:
        maps, records, seq, cfg = load_run(Path(run))
        rel = odometry_relative_errors(maps, seq.gt)
        for r, per in rel.items():
            print(f"{run} robot {r} odometry over " + "; ".join(
                f"{d} kf: x y z {v['t_cm'][0]:.2f} {v['t_cm'][1]:.2f} {v['t_cm'][2]:.2f} cm" for d, v in per.items()))
        rows = []
        for s in settings:
            b = dataclasses.replace(cfg.backend, **s)
            row = {"setting": s, **evaluate(maps, records, seq.gt, b)}
            rows.append(row)
            per = " ".join(f"{v:.3f}" for v in row["ate_per_robot_m"].values())
            print(f"{run} {s or 'as run'}: {row['accepted']}/{row['closures']} accepted, "
                  f"{row['accepted_wrong']} wrong, merged ATE {row['ate_merged_m']:.3f} m, per robot {per}",
                  flush=True)
        out["runs"][run] = {"keyframes": {str(r): len(k) for r, k in maps.items()}, "odometry_relative": rel,
                            "rows": rows}
    save(a.name, out)


if __name__ == "__main__":
    main()
