"""``mrslam run --robot-data``: a recording per robot. Robot 0 reads the real KITTI 00 folder, robot 1 a ROS 2 bag
of the same drive recorded on another clock (stamps 1.7e9 s later); the two meet where their images do."""

from __future__ import annotations

import csv
import json

import numpy as np

from tests.conftest import need_data, run_cli
from tests.e2e.conftest import fleet_processes
from tests.io.bagwriter import write_bag

CLOCK = 1_700_000_000 * 10**9  # robot 1's clock starts here (ns)


def test_a_kitti_folder_and_a_bag_as_two_robots(tmp_path):
    from mrslam.io import KittiSequence

    kitti = need_data("kitti")
    seq = KittiSequence.open(kitti, "00")
    P = seq.projections
    bag = write_bag(tmp_path / "robot1", "mcap", [(CLOCK + int(round(f.t * 1e9)), f.left, f.right)
                                                  for f in seq.frames()], infos=(P["P0"], P["P1"], 1241, 376))
    out = tmp_path / "run"
    r = run_cli("run", "--robot-data", f"kitti:{kitti}:00,bag:{bag}", "--left-topic", "/cam0/image_raw",
                "--right-topic", "/cam1/image_raw", "--camera-info-topic", "/cam0/camera_info",
                "--compare", "centralized", "--out", str(out))
    assert r.returncode == 0, r.stderr[-2000:]
    assert not fleet_processes(out / "fleet.json")
    run = json.loads((out / "run.json").read_text())
    assert [x["kind"] for x in run["recordings"]] == ["kitti", "bag"]
    assert run["parts"] == {"0": [0, 11], "1": [11, 22]}
    assert run["ground_truth"] == "a recording without ground truth"
    rep = json.loads((out / "report.json").read_text())
    assert rep["relative_recall"] == 1.0 and rep["reference_matches"] >= 3
    rows = [x for x in csv.DictReader((out / "closures.csv").open()) if x["status"] == "accepted"]
    pairs = [x for x in rows if {x["query_robot"], x["candidate_robot"]} == {"0", "1"}]
    assert len(pairs) >= 3
    # the same image on both robots (run frames f and 11 + f): the closure is the identity
    same = [x for x in pairs if abs(int(x["query_frame"]) - int(x["candidate_frame"])) == 11]
    assert same
    for x in same:
        assert np.linalg.norm([float(x[f"T{i}3"]) for i in range(3)]) < 0.05
    # each robot keeps its own clock
    t1 = np.loadtxt(out / "robots" / "robot_1" / "frames.tum.txt")[:, 0]
    np.testing.assert_allclose(t1, CLOCK / 1e9 + seq.times_all[:11], rtol=0, atol=1e-6)
    t0 = np.loadtxt(out / "robots" / "robot_0" / "frames.tum.txt")[:, 0]
    np.testing.assert_allclose(t0, seq.times_all[:11], rtol=0, atol=1e-6)
