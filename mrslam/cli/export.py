"""``mrslam export RUNDIR --rosbag2 OUT``: a finished run as a ROS 2 bag (:mod:`mrslam.io.rosbag`)."""

from __future__ import annotations

import argparse


def add(sub, _common) -> None:
    ex = sub.add_parser("export", help="a finished run as a ROS 2 bag (Foxglove, RViz)")
    ex.add_argument("rundir")
    ex.add_argument("--rosbag2", required=True, metavar="OUT", help="the bag to write (a new directory)")
    ex.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap")
    ex.set_defaults(func=export)


def export(args: argparse.Namespace) -> int:
    from mrslam.io.rosbag import export_rosbag2
    from mrslam.optional import require
    from mrslam.vo.keyframe import MapStore

    require("rosbags.rosbag2", "mrslam export --rosbag2")

    counts = export_rosbag2(args.rundir, args.rosbag2, args.storage, keyframes=MapStore)
    print(f"wrote {args.rosbag2} ({args.storage}): " + ", ".join(f"{t} {n}" for t, n in sorted(counts.items())))
    return 0
