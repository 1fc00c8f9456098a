"""Message signatures (Ed25519 keys certified by the fleet's CA, mrslam.net.certs.SigningKeys): with them, every
message is bound to its sender whatever the links are (no TLS needed): a forged sender id, a tampered message, a
replayed one, an unsigned one or one signed by a key the CA did not certify is rejected and counted; the honest
traffic between real endpoints and handlers flows as before (on the in-process bus, tests/net/inproc.py)."""

from __future__ import annotations

import numpy as np
import pytest

from mrslam.net.certs import CertError, SigningKeys, make_fleet_certs
from mrslam.net.codec import OBSERVER, SIG_BYTES, MsgType, decode, encode, fleet_id
from mrslam.net.transport import Endpoint
from tests.net.inproc import Bus

FLEET = "signed"
FID = fleet_id(FLEET)


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    d = tmp_path_factory.mktemp("certs")
    make_fleet_certs(d, 3)
    return d


def _closure_fields(robot_b=1):
    return dict(robot_a=[0], kf_a=[1], robot_b=[robot_b], kf_b=[2], T_ab=np.eye(4)[None], inliers=[40],
                information=np.zeros((1, 6, 6)))


def test_signed_messages_flow_and_every_forgery_is_rejected(monkeypatch, certs, tmp_path):
    bus = Bus().install(monkeypatch)
    keys = {r: SigningKeys.load(certs, r) for r in range(3)}
    eps = {r: Endpoint(FLEET, r, None, [], members={0, 1, 2}, keys=keys[r]) for r in range(3)}
    got = []
    eps[0].subscribe("robot/*/closure", got.append)
    eps[0].serve("robot/0/pq", lambda m: (MsgType.PARTIAL_RESPONSE, dict(
        query_robot=m.sender, query_kf=m.scalar("query_kf"), robots=[0], frames=[3], scores=[0.5])))

    # honest traffic: a publication and a query with its reply, both signed and verified
    eps[1].publish("robot/1/closure", MsgType.CLOSURE, **_closure_fields())
    assert len(got) == 1 and got[0].signed
    rep = eps[2].request("robot/0/pq", 0, MsgType.PARTIAL_QUERY, 0.1, query_robot=2, query_kf=7, t=0.0,
                         ref_score=0.0, insert=0, top_k=1, norm=1.0, words=[3], counts=[1])
    assert len(rep) == 1 and rep[0].signed and rep[0]["frames"].tolist() == [3]
    assert eps[0].received.rejected == {} and eps[2].received.rejected == {}

    key = f"mrslam/{FLEET}/robot/1/closure"
    honest = bus.log[0][1]
    bus.put(key, honest)  # 1. the same message again (a recording replayed)
    tampered = bytearray(honest)
    tampered[-SIG_BYTES - 10] ^= 1  # 2. one bit of its payload changed
    bus.put(key, bytes(tampered))
    # 3. robot 1 speaking as robot 2 (its own key, robot 2's id) and 4. robot 2's id on robot 2's key
    forged = encode(MsgType.CLOSURE, FID, 2, 0xFFFF, 10**6, sign=keys[1].sign, **_closure_fields(2))
    bus.put(key, forged)
    bus.put(f"mrslam/{FLEET}/robot/2/closure", forged)
    # 5. unsigned (a member without keys, or a recording of an unsigned fleet)
    bus.put(key, encode(MsgType.CLOSURE, FID, 1, 0xFFFF, 10**6, **_closure_fields()))
    # 6. a key the fleet's CA did not certify
    other = tmp_path / "other"
    make_fleet_certs(other, 3)
    bus.put(key, encode(MsgType.CLOSURE, FID, 1, 0xFFFF, 10**6 + 1, sign=SigningKeys.load(other, 1).sign,
                        **_closure_fields()))
    assert len(got) == 1  # nothing of it reached the handler
    assert eps[0].received.rejected == {"replayed message": 1, "bad signature": 4, "unsigned message": 1}
    # a newer honest message still goes through; so does one that arrives a little out of order
    eps[1].publish("robot/1/closure", MsgType.CLOSURE, **_closure_fields())
    late = encode(MsgType.CLOSURE, FID, 1, 0xFFFF, got[0].seq + 1000, sign=keys[1].sign, **_closure_fields())
    early = encode(MsgType.CLOSURE, FID, 1, 0xFFFF, got[0].seq + 999, sign=keys[1].sign, **_closure_fields())
    bus.put(key, late)
    bus.put(key, early)
    bus.put(key, early)
    assert len(got) == 4 and eps[0].received.rejected["replayed message"] == 2


def test_the_observer_signs_its_queries_and_keys_are_checked_at_load(certs, tmp_path):
    obs = SigningKeys.load(certs, "observer")
    r0 = SigningKeys.load(certs, 0)
    data = encode(MsgType.CONTROL, FID, OBSERVER, 0, 1, sign=obs.sign, text="?")
    assert decode(data, FID, verify=r0.verify).signed
    with pytest.raises(CertError, match="signing key"):
        SigningKeys.load(tmp_path, 0)  # no keys at all
    import shutil

    mixed = tmp_path / "mixed"
    shutil.copytree(certs, mixed)
    make_fleet_certs(tmp_path / "other", 1)
    shutil.copy(tmp_path / "other" / "robot_0.sign.cert.pem", mixed / "robot_7.sign.cert.pem")
    with pytest.raises(CertError, match="robot_7.sign.cert.pem: not a certificate of this fleet's CA"):
        SigningKeys.load(mixed, 0)


def test_two_handlers_of_one_topic_both_get_every_signed_message(monkeypatch, tmp_path):
    """A robot subscribes to the closures twice (its collector and the standalone robot): a signed message is
    decoded and checked for replay once, then given to both, none rejected as a replay of itself (each
    subscriber decoding it on its own had the second one drop every message as "replayed message"); and a run's
    own signing keys (make_signing_keys: a CA for the run, its key never written) are enough to sign."""
    from mrslam.net.certs import make_signing_keys

    make_signing_keys(tmp_path / "keys", [0, 1])
    assert not list((tmp_path / "keys").glob("ca.key*"))
    Bus().install(monkeypatch)
    keys = {r: SigningKeys.load(tmp_path / "keys", r) for r in (0, 1)}
    eps = {r: Endpoint(FLEET, r, None, [], members={0, 1}, keys=keys[r]) for r in (0, 1)}
    a, b = [], []
    eps[0].subscribe("robot/*/closure", a.append)
    eps[0].subscribe("robot/*/closure", b.append)
    for _ in range(5):
        eps[1].publish("robot/1/closure", MsgType.CLOSURE, **_closure_fields())
    assert len(a) == len(b) == 5 and [m.seq for m in a] == [m.seq for m in b]
    assert dict(eps[0].received.rejected) == {}
