"""``mrslam run --robot-data``: a recording per robot. Robot 0 reads the real KITTI 00 folder, robot 1 a ROS 2 bag
of the same drive recorded on another clock (stamps 1.7e9 s later); the two meet where their images do."""

from __future__ import annotations

import csv
import json
import subprocess
import sys

import numpy as np
import pytest

from tests.conftest import need_data, run_cli
from tests.e2e.conftest import fleet_processes
from tests.io.bagwriter import write_bag

CLOCK = 1_700_000_000 * 10**9  # robot 1's clock starts here (ns)


BAG_FLAGS = ("--left-topic", "/cam0/image_raw", "--right-topic", "/cam1/image_raw", "--camera-info-topic",
             "/cam0/camera_info")


@pytest.fixture(scope="module")
def kitti_and_bag(tmp_path_factory):
    """The real KITTI 00 folder, and a bag of its 11 frames on robot 1's clock (sqlite3 storage)."""
    from mrslam.io import KittiSequence

    kitti = need_data("kitti")
    seq = KittiSequence.open(kitti, "00")
    P = seq.projections
    d = tmp_path_factory.mktemp("bag")
    bag = write_bag(d / "robot1", "sqlite3", [(CLOCK + int(round(f.t * 1e9)), f.left, f.right) for f in seq.frames()],
                    infos=(P["P0"], P["P1"], 1241, 376))
    from mrslam.vo.features import detect_orb
    from place_recognition.vocabulary import VocabularyTree

    # the fleet's vocabulary, small and quick (the runner's default would train one on the run's frames)
    VocabularyTree.train([detect_orb(f.left, 1000)[1] for f in seq.frames()], k=8, L=3).save(d / "voc.npz")
    return kitti, seq, bag, d / "voc.npz"


def test_a_kitti_folder_and_a_bag_as_two_robots(kitti_and_bag, tmp_path):
    kitti, seq, bag, voc = kitti_and_bag
    out = tmp_path / "run"
    r = run_cli("run", "--robot-data", f"kitti:{kitti}:00,bag:{bag}", *BAG_FLAGS, "--compare", "centralized",
                "--vocabulary", str(voc), "--out", str(out))
    assert r.returncode == 0, r.stderr[-2000:]
    assert not fleet_processes(out / "fleet.json")
    run = json.loads((out / "run.json").read_text())
    assert [x["kind"] for x in run["recordings"]] == ["kitti", "bag"]
    assert run["parts"] == {"0": [0, 11], "1": [11, 22]}
    assert run["ground_truth"] == f"bag:{bag} has no ground truth"
    rep = json.loads((out / "report.json").read_text())
    assert rep["relative_recall"] == 1.0 and rep["reference_matches"] >= 3
    # no shared ground truth: the KITTI robot's own ATE only, against its own ground truth
    assert set(rep["accuracy"]["ate_per_robot_m"]) == {"0"} and 0 < rep["accuracy"]["ate_per_robot_m"]["0"] < 1.0
    assert rep["accuracy"]["note"] == f"per robot only: bag:{bag} has no ground truth"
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


def test_standalone_robots_one_on_a_kitti_folder_one_on_a_bag(kitti_and_bag, tmp_path):
    """mrslam robot --bag: a standalone robot on its bag finds the other one, on its KITTI folder."""
    from mrslam.net.transport import free_port

    kitti, seq, bag, voc = kitti_and_bag
    secret = tmp_path / "secret"
    subprocess.run([sys.executable, "-m", "mrslam", "fleet", "secret", str(secret)], check=True, capture_output=True)
    ports = [free_port(), free_port()]
    data = [["--kitti", str(kitti), "--sequence", "00"], ["--bag", str(bag), *BAG_FLAGS]]
    procs = [subprocess.Popen(
        [sys.executable, "-m", "mrslam", "robot", "--id", str(r), "--robots", "2", *data[r], "--vocabulary",
         str(voc), "--fleet", "bag-test", "--secret", str(secret), "--listen",
         f"127.0.0.1:{ports[r]}", "--fast", "--linger", "4", "--out", str(tmp_path / f"r{r}"),
         *(["--connect", f"127.0.0.1:{ports[0]}"] if r else [])],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for r in (0, 1)]
    texts = [p.communicate(timeout=240)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], texts
    for r in (0, 1):
        rep = json.loads((tmp_path / f"r{r}" / "report.json").read_text())
        assert rep["closures"]["accepted"] >= 1, texts[r]
        assert rep["aligned_robots"] == [0, 1]
    run1 = json.loads((tmp_path / "r1" / "run.json").read_text())
    assert run1["recordings"][0]["kind"] == "bag"
    assert run1["ground_truth"] == "a robot on its own recording: no ground truth across the fleet"
    t1 = np.loadtxt(tmp_path / "r1" / "robot_1" / "frames.tum.txt")[:, 0]
    np.testing.assert_allclose(t1, CLOCK / 1e9 + seq.times_all[:11], rtol=0, atol=1e-6)
