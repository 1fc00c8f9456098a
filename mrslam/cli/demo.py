"""``mrslam demo``: render a city with revisits, map it with four robot processes, align them."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from mrslam.cli._common import print_run
from mrslam.progress import ProgressBar


def add(sub, common) -> None:
    demo = sub.add_parser("demo", parents=[common], help="run the embedded default on generated data")
    demo.add_argument("--out", default="mrslam-demo", help="output folder (default: ./mrslam-demo)")
    demo.add_argument("--robots", type=int, default=4)
    demo.add_argument("--seed", type=int, default=0)
    demo.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """The embedded default: render a city route with revisits, map it with 4 robot processes, align them."""
    from mrslam import vocab
    from mrslam.config import load_config
    from mrslam.fleet.launcher import RunOptions, install_sigterm, run_fleet
    from mrslam.io import KittiSequence
    from mrslam.optional import require
    from mrslam.sim.route import grid_route
    from mrslam.sim.simulate import RENDER_VERSION, simulate

    cfg = load_config(args.config, args.set)
    require("open3d", "mrslam demo (the run's map.ply)")  # before minutes of work, not after them
    install_sigterm()
    out = Path(args.out)
    t_start = time.perf_counter()
    traj = grid_route(blocks=2, legs=8, seed=4)
    data = out / "data"
    bar = ProgressBar("rendering", len(traj))
    try:
        sim = simulate(traj, data, "00", seed=args.seed, workers=2, on_progress=bar.update, replace_stale=True)
    finally:
        bar.close()
    print(f"[{time.perf_counter() - t_start:5.1f} s] synthetic KITTI-format sequence: {len(traj)} frames, "
          f"{traj.length():.0f} m ({sim['frames_rendered']} rendered, {sim['frames_skipped']} cached) in {data}")
    seq = KittiSequence.open(data, "00")
    voc_path = out / f"vocabulary_r{RENDER_VERSION}.npz"  # retrained when the renderer changes the images
    if not voc_path.is_file():
        descs = vocab.descriptors_of([(seq, int(i)) for i in seq.frame_ids[::10]], 1000)
        vocab.train(descs, 10, 4, args.seed).save(voc_path)
        print(f"[{time.perf_counter() - t_start:5.1f} s] vocabulary trained (k=10, L=4) -> {voc_path}")
    run_dir = out / "run"
    if run_dir.exists():  # a fresh run every time (the data and vocabulary above are the cache)
        import shutil

        shutil.rmtree(run_dir)
    opts = RunOptions(root=str(data), sequence="00", out=str(run_dir), robots=args.robots, whole_sequence=True,
                      vocabulary=str(voc_path), compare=["query_all"])
    rep = run_fleet(opts, cfg, log=lambda m: print(f"[{time.perf_counter() - t_start:5.1f} s] {m.split('] ')[-1]}",
                                                     flush=True))
    print(f"[{time.perf_counter() - t_start:5.1f} s] done")
    print_run(rep, run_dir)
    return 130 if rep.get("interrupted") else 0
