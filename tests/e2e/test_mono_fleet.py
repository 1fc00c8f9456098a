"""Two monocular robot processes on the real KITTI 00 left images: loops closed between real images of two
robots by Sim(3) verification, and a Sim(3) back end that aligns their frames and scales."""

import csv
import json

import numpy as np

from mrslam.config import Config
from mrslam.fleet import RunOptions, run_fleet
from tests.conftest import need_data


def test_two_mono_robots_close_loops_between_real_images(tmp_path):
    root = need_data("kitti_mono")
    from mrslam import vocab
    from mrslam.io import KittiSequence

    seq = KittiSequence.open(root, "00")
    vocab.train(vocab.descriptors_of([(seq, f) for f in range(500, 800, 5)], 1000), 8, 4).save(tmp_path / "v.npz")
    out = tmp_path / "run"
    # robot 1 drives robot 0's road from frame 560 on: the same places, seen by another robot, in another scale
    rep = run_fleet(RunOptions(root=str(root), sequence="00", out=str(out), robot_frames=[(500, 640), (560, 700)],
                               vocabulary=str(tmp_path / "v.npz"), quiet=True), Config(), log=lambda *a: None)
    assert rep["monocular_robots"] == [0, 1] and rep["accuracy"]["robots_aligned"] == [0, 1]
    assert rep["backend"]["world_scale"] == "robot 0's unit (monocular)"
    with open(out / "closures.csv") as fh:
        rows = [r for r in csv.DictReader(fh) if r["status"] == "accepted"]
    # accepted closures between DIFFERENT real images, right by ground truth (metric after each robot's unit)
    distinct = [r for r in rows if r["query_frame"] != r["candidate_frame"]]
    good = [r for r in distinct if float(r["gt_error_m"]) < 1.0 and float(r["gt_error_deg"]) < 2.0]
    assert len(good) >= 3, rows
    # each closure's Sim(3) scale is the ratio of the two robots' units: T_ab maps the query robot b's camera
    # into the candidate a's, X_a = s R X_b + t, so s = (metres per unit of b) / (metres per unit of a)
    units = rep["metres_per_unit"]
    for r in good:
        T = np.array([[float(r[f"T{i}{j}"]) for j in range(4)] for i in range(3)])
        s = float(np.cbrt(np.linalg.det(T[:, :3])))
        expected = units[r["query_robot"]] / units[r["candidate_robot"]]
        assert abs(s / expected - 1.0) < 0.15, (s, expected)
    # the two trajectories, aligned in one frame and one scale, within a few metres of the truth
    assert rep["accuracy"]["ate_keyframes_aligned_sim3_m"] < 3.0
    assert json.loads((out / "robots" / "robot_1" / "vo.json").read_text())["mono"] is True


def test_a_mixed_fleet_is_aligned_in_the_stereo_robots_metres(world, tmp_path):
    """Robot 0 stereo, robot 1 monocular on the same streets (synthetic city): stereo-mono closures by Sim(3),
    the fleet aligned in metres (the stereo robot's), the monocular robot's keyframes metric after alignment."""
    from tests.e2e.conftest import PARTS

    out = tmp_path / "run"
    rep = run_fleet(RunOptions(root=str(world / "data"), sequence="00", out=str(out), robot_frames=PARTS[:2],
                               mono_robots=[1], vocabulary=str(world / "voc.npz"), quiet=True), Config(),
                    log=lambda *a: None)
    assert rep["monocular_robots"] == [1]
    assert rep["backend"]["world_scale"] == "metric"
    assert rep["accuracy"]["robots_aligned"] == [0, 1]
    assert json.loads((out / "robots" / "robot_0" / "vo.json").read_text())["mono"] is False
    assert json.loads((out / "robots" / "robot_1" / "vo.json").read_text())["mono"] is True
    # metric without any scale fitted at evaluation: the plain (SE(3)) ATE of the aligned keyframes is small
    assert rep["accuracy"]["ate_keyframes_aligned_m"] < 1.0, rep["accuracy"]
