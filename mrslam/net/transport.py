"""zenoh sessions for mrslam: peer mode, no multicast scouting, no gossip, explicit loopback endpoints.

Key expressions (other tools, e.g. ROS 2 over rmw_zenoh, can listen on them)::

    mrslam/<fleet>/robot/<r>/pq        queryable: partial queries -> partial responses
    mrslam/<fleet>/robot/<r>/vq        queryable: verification queries -> verification responses
    mrslam/<fleet>/robot/<r>/odom      publication: odometry summaries
    mrslam/<fleet>/robot/<r>/closure   publication: verified closures
    mrslam/<fleet>/robot/<r>/lq        queryable: whole-vector queries on the robot's own frames (query_all_gv1)
    mrslam/<fleet>/robot/<r>/graph     queryable: the robot's odometry and closures (the backend's sync)
    mrslam/<fleet>/robot/<r>/fleet     queryable: the other robots' odometry and closures it heard (a relay)
    mrslam/<fleet>/robot/<r>/ctl       queryable: control commands of the fleet runner (JSON text)
    mrslam/<fleet>/robot/<r>/status    publication: keyframes, progress, query results (JSON text)
    mrslam/<fleet>/robot/<r>/alignment publication: the backend robot's alignment of the fleet
    mrslam/<fleet>/server/vq           queryable: the centralized scheme's server

Every payload is an :mod:`mrslam.net.codec` message; :class:`Endpoint` counts
the bytes of every message it sends or receives by type, and rejects (and
counts) what fails to decode or belongs to another fleet.
"""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Callable

import numpy as np

from mrslam.net.codec import (
    BROADCAST,
    ERROR_TEXT_MAX,
    OBSERVER,
    ByteCounter,
    Message,
    MsgType,
    WireError,
    decode,
    encode,
    fleet_id,
)
from mrslam.net.links import (
    FAULTY,
    FAULTY_REPLIES,
    HEDGED,
    HEDGED_REPLIES,
    REPLAY_WINDOW,
    Faults,
    NetError,
    RateLimit,
    RttEstimator,
    TlsFiles,
    free_port,
    identity_acl,
    key,
    key_robot,
    port_in_use,
    read_auth,
    session_config,
    write_auth,
)


def open_session(listen_port: int | None, connect_ports: list = (), auth_file: str | None = None,
                 host: str = "127.0.0.1", tls: TlsFiles | None = None, fleet: str = "",
                 members: set[int] | None = None, client: bool = False):
    import zenoh

    if listen_port is not None and port_in_use(listen_port, host):
        raise NetError(f"tcp/{host}:{listen_port} is already in use; choose another port")
    try:
        return zenoh.open(zenoh.Config.from_json5(session_config(listen_port, list(connect_ports), auth_file, host,
                                                                 tls, fleet, members, client)))
    except Exception as e:  # noqa: BLE001 - zenoh raises ZError and others
        raise NetError(f"cannot open a zenoh session on tcp/{host}:{listen_port}: {e}") from None

class Endpoint:
    """One robot's (or tool's) view of the fleet's network: encode, count, send; receive, decode, count.

    ``members``: the sender ids this endpoint accepts (None: any); a message from anyone else is rejected
    and counted as "unknown sender". ``faults``: loss and delay injected on this endpoint's data messages.
    """

    def __init__(self, fleet: str, robot: int, listen_port: int | None, connect_ports: list[int] = (),
                 max_bytes: int = 16 * 1024 * 1024, members: set[int] | None = None, faults: Faults | None = None,
                 auth_file: str | None = None, host: str = "127.0.0.1", tls: TlsFiles | None = None,
                 adaptive_timeouts: bool = True, min_timeout_s: float = 0.05, client: bool = False,
                 keys=None, query_limit: tuple[float, float] = (50.0, 200.0),
                 verify_limit: tuple[float, float] = (20.0, 60.0), hedge: int = 2):
        self.fleet, self.robot, self.fid = fleet, robot, fleet_id(fleet)
        # keys (mrslam.net.certs.SigningKeys): every message sent is signed, every one received must be signed by
        # its sender's key and not seen before (its seq within a window of the sender's latest)
        self.keys = keys
        self._window: dict[int, list] = {}  # sender -> [its latest seq, the seqs seen in the window]
        self._window_lock = threading.Lock()
        # adaptive: a query's first attempt waits srtt + 4 rttvar of its type (measured), its last the full
        # timeout, so a lost message costs about a round trip instead of the fixed timeout (from the first
        # unanswered query of that type on, or at once with injected faults)
        self.adaptive, self.min_timeout_s = adaptive_timeouts, min_timeout_s
        if hedge < 1:
            raise NetError(f"hedged copies {hedge} < 1")
        self.hedge = hedge  # copies of a hedged query type sent at once after its first loss (1: no hedging)
        self._held: list = []  # (until, query): queries whose every reply was lost, kept open as on a real link
        self._held_lock = threading.Lock()
        self.rtt: dict[MsgType, RttEstimator] = {}
        self.session = open_session(listen_port, list(connect_ports), auth_file, host, tls, fleet, members, client)
        self.sent, self.received = ByteCounter(), ByteCounter()
        self.max_bytes = max_bytes
        self.members = members
        self.faults = faults or Faults()
        self.stats = {"retries": 0, "timeouts": 0, "dropped": 0, "handler_errors": 0}
        # CPU seconds spent serving each query type (decoding, the handler, encoding the replies: the serving
        # thread's own time, time.thread_time), for the fleet's CPU by role (report.json "cpu_s")
        self.cpu_served: dict[str, float] = {}
        self._cpu_lock = threading.Lock()
        # the queries served per sender (rate a second, burst): full queries (a verification each) and the others
        self.limits = {True: RateLimit(*verify_limit), False: RateLimit(*query_limit)}
        self.handler_errors: list[str] = []  # the reasons of this endpoint's handlers' failures (last 100 kept)
        import zenoh

        self._no_consolidation = zenoh.ConsolidationMode.NONE
        # signed: a restarted member's sequence goes on past its previous life's (milliseconds since the epoch)
        self._seq = int(time.time() * 1000) & 0xFFFFFFFF if keys is not None else 0
        self._seq_lock = threading.Lock()
        self._keep: list = []
        self._handlers: dict[str, list] = {}  # topic -> its subscribers' handlers (one zenoh subscriber each)

    def close(self) -> None:
        for x in self._keep:
            try:
                x.undeclare()
            except Exception:  # noqa: BLE001
                pass
        self.session.close()

    def _encode(self, mtype: MsgType, receiver: int, **fields) -> bytes:
        with self._seq_lock:
            self._seq = (self._seq + 1) & 0xFFFFFFFF
            seq = self._seq
        data = encode(mtype, self.fid, self.robot, receiver, seq, sign=self.keys.sign if self.keys else None,
                      **fields)
        if len(data) > self.max_bytes:
            raise NetError(f"message of {len(data)} bytes exceeds the limit of {self.max_bytes}")
        self.sent.add(mtype, len(data))
        return data

    def _lost(self, mtype: MsgType, data: bool = False) -> bool:
        """Apply the injected faults to one outgoing message (``data``: a data message whatever its type): True
        when it is lost."""
        if (mtype not in FAULTY and not data) or not self.faults.active:
            return False
        if self.faults.drop():
            self.stats["dropped"] += 1
            return True
        return False

    def _decode(self, data: bytes, key_expr=None, query: bool = False) -> Message | None:
        """Decode one received message; ``key_expr``: the key it came on. A publication or reply under
        ``robot/<r>/`` whose sender is not r is rejected ("sender is not the key's robot"): with TLS, zenoh's
        access control lets only robot r's certificate publish or answer there, so the sender id is bound
        too. A ``query`` (on one of this robot's queryables) must be addressed to that key's robot ("receiver
        is not the key's robot": a query recorded for another robot is not answered here; or to everyone, as
        ``mrslam fleet status`` asks), from a member."""
        try:
            m = decode(data, self.fid, self.max_bytes, self.keys.verify if self.keys else None)
            if self.keys is not None:
                self._fresh(m)
        except WireError as e:
            self.received.reject(e.reason)
            return None
        if self.members is not None and m.sender not in self.members and m.sender != OBSERVER:
            self.received.reject("unknown sender")  # (the observer's only messages that count are queries:
            return None  # anything it published would fail the sender binding below)
        if m.sender == OBSERVER and not query:  # (it publishes and answers nothing)
            self.received.reject("the observer may only query")
            return None
        owner = key_robot(str(key_expr)) if key_expr is not None else None
        if owner is not None and (m.receiver not in (owner, BROADCAST) if query else m.sender != owner):
            self.received.reject("receiver is not the key's robot" if query else "sender is not the key's robot")
            return None
        self.received.add(m.type, m.nbytes)
        return m

    def _fresh(self, m: Message) -> None:
        """A signed message's seq is new for its sender: above its latest (serial arithmetic, 32 bits), or
        within REPLAY_WINDOW below it and not seen yet (messages take several paths, out of order); else it is
        a replay (WireError)."""
        with self._window_lock:
            w = self._window.setdefault(m.sender, [None, set()])
            top, seen = w
            if top is None or 0 < (m.seq - top) & 0xFFFFFFFF < 1 << 31:
                w[0] = m.seq
                seen.add(m.seq)
                if len(seen) > 2 * REPLAY_WINDOW:  # (now and then: what fell out of the window)
                    w[1] = {s for s in seen if (m.seq - s) & 0xFFFFFFFF < REPLAY_WINDOW}
            elif (top - m.seq) & 0xFFFFFFFF < REPLAY_WINDOW and m.seq not in seen:
                seen.add(m.seq)
            else:
                raise WireError("replayed message", f"from {m.sender}, seq {m.seq}")

    def _failed(self, where: str, m: Message, e: Exception) -> str:
        """Count a handler's failure on message ``m``: a :class:`WireError` (its content rejected) by its
        reason among the rejections, anything else among the handler errors. Returns the reason."""
        if isinstance(e, WireError):
            self.received.reject(e.reason)
            return f"{where}: rejected: {e}"
        reason = f"{where}: {type(e).__name__}: {e}"
        self.stats["handler_errors"] += 1
        self.handler_errors = [*self.handler_errors[-99:], reason]
        print(f"mrslam: {where}: message from {m.sender} failed: {type(e).__name__}: {e}", file=sys.stderr)
        return reason

    # --------------------------------------------------------------- pub/sub
    def publish(self, topic: str, mtype: MsgType, **fields) -> None:
        data = self._encode(mtype, BROADCAST, **fields)
        if self._lost(mtype):
            return
        k = key(self.fleet, *topic.split("/"))
        if mtype in FAULTY:
            self.faults.later(lambda: self.session.put(k, data))
        else:
            self.session.put(k, data)

    def subscribe(self, topic: str, handler: Callable[[Message], None]) -> None:
        """Call ``handler`` with every message published on ``topic``. Several handlers of one topic share one
        subscriber: a message is decoded (and, signed, checked for replay) once, then given to each in turn."""
        handlers = self._handlers.get(topic)
        if handlers is not None:
            handlers.append(handler)
            return
        handlers = self._handlers[topic] = [handler]

        def cb(sample) -> None:
            m = self._decode(sample.payload.to_bytes(), sample.key_expr)
            if m is None:
                return
            for h in list(handlers):
                try:
                    h(m)
                except Exception as e:  # noqa: BLE001 - a bad publication must not take the subscriber down
                    self._failed(str(sample.key_expr), m, e)

        self._keep.append(self.session.declare_subscriber(key(self.fleet, *topic.split("/")), cb))

    # --------------------------------------------------------------- liveliness
    def declare_alive(self, name: str) -> None:
        """A zenoh liveliness token ``mrslam/<fleet>/alive/<name>``: it vanishes when this session dies."""
        self._keep.append(self.session.liveliness().declare_token(key(self.fleet, "alive", name)))

    def watch_alive(self, handler: Callable[[str, bool], None]) -> None:
        """handler(name, alive) whenever a fleet member's token appears or disappears."""
        import zenoh

        prefix = key(self.fleet, "alive") + "/"

        def cb(sample) -> None:
            name = str(sample.key_expr)[len(prefix):]
            handler(name, sample.kind == zenoh.SampleKind.PUT)

        self._keep.append(self.session.liveliness().declare_subscriber(prefix + "*", cb, history=True))

    # --------------------------------------------------------------- query/reply
    def serve(self, topic: str, handler: Callable[[Message], tuple[MsgType, dict] | None]) -> None:
        """Answer queries on ``topic`` with ``handler(message) -> (type, fields)``, a list of them (several
        replies) or None (no reply)."""
        k = key(self.fleet, *topic.split("/"))

        def error(reason: str) -> tuple[MsgType, dict]:
            return MsgType.ERROR, dict(reason=np.frombuffer(reason.encode("utf-8")[:ERROR_TEXT_MAX], np.uint8))

        def cb(query) -> None:
            c0 = time.thread_time()
            name = serve_one(query)
            with self._cpu_lock:
                self.cpu_served[name] = self.cpu_served.get(name, 0.0) + time.thread_time() - c0

        def serve_one(query) -> str:
            """One query answered; the name of its type (what its CPU is counted under)."""
            payload = query.payload
            m = self._decode(payload.to_bytes(), k, query=True) if payload is not None else None
            if m is None:
                return "undecoded"
            lim = self.limits[m.type == MsgType.VERIFICATION_QUERY]
            if not lim.admit(m.sender, m.type):  # a flood: refused at once, its handler not run
                self.received.reject("flood: over the query rate")
                out = error(f"flood: over {lim.rate:g} {m.type.name.lower()} a second from member {m.sender}")
            else:
                try:
                    out = handler(m)
                except Exception as e:  # noqa: BLE001 - a bad request must not take the robot down
                    out = error(self._failed(topic, m, e))  # (a rejection too: the asker need not wait it out)
            if out is None:
                return m.type.name
            try:
                encoded = [(mtype, self._encode(mtype, m.sender, **fields))
                           for mtype, fields in (out if isinstance(out, list) else [out])]
            except Exception as e:  # noqa: BLE001 - a reply that cannot be encoded is an error, not silence
                mtype, fields = error(self._failed(f"{topic}: encoding the reply", m, e))
                encoded = [(mtype, self._encode(mtype, m.sender, **fields))]
            replies, delayed = [], False
            lossy = m.type in FAULTY_REPLIES
            for mtype, data in encoded:
                # (a small reply on lossy links goes out in copies too; its asker keeps one)
                for c in range(self.hedge if mtype in HEDGED_REPLIES and self._links_lose() else 1):
                    if c:
                        self.sent.add(mtype, len(data))  # (the copy is on the wire too)
                    if not self._lost(mtype, lossy):
                        replies.append(data)
                        delayed |= mtype in FAULTY or lossy

            def send() -> None:
                for data in replies:
                    query.reply(k, data)
                if not replies and encoded:  # every reply lost on the way: the asker hears nothing, not an end
                    self._hold(query)
                    return
                query.drop()  # the query's end: its asker stops waiting for more replies

            if delayed:
                self.faults.later(send)
            else:
                send()
            return m.type.name

        self._keep.append(self.session.declare_queryable(k, cb))

    def served_cpu_s(self) -> dict[str, float]:
        """CPU seconds spent serving each query type so far (a copy)."""
        with self._cpu_lock:
            return dict(self.cpu_served)

    def _links_lose(self) -> bool:
        """Whether this endpoint's links lost a message: one of its queries went unanswered (adaptive mode)."""
        return self.adaptive and self.hedge > 1 and any(e.lost for e in list(self.rtt.values()))

    def _hold(self, query) -> None:
        """Keep a query whose replies were all lost open, so that its asker waits out its own timeout instead
        of learning of the loss from the query's end; kept at least a minute (pruned at the next hold or at close)."""
        now = time.monotonic()
        with self._held_lock:
            self._held = [(u, q) for u, q in self._held if u > now]
            self._held.append((now + 60.0, query))

    def request(self, topic: str, receiver: int, mtype: MsgType, timeout_s: float, counter: ByteCounter | None = None,
                **fields) -> list[Message]:
        """Send one query and collect the decoded replies that arrive within ``timeout_s``."""
        return self.request_many([(topic, receiver, fields)], mtype, timeout_s, counter)[0]

    def request_many(self, targets: list[tuple[str, int, dict]], mtype: MsgType, timeout_s: float,
                     counter: ByteCounter | None = None, retries: int = 0) -> list[list[Message]]:
        """Send queries to several robots at once, then collect each one's replies (in parallel on the wire).

        ``counter`` (optional) also receives the bytes of these queries and of their replies, so that a
        caller can account the traffic of one operation while other traffic flows through the endpoint.
        A query without a reply within ``timeout_s`` is sent again up to ``retries`` times. Once a query of a
        hedged type (:data:`HEDGED`: the partial queries, small and on every add-query's critical path) went
        unanswered, each is sent ``hedge`` times at once and the first copy answered counts: a lost copy then
        costs nothing instead of a timeout and a round trip (the bytes of that type grow ``hedge`` times; a
        repeated add-query inserts nothing twice). Likewise an endpoint that lost a query sends its small
        replies (:data:`HEDGED_REPLIES`) in ``hedge`` copies; the asker keeps one.
        """
        out: list[list[Message]] = [[] for _ in targets]
        todo = list(range(len(targets)))
        est = self.rtt.setdefault(mtype, RttEstimator())
        got = _Replies(self, len(targets), est, counter)
        try:
            for attempt in range(retries + 1):
                if attempt:
                    self.stats["retries"] += len(todo)
                wait_s = timeout_s
                # (once this type lost a query, or with injected faults: on clean links every attempt waits the
                # full timeout, so a slow reply is not asked again and the bytes are the replay's)
                if self.adaptive and attempt < retries and (est.lost or self.faults.active):
                    wait_s = est.timeout(timeout_s, self.min_timeout_s) * (2**attempt)
                    wait_s = min(wait_s, timeout_s)
                copies = self.hedge if (self.adaptive and est.lost and mtype in HEDGED) else 1
                if mtype in FAULTY:
                    self.faults.wait()  # the links' delay (concurrent on the n links)
                got.attempt()
                for i in todo:
                    topic, receiver, fields = targets[i]
                    k = key(self.fleet, *topic.split("/"))
                    for _c in range(copies):
                        data = self._encode(mtype, receiver, **fields)
                        if counter is not None:
                            counter.add(mtype, len(data))
                        if self._lost(mtype):  # the copy never arrives: its get would time out
                            got.lost(i)
                            continue
                        # no consolidation: a queryable may answer with several messages on the same key
                        self.session.get(k, payload=data, timeout=wait_s, consolidation=self._no_consolidation,
                                         handler=got.handler(i))
                got.wait(todo, time.monotonic() + wait_s)
                for i in todo:
                    out[i] = got.result(i)
                todo = [i for i in todo if not out[i]]
                if not todo:
                    break
                est.lost = True
        finally:
            got.close()
        self.stats["timeouts"] += len(todo)
        return out

    def peers(self) -> int:
        """How many zenoh peers this session is connected to now."""
        return sum(1 for _ in self.session.info.peers_zid())


class _Replies:
    """The replies of one :meth:`Endpoint.request_many`, collected by zenoh's callbacks: per target, the
    decoded replies of its first copy that ended with a reply (a copy's query ends when its queryable drops
    it, or at its timeout). A target is settled when one copy answered, or when every copy sent in this
    attempt ended without a reply and none was lost on the way (a robot gone: no need to wait); a copy lost
    on the way settles only at the attempt's deadline, as on a real link."""

    def __init__(self, ep: Endpoint, n: int, est: RttEstimator, counter: ByteCounter | None):
        self.ep, self.est, self.counter = ep, est, counter
        self.cv = threading.Condition()
        self.done: list[list[Message] | None] = [None] * n  # the answering copy's replies
        self.open = [0] * n  # copies in flight in this attempt
        self.lost_now = [False] * n
        self.sampled = [False] * n
        self.t_send = time.monotonic()
        self.closed = False

    def attempt(self) -> None:
        with self.cv:
            self.t_send = time.monotonic()
            self.lost_now = [False] * len(self.done)
            self.sampled = [False] * len(self.done)

    def lost(self, i: int) -> None:
        with self.cv:
            self.lost_now[i] = True

    def handler(self, i: int):
        import zenoh

        mine: list[Message] = []
        seen: dict[bytes, MsgType | None] = {}  # the replies' bytes so far, and their types
        with self.cv:
            self.open[i] += 1

        def on_reply(r) -> None:
            if r.ok is None:
                return
            data = r.ok.payload.to_bytes()
            with self.cv:
                if data in seen:  # (a reply's hedged copy: the same bytes again, counted, not decoded)
                    if self.counter is not None and seen[data] is not None:
                        self.counter.add(seen[data], len(data))
                    return
                seen[data] = None
            m = self.ep._decode(data, r.ok.key_expr)
            if m is None:
                return
            with self.cv:
                seen[data] = m.type
                if self.closed or self.done[i] is not None:
                    return
                if not self.sampled[i]:  # (the round trip of the target's first reply)
                    self.sampled[i] = True
                    self.est.sample(time.monotonic() - self.t_send)
                mine.append(m)
                if self.counter is not None:
                    self.counter.add(m.type, m.nbytes)

        def on_end() -> None:
            with self.cv:
                self.open[i] -= 1
                if mine and self.done[i] is None and not self.closed:
                    self.done[i] = list(mine)
                self.cv.notify_all()

        return zenoh.handlers.Callback(on_reply, on_end)

    def _settled(self, i: int) -> bool:
        return self.done[i] is not None or (self.open[i] == 0 and not self.lost_now[i])

    def wait(self, todo: list[int], deadline: float) -> None:
        with self.cv:
            while not all(self._settled(i) for i in todo):
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self.cv.wait(left)

    def result(self, i: int) -> list[Message]:
        with self.cv:
            return list(self.done[i] or [])

    def close(self) -> None:
        with self.cv:
            self.closed = True


#: (what this module defines, and the links' names its callers import from it: one import for a fleet's net)
__all__ = ["Endpoint", "open_session", "Faults", "NetError", "RateLimit", "RttEstimator", "TlsFiles", "free_port",
           "identity_acl", "key", "key_robot", "port_in_use", "read_auth", "session_config", "write_auth"]
