"""Three robot processes over zenoh: distributed inverted index, verification, alignment.

Robot 0 drives part of a synthetic city, robot 1 drives the same street 3 frames later (a revisit
from a shifted viewpoint), robot 2 elsewhere. Their keyframe maps (VO + BoW) are made first; then
three real OS processes hold their shards and answer each other's partial and verification queries
over zenoh on loopback, driven in dataset-time order by this test.
"""

import json
import subprocess
import sys

import numpy as np

from backend.graph import Closure, PoseGraph
from mrslam.config import Config
from mrslam.io import KittiSequence
from mrslam.net.transport import free_port
from mrslam.pipeline import run_robot_vo
from mrslam.sim.route import grid_route
from mrslam.sim.simulate import simulate
from mrslam.vo.features import detect_orb
from mrslam.vo.keyframe import MapStore
from place_recognition.vocabulary import VocabularyTree


def test_three_robot_processes_find_and_verify_a_closure(tmp_path):
    traj = grid_route(blocks=2, legs=8, seed=4)
    parts = [np.arange(0, 60), np.arange(3, 63), np.arange(300, 360)]
    frames = np.unique(np.concatenate(parts))
    simulate(traj, tmp_path / "data", "00", frames, seed=0, workers=2)
    seq = KittiSequence.open(tmp_path / "data", "00")
    voc = VocabularyTree.train([detect_orb(seq.read(int(i)).left, 1000)[1] for i in frames[::6]], k=8, L=4)
    runs = []
    for r, fr in enumerate(parts):
        run = run_robot_vo(seq, r, fr, Config(), voc)
        store = MapStore(tmp_path / f"map{r}")
        for k in run.keyframes:
            store.append(k)
        runs.append(run)
    ports = [free_port() for _ in parts]
    K = seq.calib.K
    procs = []
    try:
        for r in range(3):
            procs.append(subprocess.Popen(
                [sys.executable, "-m", "mrslam.robot", "--fleet", "e2e", "--robot", str(r), "--robots", "3",
                 "--port", str(ports[r]), "--peers", ",".join(str(p) for p in ports[:r]), "--map",
                 str(tmp_path / f"map{r}"), "--K", f"{K[0, 0]},{K[1, 1]},{K[0, 2]},{K[1, 2]}", "--timeout", "2.0"],
                stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True))
        for p in procs:
            assert json.loads(p.stdout.readline())["ready"] in (0, 1, 2)
        import time

        time.sleep(1.0)  # let the peer links come up
        order = sorted((k.t - run.t0, run.robot, k.index) for run in runs for k in run.keyframes)
        results = []
        for _dt, r, ki in order:
            procs[r].stdin.write(f"add {ki}\n")
            procs[r].stdin.flush()
            results.append((r, json.loads(procs[r].stdout.readline())))
        stats = []
        for p in procs:
            p.stdin.write("stats\n")
            p.stdin.flush()
            stats.append(json.loads(p.stdout.readline()))
            p.stdin.write("quit\n")
            p.stdin.flush()
        for p in procs:
            p.wait(timeout=20)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    assert not any(res["timeouts"] for _r, res in results)
    matches = [(r, res) for r, res in results if res["match"]]
    inter01 = [(r, res) for r, res in matches if {r, res["match"][0]} == {0, 1}]
    print(f"{len(results)} add-queries over zenoh, {len(matches)} verified matches, "
          f"{len(inter01)} between robots 0 and 1")
    assert len(inter01) >= 2, matches
    assert not any(2 in (r, res["match"][0]) for r, res in matches)  # robot 2 shares no place
    # bytes went over the wire, by type, and every robot received partial queries
    assert all(s["received"]["bytes"].get("partial_query", 0) > 0 for s in stats)
    assert sum(s["sent"]["bytes"].get("verification_query", 0) for s in stats) > 0
    # align robot 1 to robot 0 from the verified closures and compare with ground truth
    g = PoseGraph()
    for run in runs[:2]:
        g.add_chain(run.robot, np.array([k.index for k in run.keyframes]),
                    np.array([k.T_odom_cam for k in run.keyframes]))
    for i, (r, res) in enumerate(inter01):
        a, fa = res["match"]
        g.add_closure(Closure(a, fa, r, res["keyframe"], np.array(res["T_ab"]), id=i))
    out = g.optimize()
    assert out.aligned(1)
    W = out.T_world_odom[(1, 0)]  # robot 1's odometry frame in robot 0's
    gt = seq.gt.poses
    W_true = np.linalg.inv(gt[parts[0][0]]) @ gt[parts[1][0]]
    err = np.linalg.norm(W[:3, 3] - W_true[:3, 3])
    print(f"robot 1 frame aligned to robot 0 within {err:.3f} m of ground truth; "
          f"bytes sent {[s['sent']['bytes'] for s in stats]}")
    assert err < 0.5
