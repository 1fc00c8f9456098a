import math
import subprocess
import sys

import gtsam
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from backend.errors import BackendError
from backend.g2o import format_g2o, graph_from_g2o, read_g2o, write_g2o
from backend.graph import Closure, PoseGraph
from backend.incremental import IncrementalPoseGraph
from backend.keys import key, split_key


def pose(rv=(0, 0, 0), t=(0, 0, 0), s=1.0):
    T = np.eye(4)
    T[:3, :3] = s * Rotation.from_rotvec(rv).as_matrix()
    T[:3, 3] = t
    return T


def circle(n=40, r=20.0, z0=0.0):
    """KITTI-like: driving a circle in the x-z plane, camera y down."""
    out = []
    for i in range(n):
        a = 2 * math.pi * i / n
        out.append(pose((0, a, 0), (r * math.sin(a), 0, r * (1 - math.cos(a)) + z0)))
    return np.asarray(out)


# ----------------------------------------------------------------------------- closure factors
def _closure_factor(sig_t=0.1, sig_r=0.02):
    g = PoseGraph(closure_sigma_t=sig_t, closure_sigma_r_deg=math.degrees(sig_r))
    Xa, Xb = pose((0.1, 0.2, -0.3), (1, 2, 3)), pose((-0.2, 0.4, 0.1), (4, -1, 2))
    Z = np.linalg.inv(Xa) @ Xb
    f = g._between(key(0, 1), key(1, 7), Z, g._noise(None, g.closure_sigmas))
    v = gtsam.Values()
    v.insert(key(0, 1), gtsam.Pose3(Xa))
    v.insert(key(1, 7), gtsam.Pose3(Xb))
    return f, v, Xa, Xb, (sig_t, sig_r)


def test_closure_factor_zero_at_truth_and_grows_as_expected():
    f, v, Xa, Xb, (st, sr) = _closure_factor()
    assert f.error(v) == pytest.approx(0.0, abs=1e-18)
    for d in (0.01, 0.05, 0.2):  # translate b along its own x: error 0.5 (d / sigma_t)^2
        w = gtsam.Values(v)
        w.update(key(1, 7), gtsam.Pose3(Xb @ pose(t=(d, 0, 0))))
        assert f.error(w) == pytest.approx(0.5 * (d / st) ** 2, rel=1e-6)
    w = gtsam.Values(v)
    w.update(key(1, 7), gtsam.Pose3(Xb @ pose(rv=(0, 0.01, 0))))
    assert f.error(w) == pytest.approx(0.5 * (0.01 / sr) ** 2, rel=1e-3)


def test_closure_factor_whitening_and_jacobians():
    f, v, Xa, Xb, (st, sr) = _closure_factor()
    w = gtsam.Values(v)
    w.update(key(1, 7), gtsam.Pose3(Xb @ pose((0.01, -0.02, 0.03), (0.05, 0.02, -0.04))))
    raw = np.asarray(f.unwhitenedError(w))
    white = np.asarray(f.whitenedError(w))
    assert np.allclose(white, raw / np.array([sr, sr, sr, st, st, st]))
    lin = f.linearize(w)
    A = lin.jacobian()[0]  # whitened [H_a H_b]
    eps = 1e-6
    num = np.zeros((6, 12))
    keys = [key(0, 1), key(1, 7)]
    for j in range(12):
        k, d = keys[j // 6], np.zeros(6)
        d[j % 6] = eps
        plus, minus = gtsam.Values(w), gtsam.Values(w)
        plus.update(k, w.atPose3(k).retract(d))
        minus.update(k, w.atPose3(k).retract(-d))
        num[:, j] = (np.asarray(f.whitenedError(plus)) - np.asarray(f.whitenedError(minus))) / (2 * eps)
    assert np.allclose(A, num, atol=1e-5)


def test_information_matrix_noise_model():
    info = np.diag([400.0, 400, 400, 100, 100, 100])  # sigma_r 0.05, sigma_t 0.1
    g = PoseGraph()
    m = g._noise(info, g.closure_sigmas)
    assert np.allclose(np.asarray(m.whiten(np.ones(6))), [20, 20, 20, 10, 10, 10])


# ----------------------------------------------------------------------------- alignment
def _two_robots(T_world_odom_b, noise=0.0, seed=0):
    gt = circle(40)
    a_gt, b_gt = gt[:25], gt[15:]
    g = PoseGraph(min_support=1)
    g.add_chain(0, np.arange(25), a_gt)  # robot a: its odometry frame is the world
    b_odo = np.linalg.inv(T_world_odom_b) @ b_gt
    g.add_chain(1, np.arange(15, 40), b_odo)
    return g, gt


def test_two_robots_one_noiseless_closure_align_exactly():
    W = pose((0.3, -1.2, 0.5), (10, -3, 7))
    g, gt = _two_robots(W)
    g.add_closure(Closure(0, 20, 1, 22, np.linalg.inv(gt[20]) @ gt[22]))
    res = g.optimize("gnc")
    assert np.abs(res.T_world_odom[(1, 0)] - W).max() < 1e-9
    assert res.aligned(0) and res.aligned(1) and len(res.components) == 1
    assert np.abs(res.poses[1][1] - gt[15:]).max() < 1e-9


def test_unlinked_robot_is_its_own_component():
    g, gt = _two_robots(pose(t=(5, 0, 0)))
    g.add_chain(2, np.arange(5), circle(5))
    g.add_closure(Closure(0, 20, 1, 22, np.linalg.inv(gt[20]) @ gt[22]))
    res = g.optimize()
    assert res.aligned(1) and not res.aligned(2)
    assert res.components == [[(0, 0), (1, 0)], [(2, 0)]]


def test_segments_are_separate_chains():
    gt = circle(30)
    g = PoseGraph(min_support=1)
    odo = gt.copy()
    W2 = pose((0, 0.7, 0), (3, 0, -2))
    odo[15:] = np.linalg.inv(W2) @ gt[15:]  # VO restarted after a tracking loss at frame 15
    seg = np.array([0] * 15 + [1] * 15)
    g.add_chain(0, np.arange(30), odo, seg)
    g.add_closure(Closure(0, 14, 0, 16, np.linalg.inv(gt[14]) @ gt[16]))
    res = g.optimize()
    assert sorted(res.T_world_odom) == [(0, 0), (0, 1)]
    assert np.abs(res.T_world_odom[(0, 1)] - W2).max() < 1e-8
    assert np.abs(res.poses[0][1] - gt).max() < 1e-8


def test_sim3_closure_recovers_scale():
    gt = circle(40)
    g = PoseGraph(mode="sim3", min_support=1)
    g.add_chain(0, np.arange(25), gt[:25])
    s = 0.37  # robot b's monocular map is at another scale
    W = pose((0.2, 0.4, -0.1), (2, 1, -3), s=1 / s)  # T_world_odom_b as a similarity
    b_odo = np.linalg.inv(W) @ gt[15:]
    # poses must stay rigid in the chain: split the scale out of the rotation block
    sc = np.cbrt(np.linalg.det(b_odo[:, :3, :3]))
    b_odo[:, :3, :3] /= sc[:, None, None]
    g.add_chain(1, np.arange(15, 40), b_odo)
    Xa, Xb = gt[20], W @ b_odo[22 - 15]  # the closure measures the similarity between a and b's keyframe
    g.add_closure(Closure(0, 20, 1, 22, np.linalg.inv(Xa) @ Xb))
    res = g.optimize("none")
    assert np.cbrt(np.linalg.det(res.T_world_odom[(1, 0)][:3, :3])) == pytest.approx(1 / s, rel=1e-6)
    assert np.abs(res.poses[1][1][:, :3, 3] - gt[15:, :3, 3]).max() < 1e-6


# ----------------------------------------------------------------------------- robustness
def _noisy_pair(seed=0):
    rng = np.random.default_rng(seed)
    gt = circle(60, r=30)
    W = pose((0.1, 1.0, 0.0), (8, 0, -4))
    g = PoseGraph(odom_sigma_t=0.02, odom_sigma_r_deg=0.2, closure_sigma_t=0.05, closure_sigma_r_deg=0.5)
    g.add_chain(0, np.arange(40), gt[:40])
    g.add_chain(1, np.arange(20, 60), np.linalg.inv(W) @ gt[20:])
    good = []
    for i in range(22, 38, 2):
        N = pose(rng.normal(size=3) * 0.003, rng.normal(size=3) * 0.02)
        good.append(Closure(0, i, 1, i + 1, np.linalg.inv(gt[i]) @ gt[i + 1] @ N))
    bad = Closure(0, 30, 1, 50, pose((1.0, -2.0, 0.5), (12, -5, 3)))
    return g, good, bad, W


@pytest.mark.parametrize("mode", ["gnc", "pcm"])
def test_outlier_rejected_and_solution_matches_outlier_free(mode):
    g_clean, good, bad, W = _noisy_pair()
    for c in good:
        g_clean.add_closure(Closure(c.robot_a, c.kf_a, c.robot_b, c.kf_b, c.T_ab))
    clean = g_clean.optimize("none")
    g, good, bad, W = _noisy_pair()
    for c in good + [bad]:
        g.add_closure(c)
    res = g.optimize("gnc", pcm=(mode == "pcm"))
    rep = {c.id: c for c in res.closures}
    assert rep[bad.id].status == "rejected"
    assert rep[bad.id].reason.startswith("gnc" if mode == "gnc" else "pcm")
    assert all(rep[c.id].status == "accepted" for c in good)
    assert res.final_error == pytest.approx(clean.final_error, rel=1e-3, abs=1e-6)
    assert np.abs(res.T_world_odom[(1, 0)] - clean.T_world_odom[(1, 0)]).max() < 1e-4
    assert np.linalg.norm(res.T_world_odom[(1, 0)][:3, 3] - W[:3, 3]) < 0.2
    # without robustness the outlier drags the solution away
    g2, good2, bad2, _ = _noisy_pair()
    for c in good2 + [bad2]:
        g2.add_closure(c)
    naive = g2.optimize("none", pcm=False)
    assert np.linalg.norm(naive.T_world_odom[(1, 0)][:3, 3] - W[:3, 3]) > 0.5


def test_single_unsupported_closure_is_rejected_by_default():
    g, good, bad, W = _noisy_pair()
    g.add_closure(bad)
    res = g.optimize()
    assert res.closures[0].reason == "pcm: no consistent support"
    assert not res.aligned(1)


# ----------------------------------------------------------------------------- bad input
def test_bad_closures_and_chains_named():
    g, gt = _two_robots(np.eye(4))
    with pytest.raises(BackendError, match=r"unknown keyframe \(robot 1, frame 99\)"):
        g.add_closure(Closure(0, 1, 1, 99, np.eye(4)))
    with pytest.raises(BackendError, match="NaN"):
        g.add_closure(Closure(0, 1, 1, 20, np.full((4, 4), np.nan)))
    with pytest.raises(BackendError, match="not positive definite"):
        g.add_closure(Closure(0, 1, 1, 20, np.eye(4), information=-np.eye(6)))
    with pytest.raises(BackendError, match="not a rotation"):
        g.add_closure(Closure(0, 1, 1, 20, np.diag([2.0, 1, 1, 1])))
    with pytest.raises(BackendError, match="robot 7 keyframe 0 pose"):
        g.add_chain(7, np.arange(2), np.array([np.eye(4) * 2, np.eye(4)]))


# ----------------------------------------------------------------------------- g2o
def test_g2o_roundtrip_keeps_robot_keys(tmp_path):
    g, gt = _two_robots(pose(t=(1, 2, 3)))
    g.add_closure(Closure(0, 20, 1, 22, np.linalg.inv(gt[20]) @ gt[22]))
    g.add_closure(Closure(0, 21, 1, 23, np.linalg.inv(gt[21]) @ gt[23]))
    write_g2o(tmp_path / "g.g2o", g)
    vertices, edges = read_g2o(tmp_path / "g.g2o")
    assert len(vertices) == 50 and len(edges) == 24 + 24 + 2
    assert {split_key(k)[0] for k in vertices} == {0, 1}
    back, counts = graph_from_g2o(tmp_path / "g.g2o", min_support=1)
    assert counts["odometry_edges"] == 48 and len(back.closures) == 2
    assert np.allclose(back.chains[1]["poses"], g.chains[1]["poses"], atol=1e-6)
    # gtsam's own reader keeps the full Symbol keys of our file
    gg, vals = gtsam.readG2o(str(tmp_path / "g.g2o"), True)
    assert vals.exists(key(1, 39)) and vals.exists(key(0, 0))
    assert format_g2o(back) == format_g2o(graph_from_g2o(tmp_path / "g.g2o", min_support=1)[0])


def test_keys_past_52_robots_are_distinct_and_the_first_52_unchanged():
    """A fleet of 100 robots (the protocol at n = 100) has keys the back end tells apart; robots 0..51 keep
    the one-character Symbol keys of earlier files."""
    from backend.keys import MAX_ROBOTS, robot_char

    assert key(0, 7) == gtsam.Symbol("a", 7).key() and key(51, 3) == gtsam.Symbol("Z", 3).key()
    ks = {key(r, f): (r, f) for r in range(120) for f in (0, 1, 5000, (1 << 48) - 1)}
    assert len(ks) == 480 and all(split_key(k) == rf for k, rf in ks.items())
    assert split_key(key(MAX_ROBOTS - 1, 9)) == (MAX_ROBOTS - 1, 9)
    assert [robot_char(r) for r in (0, 25, 26, 51, 52, 103, 104)] == ["a", "z", "A", "Z", "a1", "Z1", "a2"]
    with pytest.raises(BackendError, match="robot id"):
        key(MAX_ROBOTS, 0)
    with pytest.raises(BackendError, match="keyframe index"):
        key(52, 1 << 48)
    # 60 robots, each in its own odometry frame, linked in a chain of closures: all aligned, exactly
    g, gt = PoseGraph(min_support=1), circle(61)
    for r in range(60):
        g.add_chain(r, np.arange(2), np.linalg.inv(pose(t=(r, 0, 0))) @ gt[r:r + 2])
    for r in range(59):
        g.add_closure(Closure(r, 1, r + 1, 0, np.linalg.inv(gt[r + 1]) @ gt[r + 1]))
    res = g.optimize()
    assert len(res.components) == 1
    assert all(np.abs(res.T_world_odom[(r, 0)] - pose(t=(r, 0, 0))).max() < 1e-6 for r in range(60))


@pytest.mark.parametrize("line,msg", [
    ("VERTEX_SE3:QUAT 1 2 3", "expected 9 fields"),
    ("EDGE_SE3:QUAT 1 2 0 0 0 0 0 0 1", "expected 31 fields"),
    ("VERTEX_SE3:QUAT {k} nan 0 0 0 0 0 1", "NaN"),
    ("VERTEX_SE2 1 0 0 0", "unsupported record"),
])
def test_malformed_g2o_lines(tmp_path, line, msg):
    p = tmp_path / "bad.g2o"
    p.write_text(f"VERTEX_SE3:QUAT {key(0, 0)} 0 0 0 0 0 0 1\n" + line.format(k=key(0, 1)) + "\n")
    with pytest.raises(BackendError, match=msg) as e:
        read_g2o(p)
    assert "bad.g2o:2" in str(e.value)


def test_optimize_cli(tmp_path):
    g, good, bad, W = _noisy_pair()
    for c in good + [bad]:
        g.add_closure(c)
    write_g2o(tmp_path / "in.g2o", g)
    r = subprocess.run([sys.executable, "-m", "mrslam", "optimize", str(tmp_path / "in.g2o"), "--out",
                        str(tmp_path / "out")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    import json

    s = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert s["rejected"] == 1 and s["accepted"] == len(good)
    assert (tmp_path / "out" / "robot_b.kitti.txt").read_text().count("\n") == 40
    assert (tmp_path / "out" / "merged.kitti.txt").read_text().count("\n") == 80
    vertices, _ = read_g2o(tmp_path / "out" / "optimized.g2o")
    assert len(vertices) == 80
    (tmp_path / "broken.g2o").write_text("EDGE_SE3:QUAT 1\n")
    r = subprocess.run([sys.executable, "-m", "mrslam", "optimize", str(tmp_path / "broken.g2o"), "--out",
                        str(tmp_path / "o2")], capture_output=True, text=True)
    assert r.returncode == 2 and "broken.g2o:1" in r.stderr and "Traceback" not in r.stderr


# ----------------------------------------------------------------------------- iSAM2
def test_incremental_matches_batch():
    g, good, bad, W = _noisy_pair()
    inc = IncrementalPoseGraph(odom_sigma_t=0.02, odom_sigma_r_deg=0.2, closure_sigma_t=0.05,
                               closure_sigma_r_deg=0.5)
    for r, ch in g.chains.items():
        inc.add_chain(r, ch["frames"], ch["poses"])
    assert inc.add_closure(good[0]) == "pending"  # one closure is not support enough
    assert (1, 0) not in inc.T_world_odom()
    states = [inc.add_closure(c) for c in good[1:]]
    assert states[0] == "accepted"
    assert inc.add_closure(bad).startswith("rejected")
    for c in good:
        g.add_closure(Closure(c.robot_a, c.kf_a, c.robot_b, c.kf_b, c.T_ab))
    batch = g.optimize("none")
    Wi = inc.T_world_odom()[(1, 0)]
    assert np.abs(Wi - batch.T_world_odom[(1, 0)]).max() < 1e-3


def test_a_closure_checked_against_the_accepted_ones_is_row_zero_of_the_pcm_matrix():
    """The online back end tests a new closure against a pair's accepted ones (_consistent_with_first, O(n)):
    the same verdicts as the first row of the full pairwise matrix, both orientations, outliers among them."""
    g, good, bad, _W = _noisy_pair()
    rng = np.random.default_rng(3)
    flipped = [Closure(c.robot_b, c.kf_b, c.robot_a, c.kf_a, np.linalg.inv(c.T_ab)) for c in good[::3]]
    wrong = [Closure(0, int(i), 1, int(i) + 1, pose(rng.normal(size=3) * 0.2, rng.normal(size=3) * 3))
             for i in rng.integers(20, 39, 6)]
    pool = good + flipped + wrong + [bad]
    seen = set()
    for _trial in range(30):
        cl = [pool[i] for i in rng.permutation(len(pool))[:int(rng.integers(2, len(pool) + 1))]]
        row = g._consistent_with_first(cl)
        assert row.dtype == bool and np.array_equal(row, g._consistency_matrix(cl)[0, 1:])
        seen.update(row.tolist())
    assert seen == {True, False}  # both verdicts were exercised


def test_real_kitti00_ten_robots_with_outliers(kitti_root):
    from backend.align import ate_rmse
    from mrslam.io import read_kitti
    from mrslam.sim.posegraph import build, make_problem

    poses = read_kitti(kitti_root / "poses" / "00.txt").poses
    chains, closures, outliers = make_problem(poses, 10, 1, 0.2)

    def ate(res, robots):
        est = np.concatenate([res.poses[r][1][:, :3, 3] for r in robots])
        return ate_rmse(est, np.concatenate([chains[r][1][:, :3, 3] for r in robots]))

    def copy(cs):
        return [Closure(c.robot_a, c.kf_a, c.robot_b, c.kf_b, c.T_ab) for c in cs]

    clean = build(chains, copy(closures)).optimize()
    aligned = [r for r in range(10) if clean.aligned(r)]
    res = build(chains, copy(closures + outliers)).optimize()
    assert [r for r in range(10) if res.aligned(r)] == aligned and len(aligned) >= 7
    out_ids = set(range(len(closures), len(closures) + len(outliers)))
    rejected = {c.id for c in res.closures if c.status != "accepted"}
    assert out_ids <= rejected
    # odometry only: every robot in its own frame, starting at the origin (nothing aligns them)
    odo = np.concatenate([chains[r][2][:, :3, 3] for r in aligned])
    odo_ate = ate_rmse(odo, np.concatenate([chains[r][1][:, :3, 3] for r in aligned]))
    assert ate(res, aligned) <= 1.5 * ate(clean, aligned)
    assert ate(res, aligned) < 0.05 * odo_ate


def test_chi2_constants_are_scipys():
    from scipy.stats import chi2

    from backend.graph import CHI2_99

    assert set(CHI2_99) == {6, 7} and all(CHI2_99[d] == chi2.ppf(0.99, d) for d in CHI2_99)
