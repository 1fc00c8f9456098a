"""``mrslam run``: multi-robot mapping, one robot process per robot over zenoh (:mod:`mrslam.fleet`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from mrslam.cli._common import add_dataset_args, add_drop_args, add_view_args, drop_ranges, frame_range, print_run
from mrslam.errors import DatasetError
from mrslam.optional import require


def add(sub, common) -> None:
    rn = sub.add_parser("run", parents=[common], help="multi-robot mapping: robot processes over zenoh")
    add_dataset_args(rn)
    rn.add_argument("--robot-data", metavar="SPEC,...|FLEET.toml",
                    help="a recording per robot: kitti:ROOT:SEQ[:A:B], euroc:DIR[:A:B], bag:PATH[:A:B] (with the "
                         "--left-topic ... flags), comma-separated, or a fleet file of [[robot]] tables (README, "
                         "'Your own robots')")
    rn.add_argument("--robots", type=int, help="robots (processes), default run.robots = 2")
    rn.add_argument("--parts", type=int, help="parts the sequence is cut into (default run.parts = 20); "
                                              "n of them are drawn per trial so that two share a revisit")
    rn.add_argument("--whole", action="store_true", help="cut the sequence into exactly --robots parts")
    rn.add_argument("--trial", type=int, help="trial number (default run.trial = 0)")
    rn.add_argument("--seed", type=int, help="seed of the trial's draw of parts (default run.seed = 0)")
    rn.add_argument("--frames", metavar="A:B", help="use only frames A..B-1 of the sequence")
    rn.add_argument("--robot-frames", metavar="A:B,C:D", help="explicit frame range of each robot (sets --robots)")
    rn.add_argument("--scheme", choices=["dii", "centralized", "query_all", "query_all_gv1"],
                    help="place-recognition scheme (default place_recognition.scheme = dii)")
    rn.add_argument("--compare", metavar="S1,S2", help="also run these schemes on the same maps and queries")
    rn.add_argument("--vocabulary", metavar="FILE", help="vocabulary (default: trained on the sequence, cached)")
    rn.add_argument("--mono", action="store_true",
                    help="monocular VO on every robot (chosen automatically when the sequence has no right camera)")
    rn.add_argument("--mono-robots", metavar="R1,R2", help="a mixed fleet: monocular VO on these robots, stereo on "
                    "the others (a stereo robot's metres then anchor the monocular ones' scale)")
    rn.add_argument("--realtime", action="store_true", help="robots add-query freely (not in dataset-time order)")
    rn.add_argument("--ports", metavar="P0,P1,...", help="robot ports (default: free ports)")
    rn.add_argument("--startup-timeout", type=float, default=30.0, help="seconds for every robot to come up")
    rn.add_argument("--resume", action="store_true", help="continue in an existing RUNDIR (complete maps load)")
    rn.add_argument("--kill", action="append", default=[], metavar="ROBOT@FRACTION",
                    help="fault injection: SIGKILL a robot when the fleet has processed this fraction of its frames")
    rn.add_argument("--drop-rate", type=float, help="fault injection: probability that a data message is lost")
    rn.add_argument("--delay", type=float, metavar="MS", help="fault injection: delay of every data message")
    rn.add_argument("--live", action="store_true",
                    help="standalone robots (the mrslam robot code path: nothing orders their add-queries, each "
                         "aligns the fleet itself, online) instead of the runner's deterministic replay")
    rn.add_argument("--replicas", type=int, default=1, metavar="R", help="with --live: words on R live members")
    rn.add_argument("--rate", type=float, metavar="HZ",
                    help="with --live: frames per second of each robot (default: as fast as the VO can)")
    rn.add_argument("--drop-policy", choices=("none", "latest"), default="none",
                    help="with --live --rate: what a robot behind its camera does (mrslam robot --drop-policy)")
    rn.add_argument("--linger", type=float, default=15.0, metavar="S",
                    help="with --live: each robot serves this long after its last add-query (default 15)")
    add_view_args(rn)
    add_drop_args(rn)
    rn.add_argument("--out", required=True, metavar="RUNDIR")
    rn.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from mrslam.config import load_config
    from mrslam.fleet.launcher import RunOptions, install_sigterm, run_fleet

    cfg = load_config(args.config, args.set)
    recordings = _recordings(args, cfg)
    if not recordings and (not args.kitti or args.sequence is None):
        raise DatasetError("mrslam run needs --kitti ROOT and --sequence SEQ, --euroc DIR, --bag PATH or "
                           "--robot-data SPEC,...")
    install_sigterm()
    rc = cfg.run
    opts = RunOptions(root=args.kitti or "", sequence=args.sequence or "", out=args.out,
                      robots=args.robots if args.robots is not None else rc.robots,
                      parts=args.parts if args.parts is not None else rc.parts,
                      trial=args.trial if args.trial is not None else rc.trial,
                      seed=args.seed if args.seed is not None else rc.seed,
                      scheme=args.scheme or cfg.place_recognition.scheme, realtime=args.realtime,
                      vocabulary=args.vocabulary or "",
                      compare=[s for s in (args.compare or "").split(",") if s],
                      ports=[int(p) for p in (args.ports or "").split(",") if p],
                      startup_timeout_s=args.startup_timeout, whole_sequence=args.whole,
                      frames=frame_range(args.frames),
                      robot_frames=[frame_range(x, "--robot-frames") for x in (args.robot_frames or "").split(",")
                                    if x])
    opts.recordings = [r.to_dict() for r in recordings]
    if len(recordings) > 1 and (opts.robot_frames or args.robots is not None or args.parts is not None
                                or args.frames or args.whole):
        raise DatasetError("--robot-data gives a robot per recording: no --robots, --parts, --whole, --frames or "
                           "--robot-frames (a recording's frames: kitti:ROOT:SEQ:A:B, euroc:DIR:A:B, ...)")
    if opts.robot_frames:
        opts.robots = len(opts.robot_frames)
    opts.resume = args.resume
    opts.drop_frames = drop_ranges(args.drop_frames)
    opts.view, opts.record = args.view, args.record or ""
    opts.mono = True if args.mono else None
    try:
        opts.mono_robots = [int(x) for x in (args.mono_robots or "").split(",") if x]
    except ValueError:
        raise DatasetError(f"--mono-robots {args.mono_robots!r}: expected robot ids, e.g. 1,3") from None
    for k in args.kill:
        r, _, f = k.partition("@")
        try:
            opts.kill.append((int(r), float(f)))
        except ValueError:
            raise DatasetError(f"--kill {k!r}: expected ROBOT@FRACTION, e.g. 3@0.5") from None
    if args.drop_rate is not None:
        cfg.net.drop_rate = args.drop_rate
    if args.delay is not None:
        cfg.net.delay_ms = args.delay
    if args.live:
        return _live(args, opts, cfg)
    for flag, used in (("--rate", args.rate is not None), ("--drop-policy", args.drop_policy != "none")):
        if used:  # (the runner's replay processes every frame, as fast as it can or --realtime)
            from mrslam.errors import FleetError

            raise FleetError(f"{flag} is an option of --live (standalone robots), not of the runner's replay")
    require("open3d", "mrslam run (the run's map.ply)")  # before the run, not after it
    report = run_fleet(opts, cfg)
    print_run(report, Path(args.out))
    return 130 if report.get("interrupted") else 0


def _recordings(args: argparse.Namespace, cfg) -> list:
    """--robot-data (a recording per robot), or --euroc / --bag (one recording, cut into parts like KITTI's)."""
    from mrslam.cli._common import bag_spec
    from mrslam.io.recordings import Recording, parse_robot_data

    given = [f for f, v in (("--kitti", args.kitti), ("--euroc", args.euroc), ("--bag", args.bag),
                            ("--robot-data", args.robot_data)) if v]
    if len(given) > 1:
        raise DatasetError(f"give one of --kitti, --euroc, --bag, --robot-data (got {', '.join(given)})")
    if args.robot_data:
        fields = {"left_topic": args.left_topic or "", "right_topic": args.right_topic or "",
                  "camera_info_topic": args.camera_info_topic or "",
                  "right_camera_info_topic": args.right_camera_info_topic or "", "calib": args.calib or "",
                  "tolerance_s": cfg.bag.stereo_tolerance_s}
        return parse_robot_data(args.robot_data, fields)
    if args.euroc:
        return [Recording("euroc", args.euroc)]
    b = bag_spec(args, cfg)
    if b is not None:
        d = b.to_dict()
        return [Recording("bag", d.pop("path"), bag=d)]
    return []


def _live(args: argparse.Namespace, opts, cfg) -> int:
    """mrslam run --live: the parts of the run, one standalone robot each (:mod:`mrslam.fleet.local`)."""
    from mrslam.errors import FleetError
    from mrslam.fleet.launcher import choose_parts
    from mrslam.fleet.local import LocalFleet, run_local_fleet
    from mrslam.io import KittiSequence
    from mrslam.viz import available as viz_available
    from mrslam.vocab import default_vocabulary
    from place_recognition.schemes import scheme_of

    for flag, used in (("--compare", opts.compare), ("--realtime", opts.realtime), ("--ports", opts.ports),
                       ("--resume", opts.resume), ("--kill", opts.kill), ("--mono", opts.mono),
                       ("--drop-frames", opts.drop_frames)):
        if used:
            raise FleetError(f"{flag} is an option of the runner's replay, not of --live")
    if not scheme_of(opts.scheme).standalone:
        raise FleetError(f"--live runs the DII (standalone robots); --scheme {opts.scheme} needs the runner")
    if opts.record:
        raise FleetError("--record is the runner's: with --live each robot records RUNDIR/robot_<r>/run.rrd")
    if args.drop_policy != "none" and (args.rate is None or args.rate <= 0):  # (else: as fast as they can)
        raise FleetError(f"--drop-policy {args.drop_policy} needs --rate HZ > 0 (robots at a camera's rate)")
    robot_data: list[list[str]] = []
    if opts.recordings:  # each robot's mrslam robot dataset flags: its recording, in its own frame numbers
        from mrslam.fleet.launcher import open_run_sequence
        from mrslam.io.recordings import Recording, robot_flags

        seq = open_run_sequence(opts)
        recs = [Recording.from_dict(d) for d in opts.recordings]
        if len(recs) > 1:
            parts = [(b.first, b.first + b.span) for b in seq.blocks]
            robot_data = [robot_flags(rec, part) for rec, part in zip(recs, parts, strict=True)]
        else:  # one recording cut into parts: run frames are its own
            parts = choose_parts(seq, cfg, opts)
            robot_data = [robot_flags(recs[0], part) for part in parts]
    else:
        seq = KittiSequence.open(opts.root, opts.sequence)
        parts = choose_parts(seq, cfg, opts)
    out = Path(opts.out)
    out.mkdir(parents=True, exist_ok=True)
    voc = Path(opts.vocabulary) if opts.vocabulary else default_vocabulary(seq, cfg, out.parent, print)
    sets = [*args.set, f"net.drop_rate={cfg.net.drop_rate}", f"net.delay_ms={cfg.net.delay_ms}"]
    rep = run_local_fleet(LocalFleet(opts.root, opts.sequence, parts, str(voc), str(out), replicas=args.replicas,
                                     rate_hz=args.rate if args.rate is not None else 0.0, sets=sets,
                                     drop_policy=args.drop_policy,
                                     mono_robots=opts.mono_robots, config=args.config or "",
                                     linger_s=args.linger, view=opts.view, record=viz_available(),
                                     robot_data=robot_data))
    r0 = rep["per_robot"][rep["merged_from_robot"]]
    print(f"{rep['robots']} standalone robots in {rep['wall_s']:.0f} s: robot {rep['merged_from_robot']} aligned "
          f"{r0['aligned_robots']} with {r0['closures']['accepted']} accepted closures "
          f"({r0['bytes_per_add_query']['total'] / 1e3:.1f} kB per add-query); outputs in {out}")
    return 0
