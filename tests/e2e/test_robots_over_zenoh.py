"""Three robot processes over zenoh (``mrslam run``): distributed inverted index, verification, alignment.

Robot 0 drives part of a synthetic city, robot 1 drives the same streets 3 frames behind (a revisit from
a shifted viewpoint, in its own odometry frame), robot 2 elsewhere. The runner starts three real OS
processes; each runs VO on its frames and they find each other's places through their shards.
"""

import csv
import json

import numpy as np

from mrslam.config import Config
from mrslam.fleet import RunOptions, run_fleet
from mrslam.io import KittiSequence, read_kitti
from tests.e2e.conftest import PARTS, fleet_processes


def test_three_robot_processes_find_verify_and_align(world, tmp_path):
    out = tmp_path / "run"
    opts = RunOptions(root=str(world / "data"), sequence="00", out=str(out), robots=3, robot_frames=PARTS,
                      vocabulary=str(world / "voc.npz"), quiet=True,
                      compare=["centralized", "query_all", "query_all_gv1"])
    cfg = Config()
    # clean links, and timeouts no busy machine reaches: on 2 loaded cores a partial response once came after the
    # default 0.5 s, the query was sent again and the partial queries hedged from then on (two copies: the
    # adaptive timeouts' design), so the wire's bytes were no longer the replay's that this test compares
    cfg.net.query_timeout_s, cfg.net.verify_timeout_s = 10.0, 20.0
    rep = run_fleet(opts, cfg, log=lambda *a: None)
    assert not fleet_processes(out / "fleet.json"), "robot processes left behind"
    # every keyframe was add-queried over the network, and partial queries went to the other robots
    assert rep["queries"] == rep["keyframes"] > 20
    assert rep["bytes_per_query"]["partial_query"] > 0 and rep["query_timeouts"] == 0
    net = rep["network"]
    assert all(net[str(r)]["received"]["messages"].get("partial_query", 0) > 0 for r in range(3))
    # each process's CPU by role: the VO loop, the queries it served (verifications where it was a candidate),
    # start-up; the roles within its process's total, which with the runner's makes the fleet's
    cpu = rep["cpu_s"]
    assert set(cpu["robots"]) == {"0", "1", "2"}
    for r, c in cpu["robots"].items():
        parts = c["startup_s"] + c["vo_s"] + c["add_query_s"] + c["align_s"] + sum(c["served"].values())
        assert c["vo_s"] > 1.0 and c["startup_s"] > 0.1 and c["served"]["partial_query"] > 0, (r, c)
        assert parts <= c["process_s"] + 0.05 and abs(c["other_s"] - (c["process_s"] - parts)) < 0.01, (r, c)
    served = {r: c["served"].get("verification_query", 0.0) for r, c in cpu["robots"].items()}
    assert max(served.values()) > 0.1, served  # (robot 0's keyframes are robot 1's candidates and back)
    assert abs(cpu["total_s"] - cpu["runner_s"] - sum(c["process_s"] for c in cpu["robots"].values())) < 0.01
    # (both rounded: per_frame_ms to 0.01 ms, total_s to 1 ms, which moves the quotient by up to 0.5 / frames ms)
    assert abs(cpu["per_frame_ms"] - 1e3 * cpu["total_s"] / rep["frames"]) <= 0.005 + 0.5 / rep["frames"] + 1e-9
    # an inter-robot closure between robots 0 and 1 was verified through the index and accepted
    with open(out / "closures.csv") as fh:
        rows = list(csv.DictReader(fh))
    acc01 = [r for r in rows if r["status"] == "accepted" and {r["query_robot"], r["candidate_robot"]} == {"0", "1"}]
    assert acc01, rows
    # the backend robot's alignment equals a batch optimisation of the same closures in this process
    assert rep["backend_batch_check"]["max_position_difference_m"] < 1e-6
    # robot 1's frames, aligned into robot 0's world (its first camera), within 0.5 m of ground truth
    gt = KittiSequence.open(world / "data", "00").gt.poses
    from mrslam.io.rundir import read_run_dir

    rd = read_run_dir(out)
    frames, est = rd.merged_frames, rd.merged_poses
    assert set(rd.merged_robots) == {0, 1}
    assert len(frames) == len(est)
    world0 = np.linalg.inv(gt[PARTS[0][0]])
    assert len(frames) >= 100  # robots 0 and 1 are both in the merged trajectory (60 frames each)
    err = [np.linalg.norm((world0 @ gt[f])[:3, 3] - P[:3, 3]) for f, P in zip(frames, est, strict=True)]
    assert max(err) < 0.5, max(err)
    # every member's messages are signed with a key of the run's own: a CA made for the run certified them and
    # was forgotten (no CA key on disk), the keys only the owner may read
    import stat

    keys = out / ".keys-dii"
    assert stat.S_IMODE(keys.stat().st_mode) == 0o700 and (keys / "ca.pem").is_file()
    assert not list(keys.glob("ca.key*")) and {p.name for p in keys.glob("*.sign.key.pem")} == {
        "robot_0.sign.key.pem", "robot_1.sign.key.pem", "robot_2.sign.key.pem", "runner.sign.key.pem"}
    assert stat.S_IMODE((keys / "robot_1.sign.key.pem").stat().st_mode) == 0o600
    assert (out / ".keys-centralized" / "server.sign.key.pem").is_file()
    # the in-process replay (the protocol's instrument) runs the same engine: for every scheme, the same
    # add-queries, the same candidates verified, exactly the bytes the wire carried (each message with its
    # 64-byte signature: signed=True; the protocol's figures are the unsigned ones)
    from mrslam.replay import replay
    from mrslam.vo.keyframe import MapStore

    seq = KittiSequence.open(world / "data", "00")
    maps = {r: list(MapStore(out / "robots" / f"robot_{r}" / "map")) for r in range(3)}
    t0 = {r: float(seq.times_all[a]) for r, (a, _b) in enumerate(PARTS)}
    for scheme in ("dii", "centralized", "query_all", "query_all_gv1"):
        _fleet, records, _t = replay(maps, t0, scheme, Config(), seq.calib.K, seq.calib.fx * seq.calib.baseline,
                                     signed=True)
        d = out if scheme == "dii" else out / "compare" / scheme
        net = [json.loads(x) for x in (d / "queries.jsonl").read_text().splitlines()]
        assert [(a["robot"], a["kf"]) for a in records] == [(a["robot"], a["kf"]) for a in net], scheme
        for t in ("partial_query", "partial_response", "verification_query"):
            assert sum(a["bytes"].get(t, 0) for a in records) == sum(a["bytes"].get(t, 0) for a in net), (scheme, t)
        vr = [sum(a["bytes"].get("verification_response", 0) for a in x) for x in (records, net)]
        assert vr[0] == vr[1], (scheme, vr)  # (the same verifications: the same reasons, to the byte)
        same = {(a["robot"], a["kf"], v["cand_robot"], v["cand_kf"]) for a in records for v in a["verifications"]}
        assert same == {(a["robot"], a["kf"], v["cand_robot"], v["cand_kf"]) for a in net
                        for v in a["verifications"]}, scheme
        assert not any(a.get("errors") or a["timeouts"] for a in net), scheme
    # the centralized server and the robots' whole-vector queries (query_all_gv1) served over the network
    sch = rep["schemes"]
    assert sch["centralized"]["verified_matches"] > 0 and sch["query_all_gv1"]["verified_matches"] > 0
    assert sch["query_all_gv1"]["bytes_per_query"]["partial_query"] > 0
    assert sch["centralized"]["bytes_per_query"]["partial_query"] == 0  # the server derives v_q itself
    # mrslam eval: the centralized reference replayed from the persisted keyframes; ATE cross-checked with evo
    from mrslam.eval.run_eval import evaluate_run

    ev = evaluate_run(out)
    assert ev["reference_matches"] > 0 and ev["relative_recall"] >= 0.5 and ev["queries"] == rep["queries"]
    assert ev["accepted_closures_per_pair"].get("0-1", 0) >= 1
    assert ev["trajectories"]["merged"]["ate_se3_m"] < 0.5
    # the run directory is complete and consistent
    for f in ("config.toml", "report.json", "robot_a.kitti.txt", "robot_b.tum.txt", "plots/trajectories.png",
              "plots/bytes_per_query.png", "map.ply", "groundtruth.kitti.txt", "report.html"):
        assert (out / f).is_file(), f
    page = (out / "report.html").read_text()
    assert page.count("data:image/png;base64,") == 2 and "0 - 1" in page  # plots inline, closures by pair
    # mrslam export --rosbag2: read back with the same library
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    from tests.conftest import run_cli

    r = run_cli("export", str(out), "--rosbag2", str(tmp_path / "bag"))
    assert r.returncode == 0, r.stderr
    ts = get_typestore(Stores.ROS2_HUMBLE)
    got: dict = {}
    with Reader(tmp_path / "bag") as bag:
        assert (tmp_path / "bag" / "bag.mcap").is_file()
        for conn, _t, raw in bag.messages():
            got.setdefault(conn.topic, []).append(ts.deserialize_cdr(raw, conn.msgtype))
    tracked = {r: len(np.loadtxt(out / f"robot_{c}.frames.txt")) for r, c in enumerate("abc")}
    for r in range(3):
        assert len(got[f"/robot_{r}/pose"]) == tracked[r] and len(got[f"/robot_{r}/path"][0].poses) == tracked[r]
        assert len(got[f"/robot_{r}/keyframe/image/compressed"]) == len(list((out / "robots" / f"robot_{r}" /
                                                                               "map").glob("kf_*.npz")))
    p0 = got["/robot_0/pose"][5].pose.position
    assert np.allclose([p0.x, p0.y, p0.z], read_kitti(out / "robot_a.kitti.txt").poses[5][:3, 3], atol=1e-9)
    with (out / "closures.csv").open() as fh:
        accepted = sum(1 for row in csv.DictReader(fh) if row["status"] == "accepted")
    assert accepted > 0 and sum(1 for m in got["/closures"][0].markers if m.ns == "accepted") == accepted
    assert json.loads((out / "report.json").read_text())["scheme"] == "dii"
    assert len(read_kitti(out / "groundtruth.kitti.txt").poses) == len(frames)
    _check_recording(out, rep, maps, accepted)


def _check_recording(out, rep, maps, accepted):
    """RUN/run.rrd, the live view's stream (the viz extra), read back with rerun's own reader: its entities
    and counts agree with the run's report and files."""
    import os

    import pytest

    from mrslam import viz

    if not viz.available():
        if os.environ.get("CI"):
            pytest.fail("CI installs the viz extra (rerun): run.rrd must be written")
        pytest.skip("rerun (the viz extra) is not installed: no run.rrd to check")
    assert not (out / "run.rrd.part").exists()
    # the robots wrote their keyframes' view images for the runner (no second decode there), all taken and removed
    assert json.loads((out / "fleet.json").read_text())["view_thumbnails"] is True
    assert not list((out / "robots").glob("robot_*/view"))
    rows = viz.summary(out / "run.rrd")
    aligned = set(rep["accuracy"]["robots_aligned"])
    for r in range(3):
        n = len(maps[r])
        # one trajectory and camera row per keyframe as it came, the trajectory once more with the back end's
        # poses when the robot was aligned; the images: one per keyframe (and the static pinhole)
        assert rows[f"/world/robot_{r}/trajectory"] == n + (r in aligned), (r, n, rows)
        assert rows[f"/world/robot_{r}/camera"] == n
        assert rows[f"/world/robot_{r}/camera/image"] == n + 1
        assert sum(1 for p in rows if p.startswith(f"/world/robot_{r}/landmarks/kf_")) == n
    assert rows["/stats/bytes/total"] == rep["queries"]  # one per add-query of the primary scheme
    assert rows["/stats/bytes/partial_query"] == rep["queries"]
    strips = viz.last_row(out / "run.rrd", "/world/closures/accepted", "LineStrips3D:strips")
    inter = rep["closures"]["accepted"] - rep["closures"]["intra_robot"]["accepted"]
    assert strips is not None and len(strips) == inter > 0 and inter <= accepted
    got = viz.last_row(out / "run.rrd", "/stats/alignment/aligned_robots", "Scalars:scalars")
    assert got == [float(len(aligned))]


def test_ctrl_c_stops_the_fleet_and_keeps_what_was_done(world, tmp_path):
    """--realtime (robots query as they map) and a Ctrl-C in the middle."""
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "run"
    p = subprocess.Popen([sys.executable, "-m", "mrslam", "run", "--kitti", str(world / "data"), "--sequence", "00",
                          "--robot-frames", ",".join(f"{a}:{b}" for a, b in PARTS), "--vocabulary",
                          str(world / "voc.npz"), "--realtime", "--out", str(out)], stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True)
    try:
        line = ""
        while "robot processes up" not in line:
            line = p.stdout.readline()
            assert line or p.poll() is None, "the run ended before its robots were up"
        time.sleep(2.0)  # mid-run: VO and add-queries under way
        t = time.monotonic()
        p.send_signal(signal.SIGINT)
        rest = p.communicate(timeout=60)[0]
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 130, rest
    assert time.monotonic() - t < 30
    assert not fleet_processes(out / "fleet.json"), "robot processes left behind"
    rep = json.loads((out / "report.json").read_text())
    assert rep["interrupted"] is True and 0 < rep["queries"]
    # what was done is on disk and loads: every robot's map up to its last keyframe, the closures file
    from mrslam.vo.keyframe import MapStore

    assert sum(len(MapStore(out / "robots" / f"robot_{r}" / "map")) for r in range(3)) >= rep["queries"]
    assert (out / "closures.csv").read_text().startswith("query_robot,")
    # the same RUNDIR again: refused without --resume; with it, the run completes from what is on disk
    again = [sys.executable, "-m", "mrslam", "run", "--kitti", str(world / "data"), "--sequence", "00",
             "--robot-frames", ",".join(f"{a}:{b}" for a, b in PARTS), "--vocabulary", str(world / "voc.npz"),
             "--out", str(out)]
    r = subprocess.run(again, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "--resume" in r.stderr and r.stderr.count("\n") == 1
    done_before = [json.loads((out / "robots" / f"robot_{i}" / "vo.json").read_text())["done"]
                   if (out / "robots" / f"robot_{i}" / "vo.json").is_file() else False for i in range(3)]
    r = subprocess.run(again + ["--resume"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    rep = json.loads((out / "report.json").read_text())
    assert rep["interrupted"] is False and rep["queries"] == rep["keyframes"] > 20
    assert [bool(rep["vo"][str(i)].get("loaded")) for i in range(3)] == done_before  # complete maps loaded
    assert not fleet_processes(out / "fleet.json")
