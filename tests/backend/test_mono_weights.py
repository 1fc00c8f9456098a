"""A monocular map's unit is arbitrary: the back end weighs its odometry and Sim(3) closures relative to the
chain's own lengths, so a closure a few metres off among right ones is rejected whatever the map's unit."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from backend.graph import Closure
from mrslam.alignment import _mono_closure_information, _odometry_information, align_graph
from mrslam.config import load_config


def pose(rv=(0, 0, 0), t=(0, 0, 0)):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rv).as_matrix()
    T[:3, 3] = t
    return T


def circle(n=60, r=30.0):  # keyframes 3.1 m apart
    return np.asarray([pose((0, 2 * math.pi * i / n, 0), (r * math.sin(2 * math.pi * i / n), 0,
                                                         r * (1 - math.cos(2 * math.pi * i / n)))) for i in range(n)])


W1 = pose((0.1, 1.0, 0.0), (8, 0, -4))  # robot 1's odometry frame in the world (metres)


def _fleet(unit0: float, unit1: float):
    """Two monocular robots on one circle, robot 0 keyframes 0-39 in a map of ``unit0`` metres per unit,
    robot 1 keyframes 20-59 in its own frame, ``unit1`` metres per unit; both maps slightly drifting (1 %)."""
    gt = circle()
    rng = np.random.default_rng(5)
    odom, maps = {}, {}
    for r, (lo, unit, W) in enumerate(((0, unit0, np.eye(4)), (20, unit1, W1))):
        P = np.linalg.inv(W) @ gt[lo:lo + 40]
        P[:, :3, 3] /= unit
        P[1:, :3, 3] += np.cumsum(rng.normal(0, 0.01 * 3.1 / unit / math.sqrt(3), (39, 3)), axis=0)
        maps[r] = (P, unit, W)
        odom[r] = {i: (lo + i, 0, float(i), P[i]) for i in range(40)}
    return gt, odom, maps


def _closure(gt, maps, kf_a: int, kf_b: int, off_m=(0.0, 0.0, 0.0), sigma_units=None):
    """A Sim(3) closure robot 0's keyframe kf_a -> robot 1's kf_b (indices in their maps) from ground truth:
    T_ab maps b's camera into a's, its translation in a's unit, ``off_m`` metres off in a's camera;
    ``sigma_units``: an information of that translation sigma in a's unit (the verification's, floored)."""
    (_P0, u0, _W0), (_P1, u1, _W1) = maps[0], maps[1]
    G = np.linalg.inv(gt[kf_a]) @ gt[20 + kf_b]
    T = G.copy()
    T[:3, 3] = (G[:3, 3] + np.asarray(off_m)) / u0
    T[:3, :3] *= u1 / u0  # b's unit in a's
    info = None
    if sigma_units is not None:
        info = np.diag([1 / math.radians(0.2) ** 2] * 3 + [1 / sigma_units ** 2] * 3)
    return Closure(0, kf_a, 1, kf_b, T, info)


def _run(closures, odom, *sets):
    cfg = load_config(None, ["backend.robust=gnc", *sets])
    _used, res = align_graph(odom, closures, cfg.backend, mono={0, 1})
    status = {(c.kf_a, c.kf_b): c.status for c in res.closures}
    return [status[(c.kf_a, c.kf_b)] for c in closures], res  # (in the closures' order)


RIGHT = [(a, a - 20) for a in range(22, 40, 2)]  # the same places, every other keyframe of the overlap
OFF = (30, 11)  # robot 0's keyframe 30 to robot 1's 11 (ground truth: 3.1 m apart), 2 m off
OLD = ["backend.mono_odometry_sigma_rel=0", "backend.mono_closure_sigma_rel=0"]


@pytest.mark.parametrize("units", [(20.0, 50.0), (180.0, 12.0)])
@pytest.mark.parametrize("with_info", [False, True])
def test_a_closure_2_m_off_among_right_ones_is_rejected_whatever_the_maps_unit(units, with_info):
    gt, odom, maps = _fleet(*units)

    def closures(sig):
        out = [_closure(gt, maps, a, b, sigma_units=sig) for a, b in RIGHT]
        return out + [_closure(gt, maps, *OFF, off_m=(1.2, 0.0, 1.6), sigma_units=sig)]

    # before: no information reached the back end from a Sim(3) verification, so the configured sigmas in the
    # map's unit (0.1 unit: 2-18 m) and odometry of 0.05 unit per edge (1-9 m): the closure 2 m off fits
    before, _ = _run(closures(None), odom, *OLD)
    assert before[-1] == "accepted"
    # now: with or without the verification's information (its 1 cm floor, taken in the map's unit)
    status, res = _run(closures(0.01 if with_info else None), odom)
    assert status[:-1] == ["accepted"] * len(RIGHT)
    assert status[-1] == "rejected"
    assert res.aligned(0) and res.aligned(1)


def test_right_closures_at_a_distance_are_kept():
    # closures between keyframes a few metres apart (the views' distance), all right, keep their weight
    gt, odom, maps = _fleet(20.0, 50.0)
    closures = [_closure(gt, maps, a, a - 20 + d, sigma_units=0.01) for a, d in zip(range(22, 40, 2), (1, -1, 2, 0, 1,
                                                                                                          -2, 1, 0, 2))]
    status, res = _run(closures, odom)
    assert status == ["accepted"] * len(closures)


def test_the_weights_are_relative_to_the_chains_lengths():
    cfg = load_config(None, ["backend.mono_odometry_sigma_rel=0.02", "backend.mono_closure_sigma_rel=0.05"]).backend
    P = np.repeat(np.eye(4)[None], 4, axis=0)
    P[:, 0, 3] = [0.0, 0.1, 0.3, 0.3]  # steps 0.1, 0.2 and 0 (the floor: a tenth of the median step, 0.1)
    sig = np.sqrt(1 / np.diagonal(_odometry_information(P, cfg, 0.02, mono=True), axis1=1, axis2=2))
    np.testing.assert_allclose(sig[:, 3], [0.002, 0.004, 0.0002])
    np.testing.assert_allclose(sig[:, 6], 0.02)
    stereo = np.sqrt(1 / np.diagonal(_odometry_information(P, cfg, 1e-4), axis1=1, axis2=2))
    np.testing.assert_allclose(stereo[:, 3], cfg.odometry_sigma_t)  # (a stereo chain: metres, unchanged)
    T = pose(t=(0.3, 0.0, 0.4))  # 0.5 units long
    info = np.diag([1 / math.radians(0.3) ** 2] * 3 + [1e8] * 3)
    cov = np.linalg.inv(_mono_closure_information(T, info, cfg, step_a=0.1))
    np.testing.assert_allclose(np.sqrt(np.diag(cov)), [math.radians(0.3)] * 3 + [0.025] * 3)
    cov = np.linalg.inv(_mono_closure_information(pose(), None, cfg, step_a=0.1))  # no length: the chain's step
    np.testing.assert_allclose(np.sqrt(np.diag(cov)), [math.radians(1.0)] * 3 + [0.005] * 3)


def test_a_sim3_verifications_information_reaches_the_reply_as_its_pose_marginal():
    # the reply's (and the wire's) information is 6x6: a Sim(3) result's 7x7 was dropped before, so the back
    # end weighed every monocular closure by configured sigmas; now its marginal over the log-scale
    from place_recognition.services import _pose_information

    rng = np.random.default_rng(1)
    A = rng.normal(size=(7, 7))
    info7 = A @ A.T + 7 * np.eye(7)
    np.testing.assert_allclose(np.linalg.inv(_pose_information(info7)), np.linalg.inv(info7)[:6, :6], atol=1e-12)
    six = info7[:6, :6]
    assert _pose_information(six) is six
    assert _pose_information(None) is None and _pose_information(np.zeros((7, 7))) is None
