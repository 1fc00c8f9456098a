"""``mrslam fleet``: a fleet's credentials (``secret``: the shared secret; ``certs``: a CA and TLS certificates)."""

from __future__ import annotations

import argparse


def add(sub, _common) -> None:
    fl = sub.add_parser("fleet", help="fleet credentials")
    fsub = fl.add_subparsers(dest="fleet_command", required=True)
    se = fsub.add_parser("secret", help="write a new fleet secret (mode 0600) to share with every member")
    se.add_argument("file")
    se.set_defaults(func=secret)
    ce = fsub.add_parser("certs", help="make a fleet CA and one TLS certificate per robot")
    ce.add_argument("dir")
    ce.add_argument("--robots", type=int, required=True, metavar="N")
    ce.add_argument("--hosts", metavar="IP,...", help="also valid for these addresses (besides 127.0.0.1)")
    ce.add_argument("--days", type=int, default=365)
    ce.set_defaults(func=certs)


def secret(args: argparse.Namespace) -> int:
    from mrslam.net.transport import write_auth

    write_auth(args.file)
    print(f"wrote a new fleet secret to {args.file} (mode 0600): give it to every member, e.g. over ssh")
    return 0


def certs(args: argparse.Namespace) -> int:
    from mrslam.net.certs import make_fleet_certs

    files = make_fleet_certs(args.dir, args.robots, [h for h in (args.hosts or "").split(",") if h], args.days)
    print(f"wrote {len(files)} files to {args.dir}: give ca.pem and robot_<r>.cert.pem + robot_<r>.key.pem to robot r "
          "(keep ca.key.pem off the robots)")
    return 0
