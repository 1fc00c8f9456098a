"""``mrslam robot``: one robot of a fleet without a runner (:mod:`mrslam.fleet.standalone`); ``mrslam fleet
secret``: a new fleet secret."""

from __future__ import annotations

import argparse

from mrslam.cli._common import add_dataset_args, frame_range
from mrslam.errors import DatasetError


def add(sub, common) -> None:
    ro = sub.add_parser("robot", parents=[common], help="one robot of a fleet, standalone (no runner)")
    add_dataset_args(ro)
    ro.add_argument("--id", type=int, required=True, metavar="R", help="this robot's id, 0..robots-1")
    ro.add_argument("--robots", type=int, required=True, metavar="N", help="the fleet's size (its ids 0..N-1)")
    ro.add_argument("--frames", metavar="A:B", help="this robot's frames (default: the whole sequence)")
    ro.add_argument("--vocabulary", required=True, metavar="FILE",
                    help="the fleet's vocabulary (the same file on every robot)")
    ro.add_argument("--fleet", required=True, metavar="NAME", help="the fleet's name (its key expressions' prefix)")
    ro.add_argument("--secret", required=True, metavar="FILE", help="the fleet's credentials (mrslam fleet secret)")
    ro.add_argument("--listen", required=True, metavar="HOST:PORT")
    ro.add_argument("--connect", metavar="HOST:PORT,...", help="other members' endpoints")
    g = ro.add_mutually_exclusive_group()
    g.add_argument("--rate", type=float, metavar="HZ", help="frames per second (default: the camera's rate)")
    g.add_argument("--fast", action="store_true", help="as fast as the VO can")
    ro.add_argument("--linger", type=float, default=30.0, metavar="S",
                    help="keep serving this many seconds after the last add-query (default 30)")
    ro.add_argument("--align-every", type=float, default=1.0, metavar="S", help="realign and rewrite outputs (1 s)")
    ro.add_argument("--startup-timeout", type=float, default=60.0, metavar="S",
                    help="wait this long for every member to come up (then go on without the missing ones)")
    ro.add_argument("--mono", action="store_true", help="monocular VO")
    ro.add_argument("--replicas", type=int, default=1, metavar="R",
                    help="1: the paper's DII (w mod n); >= 2: each word on R live members, handed off when members "
                         "die or join (default 1)")
    ro.add_argument("--tls", metavar="DIR", help="every link over TLS with the fleet's certificates (mrslam fleet "
                    "certs): ca.pem, robot_<id>.cert.pem, robot_<id>.key.pem")
    ro.add_argument("--out", required=True, metavar="DIR")
    ro.set_defaults(func=robot)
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


def robot(args: argparse.Namespace) -> int:
    import signal

    from mrslam.config import load_config
    from mrslam.fleet.standalone import RobotOptions, StandaloneRobot

    if not args.kitti or args.sequence is None:
        raise DatasetError("mrslam robot needs --kitti ROOT and --sequence SEQ")
    cfg = load_config(args.config, args.set)
    opts = RobotOptions(robot=args.id, robots=args.robots, root=args.kitti, sequence=args.sequence,
                        fleet=args.fleet, secret=args.secret, listen=args.listen, out=args.out,
                        connect=[x for x in (args.connect or "").split(",") if x], frames=frame_range(args.frames),
                        vocabulary=args.vocabulary, rate_hz=0.0 if args.fast else args.rate, linger_s=args.linger,
                        align_every_s=args.align_every, startup_timeout_s=args.startup_timeout,
                        mono=True if args.mono else None, tls=args.tls or "", replicas=args.replicas)
    rb = StandaloneRobot(opts, cfg)

    def on_term(_sig, _frm) -> None:
        rb.stop.set()

    signal.signal(signal.SIGTERM, on_term)
    signal.signal(signal.SIGINT, on_term)
    try:
        rep = rb.run()
    finally:
        rb.close()
    print(f"robot {args.id}: {rep['add_queries']} add-queries, "
          f"{rep['bytes_per_add_query']['total'] / 1e3:.1f} kB each; "
          f"{rep['closures']['heard']} closures heard ({rep['closures']['accepted']} accepted); robots aligned "
          f"{rep['aligned_robots']}; outputs in {args.out}")
    return 0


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
