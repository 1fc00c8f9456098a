"""The runner's fault-free fleet time, this code against another checkout (e.g. the commit before the pipelined
add-queries), alternating runs in one invocation: ``mrslam run`` with VO live on the same robots' frames.

    python benchmarks/bench_pipeline.py --kitti ROOT --robot-frames 0:150,100:250,200:350,300:450 \
        --baseline-code OLD_CHECKOUT [--repeat 2]

Prints each run's fleet time (report.json's ``wall_s``: VO and add-queries), the whole command's wall time and
the accepted closures, and the mean fleet-time ratio this / baseline.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from _common import ROOT, mrslam_run, save


def _run(code: Path, args, out: Path) -> dict:
    rep, wall = mrslam_run(["--kitti", args.kitti, "--sequence", args.sequence, "--robot-frames", args.robot_frames],
                           out, code, what=str(code))
    return {"fleet_s": round(rep["wall_s"], 1), "wall_s": round(wall, 1), "accepted": rep["closures"]["accepted"]}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--kitti", required=True)
    ap.add_argument("--sequence", default="00")
    ap.add_argument("--robot-frames", required=True)
    ap.add_argument("--baseline-code", required=True, help="another checkout of the project")
    ap.add_argument("--repeat", type=int, default=2)
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="mrslam-pipeline-"))
    codes = {"baseline": Path(a.baseline_code).resolve(), "this": ROOT}
    res: dict[str, list] = {k: [] for k in codes}
    for i in range(a.repeat):
        for name, code in codes.items():
            res[name].append(_run(code, a, tmp / f"{name}_{i}"))
            print(name, i, res[name][-1], flush=True)
    mean = {k: sum(r["fleet_s"] for r in v) / len(v) for k, v in res.items()}
    ratio = round(mean["this"] / mean["baseline"], 3)
    print(f"fleet time, this / baseline: {ratio}", flush=True)
    save("pipeline", {"kitti": a.kitti, "robot_frames": a.robot_frames, "baseline_code": str(a.baseline_code),
                      "runs": res, "fleet_time_ratio": ratio})


if __name__ == "__main__":
    main()
