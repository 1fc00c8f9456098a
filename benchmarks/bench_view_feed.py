"""The live view's cost per keyframe in ``mrslam run`` (issue 38): the runner decoding each keyframe's image
against the robot handing it a thumbnail made from the image its VO already read.

Replays a finished run directory's keyframes (RUNDIR/robots/robot_<r>/map) through the runner's feed
(:class:`mrslam.fleet.viewfeed.RunViewFeed`) into a recording in a temporary folder, in rounds that alternate
the two ways, and prints the CPU per keyframe (``time.process_time``: this one process, one thread):

- decode: the event without a thumbnail, the feed decodes the dataset's left image (the code before);
- thumbnail: the robot's part first (the left image it holds, :func:`mrslam.fleet.viewfeed.write_thumbnail`:
  resize, JPEG, atomic write), then the event with it (the runner reads the bytes and logs them).

The images are decoded once before the rounds for the robot's part (a robot has them in memory already).

    python benchmarks/bench_view_feed.py --run RUNDIR [--rounds 3] [--tag T]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from _common import save


def _events(run: Path) -> list[tuple[int, int, int, float]]:
    """(robot, keyframe, frame, data time) of every keyframe of the run, robot by robot."""
    out = []
    for d in sorted((run / "robots").glob("robot_*")):
        r = int(d.name.split("_")[1])
        idx = json.loads((d / "map" / "index.json").read_text())["keyframes"]
        t0 = idx[0]["t"] if idx else 0.0
        out += [(r, int(e["index"]), int(e["frame"]), float(e["t"]) - t0) for e in idx]
    return out


def one_round(staged: Path, seq, events, images, thumbs: bool, tmp: Path) -> dict:
    """All keyframes through a fresh feed; CPU seconds of the robots' part and of the runner's. ``staged``: a
    copy of the run's layout (its keyframe maps linked) where the robots' thumbnails go, never into RUNDIR."""
    from mrslam.fleet.viewfeed import RunViewFeed, write_thumbnail
    from mrslam.viz import FleetView

    robots = 1 + max(e[0] for e in events)
    view = FleetView("bench", robots, [tmp / f"{'thumb' if thumbs else 'decode'}-{time.monotonic_ns()}.rrd"])
    feed = RunViewFeed(view, seq, staged)
    robot_s = runner_s = 0.0
    for r, k, f, dt in events:
        ev = {"ev": "kf", "kf": k, "frame": f, "dt": dt}
        if thumbs:
            c0 = time.process_time()
            ev["view"] = write_thumbnail(staged / f"robot_{r}", k, images[(r, k)])
            robot_s += time.process_time() - c0
        c0 = time.process_time()
        feed.on_event(r, ev)
        runner_s += time.process_time() - c0
    view.close()
    return {"robot_s": robot_s, "runner_s": runner_s}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", required=True, help="a finished mrslam run directory (KITTI images)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--tag", default="")
    a = ap.parse_args()
    import cv2

    cv2.setNumThreads(1)
    from mrslam.fleet.viewfeed import left_image
    from mrslam.io import KittiSequence
    from mrslam.io.fleetspec import FleetSpec

    run = Path(a.run)
    spec = FleetSpec.load(run / "fleet.json")
    seq = KittiSequence.open(spec.root, spec.sequence)
    events = _events(run)
    images = {(r, k): left_image(seq, f) for r, k, f, _dt in events}
    rows = {"decode": [], "thumbnail": []}
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        for r in {e[0] for e in events}:  # the staging folder holds links to the run's keyframe maps
            (tmp / "robots" / f"robot_{r}").mkdir(parents=True)
            (tmp / "robots" / f"robot_{r}" / "map").symlink_to((run / "robots" / f"robot_{r}" / "map").resolve())
        for i in range(a.rounds):
            for way in (("decode", "thumbnail") if i % 2 == 0 else ("thumbnail", "decode")):
                got = one_round(tmp / "robots", seq, events, images, way == "thumbnail", tmp)
                rows[way].append(got)
                print(f"round {i} {way}: runner {1e3 * got['runner_s'] / len(events):.2f} ms per keyframe, "
                      f"robot {1e3 * got['robot_s'] / len(events):.2f} ms", flush=True)
    n = len(events)
    best = {w: min(rows[w], key=lambda x: x["runner_s"] + x["robot_s"]) for w in rows}
    summary = {w: {"runner_ms_per_keyframe": round(1e3 * b["runner_s"] / n, 3),
                   "robot_ms_per_keyframe": round(1e3 * b["robot_s"] / n, 3)} for w, b in best.items()}
    tot = {w: summary[w]["runner_ms_per_keyframe"] + summary[w]["robot_ms_per_keyframe"] for w in summary}
    print(f"{n} keyframes; best round of each: decode {summary['decode']}, thumbnail {summary['thumbnail']}; "
          f"total per keyframe thumbnail / decode = {tot['thumbnail'] / tot['decode']:.3f}")
    save(f"view_feed{'_' + a.tag if a.tag else ''}", {"run": str(run), "keyframes": n, "rounds": rows,
                                                      "best": summary})


if __name__ == "__main__":
    main()
