"""Three robot processes over zenoh (``mrslam run``): distributed inverted index, verification, alignment.

Robot 0 drives part of a synthetic city, robot 1 drives the same streets 3 frames behind (a revisit from
a shifted viewpoint, in its own odometry frame), robot 2 elsewhere. The runner starts three real OS
processes; each runs VO on its frames and they find each other's places through their shards.
"""

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from mrslam.config import Config
from mrslam.fleet import RunOptions, run_fleet
from mrslam.io import KittiSequence, read_kitti
from mrslam.sim.route import grid_route
from mrslam.sim.simulate import simulate
from mrslam.vo.features import detect_orb
from place_recognition.vocabulary import VocabularyTree

PARTS = [(0, 60), (3, 63), (300, 360)]


def fleet_processes(spec_path: Path) -> list[int]:
    """PIDs of live processes started with this run's fleet.json (orphans, if any)."""
    pids = []
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                cmd = (p / "cmdline").read_bytes()
            except OSError:
                continue
            if str(spec_path).encode() in cmd:
                pids.append(int(p.name))
    return pids


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("world")
    traj = grid_route(blocks=2, legs=8, seed=4)
    frames = np.unique(np.concatenate([np.arange(a, b) for a, b in PARTS]))
    simulate(traj, tmp / "data", "00", frames, seed=0, workers=2)
    seq = KittiSequence.open(tmp / "data", "00")
    voc = VocabularyTree.train([detect_orb(seq.read(int(i)).left, 1000)[1] for i in frames[::6]], k=8, L=4)
    voc.save(tmp / "voc.npz")
    return tmp


def test_three_robot_processes_find_verify_and_align(world, tmp_path):
    out = tmp_path / "run"
    opts = RunOptions(root=str(world / "data"), sequence="00", out=str(out), robots=3, robot_frames=PARTS,
                      vocabulary=str(world / "voc.npz"), quiet=True)
    rep = run_fleet(opts, Config(), log=lambda *a: None)
    assert not fleet_processes(out / "fleet.json"), "robot processes left behind"
    # every keyframe was add-queried over the network, and partial queries went to the other robots
    assert rep["queries"] == rep["keyframes"] > 20
    assert rep["bytes_per_query"]["partial_query"] > 0 and rep["query_timeouts"] == 0
    net = rep["network"]
    assert all(net[str(r)]["received"]["messages"].get("partial_query", 0) > 0 for r in range(3))
    # an inter-robot closure between robots 0 and 1 was verified through the index and accepted
    with open(out / "closures.csv") as fh:
        rows = list(csv.DictReader(fh))
    acc01 = [r for r in rows if r["status"] == "accepted" and {r["query_robot"], r["candidate_robot"]} == {"0", "1"}]
    assert acc01, rows
    # the backend robot's alignment equals a batch optimisation of the same closures in this process
    assert rep["backend_batch_check"]["max_position_difference_m"] < 1e-6
    # robot 1's frames, aligned into robot 0's world (its first camera), within 0.5 m of ground truth
    gt = KittiSequence.open(world / "data", "00").gt.poses
    frames = np.loadtxt(out / "merged.frames.txt", dtype=int)
    est = read_kitti(out / "merged.kitti.txt").poses
    assert len(frames) == len(est)
    world0 = np.linalg.inv(gt[PARTS[0][0]])
    assert len(frames) >= 100  # robots 0 and 1 are both in the merged trajectory (60 frames each)
    err = [np.linalg.norm((world0 @ gt[f])[:3, 3] - P[:3, 3]) for f, P in zip(frames, est, strict=True)]
    assert max(err) < 0.5, max(err)
    # the run directory is complete and consistent
    for f in ("config.toml", "report.json", "robot_a.kitti.txt", "robot_b.tum.txt", "plots/trajectories.png",
              "plots/bytes_per_query.png", "map.ply", "groundtruth.kitti.txt"):
        assert (out / f).is_file(), f
    assert json.loads((out / "report.json").read_text())["scheme"] == "dii"
    assert len(read_kitti(out / "groundtruth.kitti.txt").poses) == len(frames)
