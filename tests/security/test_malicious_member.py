"""A malicious member of the fleet (it holds the fleet's credentials, so links and keys do not stop it) against
the REAL handlers of honest robots: their RobotNode (DII shard, hand-off), GraphCollector (closures, odometry,
alignment) and WireTransport (replies), on the in-process bus under the real Endpoint (tests/net/inproc.py).

Each attack is rejected, counted by its reason, and leaves the honest robots' closures and alignment identical
to a run without it. (What is checked is content against the sender: without message signatures a member
that forges the header's sender id on another robot's key is stopped only by zenoh's access control with TLS,
tests/net/test_transport.py.)
"""

from __future__ import annotations

import numpy as np
import pytest

from backend.graph import Closure
from mrslam.assembly import RobotAssembly
from mrslam.config import Config
from mrslam.fleet.node import GraphCollector, RobotNode
from mrslam.net.codec import OBSERVER, MsgType, encode, fleet_id
from mrslam.net.messages import robot_key
from mrslam.net.transport import Endpoint
from mrslam.vo.keyframe import Keyframe
from place_recognition.vocabulary import VocabularyTree
from tests.backend.test_graph import circle, pose
from tests.net.inproc import Bus

FLEET = "sec"
FID = fleet_id(FLEET)
K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
SPANS = {0: range(0, 30), 2: range(20, 50)}  # robots 0 and 2 overlap over places 20-29
W = {0: pose((0.0, 0.3, 0.0), (2, 0, 1)), 2: pose((0.1, 1.0, 0.0), (8, 0, -4))}
GT = circle(50, r=25.0)


def _kf(r, k, T):
    e = np.zeros((0,), np.float32)
    return Keyframe(r, k, k, 0.1 * k, T, np.zeros((0, 2), np.float32), np.zeros(0, np.int8),
                    np.zeros((0, 32), np.uint8), np.zeros((0, 3), np.float32), e, e)


def _closure(ra, ia, rb, ib, T=None):
    ka, kb = SPANS[ra].index(ia), SPANS[rb].index(ib)
    return Closure(ra, ka, rb, kb, np.linalg.inv(GT[ia]) @ GT[ib] if T is None else T, np.eye(6) * 400.0,
                   inliers=100)


#: what the honest robots found: robot 0's add-queries matched robot 2's keyframes and robot 2's robot 0's
HONEST = {0: [_closure(2, 21, 0, 22), _closure(2, 25, 0, 25)], 2: [_closure(0, 23, 2, 24), _closure(0, 27, 2, 28)]}


class Fleet:
    """Robots 0 and 2 honest (their real nodes and collectors), robot 1 a member that lies."""

    def __init__(self, monkeypatch, replicas: int | None = None):
        self.bus = Bus().install(monkeypatch)
        voc = VocabularyTree.random(4, 3, seed=1)
        self.voc = voc
        self.nodes, self.graphs = {}, {}
        for r in (0, 1, 2):
            ep = Endpoint(FLEET, r, None, [], members={0, 1, 2})
            self.nodes[r] = RobotNode(r, 3, ep, voc, RobotAssembly(K, 50.0, query_timeout_s=0.01,
                                                                       verify_timeout_s=0.01, retries=0),
                                      replicas=replicas)
            self.graphs[r] = GraphCollector(self.nodes[r], Config())
        for r in (0, 2):
            for k, i in enumerate(SPANS[r]):
                self.nodes[r].add_keyframe(_kf(r, k, np.linalg.inv(W[r]) @ GT[i]), 0.1 * k)
            self.nodes[r].ep.publish(robot_key(r, "odom"), MsgType.ODOMETRY, **self.nodes[r].odometry_fields())

    def honest_closures(self) -> None:
        for r, cl in HONEST.items():
            node = self.nodes[r]
            for c in cl:
                node.closures[(c.robot_a, c.kf_a, c.robot_b, c.kf_b)] = c
            node.ep.publish(robot_key(r, "closure"), MsgType.CLOSURE, **node.closure_fields(cl))

    def rejected(self, r: int) -> dict:
        return dict(self.nodes[r].ep.received.rejected)

    def state(self, r: int):
        """Robot r's closures (as its collector holds them) and its alignment's poses."""
        g = self.graphs[r]
        g.sync([x for x in (0, 2) if x != r], 0.05)
        cl = {k: (c.T_ab.tobytes(), c.inliers) for k, c in g.closures.items()}
        res = g.align().result
        return cl, {x: res.poses[x][1].tobytes() for x in (0, 2)}, [rep.status for rep in res.closures]


def _baseline(monkeypatch) -> dict:
    f = Fleet(monkeypatch)
    f.honest_closures()
    return {r: f.state(r) for r in (0, 2)}


def test_forged_closures_for_others_are_rejected_and_the_honest_alignment_is_unchanged(monkeypatch):
    base = _baseline(monkeypatch)
    assert all(st == "accepted" for st in base[0][2]) and len(base[0][0]) == 4  # (both robots' closures)
    f = Fleet(monkeypatch)
    liar = f.nodes[1]
    f.honest_closures()
    wrong = pose((0.5, -1.0, 0.2), (9, 3, -2))
    forged = [
        _closure(0, 23, 2, 24, wrong),  # robot 2's closure, overwritten with a lie
        _closure(2, 21, 0, 22, wrong),  # robot 0's
        _closure(0, 20, 2, 29, wrong),  # a closure between robots 0 and 2 that neither found
    ]
    liar.ep.publish(robot_key(1, "closure"), MsgType.CLOSURE, **liar.closure_fields(forged))
    # on its own graph queryable too (what a sync fetches from it)
    liar.closures.update({(c.robot_a, c.kf_a, c.robot_b, c.kf_b): c for c in forged})
    for r in (0, 2):
        f.graphs[r].sync([1], 0.05)
    # and closures that name a robot outside the fleet, or one keyframe twice, on its own key as the querier
    bad = [Closure(7, 1, 1, 2, np.eye(4), None, inliers=50), Closure(1, 2, 1, 2, np.eye(4), None, inliers=50)]
    liar.ep.publish(robot_key(1, "closure"), MsgType.CLOSURE, **liar.closure_fields(bad))
    for r in (0, 2):
        assert f.rejected(r).get("closure not from its querier") == 6  # 3 published + 3 in its graph reply
        assert f.rejected(r).get("closure names a non-member") == 1
        assert f.rejected(r).get("closure of a keyframe with itself") == 1
    liar.closures.clear()
    got = {r: f.state(r) for r in (0, 2)}
    assert got == base


def test_postings_under_another_id_or_from_an_observer_are_not_inserted(monkeypatch):
    f = Fleet(monkeypatch)
    shard = f.nodes[0].services.shard.index
    words = np.arange(0, len(f.voc.weights), 3)  # robot 0's words (w mod 3)

    def pq(sender, query_robot, receiver=0, insert=1):
        return encode(MsgType.PARTIAL_QUERY, FID, sender, receiver, 9, query_robot=query_robot, query_kf=5, t=0.5,
                      ref_score=0.0, insert=insert, top_k=1, norm=float(f.voc.weights[words].sum()), words=words,
                      counts=np.ones(len(words)))

    def ask(data, key="robot/0/pq"):
        return f.bus.get(f"mrslam/{FLEET}/{key}", data)

    replies = ask(pq(1, 2))  # robot 1 inserts a keyframe "of robot 2"
    assert len(replies) == 1  # answered at once, with an ERROR (the asker does not wait out its timeout)
    err = f.nodes[1].ep._decode(replies[0].ok.payload.to_bytes(), replies[0].ok.key_expr)
    assert err.type == MsgType.ERROR and "query_robot is not the sender" in err.text("reason")
    assert ask(pq(OBSERVER, OBSERVER)) and f.rejected(0).get("insert from a non-member") == 1  # observers ask
    assert ask(pq(1, 1, receiver=2)) == []  # a query recorded for robot 2, replayed to robot 0: not answered
    assert f.rejected(0) == {"query_robot is not the sender": 1, "insert from a non-member": 1,
                             "receiver is not the key's robot": 1}
    assert len(shard.postings(words)[0]) == 0  # nothing was inserted
    assert len(ask(pq(1, 1))) == 1  # robot 1 speaking for itself is served
    rb = shard.postings(words)[0]
    assert len(rb) == len(words) and set(rb.tolist()) == {1}
    # an observer's query that only asks is answered
    obs = ask(pq(OBSERVER, OBSERVER, insert=0))
    assert f.nodes[1].ep._decode(obs[0].ok.payload.to_bytes()).type == MsgType.PARTIAL_RESPONSE


def test_handed_off_postings_only_from_a_words_holders(monkeypatch):
    f = Fleet(monkeypatch, replicas=2)
    node = f.nodes[0]
    own = node.ownership
    words = np.arange(len(f.voc.weights))
    held1 = np.any(own.owners(words) == 1, axis=1)
    assert held1.any() and (~held1).any()

    def handoff(ws):
        n = len(ws)
        data = encode(MsgType.POSTINGS, FID, 1, 0, 4, robots=np.ones(n), frames=np.arange(n), times=np.zeros(n),
                      words=ws, weights=np.full(n, 0.1))
        return f.bus.get(f"mrslam/{FLEET}/robot/0/ho", data)

    handoff(words[~held1][:5])  # words robot 1 never held: it does not speak for them
    assert f.rejected(0) == {"hand-off of words the sender never held": 1}
    assert len(node.services.shard.index.postings(words)[0]) == 0
    handoff(words[held1][:5])  # its own words' postings are merged
    assert len(node.services.shard.index.postings(words)[0]) == 5
    # after a membership change, from a holder under the previous membership still
    node.set_members([0, 2], handoff=False)
    prev = words[held1 & ~np.any(node.ownership.owners(words) == 1, axis=1)]
    handoff(prev[5:8])
    assert len(node.services.shard.index.postings(words)[0]) == 5 + len(prev[5:8])


@pytest.mark.parametrize("lie,reason", [
    (dict(query_kf=99), "reply to another query"),  # a recorded reply replayed to another add-query
    (dict(cand_robot=2), "verification of another robot's keyframe"),  # robot 1 speaking for robot 2
])
def test_replies_that_answer_another_query_or_speak_for_another_robot_are_rejected(monkeypatch, lie, reason):
    f = Fleet(monkeypatch)
    node = f.nodes[0]
    kf = 30  # robot 0's next keyframe

    f.bus.queryables = [d for d in f.bus.queryables if "/robot/1/" not in d.key]  # robot 1 answers as it likes
    f.bus.serve_raw(f"mrslam/{FLEET}/robot/1/pq", lambda _q: [encode(
        MsgType.PARTIAL_RESPONSE, FID, 1, 0, 1, query_robot=0, query_kf=kf, robots=[1], frames=[3], scores=[0.9])])
    f.bus.serve_raw(f"mrslam/{FLEET}/robot/1/vq", lambda _q: [encode(
        MsgType.VERIFICATION_RESPONSE, FID, 1, 0, 2, **(dict(
            query_robot=0, query_kf=kf, cand_robot=1, cand_kf=3, accepted=1, T_ab=np.eye(4), inliers=80, matches=90,
            information=np.eye(6), t_cs=0.0, t_gv=0.0, reason="accepted") | lie))])
    from mrslam.keyframes import bow_hook

    rng = np.random.default_rng(0)
    k = _kf(0, kf, np.eye(4))
    k.keypoints = rng.uniform(0, 400, (60, 2)).astype(np.float32)
    k.octaves = np.zeros(60, np.int8)
    k.descriptors = rng.integers(0, 256, (60, 32), dtype=np.uint8)
    k.points_cam = np.full((60, 3), 5.0, np.float32)
    k.depth_sigma = np.full(60, 0.1, np.float32)
    k.right_x = np.full(60, np.nan, np.float32)
    bow_hook(f.voc)(k)
    res = node.add_query(k, 3.0)
    assert res.verifications == [] and node.closures == {}
    assert f.rejected(0) == {reason: 1} and any(reason in e for e in res.errors)


def test_an_observer_may_only_query(monkeypatch):
    """The observer's id (mrslam fleet status) publishing a closure, or answering a query: rejected, counted."""
    f = Fleet(monkeypatch)
    fields = dict(robot_a=[0], kf_a=[1], robot_b=[OBSERVER], kf_b=[2], T_ab=np.eye(4)[None], inliers=[40],
                  information=np.zeros((1, 6, 6)))
    f.bus.put(f"mrslam/{FLEET}/server/closure", encode(MsgType.CLOSURE, FID, OBSERVER, 0xFFFF, 3, **fields))
    f.bus.put(f"mrslam/{FLEET}/robot/1/closure", encode(MsgType.CLOSURE, FID, OBSERVER, 0xFFFF, 4, **fields))
    assert f.rejected(0) == {"the observer may only query": 1}  # (robot/*/closure: the second one only)
    assert f.graphs[0].closures == {}


def test_a_flood_of_queries_is_refused_beyond_the_rate_and_the_others_are_still_served(monkeypatch):
    """Robot 1 floods robot 0's partial-query queryable: after its burst (net.query_burst, 200) it is served at
    most net.query_rate_per_s (50) a second, the rest refused at once with an ERROR and counted; robot 2, whose
    bucket is its own, is served as before."""
    from mrslam.net.transport import RateLimit

    f = Fleet(monkeypatch)
    words = np.arange(0, len(f.voc.weights), 3)

    def pq(sender, seq):
        return encode(MsgType.PARTIAL_QUERY, FID, sender, 0, seq, query_robot=sender, query_kf=5, t=0.5,
                      ref_score=0.0, insert=0, top_k=1, norm=float(f.voc.weights[words].sum()), words=words,
                      counts=np.ones(len(words)))

    def ask(sender, seq):
        (r,) = f.bus.get(f"mrslam/{FLEET}/robot/0/pq", pq(sender, seq))
        return f.nodes[sender].ep._decode(r.ok.payload.to_bytes(), r.ok.key_expr)

    # the flood 1 ms apart on the limiter's clock (a loaded machine's real asks can each take longer than the
    # refill's 20 ms, which would serve every one of them and test nothing)
    clock = iter(np.arange(0.0, 10.0, 0.001))
    f.nodes[0].ep.limits[False].clock = lambda: float(next(clock))
    kinds = [ask(1, 100 + i).type for i in range(400)]
    served, refused = kinds.count(MsgType.PARTIAL_RESPONSE), kinds.count(MsgType.ERROR)
    # 200 from the burst, then 0.05 tokens per ask: one more every 20 asks
    assert served + refused == 400 and 200 <= served <= 200 + 50 * 0.4 + 1, served
    assert f.rejected(0) == {"flood: over the query rate": refused}
    assert kinds[-1] == MsgType.ERROR and ask(2, 7).type == MsgType.PARTIAL_RESPONSE
    # the buckets: per sender and per message type, refilled at the rate
    now = [0.0]
    lim = RateLimit(2.0, 3, clock=lambda: now[0])
    assert [lim.admit(1, 5) for _ in range(4)] == [True, True, True, False]
    assert lim.admit(2, 5) and lim.admit(1, 6)
    now[0] += 0.6  # 1.2 tokens
    assert lim.admit(1, 5) and not lim.admit(1, 5)
    assert all(RateLimit(0.0, 1).admit(1, 5) for _ in range(100))  # rate 0: no limit
