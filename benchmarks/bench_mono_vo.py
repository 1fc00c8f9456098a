"""Monocular VO speed on one core (OpenCV one thread, the process pinned to one CPU where the OS allows) and
accuracy on the real KITTI 00 left images 500-799 (../shared/data/kitti_mono, or MRSLAM_DATA); another stretch
with ``--kitti --sequence --frames`` (the held-out check: ``--kitti ../shared/data/kitti_mono07 --sequence 07
--frames 0:160``, saved as mono_vo_vs_baseline_07_0-160).

Targets: >= 20 frames/s at 1241x376 (issue 38; issue 20's was 10); every frame tracked or the loss said; ATE
after Sim(3) alignment <= 1 % of the 198 m travelled. Images are decoded before timing: VO time only.

``--baseline-code DIR`` (an older copy: mrslam, place_recognition, backend) runs that too, each code in a process
of its own, alternating ``--repeat`` times: frames/s by the wall clock and by the process's CPU time (the best
round of each), the ratio, and whether the two trajectories are the same to the bit.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path

if "--code" in sys.argv:  # a baseline's own copy of the code, before anything imports mrslam
    sys.path.insert(0, sys.argv[sys.argv.index("--code") + 1])
import cv2  # noqa: E402
from _common import ROOT, save  # noqa: E402

if "--code" in sys.argv:
    sys.path.insert(0, sys.argv[sys.argv.index("--code") + 1])

from mrslam.config import Config  # noqa: E402
from mrslam.io import KittiSequence  # noqa: E402
from mrslam.vo.mono import MonoVO  # noqa: E402
from mrslam.vo.run import mono_report  # noqa: E402


def measure(root: str, sequence: str, frames_ab: str) -> dict:
    cv2.setNumThreads(1)
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    seq = KittiSequence.open(root, sequence)
    a, b = (int(x) for x in frames_ab.split(":"))
    frames = [seq.read(int(i)) for i in seq.ids_in(a, b)]
    c = seq.calib
    vo = MonoVO(c.K, c.width, c.height, Config().vo)
    lost = []
    c0 = time.process_time()
    for f in frames:
        r = vo.process(f)
        if r.status == "lost":
            lost.append(r.message)
    vo.finish()
    cpu = time.process_time() - c0
    fr, P, seg = vo.trajectory()
    rep = mono_report(seq, list(fr), list(P), list(seg))
    digest = hashlib.sha256(json.dumps([list(map(int, fr)), [p.tolist() for p in P]]).encode()).hexdigest()[:16]
    return {"frames": len(frames), "fps_one_core": len(frames) / vo.stats.seconds, "cpu_fps": len(frames) / cpu,
            "tracked": len(fr), "losses": lost, "keyframes": vo.stats.keyframes, "ba_s": vo.t_ba,
            "vo_s": vo.stats.seconds, "trajectory_sha256": digest, "width": c.width, "height": c.height, **rep}


def show(r: dict) -> None:
    print(f"mono VO on one core: {r['fps_one_core']:.1f} frames/s ({r['cpu_fps']:.1f} by CPU time) over "
          f"{r['frames']} frames at {r['width']}x{r['height']} (bundle adjustment {r['ba_s']:.1f} s of "
          f"{r['vo_s']:.1f} s); {r['tracked']} tracked, {r['keyframes']} keyframes, {len(r['losses'])} losses "
          f"{r['losses']}")
    print(f"ATE after Sim(3) alignment {r['ate_sim3_m']:.2f} m = {r['ate_sim3_pct']:.2f} % of "
          f"{r['path_length_m']:.1f} m; scale drift {r['scale_drift']:.3f}; targets >= 20 frames/s (issue 38), <= 1 %")


def main() -> None:
    ap = argparse.ArgumentParser()
    default = os.environ.get("MRSLAM_DATA", str(ROOT.parent / "shared" / "data")) + "/kitti_mono"
    ap.add_argument("--kitti", default=default)
    ap.add_argument("--sequence", default="00")
    ap.add_argument("--frames", default="500:800")
    ap.add_argument("--baseline-code", help="also run this copy of the code, alternating (speed ratio)")
    ap.add_argument("--repeat", type=int, default=1, help="with --baseline-code: rounds (speed: the best of each)")
    ap.add_argument("--code", help=argparse.SUPPRESS)
    ap.add_argument("--json", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    # (another stretch, e.g. the held-out KITTI 07 0:160 in kitti_mono07, is saved under its own name)
    tag = ("" if (args.sequence, args.frames) == ("00", "500:800")
           else f"_{args.sequence}_{args.frames.replace(':', '-')}")
    if args.json:
        print(json.dumps(measure(args.kitti, args.sequence, args.frames)))
        return
    if not args.baseline_code:
        r = measure(args.kitti, args.sequence, args.frames)
        show(r)
        save("mono_vo" + tag, {k: v for k, v in r.items() if k not in ("width", "height", "vo_s")})
        return

    def child(code: str) -> dict:
        out = subprocess.run([sys.executable, __file__, "--kitti", args.kitti, "--sequence", args.sequence,
                              "--frames", args.frames, "--json", "--code", code], capture_output=True, text=True,
                             check=True)
        return json.loads(out.stdout.strip().splitlines()[-1])

    runs: dict[str, list[dict]] = {"current": [], "baseline": []}
    for _ in range(args.repeat):
        runs["current"].append(child(str(ROOT)))
        runs["baseline"].append(child(str(Path(args.baseline_code).resolve())))
    res = {}
    for key, rs in runs.items():
        res[key] = {**rs[0], "fps_one_core": max(r["fps_one_core"] for r in rs),
                    "cpu_fps": max(r["cpu_fps"] for r in rs)}
        print(key)
        show(res[key])
    res["speed_ratio"] = res["current"]["fps_one_core"] / res["baseline"]["fps_one_core"]
    res["cpu_speed_ratio"] = res["current"]["cpu_fps"] / res["baseline"]["cpu_fps"]
    res["same_trajectory"] = res["current"]["trajectory_sha256"] == res["baseline"]["trajectory_sha256"]
    print(f"speed current/baseline: {res['speed_ratio']:.2f} (wall), {res['cpu_speed_ratio']:.2f} (CPU time); "
          f"the same trajectory to the bit: {res['same_trajectory']}")
    save("mono_vo_vs_baseline" + tag, {"sequence": args.sequence, "frames": args.frames, **res})


if __name__ == "__main__":
    main()
