"""The fleet's alignment (mrslam.alignment.align_graph) with monocular robots: Sim(3) odometry and closures,
a scale jump inside a monocular chain recovered, mixed stereo/mono fleets exported in metric scale."""

from __future__ import annotations

import numpy as np

from backend.graph import Closure
from mrslam.config import Config
from tests.backend.test_graph import circle, pose


def _mono_chain(gt_cams: np.ndarray, units_per_m: np.ndarray, W: np.ndarray) -> np.ndarray:
    """A monocular robot's keyframe poses in its own frame (``W``: its odometry frame in the world, rigid) and
    unit: each step's translation in map units = metres x ``units_per_m`` of that step (a scale that jumps
    where the array does)."""
    local = np.linalg.inv(W) @ gt_cams
    out = [np.eye(4)]
    out[0][:3, :3] = local[0][:3, :3]
    out[0][:3, 3] = local[0][:3, 3] * units_per_m[0]
    for i in range(1, len(local)):
        step = np.linalg.inv(local[i - 1]) @ local[i]
        step[:3, 3] *= units_per_m[i]
        out.append(out[-1] @ step)
    return np.asarray(out)


def _closure(gt, ia, ib, ra, rb, ka, kb, unit_a, unit_b) -> Closure:
    """The Sim(3) a verification measures between keyframe ka of robot ra (map units per metre ``unit_a``
    there) and kb of rb: x_a = s R x_b + t in a's units, s = unit_a / unit_b."""
    G = np.linalg.inv(gt[ia]) @ gt[ib]
    T = np.eye(4)
    T[:3, :3] = (unit_a / unit_b) * G[:3, :3]
    T[:3, 3] = G[:3, 3] * unit_a
    return Closure(ra, ka, rb, kb, T)


def _fleet(jump: bool):
    """Stereo robots 0 (gt 0-24) and 2 (gt 30-44) anchor monocular robot 1 (gt 15-44), whose unit jumps from
    2.7 to 2.0 units per metre at gt 28 (a monocular map's scale after a hard turn) when ``jump``."""
    gt = circle(45)
    u = np.where(np.arange(15, 45) < 28, 2.7, 2.0 if jump else 2.7)
    W1 = pose((0.1, 0.5, -0.05), (3.0, 0.5, -2.0))
    odom = {0: {k: (k, 0, float(k), gt[k]) for k in range(25)},
            1: {k: (15 + k, 0, 15.0 + k, T) for k, T in enumerate(_mono_chain(gt[15:], u, W1))},
            2: {k: (30 + k, 0, 30.0 + k, gt[30 + k]) for k in range(15)}}
    closures = [_closure(gt, i, i, 0, 1, i, i - 15, 1.0, u[i - 15]) for i in (17, 20, 23)]
    closures += [_closure(gt, i, i, 2, 1, i - 30, i - 15, 1.0, u[i - 15]) for i in (33, 37, 41)]
    return gt, odom, closures


def _aligned_error(res, gt, odom, r) -> float:
    fr, P = res.poses[r]
    G = gt[[odom[r][int(k)][0] for k in fr]]
    return float(np.abs(P[:, :3, 3] - G[:, :3, 3]).max())


def test_a_monocular_chain_with_a_scale_jump_is_recovered_between_stereo_anchors():
    from mrslam.alignment import align_graph

    b = Config().backend
    gt, odom, closures = _fleet(jump=True)
    used, res = align_graph(odom, closures, b, mono={1})
    assert len(used) == 6 and all(c.status == "accepted" for c in res.closures)
    assert res.world_scale == "metric"
    assert all(res.aligned(r) for r in (0, 1, 2))
    # the monocular robot's metres: its two scales, before and after the jump, both found
    fr, _P = res.poses[1]
    s = np.asarray(res.scales[1])
    assert abs(np.median(s[fr < 10]) - 1 / 2.7) < 0.01 and abs(np.median(s[fr > 16]) - 1 / 2.0) < 0.01, s
    # in metres: the jump spread over the odometry edges between the two anchors leaves at most a metre or so
    # on an 84 m chain (the tail and robot 2 have no other anchor); without the jump, exact
    assert _aligned_error(res, gt, odom, 1) < 1.5
    gt, odom, closures = _fleet(jump=False)
    _used, res = align_graph(odom, closures, b, mono={1})
    assert _aligned_error(res, gt, odom, 1) < 1e-3 and _aligned_error(res, gt, odom, 2) < 1e-3


def test_a_monocular_root_is_exported_in_the_stereo_robots_metres():
    from mrslam.alignment import align_graph

    gt, odom, closures = _fleet(jump=False)
    odom = {0: odom[1], 1: odom[0]}  # the monocular robot is now robot 0, the root of the alignment
    closures = [Closure(1 if c.robot_a == 0 else c.robot_a, c.kf_a, 0, c.kf_b, c.T_ab)
                for c in closures if c.robot_a == 0]
    _used, res = align_graph(odom, closures, Config().backend, mono={0})
    assert res.world_scale.startswith("metric (stereo robot 1)"), res.world_scale
    # metric: the stereo robot's and the monocular robot's keyframes one rigid motion away from the truth
    from backend.align import umeyama

    for r in (0, 1):
        fr, P = res.poses[r]
        G = gt[[odom[r][int(k)][0] for k in fr], :3, 3]
        _R, _t, s = umeyama(P[:, :3, 3], G, with_scale=True)
        assert abs(s - 1.0) < 0.01, (r, s)


def test_online_alignment_follows_the_batch_one_as_the_fleet_maps():
    """Three stereo robots on one circle, fed as they map (robot 1's keyframes before robot 0 has any, a
    closure before its keyframe arrived, a wrong closure): the incremental alignment (iSAM2 + PCM) places
    each robot once two consistent closures tie it in, rejects the wrong one, and ends in robot 0's frame
    within 5 cm of the batch alignment of the same graph."""
    from scipy.spatial.transform import Rotation

    from mrslam.alignment import OnlineAligner, align_graph

    rng = np.random.default_rng(1)
    gt = circle(90, r=40.0)
    spans = {0: range(0, 40), 1: range(30, 70), 2: range(60, 90)}
    W = {0: pose((0.0, 0.3, 0.0), (2, 0, 1)), 1: pose((0.1, 1.0, 0.0), (8, 0, -4)), 2: pose((0, -2.0, 0.1), (-5, 1, 9))}
    odo = {r: {k: np.linalg.inv(W[r]) @ gt[i] for k, i in enumerate(spans[r])} for r in spans}
    for r in odo:  # odometry noise: a small drift per step
        for k in range(1, len(odo[r])):
            N = np.eye(4)
            N[:3, :3] = Rotation.from_rotvec(rng.normal(size=3) * 0.001).as_matrix()
            N[:3, 3] = rng.normal(size=3) * 0.01
            odo[r][k] = odo[r][k - 1] @ (np.linalg.inv(np.linalg.inv(W[r]) @ gt[spans[r][k - 1]]) @
                                         np.linalg.inv(W[r]) @ gt[spans[r][k]]) @ N

    def closure(ra, ia, rb, ib):
        ka, kb = spans[ra].index(ia), spans[rb].index(ib)
        return Closure(ra, ka, rb, kb, np.linalg.inv(gt[ia]) @ gt[ib], None, inliers=100)

    good = [closure(0, i, 1, i + 1) for i in range(31, 39, 2)] + [closure(1, i, 2, i + 1) for i in range(61, 69, 2)]
    bad = Closure(0, 35, 2, 5, pose((1.0, -2.0, 0.5), (12, -5, 3)), None, inliers=60)
    cfg = Config().backend
    al = OnlineAligner(cfg)
    heard: dict[int, dict] = {}
    steps = [(1, 0, 20), (0, 0, 20), (2, 0, 10), (1, 20, 40), (0, 20, 40), (2, 10, 30)]
    early = closure(1, 66, 2, 67)  # heard once robot 2 has keyframe 7, before robot 1 has its 36: it waits
    for r, a, b in steps:
        heard.setdefault(r, {}).update({k: (k, 0, float(k), odo[r][k]) for k in range(a, b)})
        cl = [c for c in [*good, bad] if c.kf_a in heard.get(c.robot_a, {}) and c.kf_b in heard.get(c.robot_b, {})]
        if 7 in heard.get(2, {}):
            cl.append(early)
        usable, res = al.update(heard, cl)
    assert res.aligned(0) and res.aligned(1) and res.aligned(2)
    st = {(c.robot_a, c.kf_a, c.robot_b, c.kf_b): rep.status for c, rep in zip(usable, res.closures, strict=True)}
    assert st[(0, 35, 2, 5)] == "rejected" and sum(v == "accepted" for v in st.values()) == len(good) + 1
    _u, ref = align_graph(heard, [*good, bad, early], cfg)
    for r in (0, 1, 2):
        fr, P = res.poses[r]
        fr_ref, P_ref = ref.poses[r]
        assert list(fr) == list(fr_ref)
        assert np.abs(P[:, :3, 3] - P_ref[:, :3, 3]).max() < 0.05, r
    assert np.allclose(res.poses[0][1][0], odo[0][0], atol=0.05)  # the world is robot 0's frame
