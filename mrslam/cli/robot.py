"""``mrslam robot``: one robot of a fleet without a runner (:mod:`mrslam.fleet.standalone`)."""

from __future__ import annotations

import argparse
import functools

from mrslam.cli._common import add_dataset_args, add_drop_args, add_view_args, drop_ranges, frame_range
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
    ro.add_argument("--drop-policy", choices=("none", "latest"), default="none",
                    help="at the camera's rate, when VO falls behind: none (every frame processed, late; the "
                    "default) or latest (a frame a newer one replaced is left out: the lag stays within the frames "
                    "the camera takes while VO processes one; report.json counts the dropped)")
    ro.add_argument("--linger", type=float, default=30.0, metavar="S",
                    help="keep serving this many seconds after the last add-query (default 30)")
    ro.add_argument("--align-every", type=float, default=1.0, metavar="S",
                    help="realign every S seconds (1 s), rewriting the outputs unless the last rewrite took over a "
                    "tenth of the time since it began")
    ro.add_argument("--startup-timeout", type=float, default=60.0, metavar="S",
                    help="wait this long for every member to come up (then go on without the missing ones)")
    ro.add_argument("--mono", action="store_true", help="monocular VO")
    ro.add_argument("--replicas", type=int, default=1, metavar="R",
                    help="1: the paper's DII (w mod n); >= 2: each word on R live members, handed off when members "
                         "die or join (default 1)")
    ro.add_argument("--keys", metavar="DIR", help="sign every message with this robot's key in DIR and accept only "
                    "messages signed by the fleet's members (their certificates and ca.pem in DIR); --tls signs too")
    ro.add_argument("--tls", metavar="DIR", help="every link over TLS with the fleet's certificates (mrslam fleet "
                    "certs): ca.pem, robot_<id>.cert.pem, robot_<id>.key.pem")
    ro.add_argument("--alignment", choices=("online", "batch"), default="online",
                    help="while mapping: online (iSAM2, fed what is new; stereo fleets) or batch (PCM + GNC over "
                         "everything, every --align-every); the final alignment is always batch")
    add_view_args(ro)
    add_drop_args(ro)
    ro.add_argument("--out", required=True, metavar="DIR")
    ro.set_defaults(func=robot)


def robot(args: argparse.Namespace) -> int:
    import signal

    from mrslam.config import load_config
    from mrslam.fleet.standalone import RobotOptions, StandaloneRobot

    if args.drop_policy != "none" and (args.fast or (args.rate is not None and args.rate <= 0)):
        from mrslam.errors import FleetError

        raise FleetError(f"--drop-policy {args.drop_policy} is for a robot at its camera's rate, not --fast "
                         "or --rate 0")
    cfg = load_config(args.config, args.set)
    recording = _recording(args, cfg)
    if recording is None and (not args.kitti or args.sequence is None):
        raise DatasetError("mrslam robot needs --kitti ROOT and --sequence SEQ, --euroc DIR or --bag PATH")
    opts = RobotOptions(robot=args.id, robots=args.robots, root=args.kitti or "", sequence=args.sequence or "",
                        recording=recording,
                        fleet=args.fleet, secret=args.secret, listen=args.listen, out=args.out,
                        connect=[x for x in (args.connect or "").split(",") if x], frames=frame_range(args.frames),
                        vocabulary=args.vocabulary, rate_hz=0.0 if args.fast else args.rate, linger_s=args.linger,
                        drop_policy=args.drop_policy,
                        align_every_s=args.align_every, startup_timeout_s=args.startup_timeout,
                        mono=True if args.mono else None, tls=args.tls or "", keys=args.keys or "",
                        replicas=args.replicas,
                        online=args.alignment == "online", view=args.view, record=args.record or "",
                        drop_frames=[(a, b) for r, a, b in drop_ranges(args.drop_frames) if r in (-1, args.id)])
    rb = StandaloneRobot(opts, cfg, log=functools.partial(print, flush=True))  # (live lines in a log file)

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
          f"{rep['closures']['heard']} closures heard ({rep['closures']['accepted']} accepted); "
          f"{rep['headline']}; outputs in {args.out}")
    return 0


def _recording(args: argparse.Namespace, cfg) -> dict | None:
    """--euroc DIR or --bag PATH (with its topics) as the robot's recording; None for --kitti."""
    from mrslam.cli._common import bag_spec
    from mrslam.io.recordings import Recording

    if sum(map(bool, (args.kitti, args.euroc, args.bag))) > 1:
        raise DatasetError("give one of --kitti ROOT --sequence SEQ, --euroc DIR or --bag PATH")
    if args.euroc:
        return Recording("euroc", args.euroc).to_dict()
    b = bag_spec(args, cfg)
    if b is None:
        return None
    d = b.to_dict()
    return Recording("bag", d.pop("path"), bag=d).to_dict()
