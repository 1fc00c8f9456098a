"""A robot's services verify its candidates with their local map from its own keyframe map
(``verification.local_map_keyframes``): the replay's lookup (the fleet node's is the same assembly call)."""

import numpy as np

from mrslam.assembly import RobotAssembly
from mrslam.config import load_config
from mrslam.keyframes import local_map_of
from mrslam.replay import _Replay
from mrslam.vo.keyframe import Keyframe
from tests.place_recognition.test_verification_local_map import FB, K, _views


def _keyframe(index, f, T_odom_cam, segment=0):
    n = len(f.keypoints)
    return Keyframe(0, index, index, float(index), T_odom_cam, f.keypoints, f.octaves, f.descriptors,
                    f.points, f.depth_sigma, np.full(n, np.nan, np.float32), segment,
                    {"bow_words": np.zeros(0, np.int64), "bow_weights": np.zeros(0)})


def _robot(cfg_overrides):
    """Robot 0's map: keyframe 0 the neighbour, keyframe 1 the candidate (its VO poses: the scene's), and the
    replay's services of it; (the replay, the query's features, the true T_ab)."""
    a, n, b, T, T_an = _views(0, n_shared=16)
    T_odom_a = np.eye(4)
    kfs = [_keyframe(0, n, T_odom_a @ T_an), _keyframe(1, a, T_odom_a)]
    parts = RobotAssembly.of(load_config(None, cfg_overrides), K, FB)
    return _Replay({0: kfs}, "dii", parts, True), b, T


def test_the_services_verify_a_candidate_with_its_local_map_only_when_configured():
    off, b, T = _robot([])
    assert off.services[0].lookup(1).local_map is None
    assert not off.services[0].verify(off.services[0].lookup(1), b).accepted
    on, b, T = _robot(["verification.local_map_keyframes=2"])
    cand = on.services[0].lookup(1)
    n_pts = int(np.isfinite(on.kfs[(0, 0)].points_cam).all(1).sum())
    assert cand.local_map is not None and len(cand.local_map) == n_pts
    # the neighbour's points moved into the candidate's frame by the VO poses
    assert np.allclose(cand.local_map.points[0], (np.linalg.inv(on.kfs[(0, 1)].T_odom_cam) @ on.kfs[(0, 0)].T_odom_cam
                                                  @ np.r_[on.kfs[(0, 0)].points_cam[0], 1.0])[:3], atol=1e-5)
    r = on.services[0].verify(cand, b)
    assert r.accepted and r.checks["local_map_inliers"] > 100, r.reason
    assert np.linalg.norm(r.T_ab[:3, 3] - T[:3, 3]) < 0.05
    # the first keyframe has no preceding one; a keyframe of another segment is no neighbour
    assert on.services[0].lookup(0).local_map is None
    other = dict(on.kfs)
    other[(0, 0)] = _keyframe(0, b, np.eye(4), segment=7)
    assert local_map_of(on.kfs[(0, 1)], lambda i: other.get((0, i)), 2, FB) is None


def test_a_fleet_node_looks_its_candidates_up_with_their_local_map(monkeypatch):
    from mrslam.fleet.node import RobotNode
    from mrslam.net.transport import Endpoint
    from place_recognition.vocabulary import VocabularyTree
    from tests.net.inproc import Bus

    Bus().install(monkeypatch)
    a, n, b, T, T_an = _views(0, n_shared=16)
    ep = Endpoint("h14lm", 0, None, [], members={0})
    parts = RobotAssembly(K, FB, query_timeout_s=0.01, verify_timeout_s=0.01, retries=0, local_map_keyframes=2)
    node = RobotNode(0, 1, ep, VocabularyTree.random(4, 3, seed=1), parts)
    try:
        node.add_keyframe(_keyframe(0, n, T_an), 0.0)
        node.add_keyframe(_keyframe(1, a, np.eye(4)), 1.0)
        cand = node.services.lookup(1)
        assert cand.local_map is not None and len(cand.local_map) > 100
        r = node.services.verify(cand, b)
        assert r.accepted and np.linalg.norm(r.T_ab[:3, 3] - T[:3, 3]) < 0.05, r.reason
    finally:
        ep.close()
