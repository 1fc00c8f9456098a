"""``mrslam eval``: a run directory against a reference (default: centralized, replayed)."""

from __future__ import annotations

import argparse
import json


def add(sub, common) -> None:
    ev = sub.add_parser("eval", help="relative precision/recall, closures, ATE/RPE, bytes of a run directory")
    ev.add_argument("run", metavar="RUNDIR")
    ev.add_argument("--reference", metavar="RUNDIR_CENTRALIZED",
                    help="reference run (default: centralized, replayed from the run's persisted keyframes)")
    ev.add_argument("--json", action="store_true")
    ev.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from mrslam.eval.run_eval import evaluate_run, print_eval

    ev = evaluate_run(args.run, args.reference)
    if args.json:
        print(json.dumps(ev, indent=2, default=float))
    else:
        print_eval(ev)
    return 0
