"""Standalone robots at the camera's rate under each drop policy (issue 38): ``mrslam run --live --rate HZ``, the
policies alternating (``--repeat``) so that the machine's load hits them alike.

Per run: every process's CPU (user + system, RUSAGE_CHILDREN), the wall time; per robot its camera pace
(report.json ``camera_pace``: frames processed and dropped, the VO's rate, the largest lag, kept_up), its VO's
keyframes and trajectory error (vo.json), the time its intermediate alignments and output rewrites took
(report.json ``alignments``, ``output_writes``); robot 0's merged keyframe ATE and accepted closures.
``--baseline-code DIR`` (an older copy: mrslam, place_recognition, backend) runs each policy with that code
too, alternating with this one.

    python benchmarks/bench_camera_rate.py --kitti SIM00 --sequence 00 --vocabulary V [--robots 4] [--rate 10]
        [--policies none,latest] [--repeat 1] [--baseline-code DIR] [--tag whole00]
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from _common import ROOT, children_cpu_s, mrslam_run, save


def one(args, policy: str, out: Path, code: Path = ROOT) -> dict:
    c0 = children_cpu_s()
    argv = ["--kitti", args.kitti, "--sequence", args.sequence, "--robots", str(args.robots), "--whole", "--live",
            "--rate", str(args.rate), "--linger", "5", "--drop-policy", policy, "--vocabulary", args.vocabulary]
    rep, wall = mrslam_run(argv, out, code, what=f"drop policy {policy}")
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
                       "wall_s": rr["wall_s"], "alignments": len(rr["alignments"]),
                       "alignment_s": round(sum(a["s"] for a in rr["alignments"]), 2),
                       "output_writes": rr["output_writes"]["count"],
                       "output_write_s": round(rr["output_writes"]["s"], 2)})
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
    ap.add_argument("--baseline-code", help="also run this copy of the code, alternating")
    ap.add_argument("--tag", default="")
    args = ap.parse_args()
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(args.repeat):
            for p, code in [(p, c) for p in args.policies.split(",")
                            for c in [ROOT] + ([Path(args.baseline_code)] if args.baseline_code else [])]:
                run = one(args, p, Path(tmp) / f"{p}_{k}", code)
                run["round"], run["code"] = k, "current" if code == ROOT else "baseline"
                runs.append(run)
                fr = sum(x["frames"] for x in run["robots"])
                ates = ", ".join(f"{x['vo_ate_m']:.2f}" for x in run["robots"])
                dr = sum(x["dropped"] for x in run["robots"])
                n = len(run["robots"])
                print(f"round {k} {run['code']:8s} {p:7s}: CPU {run['cpu_s']:.1f} s, wall {run['wall_s']:.1f} s; "
                      f"dropped {dr} of "
                      f"{fr} frames; VO {min(x['vo_fps'] for x in run['robots']):.2f}-"
                      f"{max(x['vo_fps'] for x in run['robots']):.2f} frames/s processed; largest lag "
                      f"{max(x['seconds_behind_max'] for x in run['robots']):.1f} s; keyframes "
                      f"{sum(x['keyframes'] for x in run['robots'])}; each robot's VO ATE "
                      f"{ates} m; merged keyframe ATE "
                      f"{run['merged_keyframe_ate_m']:.3f} m; {run['closures_accepted']} closures accepted; "
                      f"per robot alignments {sum(x['alignment_s'] for x in run['robots']) / n:.1f} s, "
                      f"rewrites {sum(x['output_write_s'] for x in run['robots']) / n:.1f} s",
                      flush=True)
    cmd = {"kitti": args.kitti, "sequence": args.sequence, "robots": args.robots, "rate": args.rate,
           "baseline_code": args.baseline_code}
    save(f"camera_rate{'_' + args.tag if args.tag else ''}", {"command": cmd, "runs": runs})


if __name__ == "__main__":
    main()
