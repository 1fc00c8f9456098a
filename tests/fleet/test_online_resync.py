"""The online alignment recovers from lost publications: robot 1's FIRST keyframe publication never reaches
robot 0 (before, every later online update raised BackendError "unknown keyframe (robot 1, frame 0)" once a
closure named it); the real GraphCollector of robot 0 aligns online all along, a sync brings the missing keyframe,
and the online alignment then holds every keyframe and matches the batch alignment of the same graph."""

from __future__ import annotations

import numpy as np

from backend.graph import Closure
from mrslam.alignment import OnlineAligner, align_graph
from mrslam.assembly import RobotAssembly
from mrslam.config import Config
from mrslam.fleet.node import GraphCollector, RobotNode
from mrslam.net.codec import MsgType
from mrslam.net.messages import robot_key
from mrslam.net.transport import Endpoint
from mrslam.vo.keyframe import Keyframe
from place_recognition.vocabulary import VocabularyTree
from tests.backend.test_graph import circle, pose
from tests.net.inproc import Bus

K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
SPANS = {0: range(0, 40), 1: range(30, 70)}
W = {0: pose((0.0, 0.3, 0.0), (2, 0, 1)), 1: pose((0.1, 1.0, 0.0), (8, 0, -4))}


def _world():
    gt = circle(70, r=30.0)
    odo = {r: {k: np.linalg.inv(W[r]) @ gt[i] for k, i in enumerate(SPANS[r])} for r in SPANS}
    return gt, odo


def _closures(gt):
    def closure(ia, ib):  # robot 1 (the querier, b) found robot 0's keyframe ia at its ib
        ka, kb = SPANS[0].index(ia), SPANS[1].index(ib)
        return Closure(0, ka, 1, kb, np.linalg.inv(gt[ia]) @ gt[ib], None, inliers=100)

    return [closure(30, 30), closure(31, 31)] + [closure(i, i + 1) for i in range(32, 39, 2)]


def _keyframe(r, k, T):
    e = np.zeros((0,), np.float32)
    return Keyframe(r, k, k, 0.1 * k, T, np.zeros((0, 2), np.float32), np.zeros(0, np.int8),
                    np.zeros((0, 32), np.uint8), np.zeros((0, 3), np.float32), e, e)


def test_a_lost_first_keyframe_publication_is_resynced_and_aligned_online(monkeypatch):
    Bus().install(monkeypatch)  # (robots 0 and 1 on one in-process bus)
    voc = VocabularyTree.random(4, 3, seed=1)
    gt, odo = _world()
    nodes, graphs = {}, {}
    for r in (0, 1):
        ep = Endpoint("resync", r, None, [], members={0, 1})
        parts = RobotAssembly(K, 50.0, query_timeout_s=0.01, verify_timeout_s=0.01, retries=0)
        nodes[r] = RobotNode(r, 2, ep, voc, parts)
        graphs[r] = GraphCollector(nodes[r], Config())
    closures = _closures(gt)
    for k, T in odo[0].items():
        nodes[0].add_keyframe(_keyframe(0, k, T), 0.1 * k)
    for k, T in odo[1].items():  # robot 1 maps and publishes each keyframe as it is made: the first one is lost
        nodes[1].add_keyframe(_keyframe(1, k, T), 0.1 * k)
        if k > 0:
            nodes[1].ep.publish(robot_key(1, "odom"), MsgType.ODOMETRY, **nodes[1].odometry_fields([k]))
    for c in closures:  # and its closures (kf_b 0 and 1 among them: they name the lost keyframe)
        nodes[1].closures[(c.robot_a, c.kf_a, c.robot_b, c.kf_b)] = c
        nodes[1].ep.publish(robot_key(1, "closure"), MsgType.CLOSURE, **nodes[1].closure_fields([c]))
        graphs[0].add_local()
        res = graphs[0].align(online=True).result  # (raised "unknown keyframe (robot 1, frame 0)")
    assert 0 not in graphs[0].odom[1] and len(graphs[0].odom[1]) == 39
    assert res.aligned(1)  # the closures that do not need keyframe 0 placed robot 1 already
    assert 0 not in res.poses[1][0]

    assert graphs[0].sync([1], 0.5) == []  # what the lost publication missed
    assert 0 in graphs[0].odom[1]
    res = graphs[0].align(online=True).result
    assert graphs[0].online.rebuilds == 1
    assert list(res.poses[1][0]) == list(range(40)) and res.aligned(1)
    assert all(rep.status == "accepted" for rep in res.closures) and len(res.closures) == len(closures)
    _u, ref = align_graph(graphs[0].odom, closures, Config().backend)
    for r in (0, 1):
        assert np.abs(res.poses[r][1][:, :3, 3] - ref.poses[r][1][:, :3, 3]).max() < 0.05
    # and then incrementally again: a new keyframe of robot 1 goes in without a rebuild
    T = odo[1][39] @ pose((0, 0.05, 0), (0, 0, 0.9))
    nodes[1].add_keyframe(_keyframe(1, 40, T), 4.0)
    nodes[1].ep.publish(robot_key(1, "odom"), MsgType.ODOMETRY, **nodes[1].odometry_fields([40]))
    res = graphs[0].align(online=True).result
    assert graphs[0].online.rebuilds == 1 and list(res.poses[1][0]) == list(range(41))


def test_keyframes_in_any_order_and_a_refused_closure_leave_the_online_alignment_whole():
    gt, odo = _world()
    closures = _closures(gt)
    al = OnlineAligner(Config().backend)
    heard: dict[int, dict] = {0: {k: (k, 0, 0.1 * k, T) for k, T in odo[0].items()}, 1: {}}
    order = [5, 3, 9, 0, 1, 2, 4, 6, 7, 8, *range(10, 40)]  # a gap, later ones, then the gap filled
    degenerate = Closure(1, 3, 1, 3, np.eye(4), None, inliers=50)  # one keyframe twice: the graph refuses it
    for k in order:
        heard[1][k] = (k, 0, 0.1 * k, odo[1][k])
        usable, res = al.update(heard, [c for c in [*closures, degenerate] if c.kf_b in heard[1]])
    assert list(res.poses[1][0]) == list(range(40)) and res.aligned(1)
    assert al.rebuilds >= 1 and (1, 3, 1, 3) in al.refused and degenerate not in usable
    _u, ref = align_graph(heard, closures, Config().backend)
    assert np.abs(res.poses[1][1][:, :3, 3] - ref.poses[1][1][:, :3, 3]).max() < 0.05
