"""The links of a fleet without zenoh itself: free ports, TLS files, a zenoh session's JSON5 configuration
(peer mode, explicit endpoints, user/password, access control binding each robot to its certificate), the
shared-secret file, key expressions, fault injection, round-trip estimates and rate limits.
:mod:`mrslam.net.transport` (the only importer of zenoh) opens sessions and endpoints with them."""

from __future__ import annotations

import heapq
import json
import random
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from mrslam.errors import MrslamError
from mrslam.net.certs import cert_name
from mrslam.net.codec import (
    MsgType,
)


class NetError(MrslamError):
    """A zenoh session cannot be opened or a peer cannot be reached."""


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free now (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def port_in_use(port: int, host: str = "127.0.0.1") -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError:
            return True
    return False


@dataclass(frozen=True)
class TlsFiles:
    """A member's TLS credentials (``mrslam fleet certs``): the fleet CA and its own certificate and key."""

    ca: str
    cert: str
    key: str

    @classmethod
    def of(cls, directory, robot: int | str) -> TlsFiles:
        """Robot ``robot``'s files in the fleet's TLS directory (``"observer"``: the observer's)."""
        from pathlib import Path

        d = Path(directory)
        stem = f"robot_{robot}" if isinstance(robot, int) else str(robot)
        out = cls(str(d / "ca.pem"), str(d / f"{stem}.cert.pem"), str(d / f"{stem}.key.pem"))
        for f in (out.ca, out.cert, out.key):
            if not Path(f).is_file():
                raise NetError(f"{f}: TLS file not found (make the fleet's with: mrslam fleet certs {d} --robots N)")
        return out


def session_config(listen_port: int | None, connect_ports: list, auth_file: str | None = None,
                   host: str = "127.0.0.1", tls: TlsFiles | None = None, fleet: str = "",
                   members: set[int] | None = None, client: bool = False) -> str:
    """The zenoh JSON5 configuration: peer, explicit endpoints, no scouting; with ``auth_file`` (a zenoh
    user:password dictionary, the fleet's secret) links are authenticated, so that only fleet members can
    connect, publish or query; with ``tls`` every link is TLS with mutual certificates of the fleet's CA
    (encrypted, and a peer without such a certificate cannot connect) and, given the fleet's ``members``,
    zenoh's access control binds each robot's identity to its certificate (:func:`identity_acl`)."""
    proto = "tls" if tls else "tcp"
    cfg: dict = {
        "mode": "client" if client else "peer",  # a client (a tool) reaches the fleet through its peer
        "listen": {"endpoints": [f"{proto}/{host}:{listen_port}"] if listen_port else []},
        "connect": {"endpoints": [_endpoint(p, proto) for p in connect_ports]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
    }
    transport: dict = {}
    if auth_file:
        user, pw = read_auth(auth_file)
        transport["auth"] = {"usrpwd": {"user": user, "password": pw, "dictionary_file": str(auth_file)}}
    if tls:
        transport["link"] = {"tls": {"root_ca_certificate": tls.ca, "enable_mtls": True,
                                     "listen_certificate": tls.cert, "listen_private_key": tls.key,
                                     "connect_certificate": tls.cert, "connect_private_key": tls.key,
                                     "verify_name_on_connect": False}}
    if transport:
        cfg["transport"] = transport
    if client:
        cfg["listen"] = {"endpoints": []}
    if tls and members is not None:
        cfg["access_control"] = identity_acl(fleet, sorted(members))
    return json.dumps(cfg)


#: what only the owner of a key may do there: publish, serve queries, be alive under its name
OWNER_ONLY = ["put", "delete", "declare_queryable", "liveliness_token"]
#: what every member may do anywhere in its fleet: listen, ask, answer what it was asked
READER = ["declare_subscriber", "query", "reply", "declare_liveliness_subscriber", "liveliness_query"]


def identity_acl(fleet: str, members: list[int]) -> dict:
    """zenoh access control binding each robot to its certificate: the peer whose certificate names robot r
    (``mrslam-robot-<r>``) may publish, serve and declare liveliness only under ``robot/<r>/`` and
    ``alive/robot_<r>`` of this fleet; the observer (``mrslam-observer``) may only listen and query; anything
    else is denied (a key with wildcards is not included in a robot's own keys, so it is denied too).
    Enforced on what each robot receives (ingress): a member holding the fleet's credentials still cannot
    speak as another robot."""
    fk = f"mrslam/{fleet}"
    rules = [{"id": "send", "permission": "allow", "flows": ["egress"], "messages": [*OWNER_ONLY, *READER],
              "key_exprs": ["**"]},
             {"id": "read", "permission": "allow", "flows": ["ingress"], "messages": READER,
              "key_exprs": [f"{fk}/**"]}]
    subjects = [{"id": cert_name("observer"), "cert_common_names": [cert_name("observer")]}]
    policies = [{"rules": ["send", "read"], "subjects": [cert_name("observer")]}]
    for r in members:
        who = cert_name(r)
        rules.append({"id": f"own-{r}", "permission": "allow", "flows": ["ingress"], "messages": OWNER_ONLY,
                      "key_exprs": [f"{fk}/robot/{r}/**", f"{fk}/alive/robot_{r}"]})
        subjects.append({"id": who, "cert_common_names": [who]})
        policies.append({"rules": ["send", "read", f"own-{r}"], "subjects": [who]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def _endpoint(p, proto: str = "tcp") -> str:
    """A connect endpoint: a port on loopback, or "HOST:PORT" (only for addresses of network namespaces
    you created yourself, e.g. veth pairs in failure tests, or other hosts of a deployed fleet)."""
    if isinstance(p, str) and ":" in p:
        return f"{proto}/{p}"
    return f"{proto}/127.0.0.1:{int(p)}"


def read_auth(path: str) -> tuple[str, str]:
    try:
        with open(path, encoding="utf-8") as fh:
            line = fh.readline().strip()
    except OSError as e:
        raise NetError(f"{path}: cannot read the fleet's credentials ({e})") from None
    user, sep, pw = line.partition(":")
    if not sep or not user or not pw:
        raise NetError(f"{path}:1: expected user:password")
    return user, pw


def write_auth(path) -> None:
    """A fresh random secret for one fleet (file mode 0600)."""
    import os
    import secrets

    fd = os.open(str(path), os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(f"mrslam:{secrets.token_hex(16)}\n")


def key(fleet: str, *parts: object) -> str:
    return "/".join(["mrslam", fleet, *[str(p) for p in parts]])


def key_robot(k: str) -> int | None:
    """The robot r of a key ``mrslam/<fleet>/robot/<r>/...``, None for other keys."""
    parts = k.split("/")
    if len(parts) >= 4 and parts[2] == "robot" and parts[3].isdigit():
        return int(parts[3])
    return None


@dataclass
class Faults:
    """Fault injection at the transport (for users to test their set-ups): each data message a robot sends
    (queries, replies, odometry, closures; not the runner's control traffic) is lost with probability
    ``drop_rate`` and held ``delay_ms`` before it leaves. Deterministic in ``seed``."""

    drop_rate: float = 0.0
    delay_ms: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        if not 0.0 <= self.drop_rate < 1.0:
            raise NetError(f"drop rate {self.drop_rate} outside [0, 1)")
        if self.delay_ms < 0:
            raise NetError(f"delay {self.delay_ms} ms is negative")
        self._rng = random.Random(self.seed)
        self._lock = threading.Lock()

    @property
    def active(self) -> bool:
        return self.drop_rate > 0 or self.delay_ms > 0

    def drop(self) -> bool:
        if self.drop_rate <= 0:
            return False
        with self._lock:
            return self._rng.random() < self.drop_rate

    def wait(self) -> None:
        """Hold the caller ``delay_ms`` (a query's outgoing link: its sender waits for the answer anyway)."""
        if self.delay_ms > 0:
            time.sleep(self.delay_ms / 1e3)

    def later(self, send: Callable[[], None]) -> None:
        """Send ``delay_ms`` from now without holding the caller (a reply, a publication): as on a real link,
        messages in flight overlap instead of queueing behind each other's delay. In order of sending."""
        if self.delay_ms <= 0:
            send()
            return
        with self._lock:
            if not hasattr(self, "_due"):
                self._due: list = []
                self._ready = threading.Condition(self._lock)
                self._n = 0
                threading.Thread(target=self._sender, daemon=True, name="mrslam-link-delay").start()
            self._n += 1
            heapq.heappush(self._due, (time.monotonic() + self.delay_ms / 1e3, self._n, send))
            self._ready.notify()

    def _sender(self) -> None:
        while True:
            with self._lock:
                while not self._due or self._due[0][0] > time.monotonic():
                    self._ready.wait(self._due[0][0] - time.monotonic() if self._due else None)
                _t, _n, send = heapq.heappop(self._due)
            try:
                send()
            except Exception:  # noqa: BLE001 - a session closed while the message was in flight: it is lost
                pass
            del send  # (a delayed reply's query ends when its last reference goes)


#: the robots' data traffic, where faults are injected; CONTROL and the ALIGNMENT the backend robot hands to
#: the runner are the experiment harness's own channel and stay clean
FAULTY = {MsgType.PARTIAL_QUERY, MsgType.PARTIAL_RESPONSE, MsgType.VERIFICATION_QUERY,
          MsgType.VERIFICATION_RESPONSE, MsgType.ODOMETRY, MsgType.CLOSURE, MsgType.POSTINGS}
#: query types sent in several copies at once after their first loss (small, and on every add-query's path)
HEDGED = {MsgType.PARTIAL_QUERY}
#: replies sent in several copies by an endpoint whose links lost a query (small: a score list, a pose)
HEDGED_REPLIES = {MsgType.PARTIAL_RESPONSE, MsgType.VERIFICATION_RESPONSE}
#: queries whose replies are data traffic too, whatever their type (a hand-off chunk's acknowledgement)
FAULTY_REPLIES = {MsgType.POSTINGS}


class RttEstimator:
    """Round-trip times of one message type (Jacobson/Karels, as TCP): a timeout of srtt + 4 rttvar."""

    def __init__(self) -> None:
        self.srtt: float | None = None
        self.rttvar = 0.0
        self.samples = 0
        self.lost = False  # a query of this type went unanswered once: adaptive timeouts from then on

    def sample(self, rtt: float) -> None:
        self.samples += 1
        if self.srtt is None:
            self.srtt, self.rttvar = rtt, rtt / 2
        else:
            self.rttvar = 0.75 * self.rttvar + 0.25 * abs(self.srtt - rtt)
            self.srtt = 0.875 * self.srtt + 0.125 * rtt

    def timeout(self, ceiling: float, floor: float) -> float:
        if self.srtt is None:
            return ceiling
        return min(ceiling, max(floor, self.srtt + 4 * self.rttvar))


class RateLimit:
    """Token buckets per (sender, message type): a sender's queries of one type are served at most ``rate`` a
    second after a burst of ``burst``; the rest are refused at once (a flood from one member cannot take a
    robot's queryables from the others, whose buckets are their own). ``rate`` 0: no limit."""

    def __init__(self, rate: float, burst: float, clock=time.monotonic):
        """``clock``: seconds, monotonic (a test's own clock)."""
        self.rate, self.burst, self.clock = float(rate), max(1.0, float(burst)), clock
        self._b: dict[tuple[int, int], list[float]] = {}
        self._lock = threading.Lock()

    def admit(self, sender: int, mtype: int) -> bool:
        if self.rate <= 0:
            return True
        now = self.clock()
        with self._lock:
            b = self._b.setdefault((int(sender), int(mtype)), [self.burst, now])
            b[0] = min(self.burst, b[0] + (now - b[1]) * self.rate)
            b[1] = now
            if b[0] < 1.0:
                return False
            b[0] -= 1.0
            return True


REPLAY_WINDOW = 4096  # a signed message's seq may trail its sender's latest by this much (and be new)
