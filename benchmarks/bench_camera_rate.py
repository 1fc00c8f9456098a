"""Standalone robots at the camera's rate under each drop policy (issue 38): ``mrslam run --live --rate HZ``, the
policies alternating (``--repeat``) so that the machine's load hits them alike.

Per run: every process's CPU (user + system, RUSAGE_CHILDREN), the wall time; per robot its camera pace
(report.json ``camera_pace``: frames processed and dropped, the VO's rate, the largest lag, kept_up), its VO's
keyframes and trajectory error (vo.json); robot 0's merged keyframe ATE and accepted closures.

    python benchmarks/bench_camera_rate.py --kitti SIM00 --sequence 00 --vocabulary V [--robots 4] [--rate 10]
        [--policies none,latest] [--repeat 1] [--tag whole00]
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from _common import children_cpu_s, mrslam_run, save


def one(args, policy: str, out: Path) -> dict:
    c0 = children_cpu_s()
    argv = ["--kitti", args.kitti, "--sequence", args.sequence, "--robots", str(args.robots), "--whole", "--live",
            "--rate", str(args.rate), "--linger", "5", "--drop-policy", policy, "--vocabulary", args.vocabulary]
    rep, wall = mrslam_run(argv, out, what=f"drop policy {policy}")
    cpu = children_cpu_s() - c0
    robots = []
    for r in range(args.robots):
        rr = json.loads((out / f"robot_{r}" / "report.json").read_text())
        vo = json.loads((out / f"robot_{r}" / f"robot_{r}" / "vo.json").read_text())
        pace = rr["camera_pace"]
        robots.append({"frames": pace["frames"], "dropped": pace["frames_dropped"], "vo_fps": pace["vo_fps"],
                       "seconds_behind_max": pace["seconds_behind_max"], "kept_up": pace["kept_up"],
                       "keyframes": vo["keyframes"], "relocalisations": vo["relocalisations"],
                       "tracking_losses": vo["tracking_losses"], "vo_ate_m": vo.get("ate_rmse_m"),
                       "wall_s": rr["wall_s"]})
    r0 = json.loads((out / "robot_0" / "report.json").read_text())
    return {"policy": policy, "cpu_s": cpu, "wall_s": wall, "robots": robots,
            "merged_keyframe_ate_m": r0["ate_merged_keyframes"]["se3_m"],
            "closures_accepted": r0["closures"]["accepted"], "aligned_robots": r0["aligned_robots"],
            "fleet_wall_s": rep["wall_s"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kitti", required=True)
    ap.add_argument("--sequence", default="00")
    ap.add_argument("--vocabulary", required=True)
    ap.add_argument("--robots", type=int, default=4)
    ap.add_argument("--rate", type=float, default=10.0)
    ap.add_argument("--policies", default="none,latest")
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--tag", default="")
    args = ap.parse_args()
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(args.repeat):
            for p in args.policies.split(","):
                run = one(args, p, Path(tmp) / f"{p}_{k}")
                run["round"] = k
                runs.append(run)
                fr = sum(x["frames"] for x in run["robots"])
                ates = ", ".join(f"{x['vo_ate_m']:.2f}" for x in run["robots"])
                dr = sum(x["dropped"] for x in run["robots"])
                print(f"round {k} {p:7s}: CPU {run['cpu_s']:.1f} s, wall {run['wall_s']:.1f} s; dropped {dr} of "
                      f"{fr} frames; VO {min(x['vo_fps'] for x in run['robots']):.2f}-"
                      f"{max(x['vo_fps'] for x in run['robots']):.2f} frames/s processed; largest lag "
                      f"{max(x['seconds_behind_max'] for x in run['robots']):.1f} s; keyframes "
                      f"{sum(x['keyframes'] for x in run['robots'])}; each robot's VO ATE "
                      f"{ates} m; merged keyframe ATE "
                      f"{run['merged_keyframe_ate_m']:.3f} m; {run['closures_accepted']} closures accepted",
                      flush=True)
    cmd = {"kitti": args.kitti, "sequence": args.sequence, "robots": args.robots, "rate": args.rate}
    save(f"camera_rate{'_' + args.tag if args.tag else ''}", {"command": cmd, "runs": runs})


if __name__ == "__main__":
    main()
