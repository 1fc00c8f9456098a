"""Faults on a live fleet: a robot SIGKILLed mid-run, 10 % message loss and 50 ms delay on every link."""

import time

from mrslam.config import Config
from mrslam.fleet import RunOptions, run_fleet
from mrslam.vo.keyframe import MapStore
from tests.e2e.conftest import PARTS, fleet_processes


def test_killed_robot_and_lossy_links_the_fleet_goes_on(world, tmp_path):
    out = tmp_path / "run"
    cfg = Config()
    cfg.net.drop_rate, cfg.net.delay_ms = 0.1, 50.0
    cfg.net.query_timeout_s, cfg.net.verify_timeout_s = 0.3, 1.0  # a lost message costs its timeout
    opts = RunOptions(root=str(world / "data"), sequence="00", out=str(out), robot_frames=PARTS,
                      vocabulary=str(world / "voc.npz"), quiet=True, kill=[(2, 0.5)])
    t = time.monotonic()
    rep = run_fleet(opts, cfg, log=lambda *a: None)
    assert time.monotonic() - t < 240, "the fleet hung"
    assert not fleet_processes(out / "fleet.json")
    f = rep["faults"]
    # the report says which robot died, when, and which queries were affected
    assert [k["robot"] for k in f["killed"]] == [2] and rep["dead_robots"] == [2]
    assert "robot_2" in f["liveliness_gone_at_s"]
    assert f["liveliness_gone_at_s"]["robot_2"] >= f["killed"][0]["at_s"] - 1.0
    assert f["queries_affected"] > 0 and 2 in f["affected_robots"]
    # lost messages were re-sent and counted
    assert f["retries"] > 0 and sum(v["dropped"] for v in f["transport"].values() if v) > 0
    # the survivors still found each other and are aligned
    assert rep["closures"]["accepted"] >= 1 and rep["accuracy"]["robots_aligned"] == [0, 1]
    assert rep["accuracy"]["ate_keyframes_aligned_m"] < 0.5
    # the dead robot's map on disk is intact up to its last keyframe
    store = MapStore(out / "robots" / "robot_2" / "map")
    kfs = list(store)
    assert 0 < len(kfs) <= f["killed"][0]["keyframes"] + 2 and [k.index for k in kfs] == list(range(len(kfs)))


def test_broken_images_stay_with_their_robot(world, tmp_path):
    """Robot 1 meets a corrupt and a missing image mid-part; robot 2's camera is black throughout (its VO
    never starts a map). Both say so; the fleet maps on and robots 0 and 1 still align."""
    import shutil

    import cv2
    import numpy as np

    data = tmp_path / "data"
    shutil.copytree(world / "data", data)
    seq = data / "sequences" / "00"
    (seq / "image_0" / "000030.png").write_bytes(b"\x89PNG\r\n\x1a\n broken")
    (seq / "image_1" / "000031.png").unlink()
    (seq / "image_0" / "000031.png").unlink()  # (both cameras, so that the sequence still opens)
    for f in range(300, 360):
        for cam in ("image_0", "image_1"):
            p = seq / cam / f"{f:06d}.png"
            cv2.imwrite(str(p), np.zeros_like(cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)))
    out = tmp_path / "run"
    opts = RunOptions(root=str(data), sequence="00", out=str(out), robot_frames=PARTS,
                      vocabulary=str(world / "voc.npz"), quiet=True)
    rep = run_fleet(opts, Config(), log=lambda *a: None)
    warnings = "\n".join(rep["warnings"])
    assert "robot 1: frame 30" in warnings and "000030.png" in warnings and "cannot decode" in warnings
    assert "robot 1: frame 31" in warnings and "frame 31 not in the sequence" in warnings
    assert rep["vo"]["2"]["keyframes"] == 0 and rep["vo"]["2"]["tracked"] == 0
    assert rep["accuracy"]["robots_aligned"] == [0, 1] and rep["closures"]["accepted"] >= 1
    assert not fleet_processes(out / "fleet.json")


def test_eval_against_a_reference_when_a_robot_died(world, tmp_path):
    """Robot 1 (which revisits robot 0's streets) is killed half-way; ``mrslam eval RUN --reference BASE``
    evaluates what exists and counts the reference matches the dead robot could not make."""
    import json
    import subprocess
    import sys

    base, run = tmp_path / "base", tmp_path / "run"
    common = dict(root=str(world / "data"), sequence="00", robot_frames=PARTS, vocabulary=str(world / "voc.npz"),
                  quiet=True)
    run_fleet(RunOptions(out=str(base), scheme="centralized", **common), Config(), log=lambda *a: None)
    rep = run_fleet(RunOptions(out=str(run), kill=[(1, 0.5)], **common), Config(), log=lambda *a: None)
    assert rep["dead_robots"] == [1]
    r = subprocess.run([sys.executable, "-m", "mrslam", "eval", str(run), "--reference", str(base), "--json"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
    ev = json.loads(r.stdout)
    assert ev["dead_robots"] == [1] and ev["reference_matches"] > 0
    # the reference's 0-1 matches after robot 1 died are ones the run could not make
    assert 0 < ev["reference_matches_of_dead_robots"] <= ev["reference_matches"]
    assert ev["relative_recall"] < 1.0
