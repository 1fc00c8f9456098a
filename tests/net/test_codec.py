import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mrslam.net.codec import (
    HEADER,
    SCHEMAS,
    VARINTS,
    ByteCounter,
    MsgType,
    WireError,
    decode,
    encode,
    fleet_id,
    varint_bytes,
    varint_values,
)
from tests.net.inproc import raw_encode

FLEET = fleet_id("test-fleet")


def _pq(n=5):
    return encode(MsgType.PARTIAL_QUERY, FLEET, 2, 1, 7, query_robot=2, query_kf=40, t=4.0, ref_score=0.3,
                  insert=1, top_k=1, norm=2.5, words=np.arange(n) * 3, counts=np.ones(n))


def test_roundtrip_and_exact_size():
    data = _pq(100)
    scalars = (1 + 2) + (1 + 4) + (1 + 8) + (1 + 8) + (1 + 1) + (1 + 2) + (1 + 8)  # ndim byte + value each
    # words 0, 3, 6, ...: gaps of 3, one varint byte each; counts of 1, one byte each
    assert len(data) == HEADER.size + scalars + (1 + 4 + 100) + (1 + 4 + 100)  # + ndim, shape, data
    m = decode(data, FLEET)
    assert m.type == MsgType.PARTIAL_QUERY and m.sender == 2 and m.receiver == 1 and m.seq == 7
    assert m["words"].tolist() == list(range(0, 300, 3)) and m.scalar("query_kf") == 40
    assert m["words"].dtype == np.uint32 and m["counts"].tolist() == [1] * 100
    v = encode(MsgType.VERIFICATION_QUERY, FLEET, 0, 3, 1, query_robot=0, query_kf=9, t=1.0, ref_score=0.5,
               fb=386.0, cam_fx=718.9, cam_fy=718.9, cam_cx=607.2, cam_cy=185.2,
               kp_scale=16, keypoints=np.zeros((10, 2)), octaves=np.zeros(10),
               descriptors=np.zeros((10, 32)), points=np.ones((7, 3)), depths=np.zeros(0))
    back = decode(v, FLEET)
    assert back["descriptors"].shape == (10, 32) and back["descriptors"].dtype == np.uint8
    c = encode(MsgType.CONTROL, FLEET, 0, 0xFFFF, 2, text='{"cmd": "stop"}')
    assert decode(c, FLEET).text() == '{"cmd": "stop"}'


@pytest.mark.parametrize("mutate,reason", [
    (lambda b: b"XXXX" + b[4:], "bad magic"),
    (lambda b: b[:4] + bytes([9]) + b[5:], "wrong version"),
    (lambda b: b[:10], "truncated"),
    (lambda b: b[:-1], "length mismatch"),
    (lambda b: b + b"\0", "length mismatch"),
    (lambda b: b[:5] + bytes([99]) + b[6:], "unknown type"),
])
def test_rejections(mutate, reason):
    with pytest.raises(WireError) as e:
        decode(mutate(_pq()), FLEET)
    assert e.value.reason == reason


def test_wrong_fleet_oversized_and_nonfinite():
    with pytest.raises(WireError, match="wrong fleet"):
        decode(_pq(), fleet_id("other"))
    with pytest.raises(WireError, match="oversized"):
        decode(_pq(1000), FLEET, max_bytes=1000)
    bad = encode(MsgType.PARTIAL_RESPONSE, FLEET, 1, 2, 3, query_robot=2, query_kf=1, robots=[1], frames=[2],
                 scores=[np.nan])
    with pytest.raises(WireError, match="non-finite"):
        decode(bad, FLEET)


def test_huge_declared_shape_is_rejected_before_allocation():
    data = bytearray(_pq(4))
    # the words array's first shape entry sits after the 7 scalar fields; overwrite it with 2**31
    off = HEADER.size
    for _name, dtype, ndim, _t in SCHEMAS[MsgType.PARTIAL_QUERY][:7]:
        off += 1 + 4 * ndim + np.dtype(dtype).itemsize
    data[off + 1:off + 5] = (2**31).to_bytes(4, "little")
    with pytest.raises(WireError, match="truncated"):
        decode(bytes(data), FLEET)


def test_counter():
    c = ByteCounter()
    c.add(MsgType.PARTIAL_QUERY, 100)
    c.add(MsgType.PARTIAL_QUERY, 50)
    c.reject("wrong fleet")
    assert c.to_dict() == {"bytes": {"partial_query": 150}, "messages": {"partial_query": 2},
                           "rejected": {"wrong fleet": 1}}


@settings(max_examples=2000, deadline=None)
@given(st.binary(max_size=400))
def test_fuzz_random_bytes_never_crash(data):
    try:
        decode(data, FLEET, max_bytes=1 << 16)
    except WireError:
        pass


@settings(max_examples=1000, deadline=None)
@given(st.integers(0, 200), st.integers(0, 255), st.integers(0, 255))
def test_fuzz_mutated_valid_messages(pos, byte, cut):
    data = bytearray(_pq(20))
    if pos < len(data):
        data[pos] = byte
    data = bytes(data[: max(0, len(data) - cut % 8)])
    try:
        m = decode(data, FLEET, max_bytes=1 << 16)
        assert m.type in SCHEMAS
    except WireError:
        pass


def test_message_size_is_the_encoded_length():
    from mrslam.net.codec import message_size

    assert message_size(MsgType.PARTIAL_QUERY, words=(37,), counts=(37,)) == len(_pq(37))  # (1 B per varint)
    v = encode(MsgType.VERIFICATION_QUERY, FLEET, 0, 3, 1, query_robot=0, query_kf=9, t=1.0, ref_score=0.5,
               fb=386.0, cam_fx=718.9, cam_fy=718.9, cam_cx=607.2, cam_cy=185.2,
               kp_scale=16, keypoints=np.zeros((10, 2)), octaves=np.zeros(10),
               descriptors=np.zeros((10, 32)), points=np.ones((7, 3)), depths=np.zeros(0))
    assert message_size(MsgType.VERIFICATION_QUERY, keypoints=(10, 2), octaves=(10,), descriptors=(10, 32),
                        points=(7, 3), depths=(0,)) == len(v)
    with pytest.raises(ValueError):
        message_size(MsgType.PARTIAL_QUERY, words=(3, 1), counts=(3,))


def _rigid(rng, k):
    """k random rigid transforms (4x4)."""
    from scipy.spatial.transform import Rotation

    T = np.repeat(np.eye(4)[None], k, 0)
    if k:
        T[:, :3, :3] = Rotation.random(k, random_state=int(rng.integers(1 << 30))).as_matrix()
        T[:, :3, 3] = rng.standard_normal((k, 3))
    return T


def _valid(mtype, rng, n):
    """A valid message of any type with random array sizes (built from its schema: the lengths its fields
    share, its values within their bounds, transforms rigid)."""
    from mrslam.net.codec import FIELDS

    lengths = {"P": int(rng.integers(0, n + 1)) if n else 0} if mtype == MsgType.VERIFICATION_QUERY else {}
    if mtype == MsgType.VERIFICATION_QUERY and rng.integers(2):
        lengths = {"P": 0, "D": int(n)}
    vals = {}
    for f in FIELDS[mtype]:
        shape = tuple(lengths.setdefault(d, int(n) if d != "D" else 0) if isinstance(d, str) else d
                      for d in f.shape)
        if f.max_len is not None:
            shape = (min(shape[0], f.max_len),)
        if f.dtype in VARINTS:  # (gaps up to 2^20: varints of 1-3 bytes)
            v = rng.integers(1, 1 << rng.integers(1, 21), shape)
            vals[f.name] = np.cumsum(v) if VARINTS[f.dtype][1] else np.minimum(v, 65535)
            continue
        if f.transform:
            vals[f.name] = _rigid(rng, int(np.prod(shape[:-2]))).reshape(shape)
            continue
        lo, hi = (f.lo if f.lo is not None else 0), (f.hi if f.hi is not None else 199)
        if np.dtype(f.dtype).kind == "f":
            vals[f.name] = rng.uniform(lo, lo + 3, shape) if f.lo is not None else rng.standard_normal(shape)
        else:
            vals[f.name] = rng.integers(lo, hi + 1, shape)
    return encode(mtype, FLEET, 1, 2, 3, **vals)


@settings(max_examples=600, deadline=None)
@given(st.sampled_from(list(MsgType)), st.integers(0, 2**31), st.integers(0, 30), st.integers(0, 10**6),
       st.integers(0, 255), st.integers(0, 16))
def test_fuzz_every_decoder_with_mutated_messages(mtype, seed, n, pos, byte, cut):
    """Every message type: a valid message decodes to its own fields; any mutation of it either decodes
    to a well-formed message or is rejected with WireError, never a crash or a huge allocation."""
    rng = np.random.default_rng(seed)
    data = _valid(mtype, rng, n)
    m = decode(data, FLEET, max_bytes=1 << 20)
    assert m.type == mtype and m.nbytes == len(data)
    bad = bytearray(data)
    bad[pos % len(bad)] = byte
    bad = bytes(bad[: max(0, len(bad) - cut)])
    try:
        m = decode(bad, FLEET, max_bytes=1 << 20)
        assert m.type in SCHEMAS and m.nbytes == len(bad)
    except WireError:
        pass


def test_varints_round_trip_and_reject_what_is_malformed():
    rng = np.random.default_rng(4)
    words = np.unique(rng.integers(0, 2**32, 3000))
    b = varint_bytes(words, "dv4")
    assert np.array_equal(varint_values(b, "dv4", "w"), words) and varint_values(b, "dv4", "w").dtype == np.uint32
    counts = rng.integers(0, 65536, 500)
    assert np.array_equal(varint_values(varint_bytes(counts, "v2"), "v2", "c"), counts)
    # sizes: 7 bits a byte
    assert [len(varint_bytes([x], "v2")) for x in (0, 127, 128, 16383, 16384, 65535)] == [1, 1, 2, 2, 3, 3]
    assert len(varint_bytes([5, 6, 6 + 128], "dv4")) == 4  # first value, then the gaps 1 and 128
    for bad, why in (([3, 3], "increasing"), ([5, 2], "increasing"), ([-1], "outside"), ([2**32], "outside")):
        with pytest.raises(ValueError, match=why):
            varint_bytes(bad, "dv4")
    with pytest.raises(ValueError, match="outside"):
        varint_bytes([65536], "v2")
    for data, why in (([0x81], "truncated"), ([0x80] * 5 + [1], "longer"), ([5, 0], "increasing"),
                      ([0xFF, 0xFF, 0x04], "over 65535")):
        with pytest.raises(WireError, match=why):
            varint_values(np.array(data, np.uint8), "v2" if why.startswith("over") else "dv4", "f")
    with pytest.raises(WireError, match="over 4294967295"):
        varint_values(varint_bytes([2**32 - 1], "dv4").tolist() + [1], "dv4", "f")
    # a partial query's unordered words are a clear error at the sender, not a silent reordering
    with pytest.raises(ValueError, match="PARTIAL_QUERY.words"):
        encode(MsgType.PARTIAL_QUERY, FLEET, 2, 1, 7, query_robot=2, query_kf=40, t=4.0, ref_score=0.3,
               insert=1, top_k=1, norm=2.5, words=[9, 4], counts=[1, 1])


def _reply_fields(**over):
    f = dict(query_robot=0, query_kf=3, cand_robot=1, cand_kf=7, accepted=1, T_ab=np.eye(4), inliers=40,
             matches=60, information=np.eye(6), t_cs=0.0, t_gv=0.0, reason=np.zeros(0, np.uint8))
    return f | over


@pytest.mark.parametrize("mtype,over,reason", [
    (MsgType.VERIFICATION_RESPONSE, dict(T_ab=np.eye(4)[:2].reshape(2, 4)), "bad shape"),
    (MsgType.VERIFICATION_RESPONSE, dict(information=np.ones((1, 6))), "bad shape"),
    (MsgType.VERIFICATION_RESPONSE, dict(T_ab=np.eye(4) * 2), "bad value"),  # last row 0 0 0 2
    (MsgType.VERIFICATION_RESPONSE, dict(T_ab=np.diag([1.0, 1, -1, 1])), "bad value"),  # a reflection
    (MsgType.VERIFICATION_RESPONSE, dict(T_ab=np.diag([1.0, 2, 1, 1])), "bad value"),  # not a rotation
    (MsgType.VERIFICATION_RESPONSE, dict(accepted=2), "bad value"),
    (MsgType.VERIFICATION_RESPONSE, dict(reason=np.zeros(501, np.uint8)), "bad length"),
])
def test_every_fields_shape_and_values_are_checked_at_decode(mtype, over, reason):
    data = raw_encode(mtype, _reply_fields(**over), FLEET)
    with pytest.raises(WireError) as e:
        decode(data, FLEET)
    assert e.value.reason == reason
    assert decode(raw_encode(mtype, _reply_fields(), FLEET), FLEET)["T_ab"].shape == (4, 4)  # (the unmutated one)
    # a similarity transform with scale (a Sim(3) verification's) is a transform
    S = np.eye(4)
    S[:3, :3] *= 2.5
    assert decode(raw_encode(mtype, _reply_fields(T_ab=S), FLEET), FLEET)["T_ab"][0, 0] == 2.5


def test_lengths_a_message_shares_must_agree():
    cl = dict(robot_a=[0, 1], kf_a=[1, 2], robot_b=[1, 1], kf_b=[3, 4], T_ab=np.repeat(np.eye(4)[None], 2, 0),
              inliers=[30, 40], information=np.zeros((2, 6, 6)))
    assert len(decode(raw_encode(MsgType.CLOSURE, cl, FLEET), FLEET)["kf_b"]) == 2
    for name, short in (("kf_a", [1]), ("T_ab", np.eye(4)[None]), ("information", np.zeros((3, 6, 6)))):
        with pytest.raises(WireError, match=f"bad length.*CLOSURE.{name}"):
            decode(raw_encode(MsgType.CLOSURE, cl | {name: short}, FLEET), FLEET)
        with pytest.raises(ValueError, match=f"CLOSURE.{name}"):  # the sender refuses them too
            encode(MsgType.CLOSURE, FLEET, 1, 2, 3, **(cl | {name: short}))
    pq = dict(query_robot=2, query_kf=40, t=4.0, ref_score=0.3, insert=1, top_k=1, norm=2.5, words=[1, 5, 9],
              counts=[1, 2])
    with pytest.raises(WireError, match="bad length.*counts"):  # (3 words, 2 counts: the values, not bytes)
        decode(raw_encode(MsgType.PARTIAL_QUERY, pq, FLEET), FLEET)
    vq = dict(query_robot=0, query_kf=9, t=1.0, ref_score=0.5, fb=386.0, cam_fx=718.9, cam_fy=718.9, cam_cx=607.2,
              cam_cy=185.2, kp_scale=16, keypoints=np.zeros((10, 2)), octaves=np.zeros(10),
              descriptors=np.zeros((10, 32)),
              points=np.ones((7, 3)), depths=np.zeros(0))
    assert decode(raw_encode(MsgType.VERIFICATION_QUERY, vq, FLEET), FLEET)["points"].shape == (7, 3)
    for over, why in ((dict(octaves=np.zeros(9)), "bad length"), (dict(descriptors=np.zeros((11, 32))), "bad length"),
                      (dict(points=np.ones((11, 3))), "11 points for 10"),
                      (dict(depths=np.ones(4)), "lean"), (dict(depths=np.ones(10)), "lean"),  # (and 7 points)
                      (dict(kp_scale=0), "bad value"), (dict(octaves=np.full(10, 40)), "bad value"),
                      (dict(cam_fx=-1.0), "bad value"), (dict(cam_cy=np.nan), "non-finite"),
                      (dict(points=np.zeros((0, 3)), depths=-np.ones(10)), "bad value")):
        with pytest.raises(WireError, match=why):
            decode(raw_encode(MsgType.VERIFICATION_QUERY, vq | over, FLEET), FLEET)
    lean = vq | dict(points=np.zeros((0, 3)), depths=np.ones(10))
    assert decode(raw_encode(MsgType.VERIFICATION_QUERY, lean, FLEET), FLEET)["depths"].shape == (10,)
