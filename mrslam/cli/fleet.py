"""``mrslam fleet``: a fleet's credentials (``secret``: the shared secret; ``certs``: a CA and TLS certificates) and
``status`` (what a running fleet is doing)."""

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
    st = fsub.add_parser("status", help="a running fleet's members, keyframes, closures and components")
    st.add_argument("--fleet", required=True, metavar="NAME")
    st.add_argument("--secret", required=True, metavar="FILE")
    st.add_argument("--connect", required=True, metavar="HOST:PORT,...", help="one or more members' endpoints")
    st.add_argument("--tls", metavar="DIR", help="the fleet's TLS directory (uses observer.cert.pem)")
    st.add_argument("--timeout", type=float, default=3.0, metavar="S")
    st.add_argument("--json", action="store_true")
    st.set_defaults(func=status)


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


def status(args: argparse.Namespace) -> int:
    import json

    from mrslam.fleet.status import fleet_status, format_status

    st = fleet_status(args.fleet, args.secret, [x for x in args.connect.split(",") if x], args.tls or "",
                      args.timeout)
    print(json.dumps(st, indent=1) if args.json else format_status(st))
    return 0
