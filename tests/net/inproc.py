"""An in-process stand-in for zenoh sessions, so that tests drive the REAL :class:`mrslam.net.transport.Endpoint`
(its decoding, sender checks, counting, error replies) and the real handlers behind it, synchronously and without
sockets. ``bus.install(monkeypatch)`` makes every Endpoint opened afterwards a session on the bus; ``bus.put``,
``bus.get`` and ``bus.serve_raw`` let a test speak raw bytes on any key, as a buggy or hostile member would (the
bus has no access control: it models a member that holds the fleet's credentials).

Delivery is synchronous (a put calls every matching subscriber in the caller's thread; a get calls every matching
queryable and returns its replies), which is what makes property tests over the handlers deterministic.
"""

from __future__ import annotations

from dataclasses import dataclass, field


def _chunks_match(a: list[str], b: list[str]) -> bool:
    """Key expressions ``a`` and ``b`` intersect (``*``: one chunk, ``**``: any number, in either)."""
    if not a or not b:
        return (not a or a == ["**"]) and (not b or b == ["**"])
    if a[0] == "**":
        return _chunks_match(a[1:], b) or _chunks_match(a, b[1:])
    if b[0] == "**":
        return _chunks_match(b, a)
    if a[0] == "*" or b[0] == "*" or a[0] == b[0]:
        return _chunks_match(a[1:], b[1:])
    return False


def intersects(a: str, b: str) -> bool:
    return _chunks_match(str(a).split("/"), str(b).split("/"))


class _Bytes:
    def __init__(self, data: bytes):
        self._data = bytes(data)

    def to_bytes(self) -> bytes:
        return self._data


@dataclass
class Sample:
    key_expr: str
    payload: _Bytes
    kind: object = None


@dataclass
class _Reply:
    ok: Sample | None
    err: object = None


class Query:
    def __init__(self, key: str, data: bytes | None):
        self.key_expr = key
        self.payload = _Bytes(data) if data is not None else None
        self.replies: list[_Reply] = []

    def reply(self, key, data) -> None:
        self.replies.append(_Reply(Sample(str(key), _Bytes(bytes(data)))))

    def drop(self) -> None:
        pass


@dataclass
class _Decl:
    bus: Bus
    table: str
    key: str
    cb: object

    def undeclare(self) -> None:
        lst = getattr(self.bus, self.table)
        if self in lst:
            lst.remove(self)


class _Liveliness:
    def __init__(self, bus: Bus):
        self.bus = bus

    def declare_token(self, key):
        import zenoh

        self.bus.tokens.append(str(key))
        for d in list(self.bus.alive_subs):
            if intersects(d.key, key):
                d.cb(Sample(str(key), _Bytes(b""), zenoh.SampleKind.PUT))
        return _Decl(self.bus, "tokens_decl", str(key), None)

    def declare_subscriber(self, key, cb, history: bool = False):
        import zenoh

        d = _Decl(self.bus, "alive_subs", str(key), cb)
        self.bus.alive_subs.append(d)
        if history:
            for t in self.bus.tokens:
                if intersects(key, t):
                    cb(Sample(t, _Bytes(b""), zenoh.SampleKind.PUT))
        return d


class _Info:
    def __init__(self, bus: Bus):
        self.bus = bus

    def peers_zid(self):
        return list(range(max(0, self.bus.sessions - 1)))


class Session:
    """What :class:`~mrslam.net.transport.Endpoint` uses of a zenoh session."""

    def __init__(self, bus: Bus):
        self.bus = bus
        self.info = _Info(bus)

    def put(self, key, data) -> None:
        self.bus.put(key, data)

    def declare_subscriber(self, key, cb):
        d = _Decl(self.bus, "subs", str(key), cb)
        self.bus.subs.append(d)
        return d

    def declare_queryable(self, key, cb):
        d = _Decl(self.bus, "queryables", str(key), cb)
        self.bus.queryables.append(d)
        return d

    def get(self, key, payload=None, timeout=None, consolidation=None, handler=None):
        replies = self.bus.get(key, payload)
        if handler is None:
            return replies
        for r in replies:  # (a zenoh.handlers.Callback: each reply, then the query's end)
            handler.callback(r)
        if handler.drop is not None:
            handler.drop()
        return None

    def liveliness(self):
        return _Liveliness(self.bus)

    def close(self) -> None:
        pass


@dataclass
class Bus:
    subs: list = field(default_factory=list)
    queryables: list = field(default_factory=list)
    alive_subs: list = field(default_factory=list)
    tokens: list = field(default_factory=list)
    tokens_decl: list = field(default_factory=list)
    sessions: int = 0
    #: every publication put on the bus, in order: (key, bytes)
    log: list = field(default_factory=list)

    def open(self, *_a, **_k) -> Session:
        self.sessions += 1
        return Session(self)

    def install(self, monkeypatch) -> Bus:
        from mrslam.net import transport

        monkeypatch.setattr(transport, "open_session", self.open)
        return self

    def put(self, key, data) -> None:
        self.log.append((str(key), bytes(data)))
        for d in list(self.subs):
            if intersects(d.key, key):
                d.cb(Sample(str(key), _Bytes(bytes(data))))

    def get(self, key, data) -> list[_Reply]:
        out = []
        for d in list(self.queryables):
            if intersects(d.key, key):
                q = Query(str(key), data)
                d.cb(q)
                out += q.replies
        return out

    def serve_raw(self, key: str, answer) -> _Decl:
        """A queryable on ``key`` answering ``answer(query_bytes) -> [reply bytes]`` (raw, unchecked)."""
        def cb(q: Query) -> None:
            for data in answer(q.payload.to_bytes() if q.payload is not None else b""):
                q.reply(key, data)

        d = _Decl(self, "queryables", key, cb)
        self.queryables.append(d)
        return d


def raw_encode(mtype, fields: dict, fleet: int, sender: int = 1, receiver: int = 2, seq: int = 3) -> bytes:
    """A message packed as the wire format says, with NO schema check: what a buggy or hostile sender puts on
    the wire (arrays as given, cast to each field's dtype; a varint field as its values' bytes)."""
    import struct

    import numpy as np

    from mrslam.net.codec import HEADER, MAGIC, SCHEMAS, VARINTS, VERSION, varint_bytes

    parts = []
    for name, dtype, _ndim, _t in SCHEMAS[mtype]:
        a = np.asarray(fields[name])
        a = varint_bytes(a.ravel(), dtype) if dtype in VARINTS else a.astype(dtype)
        parts.append(struct.pack(f"<B{a.ndim}I", a.ndim, *a.shape) + np.ascontiguousarray(a).tobytes())
    payload = b"".join(parts)
    return HEADER.pack(MAGIC, VERSION, int(mtype), 0, fleet, sender, receiver, seq, len(payload)) + payload
