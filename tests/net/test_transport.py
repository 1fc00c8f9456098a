"""Two real OS processes exchange a partial query and response over zenoh on loopback, bytes counted."""

import json
import subprocess
import sys
import textwrap

import pytest

from mrslam.net.transport import NetError, free_port, open_session, session_config

SERVER = textwrap.dedent("""
    import sys, time, json
    from mrslam.net.transport import Endpoint
    from mrslam.net.codec import MsgType
    ep = Endpoint("t", 1, int(sys.argv[1]), [])
    def h(m):
        return MsgType.PARTIAL_RESPONSE, dict(query_robot=m.scalar("query_robot"), query_kf=m.scalar("query_kf"),
                                              robots=[1], frames=[7],
                                              scores=[float(m["counts"].sum()) / m.scalar("norm")])
    ep.serve("robot/1/pq", h)
    print("ready", flush=True)
    sys.stdin.readline()
    print(json.dumps(ep.received.to_dict()), flush=True)
    ep.close()
""")


def test_query_reply_between_processes_counts_bytes():
    import numpy as np

    from mrslam.net.codec import MsgType
    from mrslam.net.transport import Endpoint

    p1, p2 = free_port(), free_port()
    srv = subprocess.Popen([sys.executable, "-c", SERVER, str(p1)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                           text=True)
    try:
        assert srv.stdout.readline().strip() == "ready"
        ep = Endpoint("t", 0, p2, [p1])
        reps = []
        for _ in range(50):  # the link comes up within a moment
            reps = ep.request("robot/1/pq", 1, MsgType.PARTIAL_QUERY, 0.5, query_robot=0, query_kf=3, t=0.3,
                              ref_score=0.1, insert=1, top_k=1, norm=100.0, words=np.arange(100), counts=np.ones(100))
            if reps:
                break
        assert len(reps) == 1 and reps[0]["frames"].tolist() == [7]
        assert abs(reps[0]["scores"][0] - 1.0) < 1e-5
        sent = ep.sent.to_dict()["bytes"]["partial_query"]
        got = ep.received.to_dict()["bytes"]["partial_response"]
        # a session on the same key expressions but with another fleet id is rejected, counted, not answered
        from mrslam.net.codec import fleet_id

        other = Endpoint("t", 5, free_port(), [p1])
        other.fid = fleet_id("intruder")
        answers = []
        for _ in range(10):
            answers += other.request("robot/1/pq", 1, MsgType.PARTIAL_QUERY, 0.3, query_robot=5, query_kf=1,
                                     t=0.0, ref_score=0.0, insert=0, top_k=1, norm=1.0, words=[1], counts=[1])
        assert answers == []
        other.close()
        ep.close()
        srv.stdin.write("\n")
        srv.stdin.flush()
        seen = json.loads(srv.stdout.readline())
        assert seen["bytes"]["partial_query"] >= sent and got > 0
        assert seen["messages"]["partial_query"] >= 1
        assert seen["rejected"].get("wrong fleet", 0) >= 1
    finally:
        srv.kill()
        srv.wait()


def test_config_is_loopback_peer_without_scouting():
    cfg = json.loads(session_config(7000, [7001, 7002]))
    assert cfg["mode"] == "peer" and cfg["scouting"]["multicast"]["enabled"] is False
    assert cfg["scouting"]["gossip"]["enabled"] is False
    assert all(e.startswith("tcp/127.0.0.1:") for e in cfg["listen"]["endpoints"] + cfg["connect"]["endpoints"])


def test_port_already_taken_is_a_clear_error():
    import socket

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen(1)
    try:
        with pytest.raises(NetError, match="already in use"):
            open_session(s.getsockname()[1])
    finally:
        s.close()


def test_several_replies_to_one_query_all_arrive():
    """A queryable answering with several messages on one key (the backend's sync) loses none of them."""
    import time

    from mrslam.net.codec import MsgType
    from mrslam.net.transport import Endpoint

    p1, p2 = free_port(), free_port()
    a, b = Endpoint("t2", 1, p1, []), Endpoint("t2", 0, p2, [p1])
    try:
        a.serve("robot/1/graph", lambda m: [(MsgType.CONTROL, dict(text="one")), (MsgType.CONTROL, dict(text="two"))])
        got = []
        for _ in range(50):
            got = b.request_many([("robot/1/graph", 1, dict(text="graph"))], MsgType.CONTROL, 1.0)[0]
            if got:
                break
            time.sleep(0.1)
        assert sorted(m.text() for m in got) == ["one", "two"]
    finally:
        a.close()
        b.close()


def _closure_fields():
    import numpy as np

    return dict(robot_a=[0], kf_a=[3], robot_b=[1], kf_b=[9], T_ab=np.eye(4)[None], inliers=[50],
                information=np.eye(6)[None])


def test_outsiders_cannot_inject_a_closure(tmp_path):
    """The fleet's links are authenticated (a per-run secret): a session without it cannot connect, so it
    cannot publish a closure; a member with a foreign sender id or a foreign fleet id is rejected and counted."""
    import time

    from mrslam.net.codec import MsgType
    from mrslam.net.transport import Endpoint, write_auth

    secret = tmp_path / "fleet.auth"
    write_auth(secret)
    assert oct(secret.stat().st_mode & 0o777) == "0o600"
    p0 = free_port()
    backend = Endpoint("f", 0, p0, [], members={0, 1}, auth_file=str(secret))
    got = []
    backend.subscribe("robot/*/closure", got.append)
    member = Endpoint("f", 1, free_port(), [p0], auth_file=str(secret))
    outsider = Endpoint("f", 1, free_port(), [p0])  # right fleet name and id, no secret
    other = tmp_path / "other.auth"
    write_auth(other)
    wrong_secret = Endpoint("f", 1, free_port(), [p0], auth_file=str(other))
    rogue = Endpoint("f", 7, free_port(), [p0], auth_file=str(secret))  # a member's secret, unknown id
    try:
        time.sleep(1.5)
        for ep in (outsider, wrong_secret, rogue, member):
            ep.publish("robot/1/closure", MsgType.CLOSURE, **_closure_fields())
        deadline = time.monotonic() + 3
        while not got and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.5)
        assert [m.sender for m in got] == [1]  # the member's closure only
        assert backend.received.rejected == {"unknown sender": 1}
        assert backend.peers() == 2  # the member and the rogue member; outsiders never got a link
    finally:
        for ep in (backend, member, outsider, wrong_secret, rogue):
            ep.close()


def test_tls_links_with_the_fleets_certificates_and_none_without(tmp_path):
    """mrslam fleet certs: members with certificates of the fleet's CA connect over TLS (mutual); a peer with
    another CA's certificate, and one speaking plain TCP, get no link and cannot deliver a closure."""
    import time

    from mrslam.net.certs import make_fleet_certs
    from mrslam.net.codec import MsgType
    from mrslam.net.transport import Endpoint, TlsFiles

    files = make_fleet_certs(tmp_path / "fleet", 2)
    assert {f.name for f in files} >= {"ca.pem", "robot_0.cert.pem", "robot_1.key.pem"}
    assert (tmp_path / "fleet" / "robot_1.key.pem").stat().st_mode & 0o777 == 0o600
    make_fleet_certs(tmp_path / "other", 2)
    assert '"tls/127.0.0.1:' in session_config(7447, [], tls=TlsFiles.of(tmp_path / "fleet", 0))
    with pytest.raises(NetError, match="robot_5.cert.pem: TLS file not found"):
        TlsFiles.of(tmp_path / "fleet", 5)
    p0 = free_port()
    backend = Endpoint("f", 0, p0, [], members={0, 1}, tls=TlsFiles.of(tmp_path / "fleet", 0))
    got = []
    backend.subscribe("robot/*/closure", got.append)
    member = Endpoint("f", 1, free_port(), [f"127.0.0.1:{p0}"], tls=TlsFiles.of(tmp_path / "fleet", 1))
    foreign = Endpoint("f", 1, free_port(), [f"127.0.0.1:{p0}"], tls=TlsFiles.of(tmp_path / "other", 1))
    plain = Endpoint("f", 1, free_port(), [p0])
    try:
        time.sleep(1.5)
        assert backend.peers() == 1  # the member only
        for ep in (foreign, plain, member):
            ep.publish("robot/1/closure", MsgType.CLOSURE, **_closure_fields())
        deadline = time.monotonic() + 3
        while not got and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.3)
        assert [m.sender for m in got] == [1] and backend.received.rejected == {}
    finally:
        for ep in (backend, member, foreign, plain):
            ep.close()


@pytest.mark.parametrize("adaptive", [True, False])
def test_adaptive_timeouts_make_a_lost_query_cost_a_round_trip(adaptive):
    """A query lost on the way (fault injection): with adaptive timeouts its retry goes out after about a
    measured round trip (srtt + 4 rttvar), not after the full 2 s timeout; the last attempt still waits the
    full one."""
    import time

    from mrslam.net.codec import MsgType
    from mrslam.net.transport import Endpoint, Faults, RttEstimator

    e = RttEstimator()
    assert e.timeout(2.0, 0.05) == 2.0  # nothing measured: the configured timeout
    for x in (0.010, 0.012, 0.011):
        e.sample(x)
    assert 0.05 <= e.timeout(2.0, 0.05) < 0.1

    class LoseThe11th(Faults):
        n = 0

        def drop(self) -> bool:
            self.n += 1
            return self.n == 11

    p0 = free_port()
    srv = Endpoint("a", 1, p0, [])
    srv.serve("robot/1/closure", lambda m: (MsgType.CONTROL, dict(text="ok")))
    cli = Endpoint("a", 0, free_port(), [p0], faults=LoseThe11th(drop_rate=0.5), adaptive_timeouts=adaptive)
    q = [("robot/1/closure", 1, _closure_fields())]
    try:
        time.sleep(1.0)
        for _ in range(10):
            assert cli.request_many(q, MsgType.CLOSURE, 2.0, retries=1)[0]
        t = time.monotonic()
        got = cli.request_many(q, MsgType.CLOSURE, 2.0, retries=1)
        took = time.monotonic() - t
        assert got[0] and cli.stats["retries"] == 1
        assert (took < 0.5) if adaptive else (took >= 1.9), took
    finally:
        cli.close()
        srv.close()


def test_injected_delay_overlaps_like_a_link_instead_of_queueing():
    """A server with 100 ms of injected delay answers 8 robots' queries at once: each reply leaves 100 ms
    after its request was served, in flight together (as on a real link), so the last answer comes after
    about one delay, not after eight of them queued behind each other."""
    import threading
    import time

    from mrslam.net.codec import MsgType
    from mrslam.net.transport import Endpoint, Faults

    p0 = free_port()
    srv = Endpoint("a", 1, p0, [], faults=Faults(delay_ms=100.0))
    srv.serve("robot/1/closure", lambda m: (MsgType.CLOSURE, _closure_fields()))
    clis = [Endpoint("a", 10 + i, free_port(), [p0]) for i in range(8)]
    got: list = [None] * len(clis)
    try:
        time.sleep(1.0)

        def ask(i: int) -> None:
            got[i] = clis[i].request_many([("robot/1/closure", 1, _closure_fields())], MsgType.CLOSURE, 3.0)[0]

        t = time.monotonic()
        ths = [threading.Thread(target=ask, args=(i,)) for i in range(len(clis))]
        for th in ths:
            th.start()
        for th in ths:
            th.join()
        took = time.monotonic() - t
        assert all(g and g[0].type == MsgType.CLOSURE for g in got)
        assert 0.1 <= took < 0.45, took  # queued, the eighth would wait 0.8 s
    finally:
        for c in clis:
            c.close()
        srv.close()


def test_a_member_cannot_forge_another_robots_closure_or_answers(tmp_path):
    """With TLS each robot's identity is its certificate: robot 1 (a member, with the fleet's credentials)
    publishes a closure under robot 2's key and declares robot 2's verification queryable; robot 0's access
    control drops both (zenoh ACL on the certificate's common name). A closure under its own key but claiming
    robot 2 as sender is rejected by the sender binding. Robot 1's own closure and robot 2's real answers
    arrive, and the observer may query but not publish."""
    import time

    from mrslam.net.certs import make_fleet_certs
    from mrslam.net.codec import OBSERVER, MsgType, encode
    from mrslam.net.transport import Endpoint, TlsFiles, key

    make_fleet_certs(tmp_path / "fleet", 3)
    tls = [TlsFiles.of(tmp_path / "fleet", r) for r in range(3)]
    p0 = free_port()
    r0 = Endpoint("f", 0, p0, [], members={0, 1, 2}, tls=tls[0])
    got = []
    r0.subscribe("robot/*/closure", got.append)
    p2 = free_port()
    r2 = Endpoint("f", 2, p2, [f"127.0.0.1:{p0}"], members={0, 1, 2}, tls=tls[2])
    r2.serve("robot/2/vq", lambda m: (MsgType.CONTROL, dict(text="robot 2")))
    r1 = Endpoint("f", 1, free_port(), [f"127.0.0.1:{p0}", f"127.0.0.1:{p2}"], members={0, 1, 2}, tls=tls[1])
    obs = Endpoint("f", OBSERVER, None, [f"127.0.0.1:{p0}"], members={0, 1, 2},
                   tls=TlsFiles.of(tmp_path / "fleet", "observer"), client=True)  # through robot 0 only
    forged = encode(MsgType.CLOSURE, r1.fid, 2, 0xFFFF, 1, **_closure_fields())
    for k in (key("f", "robot", 2, "vq"), key("f", "robot", "*", "vq"), key("f", "**")):  # wildcards too
        r1.session.declare_queryable(k, lambda q: q.reply(str(q.key_expr),
                                                          encode(MsgType.CONTROL, r1.fid, 2, 0, 1, text="forged")))
    try:
        time.sleep(1.5)
        r1.session.put(key("f", "robot", 2, "closure"), forged)  # as robot 2, under robot 2's key
        r1.session.put(key("f", "robot", 1, "closure"), forged)  # under its own key, claiming robot 2
        r1.session.put(key("f", "robot", "*", "closure"), forged)  # under a wildcard
        obs.publish("robot/0/closure", MsgType.CLOSURE, **_closure_fields())  # the observer, as robot 0
        r1.publish("robot/1/closure", MsgType.CLOSURE, **_closure_fields())  # its own
        r2.publish("robot/2/closure", MsgType.CLOSURE, **_closure_fields())  # the real robot 2
        deadline = time.monotonic() + 3
        while len(got) < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.5)
        assert sorted(m.sender for m in got) == [1, 2], [m.sender for m in got]
        assert r0.received.rejected == {"sender is not the key's robot": 1}
        for asker in (r0, obs):
            replies = asker.request("robot/2/vq", 2, MsgType.CONTROL, 2.0, text="?")
            assert [m.text() for m in replies] == ["robot 2"]
    finally:
        for ep in (obs, r1, r2, r0):
            ep.close()


def test_adaptive_timeouts_on_a_clean_link_ask_a_slow_reply_once():
    """Adaptive timeouts act only from a type's first unanswered query on (or with injected faults): on a
    clean link a reply slower than the measured round trips (a verification) is waited for, not asked again,
    so the bytes are the replay's."""
    import time

    from mrslam.net.codec import MsgType
    from mrslam.net.transport import Endpoint

    slow = {"n": 0}

    def handler(m):
        slow["n"] += 1
        if slow["n"] == 11:
            time.sleep(0.4)  # 40x the round trips measured so far
        return MsgType.CONTROL, dict(text="ok")

    p0 = free_port()
    srv = Endpoint("c", 1, p0, [])
    srv.serve("robot/1/closure", handler)
    cli = Endpoint("c", 0, free_port(), [p0], adaptive_timeouts=True)
    q = [("robot/1/closure", 1, _closure_fields())]
    try:
        time.sleep(1.0)
        for _ in range(10):
            assert cli.request_many(q, MsgType.CLOSURE, 2.0, retries=4)[0]
        assert cli.request_many(q, MsgType.CLOSURE, 2.0, retries=4)[0]
        assert cli.stats["retries"] == 0 and slow["n"] == 11  # asked once
    finally:
        cli.close()
        srv.close()


def _pq_fields():
    import numpy as np

    return dict(query_robot=0, query_kf=40, t=4.0, ref_score=0.3, insert=1, top_k=1, norm=2.5,
                words=np.arange(5) * 3, counts=np.ones(5))


def test_after_a_lost_partial_query_the_next_go_out_hedged_and_a_lost_copy_costs_no_retry():
    """Once a partial query went unanswered, each one is sent twice at once (``hedge``): when one copy is lost
    the other's answer counts (no retry, no timeout), when both arrive the asker gets one answer, not two."""
    import time

    from mrslam.net.codec import MsgType
    from mrslam.net.transport import Endpoint, Faults

    class Lose(Faults):
        n = 0
        lose = {11, 14}  # the 11th query (re-sent hedged: the 12th and 13th), the first copy of the next query

        def drop(self) -> bool:
            self.n += 1
            return self.n in self.lose

    seen = []
    p0 = free_port()
    srv = Endpoint("h", 1, p0, [])
    srv.serve("robot/1/pq", lambda m: seen.append(m.seq) or (MsgType.CONTROL, dict(text="ok")))
    cli = Endpoint("h", 0, free_port(), [p0], faults=Lose(drop_rate=0.5), adaptive_timeouts=True, hedge=2)
    q = [("robot/1/pq", 1, _pq_fields())]
    try:
        time.sleep(1.0)
        for _ in range(10):
            assert len(cli.request_many(q, MsgType.PARTIAL_QUERY, 2.0, retries=3)[0]) == 1
        assert len(seen) == 10 and cli.stats["retries"] == 0
        assert cli.request_many(q, MsgType.PARTIAL_QUERY, 2.0, retries=3)[0]  # lost once, re-sent once
        time.sleep(0.2)  # (the other copy's answer may come after the first)
        assert cli.stats["retries"] == 1 and len(seen) == 12
        t = time.monotonic()
        got = cli.request_many(q, MsgType.PARTIAL_QUERY, 2.0, retries=3)[0]  # two copies, the first lost
        took = time.monotonic() - t
        time.sleep(0.2)
        assert len(got) == 1 and cli.stats["retries"] == 1 and len(seen) == 13 and took < 0.5, took
        got = cli.request_many(q, MsgType.PARTIAL_QUERY, 2.0, retries=3)[0]  # two copies, both answered
        time.sleep(0.2)
        assert len(got) == 1 and len(seen) == 15 and cli.stats["retries"] == 1
    finally:
        cli.close()
        srv.close()


def test_a_reply_lost_on_the_way_is_silence_until_the_askers_timeout():
    """A server whose reply is lost (fault injection) does not end the query early: its asker hears nothing
    and waits out its own timeout, as on a real link, instead of learning of the loss from the query's end."""
    import time

    from mrslam.net.codec import MsgType
    from mrslam.net.transport import Endpoint, Faults

    class LoseFirst(Faults):
        n = 0

        def drop(self) -> bool:
            self.n += 1
            return self.n == 1

    p0 = free_port()
    srv = Endpoint("s", 1, p0, [], faults=LoseFirst(drop_rate=0.5))
    srv.serve("robot/1/closure", lambda m: (MsgType.CLOSURE, _closure_fields()))
    cli = Endpoint("s", 0, free_port(), [p0], adaptive_timeouts=False)
    q = [("robot/1/closure", 1, _closure_fields())]
    try:
        time.sleep(1.0)
        t = time.monotonic()
        assert cli.request_many(q, MsgType.CLOSURE, 1.0, retries=0)[0] == []
        assert time.monotonic() - t >= 0.9
        t = time.monotonic()
        assert cli.request_many(q, MsgType.CLOSURE, 1.0, retries=0)[0]  # the next reply arrives
        assert time.monotonic() - t < 0.5
    finally:
        cli.close()
        srv.close()


def test_an_endpoint_that_lost_a_query_sends_its_small_replies_twice_and_the_asker_keeps_one():
    """Reply hedging: once a robot's own query went unanswered, its partial responses go out in two copies
    (counted as sent); its asker keeps one answer (the copy's bytes are dropped before decoding, so a signed
    fleet does not count it as a replay)."""
    import time

    import numpy as np

    from mrslam.net.codec import ByteCounter, MsgType
    from mrslam.net.transport import Endpoint, RttEstimator

    resp = dict(query_robot=0, query_kf=40, robots=np.array([2]), frames=np.array([7]),
                scores=np.array([0.5]))
    p0 = free_port()
    srv = Endpoint("r", 1, p0, [], hedge=2)
    srv.serve("robot/1/pq", lambda m: (MsgType.PARTIAL_RESPONSE, resp))
    cli = Endpoint("r", 0, free_port(), [p0])
    q = [("robot/1/pq", 1, _pq_fields())]
    try:
        time.sleep(1.0)
        assert len(cli.request_many(q, MsgType.PARTIAL_QUERY, 2.0)[0]) == 1
        assert srv.sent.messages["partial_response"] == 1
        srv.rtt[MsgType.PARTIAL_QUERY] = RttEstimator()
        srv.rtt[MsgType.PARTIAL_QUERY].lost = True  # (as after one of its own queries went unanswered)
        counter = ByteCounter()
        got = cli.request_many(q, MsgType.PARTIAL_QUERY, 2.0, counter)[0]
        time.sleep(0.2)
        assert len(got) == 1 and srv.sent.messages["partial_response"] == 3
        assert counter.messages["partial_response"] == 2  # (the copy was on the wire: in the query's bytes)
        assert cli.received.messages["partial_response"] == 2 and cli.received.rejected == {}
    finally:
        cli.close()
        srv.close()
