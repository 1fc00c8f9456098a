"""``mrslam simulate``: KITTI-format renders of a synthetic city, or wide-viewpoint loop pairs."""

from __future__ import annotations

import argparse
import time

from mrslam.errors import DatasetError
from mrslam.progress import ProgressBar


def add(sub, common) -> None:
    si = sub.add_parser("simulate", help="render a KITTI-format stereo sequence of a synthetic city")
    si.add_argument("--trajectory", metavar="POSES.txt", help="KITTI pose file to drive along")
    si.add_argument("--route", choices=["grid"], help="generate a route through a street grid instead")
    si.add_argument("--blocks", type=int, default=3, help="grid route: blocks per side (default 3)")
    si.add_argument("--legs", type=int, default=24, help="grid route: street segments driven (default 24)")
    si.add_argument("--out", required=True, metavar="ROOT", help="KITTI odometry root to write")
    si.add_argument("--sequence", default="00")
    si.add_argument("--frames", metavar="A:B,C:D", help="frames to render (default all)")
    si.add_argument("--seed", type=int, default=0)
    si.add_argument("--depth", action="store_true", help="also write left depth maps (depth_0, uint16 m*256)")
    si.add_argument("--workers", type=int, default=2, help="render processes (default 2)")
    si.add_argument("--viewpoint-pairs", metavar="DEG,DEG,...",
                    help="instead: stereo loop pairs seen this many degrees apart, as a raw EuRoC ASL folder")
    si.add_argument("--cameras", metavar="EUROC_DIR", help="--viewpoint-pairs: the real cameras to render through")
    si.add_argument("--pairs-per-angle", type=int, default=1)
    si.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from mrslam.io import read_kitti
    from mrslam.sim.route import grid_route
    from mrslam.sim.simulate import parse_frames, simulate

    if args.viewpoint_pairs is not None:
        return _simulate_viewpoint_pairs(args)
    if bool(args.trajectory) == bool(args.route):
        raise DatasetError("simulate: give exactly one of --trajectory POSES.txt, --route grid or --viewpoint-pairs")
    traj = read_kitti(args.trajectory) if args.trajectory else grid_route(
        blocks=args.blocks, legs=args.legs, seed=args.seed)
    frames = parse_frames(args.frames, len(traj))
    bar = ProgressBar("rendering", len(frames))
    try:
        res = simulate(traj, args.out, args.sequence, frames, seed=args.seed, depth=args.depth,
                       workers=args.workers, on_progress=bar.update)
    finally:
        bar.close()
    print(f"{res['root']}/sequences/{res['sequence']}: rendered {res['frames_rendered']} stereo frames "
          f"({res['frames_skipped']} already there) in {res['seconds']:.1f} s "
          f"({res['stereo_fps']:.1f} stereo frames/s, {res['workers']} workers)")
    return 0


def _simulate_viewpoint_pairs(args: argparse.Namespace) -> int:
    from mrslam.sim.viewpoint import render_viewpoint_pairs

    if args.trajectory or args.route:
        raise DatasetError("simulate: --viewpoint-pairs renders its own scene; drop --trajectory/--route")
    if not args.cameras:
        raise DatasetError("simulate --viewpoint-pairs: give --cameras EUROC_DIR "
                           "(a folder with mav0/cam0|cam1/sensor.yaml)")
    try:
        angles = [float(a) for a in args.viewpoint_pairs.split(",") if a.strip()]
    except ValueError:
        raise DatasetError(f"--viewpoint-pairs {args.viewpoint_pairs!r}: not a comma-separated list of degrees"
                           ) from None
    t = time.perf_counter()
    info = render_viewpoint_pairs(args.out, args.cameras, angles, seed=args.seed,
                                  pairs_per_angle=args.pairs_per_angle)
    print(f"{args.out}: {len(info['pairs'])} stereo pairs (frames 2k, 2k+1) at {angles} deg through the cameras of "
          f"{args.cameras} in {time.perf_counter() - t:.1f} s; verify one with: mrslam verify --euroc {args.out} "
          f"--frames 0 1")
    return 0
