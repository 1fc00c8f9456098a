"""One run directory for both kinds of fleet, read by one reader; a robot that loses track mid-part keeps every
aligned segment in the outputs (issue: its first segment, tied to the fleet by every closure, was dropped).

Robot 0 drives robot 1's streets (frames 0-59; robot 1: 3-62), then, after a jump, a place nobody else sees
(300-329). Its camera misses frames 25-34 (``--drop-frames``): its VO loses track there and starts a new map
segment (or relocalises), and again at the jump. The segments on robot 1's streets are aligned (each a chain
of its own, tied to robot 1 by closures), the last one cannot be: it is listed, not aligned, and the others
stay in every output. The same two robots run as ``mrslam run`` (a runner, robot processes) and, at the same
time, as two ``mrslam robot`` processes; both directories are read back by
:func:`mrslam.io.rundir.read_run_dir`."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np

from mrslam.config import Config
from mrslam.fleet import RunOptions, run_fleet
from mrslam.io.rundir import CLOSURE_COLUMNS, read_run_dir
from mrslam.net.transport import free_port
from tests.e2e.conftest import PARTS

GAP, JUMP = (25, 35), (60, 300)
ROBOT_FRAMES = [(0, 330), PARTS[1]]


def _standalone(world, tmp_path, ports, secret):
    procs = []
    for r in (0, 1):
        cmd = [sys.executable, "-m", "mrslam", "robot", "--id", str(r), "--robots", "2", "--kitti",
               str(world / "data"), "--sequence", "00", "--frames", "{}:{}".format(*ROBOT_FRAMES[r]), "--vocabulary",
               str(world / "voc.npz"), "--fleet", "rundir-test", "--secret", str(secret), "--listen",
               f"127.0.0.1:{ports[r]}", "--out", str(tmp_path / f"r{r}"), "--fast",
               # robot 1 (60 frames) outlives robot 0 (80, its last segment at the end), so that it hears that
               # segment before its own outputs: a loaded machine once made 3 s too short
               "--linger", "15" if r else "3", "--alignment", "batch"]
        cmd += ["--connect", f"127.0.0.1:{ports[0]}"] if r else ["--drop-frames", "{}:{},{}:{}".format(*GAP, *JUMP)]
        procs.append(subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True))
    return procs


def _check_lost_robot(rd, every_frame_of: set[int]) -> None:
    """Robot 0 lost track in the gap: every one of its segments is listed, its frames on both sides of the gap
    are aligned and in merged.kitti.txt (all its frames where the directory has them, else its keyframes)."""
    vo = json.loads((rd.map_dir(0) / "vo.json").read_text()) if rd.map_dir(0).is_dir() else None
    segs = [s for s in rd.report["segments"] if s["robot"] == 0]
    if vo is not None:
        assert len(segs) == vo["segments"] >= 2, (segs, vo)
    near = [s for s in segs if s["frames"][1] < JUMP[0]]
    far = [s for s in segs if s["frames"][0] >= JUMP[1]]
    assert len(near) + len(far) == len(segs) and len(far) == 1, segs
    assert all(s["aligned"] for s in near) and not far[0]["aligned"], segs  # listed, not aligned
    if len(near) > 1:  # a new segment after the gap: a chain of its own, aligned to the fleet by its closures
        assert near[0]["frames"][1] < GAP[0] and near[1]["frames"][0] >= GAP[1]
    a = rd.report["aligned"]
    assert rd.report["headline"].startswith(f"{a['frames']} of {a['of_frames']} frames aligned")
    assert a["frames"] == len(rd.merged_frames) and [0, far[0]["segment"]] in a["unaligned_segments"]
    mine = rd.merged_frames[rd.merged_robots == 0]
    assert mine.min() < GAP[0] and mine.max() > GAP[1] + 15 and not np.isin(np.arange(*GAP), mine).any()
    assert mine.max() < JUMP[0]  # its unaligned segment is not in the world
    if 0 in every_frame_of:
        tracked = np.load(rd.map_dir(0) / "frames.npz")["frames"]
        assert np.array_equal(np.sort(mine), np.sort(tracked[tracked < JUMP[0]]))  # EVERY aligned frame
        assert np.array_equal(rd.robots[0].frames, tracked[tracked < JUMP[0]])  # robot_a.kitti.txt too
    kf = [k for k in rd.keyframes if k["robot"] == "0"]
    assert kf and all((k["aligned"] == "1") == (int(k["frame"]) < JUMP[0]) for k in kf)
    for k in kf:  # keyframes.csv says where each keyframe is in merged.kitti.txt (-1: not there)
        i = int(k["line"])
        assert (i == -1) if k["aligned"] == "0" else (rd.merged_frames[i] == int(k["frame"]) and
                                                     rd.merged_robots[i] == 0)
    assert set(rd.merged_robots) == {0, 1}


def test_both_kinds_of_fleet_write_one_run_directory_and_a_lost_robot_stays_aligned(world, tmp_path):
    from mrslam.eval.run_eval import evaluate_run

    secret = tmp_path / "secret"
    subprocess.run([sys.executable, "-m", "mrslam", "fleet", "secret", str(secret)], check=True)
    procs = _standalone(world, tmp_path, [free_port(), free_port()], secret)  # (they run while the runner does)
    try:
        out = tmp_path / "run"
        rep = run_fleet(RunOptions(root=str(world / "data"), sequence="00", out=str(out), robot_frames=ROBOT_FRAMES,
                                   drop_frames=[(0, *GAP), (0, *JUMP)], vocabulary=str(world / "voc.npz"),
                                   quiet=True),
                        Config(), log=lambda *a: None)
        texts = [p.communicate(timeout=240)[0] for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    assert [p.returncode for p in procs] == [0, 0], texts
    assert rep["aligned"]["frames"] == len(read_run_dir(out).merged_frames)
    dirs = {"fleet": out, "robot 0": tmp_path / "r0", "robot 1": tmp_path / "r1"}
    for name, d in dirs.items():
        rd = read_run_dir(d)
        assert rd.kind == ("fleet" if name == "fleet" else "robot"), name
        assert (d / "closures.csv").read_text().split("\n")[0] == ",".join(CLOSURE_COLUMNS)
        assert sum(1 for c in rd.closures if c["status"] == "accepted") >= 5, name
        _check_lost_robot(rd, {0, 1} if name == "fleet" else {int(name[-1])})
        ev = evaluate_run(d)  # mrslam eval on either kind (a robot's alone: no replayed reference)
        assert ev["trajectories"]["merged"]["ate_se3_m"] < 0.5, (name, ev["trajectories"])
        assert ev["accepted_closures_per_pair"]["0-1"] >= 5
        assert ("relative_recall" in ev) == (name == "fleet"), ev["reference"]
    # mrslam export on a standalone robot's directory, as on the runner's
    from mrslam.io.rosbag import export_rosbag2
    from mrslam.vo.keyframe import MapStore

    counts = export_rosbag2(tmp_path / "r0", tmp_path / "bag0", keyframes=MapStore)
    assert counts["/robot_0/pose"] == len(read_run_dir(tmp_path / "r0").robots[0].frames)
