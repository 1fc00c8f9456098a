"""The runner's lossy run (issue 37): ``mrslam run`` with its VO live, fault-free against loss + delay on every
link, on the same robots' frames, in one invocation (the machine's load is shared alike). Prints each run's fleet
time (VO and add-queries), accepted closures, retries and final timeouts, and the ratios to the fault-free run.

    mrslam simulate --trajectory ../shared/data/kitti/poses/00.txt --out ROOT --frames 0:450
    python benchmarks/bench_lossy_run.py --kitti ROOT --robot-frames 0:150,100:250,200:350,300:450
        [--drop-rate 0.1] [--delay 50] [--retries 3] [--hedge 1,2]

The replay scheduler issues the fleet's add-queries in dataset-time order, their lookups (partial queries) one
at a time and each one's full queries overlapping the next lookups (deterministic, the replay's bytes), so a
lost partial query's wait adds to the run; ``--retries`` compares re-send counts.
"""

from __future__ import annotations

import argparse
import itertools
import tempfile
from pathlib import Path

from _common import mrslam_run, save


def _run(args, out: Path, sets: list[str]) -> dict:
    argv = ["--kitti", args.kitti, "--sequence", args.sequence, "--robot-frames", args.robot_frames]
    rep, wall = mrslam_run(argv + [x for s in sets for x in ("--set", s)], out)
    return {"sets": sets, "wall_s": round(wall, 1), "fleet_s": round(rep["wall_s"], 1),
            "accepted": rep["closures"]["accepted"], "verified": rep["closures"]["verified"],
            "retries": rep["faults"].get("retries"), "final_timeouts": rep.get("query_timeouts"),
            **lookups(out)}


def lookups(out: Path) -> dict:
    """From a run directory's queries.jsonl: the add-queries, the sum of their lookups' times (t_rd: what the
    runner does one at a time) and their bytes per add-query by message type (the querier's view)."""
    from mrslam.io.rundir import read_run_dir

    adds = [q for q in read_run_dir(out).queries() if q.get("ev") == "add"]
    by: dict[str, float] = {}
    for q in adds:
        for k, v in q["bytes"].items():
            by[k] = by.get(k, 0) + v
    return {"add_queries": len(adds), "lookup_s_sum": round(sum(q["times"].get("t_rd", 0.0) for q in adds), 1),
            "bytes_per_add_query": {k: round(v / max(1, len(adds))) for k, v in by.items()}}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--kitti", required=True)
    ap.add_argument("--sequence", default="00")
    ap.add_argument("--robot-frames", required=True)
    ap.add_argument("--drop-rate", type=float, default=0.1)
    ap.add_argument("--delay", type=float, default=50.0)
    ap.add_argument("--retries", default="3")
    ap.add_argument("--hedge", default="1,2")
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="mrslam-lossy-run-"))
    loss = [f"net.drop_rate={a.drop_rate}", f"net.delay_ms={a.delay}"]
    _run(a, tmp / "warmup", [])  # (the first run of a root pays for caches: the vocabulary, the OS's files)
    res = {"free": _run(a, tmp / "free", [])}
    print("free", res["free"], flush=True)
    for r, h in itertools.product(a.retries.split(","), a.hedge.split(",")):
        name = f"loss_retries{r}_hedge{h}"
        res[name] = _run(a, tmp / name, [*loss, f"net.retries={r}", f"net.hedged_copies={h}"])
        print(name, res[name], flush=True)
    # a second fault-free run last: the ratios are to the mean of the two (the machine's load drifts)
    res["free_again"] = _run(a, tmp / "free_again", [])
    print("free_again", res["free_again"], flush=True)
    base = {k: (res["free"][k] + res["free_again"][k]) / 2 for k in ("fleet_s", "wall_s", "accepted")}
    for name, x in res.items():
        if name.startswith("loss"):
            x["fleet_ratio"] = round(x["fleet_s"] / base["fleet_s"], 2)
            x["wall_ratio"] = round(x["wall_s"] / base["wall_s"], 2)
            x["closures_ratio"] = round(x["accepted"] / max(1, res["free"]["accepted"]), 3)
            print(name, {k: x[k] for k in ("fleet_ratio", "wall_ratio", "closures_ratio")}, flush=True)
    save("lossy_run", {"kitti": a.kitti, "robot_frames": a.robot_frames, "drop_rate": a.drop_rate,
                       "delay_ms": a.delay, "runs": res})


if __name__ == "__main__":
    main()
