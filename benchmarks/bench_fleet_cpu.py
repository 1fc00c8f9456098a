"""A whole fleet's CPU (issue 38): ``mrslam run`` as a user runs it, its CPU seconds per frame and by role.

Each run is ``python -m mrslam run --kitti ROOT --sequence SEQ --robots N --whole --vocabulary V`` in a process
of its own; its CPU is every process's user + system time (the runner's children, ``resource.RUSAGE_CHILDREN``
around the run), the fleet's rate the report's ``fleet_fps`` (frames over the VO and add-queries' wall time). The
report's ``cpu_s`` (each process's own accounting: the VO loop, the queries served per type, the add-queries,
start-up, the runner) splits it by role when the code has it. ``--baseline-code DIR`` (an older copy: mrslam,
place_recognition, backend) runs that code too, alternating, on the same render: CPU ratios in one session.

    python benchmarks/bench_fleet_cpu.py --kitti ROOT --sequence 00 --vocabulary V.npz [--robots 4]
        [--baseline-code DIR] [--repeat 1] [--tag T]

4 cameras at 10 Hz on 2 cores leave 50 ms of CPU per frame (40 frames/s over the fleet, 1.0x real time).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

from _common import ROOT, children_cpu_s, mrslam_run, save


def one_run(code: Path, a, out: Path) -> dict:
    """One ``mrslam run`` with ``code`` on the import path: its CPU, wall time and report figures."""
    argv = ["--kitti", str(Path(a.kitti).resolve()), "--sequence", a.sequence, "--vocabulary",
            str(Path(a.vocabulary).resolve()), "--robots", str(a.robots), "--whole"]
    c0 = children_cpu_s()
    rep, wall = mrslam_run(argv, out, code)
    cpu = children_cpu_s() - c0
    c, acc = rep["closures"], rep.get("accuracy") or {}
    row = {"cpu_s": round(cpu, 2), "cpu_per_frame_ms": round(1e3 * cpu / rep["frames"], 2),
           "process_wall_s": round(wall, 1), "fleet_fps": round(rep["fleet_fps"], 2),
           "real_time_factor": round(rep["fleet_fps"] / (10.0 * a.robots), 3), "frames": rep["frames"],
           "keyframes": rep["keyframes"], "verifications": c["verifications"], "accepted": c["accepted"],
           "accepted_wrong": c.get("accepted_wrong"), "ate_keyframes_aligned_m": acc.get("ate_keyframes_aligned_m")}
    if rep.get("cpu_s"):
        row["by_role"] = {"runner_s": rep["cpu_s"]["runner_s"], **rep["cpu_s"]["robots_by_role_s"]}
    return row


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--kitti", required=True)
    ap.add_argument("--sequence", default="00")
    ap.add_argument("--vocabulary", required=True)
    ap.add_argument("--robots", type=int, default=4)
    ap.add_argument("--baseline-code", help="also run this copy of the code, alternating")
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--tag", default="")
    a = ap.parse_args()
    codes = {"current": ROOT}
    if a.baseline_code:
        codes["baseline"] = Path(a.baseline_code).resolve()
    runs: dict[str, list] = {k: [] for k in codes}
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(a.repeat):
            for name, code in (codes.items() if i % 2 == 0 else reversed(codes.items())):
                row = one_run(code, a, Path(tmp) / f"{name}_{i}")
                runs[name].append(row)
                print(f"{name} round {i}: {row['cpu_s']:.1f} CPU-s = {row['cpu_per_frame_ms']:.1f} ms per frame, "
                      f"{row['fleet_fps']:.1f} frames/s over the fleet ({row['real_time_factor']:.2f}x real time), "
                      f"{row['accepted']} of {row['verifications']} verifications accepted, "
                      f"{row['accepted_wrong']} wrong, ATE {row['ate_keyframes_aligned_m']}", flush=True)
                if "by_role" in row:
                    print("  by role (s): " + ", ".join(f"{k} {v:.1f}" for k, v in row["by_role"].items()))
    res = {"command": " ".join(sys.argv[1:]), "runs": runs}
    if a.baseline_code:
        best = {k: min(r["cpu_s"] for r in v) for k, v in runs.items()}
        res["cpu_ratio_baseline_over_current"] = round(best["baseline"] / best["current"], 3)
        print(f"CPU, the best of each: baseline {best['baseline']:.1f} s / current {best['current']:.1f} s = "
              f"{res['cpu_ratio_baseline_over_current']:.3f}x")
    save("fleet_cpu" + (f"_{a.tag}" if a.tag else ""), res)


if __name__ == "__main__":
    main()
