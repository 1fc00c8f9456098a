"""Where a fleet's time goes, per stage (issue 38): ``mrslam run`` sampled by py-spy in every process.

py-spy (``pip install py-spy``; not a dependency of mrslam) samples the Python stacks of the runner and of every
robot process (``--subprocesses``) at ``--rate`` Hz. Each sample goes to the first stage of STAGES whose function
is on its stack; samples of waiting threads are left out (a zenoh callback thread parked in native code shows as
a bare ``Thread.run``; queues, conditions, events and sleeps are waits). The shares are of the busy samples of
the robots (the runner apart); py-spy samples by the wall clock, so on a loaded machine a stage that waits for a
core counts as busy too: compare stages within one run. The CPU itself, by role: ``bench_fleet_cpu.py``
(report.json's ``cpu_s``; over a whole render of KITTI 00 py-spy gave the VO 82 % of the robots' busy samples,
their own CPU accounting 68 % of the robots' CPU, 60 % of the fleet's).

    python benchmarks/bench_fleet_profile.py --kitti ROOT --sequence 00 --vocabulary V.npz [--robots 4]
        [--robot-frames 0:150,...] [--rate 50] [--py-spy PATH]
"""

from __future__ import annotations

import argparse
import collections
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from _common import save

# (stage, functions any of which on the stack puts a sample there), first match wins: the inner stages first
STAGES = [
    ("import", ("_find_and_load",)),
    ("vo: image decode", ("KittiSequence._image", "read_grey", "StereoFrame.right")),
    ("vo: ORB (left)", ("left_features",)),
    ("vo: stereo matching (right ORB, disparities)", ("StereoVO._stereo",)),
    ("vo: projection matching", ("StereoVO._match_projected", "StereoVO._match_global")),
    ("vo: PnP", ("StereoVO._pnp",)),
    ("vo: keyframe insertion (map, BoW, hooks)", ("StereoVO._make_keyframe",)),
    ("vo: monocular", ("MonoVO._process", "MonoVO.finish")),
    ("vo: other", ("run_vo",)),
    ("serving: verification", ("RobotServices.on_full",)),
    ("serving: partial queries", ("RobotServices.on_partial", "RobotServices.on_local", "RobotServices.on_postings")),
    ("add-query", ("RobotNode.add_query", "SchemeEngine.add_query")),
    ("alignment (back end)", ("GraphCollector.align", "align_graph")),
    ("signatures", ("SigningKeys.sign", "SigningKeys.verify")),
    ("serialisation", ("encode", "decode", "Endpoint._encode", "Endpoint._decode")),
    ("keyframe map writes and reads", ("MapStore.append", "MapStore.load", "Keyframe.to_bytes", "Keyframe.from_bytes")),
    ("run directory writes", ("write_run", "write_run_dir")),
]
WAITS = ("Condition.wait", "Queue.get", "Event.wait", "sleep", "select", "_wait_for_tstate_lock",
         "Semaphore.acquire", "Thread.join", "poll")


def classify(raw: Path) -> dict:
    """Busy samples per stage, robots and runner apart, from py-spy's raw (collapsed) output."""
    out = {"robots": collections.Counter(), "runner": collections.Counter()}
    waits = collections.Counter()
    for line in raw.read_text().splitlines():
        stack, _, n = line.rpartition(" ")
        frames = stack.split(";")
        who = "robots" if len(frames) > 1 and "mrslam.fleet.process" in frames[1] else "runner"
        names = [f.split(" (")[0] for f in frames[1:] if not f.startswith("process ")]
        if not names or names[-1] == "Thread.run" or any(nm.endswith(w) for w in WAITS for nm in names[-3:]):
            waits[who] += int(n)
            continue
        stage = next((s for s, fns in STAGES if any(nm in fns for nm in names)), "other")
        out[who][stage] += int(n)
    return {who: {"busy_samples": sum(c.values()), "waiting_samples": waits[who],
                  "stages": {s: round(100 * k / max(sum(c.values()), 1), 1) for s, k in c.most_common()}}
            for who, c in out.items()}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--kitti", required=True)
    ap.add_argument("--sequence", default="00")
    ap.add_argument("--vocabulary", required=True)
    ap.add_argument("--robots", type=int, default=4)
    ap.add_argument("--robot-frames", default=None)
    ap.add_argument("--rate", type=int, default=50)
    ap.add_argument("--py-spy", default=shutil.which("py-spy"))
    a = ap.parse_args()
    if not a.py_spy:
        sys.exit("py-spy not found: pip install py-spy (or --py-spy PATH)")
    with tempfile.TemporaryDirectory() as tmp:
        raw = Path(tmp) / "stacks.txt"
        cmd = [a.py_spy, "record", "--subprocesses", "--rate", str(a.rate), "--format", "raw", "-o", str(raw), "--",
               sys.executable, "-m", "mrslam", "run", "--kitti", a.kitti, "--sequence", a.sequence,
               "--vocabulary", a.vocabulary, "--out", str(Path(tmp) / "run")]
        cmd += ["--robot-frames", a.robot_frames] if a.robot_frames else ["--robots", str(a.robots), "--whole"]
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        res = classify(raw)
    res["command"] = " ".join(cmd[cmd.index("run"):])
    for who in ("robots", "runner"):
        r = res[who]
        print(f"{who}: {r['busy_samples']} busy samples ({r['waiting_samples']} waiting, left out)")
        for s, pct in r["stages"].items():
            print(f"  {pct:5.1f} %  {s}")
    save("fleet_profile", res)


if __name__ == "__main__":
    main()
