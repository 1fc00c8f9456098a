"""``mrslam view RUNDIR``: replay a finished run's recording (``RUNDIR/run.rrd``) in rerun's viewer."""

from __future__ import annotations

import argparse
import subprocess
from pathlib import Path


def add(sub, common) -> None:
    vw = sub.add_parser("view", parents=[common], help="open a run's recording (run.rrd) in rerun's viewer")
    vw.add_argument("run", metavar="RUNDIR", help="a run directory (its run.rrd and robots' recordings), or an .rrd")
    g = vw.add_mutually_exclusive_group()
    g.add_argument("--summary", action="store_true",
                   help="print each entity path's row count instead of opening a viewer")
    g.add_argument("--web", action="store_true", help="serve rerun's web viewer on 127.0.0.1 instead of a window")
    vw.set_defaults(func=view)


def recordings(run: Path) -> list[Path]:
    """The recordings of a run directory: run.rrd, and each standalone robot's (robot_<r>/run.rrd)."""
    from mrslam.viz import ViewError

    if run.is_file():
        return [run]
    if not run.is_dir():
        raise ViewError(f"{run}: no such run directory")
    found = ([run / "run.rrd"] if (run / "run.rrd").is_file() else []) + sorted(run.glob("robot_*/run.rrd"))
    if not found:
        raise ViewError(f"{run}: no recording (run.rrd) here; runs record one when the viz extra is installed "
                        "(pip install -e '.[viz]')")
    return found


def view(args: argparse.Namespace) -> int:
    from mrslam.viz import rerun_executable, summary

    files = recordings(Path(args.run))
    if args.summary:
        for f in files:
            print(f"{f}:")
            for path, rows in sorted(summary(f).items()):
                print(f"  {path}  {rows}")
        return 0
    cmd = [rerun_executable(), *map(str, files)]
    if args.web:
        cmd += ["--serve-web", "--bind", "127.0.0.1"]
    return subprocess.call(cmd)
