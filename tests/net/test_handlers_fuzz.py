"""Mutated VALID messages of every type, decoded by a real Endpoint and fed to the real handlers behind it.

Robot 0 is a real :class:`RobotNode` with its :class:`GraphCollector` on an in-process bus (tests/net/inproc.py:
the real Endpoint, no sockets); robot 1 is a hostile member that sends robot 0 requests, publications and replies
built from valid messages and then mutated: bytes overwritten, the message cut, or one field re-shaped or given
extreme values (re-packed without any check). Whatever arrives must either be rejected with a WireError (counted
by reason in ``ep.received.rejected``) or be handled: no handler error, no exception out of robot 0's add-query,
sync or alignment (batch and online), and robot 0 keeps working afterwards.
"""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mrslam.assembly import RobotAssembly
from mrslam.config import Config
from mrslam.fleet.node import GraphCollector, RobotNode
from mrslam.keyframes import bow_hook
from mrslam.net.codec import FIELDS, MsgType, WireError, decode, encode, fleet_id
from mrslam.net.messages import full_query_fields, partial_query_fields, reply_fields
from mrslam.net.transport import Endpoint
from mrslam.query import FULL, Payload, bow_counts, full_query_of
from mrslam.vo.keyframe import Keyframe
from place_recognition.dii import PartialQuery
from place_recognition.schemes import VerificationReply
from place_recognition.vocabulary import VocabularyTree
from tests.net.inproc import Bus, raw_encode

FLEET = "fuzz"
FID = fleet_id(FLEET)
K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])


def _keyframe(voc, r, i, n=120, seed=0):
    rng = np.random.default_rng(seed + 31 * i + 1000 * r)
    kp = rng.uniform([0, 0], [640, 480], (n, 2)).astype(np.float32)
    z = rng.uniform(2, 30, n)
    pts = np.stack([(kp[:, 0] - 320) * z / 500, (kp[:, 1] - 240) * z / 500, z], 1).astype(np.float32)
    pts[::4] = np.nan
    T = np.eye(4)
    T[:3, 3] = [0.5 * i, 0, 0.1 * r]
    kf = Keyframe(r, i, 10 * i, 0.1 * i, T, kp, rng.integers(0, 4, n).astype(np.int8),
                  rng.integers(0, 256, (n, 32), dtype=np.uint8), pts, np.full(n, 0.05, np.float32),
                  np.full(n, np.nan, np.float32))
    bow_hook(voc)(kf)
    return kf


class Harness:
    """Robot 0 (real) and a hostile robot 1 (raw bytes) on one in-process bus."""

    def __init__(self, monkeypatch):
        self.bus = Bus().install(monkeypatch)
        self.voc = VocabularyTree.random(4, 3, seed=1)
        self.ep = Endpoint(FLEET, 0, None, [], members={0, 1})
        # (a replicated DII, so that hand-offs are merged: every word held by both robots)
        parts = RobotAssembly(K, 50.0, query_timeout_s=0.01, verify_timeout_s=0.01, retries=0)
        self.node = RobotNode(0, 2, self.ep, self.voc, parts, replicas=2)
        self.graph = GraphCollector(self.node, Config())
        self.alignments = []
        self.ep.subscribe("robot/*/alignment", self.alignments.append)  # (what the runner does with one)
        self.answer: dict[str, list[bytes]] = {}
        for what in ("pq", "lq", "vq", "graph", "fleet", "ho"):
            self.bus.serve_raw(f"mrslam/{FLEET}/robot/1/{what}", lambda _q, w=what: self.answer.get(w, []))
        self.kf_next = 0
        for _ in range(3):  # robot 0 has a map, and robot 1's shard answers nothing yet
            self.add_query()
        self.templates = self._templates()
        self.robot1_known()

    def robot1_known(self) -> None:
        """Robot 0 heard robot 1's keyframes (so that robot 1's closures reach the back end)."""
        self.graph.closures.clear()
        self.graph.odom.clear()
        self.graph.mono.clear()
        self.graph.online = None
        self.bus.put(f"mrslam/{FLEET}/robot/1/odom", encode(MsgType.ODOMETRY, FID, 1, 0xFFFF, 1,
                                                            **self.templates[7][3]))

    def add_query(self):
        kf = _keyframe(self.voc, 0, self.kf_next)
        self.kf_next += 1
        return self.node.add_query(kf, kf.t)

    def _templates(self) -> list[tuple[str, str, MsgType, dict]]:
        """(how it is delivered, where, type, fields) of valid messages of every type from robot 1."""
        kf = _keyframe(self.voc, 1, 4)
        bow_words, bow_w = kf.extra["bow_words"], kf.extra["bow_weights"]
        from place_recognition.bow import BowVector

        bow = BowVector(bow_words, bow_w)
        counts, norm = bow_counts(kf.extra["words"], bow, self.voc.weights)
        mine = bow_words % 2 == 0  # robot 0's words
        pq = PartialQuery(1, 4, 0.4, 0, bow_words[mine], bow_w[mine], True, 0.2, counts[mine], norm)
        full = full_query_of(1, 4, 0.4, 0.2, kf.keypoints, kf.octaves, kf.descriptors, kf.points_cam, 50.0, bow=bow,
                             payload=FULL)
        lean = full_query_of(1, 4, 0.4, 0.2, kf.keypoints, kf.octaves, kf.descriptors, kf.points_cam, 50.0, bow=bow,
                             payload=Payload("lean", 60), K=K, words=kf.extra["words"])
        T = np.eye(4)
        T[:3, 3] = [0.1, 0.2, 0.3]
        closures = dict(robot_a=[0, 0], kf_a=[1, 2], robot_b=[1, 1], kf_b=[0, 1], T_ab=np.stack([T, T]),
                        inliers=[40, 41], information=np.stack([np.eye(6) * 100, np.zeros((6, 6))]))
        poses = np.repeat(np.eye(4)[None], 3, 0)
        poses[:, 0, 3] = [0, 1, 2]
        odom = dict(robot=1, keyframes=[0, 1, 2], frames=[0, 10, 20], segments=[0, 0, 0], times=[0, 0.1, 0.2],
                    poses=poses, mono=0)
        v = VerificationReply(1, 2, True, T, 40, 60, np.eye(6) * 50, "accepted", 0.01, 0.02)
        reply = reply_fields(full, v, 1) | dict(query_robot=0, query_kf=0)
        return [
            ("query", "robot/0/pq", MsgType.PARTIAL_QUERY, partial_query_fields(pq, self.voc.weights, 1)),
            ("query", "robot/0/lq", MsgType.PARTIAL_QUERY, partial_query_fields(pq, self.voc.weights, 1)),
            ("query", "robot/0/vq", MsgType.VERIFICATION_QUERY, full_query_fields(full)),
            ("query", "robot/0/vq", MsgType.VERIFICATION_QUERY, full_query_fields(lean)),
            ("query", "robot/0/ho", MsgType.POSTINGS, dict(robots=[1, 1], frames=[3, 4], times=[0.3, 0.4],
                                                           words=[2, 4], weights=[0.1, 0.2])),
            ("query", "robot/0/graph", MsgType.CONTROL, dict(text="closures")),
            ("query", "robot/0/fleet", MsgType.CONTROL, dict(text="fleet")),
            ("publish", "robot/1/odom", MsgType.ODOMETRY, odom),
            ("publish", "robot/1/closure", MsgType.CLOSURE, closures),
            ("publish", "robot/1/alignment", MsgType.ALIGNMENT, dict(
                robots=[0, 1], aligned=[1, 1], kf_robot=[1, 1, 1], kf_index=[0, 1, 2], poses=poses,
                cl_robot_a=[0], cl_kf_a=[1], cl_robot_b=[1], cl_kf_b=[0], cl_accepted=[1], cl_reasons="ok")),
            ("reply", "pq", MsgType.PARTIAL_RESPONSE, dict(query_robot=0, query_kf=0, robots=[1], frames=[2],
                                                           scores=[0.4])),
            ("reply", "vq", MsgType.VERIFICATION_RESPONSE, reply),
            ("reply", "vq", MsgType.ERROR, dict(reason=b"verification exploded")),
            ("reply", "graph", MsgType.ODOMETRY, odom),
            ("reply", "graph", MsgType.CLOSURE, closures),
            ("reply", "fleet", MsgType.ODOMETRY, odom | dict(robot=0)),  # (relayed: others' keyframes)
            ("reply", "fleet", MsgType.CLOSURE, closures),
        ]

    def deliver(self, how: str, where: str, data: bytes) -> None:
        if how == "query":
            self.bus.get(f"mrslam/{FLEET}/{where}", data)
        elif how == "publish":
            self.bus.put(f"mrslam/{FLEET}/{where}", data)
        elif where in ("pq", "vq"):  # robot 0's add-query gets it as robot 1's answer
            self.answer = {where: [data], **({"pq": [self.valid_pq()]} if where == "vq" else {})}
            self.add_query()
            self.answer = {}
        else:  # robot 0's sync gets it from robot 1's graph or relay
            self.answer = {where: [data]}
            self.graph.sync([1], 0.01, fleet=where == "fleet")
            self.answer = {}

    def valid_pq(self) -> bytes:
        """Robot 1's partial response naming its keyframe 2 as the best candidate (so that a full query goes
        there)."""
        return encode(MsgType.PARTIAL_RESPONSE, FID, 1, 0, 1, query_robot=0, query_kf=self.kf_next, robots=[1],
                      frames=[2], scores=[0.9])


# one field of a message re-shaped or given extreme values, or bytes overwritten, or the message cut
FIELD_MUTATIONS = ("shrink", "grow", "ndim", "empty", "max", "zero", "neg", "nan", "huge", "tiny", "swap", "scale")


def mutate_fields(mtype: MsgType, fields: dict, which: int, how: str, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    f = FIELDS[mtype][which % len(FIELDS[mtype])]
    out = {k: np.array(v) if not isinstance(v, (bytes, str)) else np.frombuffer(
        v.encode() if isinstance(v, str) else v, np.uint8).copy() for k, v in fields.items()}
    a = np.asarray(out[f.name])
    dt = np.dtype("<u4" if f.dtype == "dv4" else "<u2" if f.dtype == "v2" else f.dtype)
    if how == "shrink" and a.ndim:
        a = a[: max(0, len(a) - 1 - int(rng.integers(3)))]
    elif how == "grow" and a.ndim:
        a = np.concatenate([a, a[-1:] if len(a) else np.zeros((1, *a.shape[1:]), a.dtype)])
    elif how == "ndim":
        a = a[None] if a.ndim < 3 else a.reshape(-1)
    elif how == "empty":
        a = np.zeros((0, *a.shape[1:]) if a.ndim else (0,), a.dtype)
    elif how == "scale" and f.transform:  # a similarity transform (a Sim(3) verification's) where SE(3) is due
        a = a.astype(np.float64).copy()
        a[..., :3, :3] *= 1.5
    elif how == "swap" and a.ndim >= 2:
        a = a.reshape(a.shape[0] * 2, -1) if a.shape[-1] % 2 == 0 else a.T
    elif a.size:
        a = a.astype(np.float64).copy()
        i = np.unravel_index(int(rng.integers(a.size)), a.shape) if a.ndim else ()
        top = float(np.finfo(dt).max) if dt.kind == "f" else float(np.iinfo(dt).max)
        a[i] = {"max": top, "zero": 0.0, "neg": -1.0, "nan": np.nan, "huge": 1e12,
                "tiny": 1e-300, "shrink": 0.0, "grow": 1.0, "swap": 3.0, "scale": 2.0}[how]
        if dt.kind != "f":
            a = np.nan_to_num(a, nan=0.0)
            a = np.clip(a, np.iinfo(dt).min, np.iinfo(dt).max).astype(dt)
        else:
            with np.errstate(over="ignore"):
                a = a.astype(dt)
    if f.dtype == "dv4" and a.ndim == 1:  # a varint field's values must still be encodable
        a = np.unique(np.asarray(a, np.int64).clip(0, 2**32 - 1))
    out[f.name] = a
    return out


MUTATION = st.one_of(
    st.tuples(st.just("byte"), st.integers(0, 10**6), st.integers(0, 255)),
    st.tuples(st.just("cut"), st.integers(1, 80), st.just(0)),
    st.tuples(st.sampled_from(FIELD_MUTATIONS), st.integers(0, 40), st.integers(0, 2**31)),
)


def check_one(h: Harness, i: int, mutation: tuple, outcomes: dict) -> None:
    """Deliver template ``i`` mutated: either rejected (a WireError, counted by reason) or handled, never a
    handler error nor an exception out of robot 0's add-query, sync or alignment."""
    how, where, mtype, fields = h.templates[i]
    if how == "reply" and "query_kf" in fields:  # (an answer to the add-query it is delivered to)
        fields = fields | {"query_kf": h.kf_next}
    receiver = 0 if how != "publish" else 0xFFFF
    kind, a, b = mutation
    if kind in ("byte", "cut"):
        data = bytearray(encode(mtype, FID, 1, receiver, 5, **fields))
        if kind == "byte":
            data[a % len(data)] = b
        else:
            del data[len(data) - a % len(data):]
        data = bytes(data)
    else:
        try:
            data = raw_encode(mtype, mutate_fields(mtype, fields, a, kind, b), FID, 1, receiver, 5)
        except ValueError:  # (a varint field's value out of its range: not encodable at all)
            return
    try:
        decode(data, FID)
        ok = True
    except WireError:
        ok = False
    if mtype in (MsgType.ODOMETRY, MsgType.CLOSURE):
        h.robot1_known()  # (each case on its own: the collector as robot 0 starts it)
    before, errors = sum(h.ep.received.rejected.values()), h.ep.stats["handler_errors"]
    h.deliver(how, where, data)
    rejected = sum(h.ep.received.rejected.values()) > before
    if mtype in (MsgType.ODOMETRY, MsgType.CLOSURE) and not rejected:  # what the collector took, aligned
        h.graph.add_local()  # (robot 0's own map, as sync adds it; its first keyframes: the graph stays small)
        h.graph.odom[0] = {k: v for k, v in h.graph.odom[0].items() if k < 3}
        h.graph.align()
        h.graph.align(online=True)
    assert h.ep.stats["handler_errors"] == errors, (i, mutation, h.ep.handler_errors[-1])
    if not ok:
        assert rejected  # (a WireError, counted by reason)
    outcomes["rejected" if rejected else "handled"] += 1


def _still_works(h: Harness) -> None:
    """An add-query answered validly by robot 1 yields its closure."""
    h.answer = {"pq": [h.valid_pq()], "vq": [encode(MsgType.VERIFICATION_RESPONSE, FID, 1, 0, 9,
                                                    **h.templates[11][3] | {"query_kf": h.kf_next})]}
    res = h.add_query()
    assert [v.accepted for v in res.verifications] == [True]
    assert h.ep.stats["handler_errors"] == 0, h.ep.handler_errors


def test_every_field_of_every_message_type_mutated_never_crashes_a_handler(monkeypatch):
    """Every field of every message type (and each way robot 0 gets it) re-shaped and given extreme values."""
    h = Harness(monkeypatch)
    assert {t for _h, _w, t, _f in h.templates} == set(MsgType)  # every message type is covered
    outcomes = {"rejected": 0, "handled": 0}
    for i, (_how, _where, mtype, _f) in enumerate(h.templates):
        for j in range(len(FIELDS[mtype])):
            for how in FIELD_MUTATIONS:
                check_one(h, i, (how, j, 1000 * i + j), outcomes)
    assert outcomes["rejected"] > 100 and outcomes["handled"] > 100, outcomes
    _still_works(h)


def test_mutated_bytes_of_valid_messages_never_crash_a_handler(monkeypatch):
    h = Harness(monkeypatch)
    outcomes = {"rejected": 0, "handled": 0}

    # derandomize: the same 150 examples every run (a CI run fails only on what a developer's run fails on)
    @settings(max_examples=150, deadline=None, suppress_health_check=list(HealthCheck), database=None,
              derandomize=True)
    @given(st.integers(0, len(h.templates) - 1), MUTATION)
    def run(i, mutation):
        check_one(h, i, mutation, outcomes)

    run()
    assert outcomes["rejected"] > 30 and outcomes["handled"] > 30, outcomes
    _still_works(h)


@pytest.mark.parametrize("field,value", [("T_ab", np.eye(4)[:2].reshape(2, 4)), ("information", np.ones((1, 6)))])
def test_a_malformed_reply_is_rejected_and_the_querier_goes_on(monkeypatch, field, value):
    """The issue's case: a verification response whose T_ab is 2x4 (or information 1x6) used to crash the
    querier's closure_fields in its worker thread; now it is rejected at decode, counted, and the add-query
    completes (as a timeout of that robot)."""
    h = Harness(monkeypatch)
    bad = raw_encode(MsgType.VERIFICATION_RESPONSE, h.templates[11][3] | {field: value, "query_kf": h.kf_next},
                     FID, 1, 0, 5)
    h.answer = {"pq": [h.valid_pq()], "vq": [bad]}
    res = h.add_query()
    assert res.verifications == [] and 1 in res.timeouts
    assert h.ep.received.rejected == {"bad shape": 1}
    assert h.ep.stats["handler_errors"] == 0


def test_a_reply_that_fails_to_encode_is_answered_with_an_error(monkeypatch):
    """A handler whose reply cannot be encoded (its lengths disagree) answers with an ERROR at once, counted
    among the handler errors, instead of leaving its asker to wait out the timeout."""
    Bus().install(monkeypatch)
    a = Endpoint(FLEET, 0, None, [], members={0, 1})
    b = Endpoint(FLEET, 1, None, [], members={0, 1})
    b.serve("robot/1/graph", lambda m: (MsgType.CLOSURE, dict(
        robot_a=[0, 0], kf_a=[1], robot_b=[1, 1], kf_b=[2, 3], T_ab=np.zeros((2, 4, 4)), inliers=[1, 2],
        information=np.zeros((2, 6, 6)))))
    got = a.request("robot/1/graph", 1, MsgType.CONTROL, 5.0, text="closures")
    assert [m.type for m in got] == [MsgType.ERROR]
    assert "encoding the reply" in got[0].text("reason") and "CLOSURE.kf_a" in got[0].text("reason")
    assert b.stats["handler_errors"] == 1 and a.stats["timeouts"] == 0
