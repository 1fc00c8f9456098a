"""The scheme engine's wire transport against real services in one zenoh session pair: the same replies as
the loopback, byte counts from the wire, and a failing receiver answered with its reason, not a timeout."""

import numpy as np
import pytest

from mrslam.net.codec import MsgType
from mrslam.net.messages import WireSizes
from mrslam.net.rpc import WireTransport, serve
from mrslam.net.transport import Endpoint, free_port
from mrslam.query import bow_counts, full_query_of
from place_recognition.bow import bow_from_words
from place_recognition.schemes import (
    LoopbackTransport,
    QueryResult,
    RobotServices,
    SchemeEngine,
)
from place_recognition.verification import VerificationResult

IDF = np.ones(5000)


def _keyframe_arrays(rng, n=300):
    kp = rng.uniform(0, 600, (n, 2)).astype(np.float32)
    pts = rng.uniform(1, 20, (n, 3)).astype(np.float32)
    pts[::3] = np.nan  # a third without stereo depth
    return kp, rng.integers(0, 8, n).astype(np.int8), rng.integers(0, 256, (n, 32), dtype=np.uint8), pts


@pytest.fixture()
def pair():
    p0, p1 = free_port(), free_port()
    a = Endpoint("rpc", 0, p0, [])
    b = Endpoint("rpc", 1, p1, [p0])
    yield a, b
    a.close()
    b.close()


def _services(r, n, fail=False):
    def verify(cand, query):
        if fail:
            raise RuntimeError("verification exploded")
        return VerificationResult(True, "accepted", np.eye(4), inliers=42, matches=50)

    return RobotServices(r, n, lambda f: None, verify, lambda d: bow_from_words(d[:, 0].astype(np.int64), IDF))


def _wait_link(ep, topic, receiver):
    import time

    for _ in range(100):
        if ep.request(topic, receiver, MsgType.CONTROL, 0.2, text="ping"):
            return
        time.sleep(0.1)  # (before the link is up a query finds no queryable and returns at once)
    raise AssertionError("no link")


def test_engine_over_the_wire_matches_the_loopback(pair):
    a, b = pair
    rng = np.random.default_rng(0)
    remote = _services(1, 2)
    serve(b, remote, IDF)
    b.serve("robot/1/ping", lambda m: (MsgType.CONTROL, dict(text="pong")))
    _wait_link(a, "robot/1/ping", 1)
    # robot 1 holds one keyframe whose words are the first descriptor byte of each feature
    kp, octv, desc, pts = _keyframe_arrays(rng)
    words = desc[:, 0].astype(np.int64)
    bow = bow_from_words(words, IDF)
    remote.add_own(0, 0.0, bow)
    engine_wire = SchemeEngine(0, 2, "query_all_gv1", WireTransport(a, IDF), _services(0, 2))
    loop_services = {1: _services(1, 2)}
    loop_services[1].add_own(0, 0.0, bow)
    engine_loop = SchemeEngine(0, 2, "query_all_gv1", LoopbackTransport(loop_services, WireSizes()), _services(0, 2))
    counts, norm = bow_counts(words, bow, IDF)
    results = []
    for eng in (engine_wire, engine_loop):
        results.append(eng.add_query(
            5, 1.0, bow, lambda ref, _room: full_query_of(0, 5, 1.0, ref, kp, octv, desc, pts, 300.0), counts, norm))
    wire, loop = results
    assert wire.best is not None and wire.best[:2] == (1, 0) and loop.best == wire.best
    assert [(v.cand_robot, v.cand_kf, v.accepted, v.inliers) for v in wire.verifications] == [(1, 0, True, 42)]
    assert wire.matches == loop.matches
    # every byte that crossed the wire is the loopback's model of it
    for t in ("partial_query", "partial_response", "verification_query"):
        assert wire.bytes[t] == loop.bytes[t] > 0, t
    assert not wire.timeouts and not wire.errors


def test_a_failing_receiver_answers_with_its_reason(pair):
    a, b = pair
    rng = np.random.default_rng(1)
    remote = _services(1, 2, fail=True)
    kp, octv, desc, pts = _keyframe_arrays(rng)
    bow = bow_from_words(desc[:, 0].astype(np.int64), IDF)
    remote.add_own(0, 0.0, bow)
    serve(b, remote, IDF)
    b.serve("robot/1/ping", lambda m: (MsgType.CONTROL, dict(text="pong")))
    _wait_link(a, "robot/1/ping", 1)
    tr = WireTransport(a, IDF, timeout_s=2.0, verify_timeout_s=2.0, retries=0)
    res = QueryResult(0, 5, 1.0)
    import time

    t = time.monotonic()
    got = tr.request_many("vq", [(1, full_query_of(0, 5, 1.0, 0.0, kp, octv, desc, pts, 300.0))], res)
    assert time.monotonic() - t < 1.5  # an answer, not the 2 s timeout
    assert got == [None]
    assert len(res.errors) == 1 and "verification exploded" in res.errors[0] and "robot 1" in res.errors[0]
    assert b.stats["handler_errors"] == 1 and "RuntimeError" in b.handler_errors[0]
    assert res.bytes["handler_error"] > 0


def test_a_byte_budget_gives_the_same_room_over_the_wire_as_on_the_loopback(pair):
    """With a byte budget the engine sizes the lean full query from the bytes the wire counted for the partial
    messages: over zenoh the room, the feature count and every byte are the loopback's."""
    from mrslam.query import Payload, lean_features_within

    a, b = pair
    rng = np.random.default_rng(2)
    K = np.array([[500.0, 0, 300], [0, 500.0, 300], [0, 0, 1]])
    remote = _services(1, 2)
    serve(b, remote, IDF, K=K)
    b.serve("robot/1/ping", lambda m: (MsgType.CONTROL, dict(text="pong")))
    _wait_link(a, "robot/1/ping", 1)
    kp, octv, desc, pts = _keyframe_arrays(rng, 2000)
    pts[:, :2] = (kp - 300.0) * pts[:, 2:3] / 500.0  # (points on their keypoints' rays)
    words = desc[:, 0].astype(np.int64)
    bow = bow_from_words(words, IDF)
    remote.add_own(0, 0.0, bow)
    loop_services = {1: _services(1, 2)}
    loop_services[1].add_own(0, 0.0, bow)
    pay, budget = Payload("lean", 700, 10, 1200), 40_000
    engines = (SchemeEngine(0, 2, "query_all_gv1", WireTransport(a, IDF), _services(0, 2), byte_budget=budget),
               SchemeEngine(0, 2, "query_all_gv1", LoopbackTransport(loop_services, WireSizes()), _services(0, 2),
                            byte_budget=budget))
    counts, norm = bow_counts(words, bow, IDF)
    rooms, sizes, results = [], [], []
    for eng in engines:
        def build(ref, room):
            fq = full_query_of(0, 5, 1.0, ref, kp, octv, desc, pts, 300.0, bow=bow, payload=pay, K=K, words=words,
                               room=room)
            rooms.append(room)
            sizes.append(len(fq.features.keypoints))
            return fq
        results.append(eng.add_query(5, 1.0, bow, build, counts, norm))
    wire, loop = results
    assert rooms[0] == rooms[1] == budget - wire.bytes["partial_query"] - wire.bytes["partial_response"]
    assert 700 < sizes[0] == sizes[1] < 1200  # more than the floor, as many as the room buys
    assert sizes[0] <= lean_features_within(rooms[0] - wire.bytes["verification_response"])
    for t in ("partial_query", "partial_response", "verification_query", "verification_response"):
        assert wire.bytes[t] == loop.bytes[t] > 0, t
    assert wire.total_bytes <= budget and engines[0].credit == engines[1].credit == budget - wire.total_bytes
    assert [v.accepted for v in wire.verifications] == [True] and not wire.timeouts and not wire.errors
