"""The fleet's graph outlives its members: a robot that joins after another died gets the dead one's odometry
and closures from a survivor (``GraphCollector.sync(fleet=True)``), over real zenoh sessions on loopback."""

import time

import numpy as np
import pytest

from backend.graph import Closure
from mrslam.assembly import RobotAssembly
from mrslam.config import Config
from mrslam.fleet.node import GraphCollector, RobotNode
from mrslam.net.codec import MsgType
from mrslam.net.messages import robot_key
from mrslam.net.transport import Endpoint, free_port
from mrslam.vo.keyframe import Keyframe
from place_recognition.vocabulary import VocabularyTree

K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])


def _keyframe(r, i):
    T = np.eye(4)
    T[:3, 3] = [i, r, 0.5 * i]
    e = np.zeros((0,), np.float32)
    return Keyframe(r, i, 100 * r + i, 0.1 * i, T, np.zeros((0, 2), np.float32), np.zeros(0, np.int8),
                    np.zeros((0, 32), np.uint8), np.zeros((0, 3), np.float32), e, e)


class _Member:
    def __init__(self, r, port, connect, voc):
        self.ep = Endpoint("relay", r, port, connect)
        self.node = RobotNode(r, 3, self.ep, voc, RobotAssembly(K, 50.0, query_timeout_s=0.3, verify_timeout_s=1.0))
        self.graph = GraphCollector(self.node, Config())
        for i in range(4):
            self.node.add_keyframe(_keyframe(r, i), 0.1 * i)

    def publish(self, closure=None):
        self.ep.publish(robot_key(self.node.robot, "odom"), MsgType.ODOMETRY, **self.node.odometry_fields())
        if closure is not None:
            self.node.closures[(closure.robot_a, closure.kf_a, closure.robot_b, closure.kf_b)] = closure
            self.ep.publish(robot_key(self.node.robot, "closure"), MsgType.CLOSURE,
                            **self.node.closure_fields([closure]))


def _until(cond, what, timeout=15.0):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if cond():
            return
        time.sleep(0.05)
    raise AssertionError(what)


@pytest.fixture()
def fleet():
    voc = VocabularyTree.random(4, 3, seed=1)
    p0 = free_port()
    members = {0: _Member(0, p0, [], voc)}
    yield members, voc, p0
    for m in members.values():
        m.ep.close()


def test_a_late_joiner_gets_a_dead_members_graph_from_a_survivor(fleet):
    members, voc, p0 = fleet
    m0 = members[0]
    members[1] = m1 = _Member(1, free_port(), [p0], voc)
    T = np.eye(4)
    T[:3, 3] = [0.1, 0.2, 0.3]
    c = Closure(0, 2, 1, 3, T, inliers=77)
    for _ in range(100):  # (a publication before the link is up is lost: again until robot 0 heard it)
        m1.publish(c)
        if len(m0.graph.odom.get(1, {})) == 4 and (0, 2, 1, 3) in m0.graph.closures:
            break
        time.sleep(0.1)
    assert len(m0.graph.odom.get(1, {})) == 4 and (0, 2, 1, 3) in m0.graph.closures
    m1.ep.close()  # robot 1 dies
    del members[1]
    members[2] = m2 = _Member(2, free_port(), [p0], voc)
    _until(lambda: m2.ep.request(robot_key(0, "graph"), 0, MsgType.CONTROL, 0.3, text="odometry"), "no link")

    # what robot 2 can ask the members themselves for: robot 0's graph, nothing of robot 1
    missing = m2.graph.sync([0, 1], 1.0)
    assert missing == [1] and 1 not in m2.graph.odom and set(m2.graph.odom) == {0, 2}
    assert (0, 2, 1, 3) not in m2.graph.closures

    # what a survivor heard: robot 1's keyframes and its closure, as robot 1 sent them
    assert m2.graph.sync([0], 1.0, fleet=True) == []
    got = m2.graph.odom[1]
    assert sorted(got) == [0, 1, 2, 3]
    for i, (frame, seg, t, pose) in got.items():
        kf = _keyframe(1, i)
        assert (frame, seg) == (kf.frame, kf.segment) and t == pytest.approx(kf.t)
        np.testing.assert_allclose(pose, kf.T_odom_cam)
    relayed = m2.graph.closures[(0, 2, 1, 3)]
    np.testing.assert_allclose(relayed.T_ab, T)
    assert relayed.inliers == 77
