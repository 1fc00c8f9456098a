"""mrslam's wire format: a fixed little-endian header and typed raw arrays (no pickle).

::

    header (24 bytes, little-endian)
      magic "MRSL" | version u8 | type u8 | flags u16 | fleet u32 | sender u16 | receiver u16 | seq u32 | length u32
    payload: for each field of the message type's schema, in order:
      ndim u8 | shape u32 x ndim | raw little-endian data (dtype fixed by the schema)

Every message type has a schema (:data:`FIELDS`: each field's name, dtype and
shape, the lengths its fields share, e.g. a full query's keypoints, octaves
and descriptors, bounds on its values, similarity transforms). Decoding checks
magic, version, fleet, type, the declared length against the bytes received
and a size limit, and every array's dtype, shape and bounds before touching
its data, then the schema (:func:`check_fields`), so malformed or hostile
input raises :class:`WireError` (and never allocates more than the message
holds); encoding refuses fields whose shapes or lengths disagree.
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

from mrslam.errors import MrslamError

MAGIC = b"MRSL"
# 2: ERROR messages, ODOMETRY says whether the robot is monocular; 3: POSTINGS (hand-off); 4: the full queries'
# keypoints in fixed point, lean full queries (float16 depths); 5: partial queries' words and counts as varints,
# ODOMETRY names its robot (a member relays others'); 6: a full query carries its sender's camera
VERSION = 6
HEADER = struct.Struct("<4sBBHIHHII")
FLAG_SIGNED = 0x1  # the header's flags: an Ed25519 signature of header + payload follows the payload
SIG_BYTES = 64
BROADCAST = 0xFFFF
OBSERVER = 0xFFF2  # the sender id of tools that only ask (mrslam fleet status)
DEFAULT_MAX_BYTES = 16 * 1024 * 1024


class WireError(MrslamError):
    """A message that cannot be decoded (and is rejected and counted)."""

    def __init__(self, reason: str, detail: str = ""):
        super().__init__(f"wire: {reason}{': ' + detail if detail else ''}")
        self.reason = reason


class MsgType(IntEnum):
    PARTIAL_QUERY = 1
    PARTIAL_RESPONSE = 2
    VERIFICATION_QUERY = 3
    VERIFICATION_RESPONSE = 4
    ODOMETRY = 5
    CLOSURE = 6
    CONTROL = 7
    ALIGNMENT = 8
    ERROR = 9  # a handler failed on a request: the reason, instead of silence that looks like a timeout
    POSTINGS = 10  # a replicated DII's hand-off: postings of words whose owners changed


# Varint fields (1-D; on the wire a byte string, its shape the byte count): LEB128, 7 bits a byte, low first;
# "dv4": strictly increasing uint32 as the first value then the gaps, "v2": uint16 values
VARINTS = {"dv4": (np.dtype("<u4"), True), "v2": (np.dtype("<u2"), False)}


def _varints(values, dtype: str) -> tuple[np.ndarray, np.ndarray]:
    """(the numbers a varint field writes: the values or their gaps, each one's byte count); ValueError on
    values that do not fit."""
    dt, delta = VARINTS[dtype]
    v = np.asarray(values, np.int64).ravel()
    if len(v) and (v.min() < 0 or v.max() > np.iinfo(dt).max):
        raise ValueError(f"varint {dtype}: values outside {dt}")
    if delta and len(v):
        d = np.diff(v)
        if len(d) and d.min() < 1:
            raise ValueError(f"varint {dtype}: values must be strictly increasing")
        v = np.concatenate([v[:1], d])
    n = np.ones(len(v), np.int64)
    for k in range(1, 5):
        n += v >= (1 << (7 * k))
    return v.astype(np.uint64), n


def varint_size(values, dtype: str) -> int:
    """The byte count of a varint field (its shape on the wire) without encoding it."""
    return int(_varints(values, dtype)[1].sum())


def varint_bytes(values, dtype: str) -> np.ndarray:
    """The wire bytes of a varint field (``dtype`` in :data:`VARINTS`); ValueError on values that do not fit."""
    v, n = _varints(values, dtype)
    out = np.empty(int(n.sum()), np.uint8)
    start = np.cumsum(n) - n
    for k in range(5):
        sel = n > k
        out[start[sel] + k] = ((v[sel] >> np.uint64(7 * k)) & np.uint64(0x7F)).astype(np.uint8) | \
            np.where(n[sel] > k + 1, 0x80, 0).astype(np.uint8)
    return out


def varint_values(data: np.ndarray, dtype: str, where: str) -> np.ndarray:
    """A varint field's values from its wire bytes; WireError on a truncated, overlong or out-of-range one."""
    dt, delta = VARINTS[dtype]
    b = np.asarray(data, np.uint8)
    if len(b) == 0:
        return np.zeros(0, dt)
    if b[-1] & 0x80:
        raise WireError("bad varint", f"{where}: truncated")
    ends = np.flatnonzero(b < 0x80)
    n = np.diff(np.concatenate([[-1], ends]))
    if n.max() > 5:
        raise WireError("bad varint", f"{where}: longer than 5 bytes")
    start = ends - n + 1
    v = np.zeros(len(ends), np.uint64)
    for k in range(int(n.max())):
        sel = n > k
        v[sel] |= (b[start[sel] + k] & 0x7F).astype(np.uint64) << np.uint64(7 * k)
    if delta:
        if len(v) > 1 and (v[1:] == 0).any():
            raise WireError("bad varint", f"{where}: not strictly increasing")
        v = np.cumsum(v, dtype=np.uint64)  # (at most 5 * 2^35 per byte of input: no wrap in 64 bits)
    if v.max() > np.iinfo(dt).max:
        raise WireError("bad varint", f"{where}: value over {np.iinfo(dt).max}")
    return v.astype(dt)


@dataclass(frozen=True)
class Field:
    """One field of a message type's schema. ``shape``: an int is a fixed dimension, a letter a length that
    every field of the message naming the same letter shares (checked at decode; a varint field's letter is
    its count of values, not of bytes). ``lo``/``hi``: inclusive bounds on every value; ``max_len``: the most
    entries of a 1-D field; ``transform``: (..., 4, 4) similarity transforms ``[sR | t; 0 0 0 1]``, s > 0
    (``"rigid"``: s = 1, e.g. a VO's poses, monocular ones too)."""

    name: str
    dtype: str  # a numpy dtype, or a varint kind of VARINTS
    shape: tuple = ()
    lo: float | None = None
    hi: float | None = None
    max_len: int | None = None
    transform: bool | str = False  # True: similarity transforms; "rigid": without scale


def _f(name, dtype, shape=(), **kw) -> Field:
    return Field(name, dtype, tuple(shape), **kw)


_FLAG = dict(lo=0, hi=1)
ERROR_TEXT_MAX = 500  # bytes of a handler's failure that travel in an ERROR
POINT_MAX = 1e6  # a full query's 3-D points (camera frame, metres or a monocular map's units)

#: every message type's fields, in wire order
FIELDS: dict[MsgType, tuple[Field, ...]] = {
    # BoW entries as word id + occurrence count; the receiver's weight is count * idf(word) / norm (the fleet
    # shares the vocabulary; norm = sum of count * idf over the whole vector): exact; the ids ascending as
    # varint gaps, the counts as varints (2-3 B per word, 6 B as u4 + u2)
    MsgType.PARTIAL_QUERY: (
        _f("query_robot", "<u2"), _f("query_kf", "<u4"), _f("t", "<f8"), _f("ref_score", "<f8"),
        _f("insert", "u1", **_FLAG), _f("top_k", "<u2"), _f("norm", "<f8", lo=0),
        _f("words", "dv4", "W"), _f("counts", "v2", "W")),
    MsgType.PARTIAL_RESPONSE: (
        _f("query_robot", "<u2"), _f("query_kf", "<u4"),
        _f("robots", "<u2", "K"), _f("frames", "<u4", "K"), _f("scores", "<f8", "K")),
    # the full query: features (keypoint in 1/kp_scale px, octave, descriptor) of which the first len(points)
    # have stereo depth (full), or all with one depth each (lean: the receiver back-projects them); the
    # receiver derives the BoW vector (the fleet shares the vocabulary) and the depth std (from fb)
    MsgType.VERIFICATION_QUERY: (
        _f("query_robot", "<u2"), _f("query_kf", "<u4"), _f("t", "<f8"), _f("ref_score", "<f8"),
        _f("fb", "<f8", lo=0, hi=1e7),
        # the sender's pinhole camera (rectified): its keypoints' pixels; all 0: the receiver's (one camera)
        _f("cam_fx", "<f8", lo=0, hi=1e7), _f("cam_fy", "<f8", lo=0, hi=1e7), _f("cam_cx", "<f8", lo=-1e7, hi=1e7),
        _f("cam_cy", "<f8", lo=-1e7, hi=1e7), _f("kp_scale", "u1", lo=1, hi=16),
        _f("keypoints", "<u2", ("N", 2)), _f("octaves", "u1", "N", hi=31), _f("descriptors", "u1", ("N", 32)),
        _f("points", "<f4", ("P", 3), lo=-POINT_MAX, hi=POINT_MAX), _f("depths", "<f2", "D", lo=0)),
    MsgType.VERIFICATION_RESPONSE: (
        _f("query_robot", "<u2"), _f("query_kf", "<u4"), _f("cand_robot", "<u2"), _f("cand_kf", "<u4"),
        _f("accepted", "u1", **_FLAG), _f("T_ab", "<f8", (4, 4), transform=True), _f("inliers", "<u4"),
        _f("matches", "<u4"), _f("information", "<f8", (6, 6)), _f("t_cs", "<f8"), _f("t_gv", "<f8"),
        _f("reason", "u1", "R", max_len=ERROR_TEXT_MAX)),
    MsgType.ODOMETRY: (  # robot's keyframes (a member relays those it heard of others: GraphCollector)
        _f("robot", "<u2"), _f("keyframes", "<u4", "K"), _f("frames", "<u4", "K"), _f("segments", "<u2", "K"),
        _f("times", "<f8", "K"), _f("poses", "<f8", ("K", 4, 4), transform="rigid"), _f("mono", "u1", **_FLAG)),
    MsgType.CLOSURE: (  # a batch of verified closures (T_ab maps b's camera into a's)
        _f("robot_a", "<u2", "C"), _f("kf_a", "<u4", "C"), _f("robot_b", "<u2", "C"), _f("kf_b", "<u4", "C"),
        _f("T_ab", "<f8", ("C", 4, 4), transform=True), _f("inliers", "<u4", "C"),
        _f("information", "<f8", ("C", 6, 6))),
    MsgType.CONTROL: (_f("text", "u1", "T"),),
    MsgType.ALIGNMENT: (  # the backend's result: optimised keyframe poses and the closures' verdicts
        _f("robots", "<u2", "R"), _f("aligned", "u1", "R", **_FLAG), _f("kf_robot", "<u2", "K"),
        _f("kf_index", "<u4", "K"), _f("poses", "<f8", ("K", 4, 4), transform=True),
        _f("cl_robot_a", "<u2", "L"), _f("cl_kf_a", "<u4", "L"), _f("cl_robot_b", "<u2", "L"),
        _f("cl_kf_b", "<u4", "L"), _f("cl_accepted", "u1", "L", **_FLAG), _f("cl_reasons", "u1", "T")),
    MsgType.ERROR: (_f("reason", "u1", "R", max_len=ERROR_TEXT_MAX),),
    MsgType.POSTINGS: (  # one posting per row: the frame's key and time, the word, its weight
        _f("robots", "<u2", "P"), _f("frames", "<u4", "P"), _f("times", "<f8", "P"), _f("words", "<u4", "P"),
        _f("weights", "<f4", "P", lo=0)),
}


def _full_query_lengths(n: dict) -> str:
    """A full query carries points for at most its features (full) or one depth per feature and no points
    (lean)."""
    if n["P"] > n["N"]:
        return f"{n['P']} points for {n['N']} features"
    if n["D"] and (n["D"] != n["N"] or n["P"]):
        return f"{n['D']} depths and {n['P']} points for {n['N']} features (lean: one depth each, no points)"
    return ""


#: a message type's rules between lengths (beyond equal letters): each returns what is wrong, "" if nothing
LENGTH_RULES = {MsgType.VERIFICATION_QUERY: _full_query_lengths}

#: (name, dtype, ndim, fixed trailing shape) of every field, in wire order (what the parser reads)
SCHEMAS: dict[MsgType, tuple[tuple[str, str, int, tuple[int, ...]], ...]] = {
    t: tuple((f.name, f.dtype, len(f.shape), tuple(int(d) for d in f.shape[1:])) for f in fs)
    for t, fs in FIELDS.items()}

TRANSFORM_TOL = 1e-6  # |R^T R - I| of a transform's rotation (the back end's own test of a pose)
TRANSLATION_MAX = 1e7  # metres (or a monocular map's units): beyond, a transform is garbage, not a place


def _bad_transforms(T: np.ndarray, rigid: bool = False) -> str:
    """What is wrong with (..., 4, 4) similarity transforms (``rigid``: without scale), "" if nothing."""
    T = T.reshape(-1, 4, 4)
    if not len(T):
        return ""
    if np.abs(T[:, 3, :3]).max() > 1e-9 or np.abs(T[:, 3, 3] - 1).max() > 1e-9:
        return "last row is not 0 0 0 1"
    A = T[:, :3, :3]
    det = np.linalg.det(A)
    if not np.all(det > 1e-18) or not np.all(det < 1e18):
        return "not a rotation with a positive scale"
    R = A if rigid else A / np.cbrt(det)[:, None, None]
    err = np.abs(np.einsum("kji,kjl->kil", R, R) - np.eye(3)).max()
    if not err <= TRANSFORM_TOL:
        return "rotation part is not a rotation"
    if np.abs(T[:, :3, 3]).max() > TRANSLATION_MAX:
        return f"translation over {TRANSLATION_MAX:g}"
    return ""


def check_fields(mt: MsgType, fields: dict[str, np.ndarray], values: bool = True) -> None:
    """A message's fields against its type's schema: every field's shape, the lengths its fields share,
    the type's length rules, and (``values``) every value's bounds; WireError ("bad shape", "bad length",
    "bad value", "non-finite value") naming the field."""
    lengths: dict[str, tuple[int, str]] = {}
    for f in FIELDS[mt]:
        a = fields[f.name]
        if a.ndim != len(f.shape) or any(isinstance(d, int) and a.shape[i] != d for i, d in enumerate(f.shape)):
            raise WireError("bad shape", f"{mt.name}.{f.name}: {a.shape}, expected {f.shape}")
        for i, d in enumerate(f.shape):
            if isinstance(d, str):
                got = lengths.setdefault(d, (a.shape[i], f.name))
                if got[0] != a.shape[i]:
                    raise WireError("bad length", f"{mt.name}.{f.name}: {a.shape[i]} entries, "
                                                  f"{got[1]} has {got[0]}")
        if f.max_len is not None and a.size > f.max_len:
            raise WireError("bad length", f"{mt.name}.{f.name}: {a.size} entries > {f.max_len}")
    rule = LENGTH_RULES.get(mt)
    if rule is not None:
        why = rule({k: v[0] for k, v in lengths.items()})
        if why:
            raise WireError("bad length", f"{mt.name}: {why}")
    if not values:
        return
    for f in FIELDS[mt]:
        a = fields[f.name]
        if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
            raise WireError("non-finite value", f"{mt.name}.{f.name}")
        if not a.size:
            continue
        if (f.lo is not None and a.min() < f.lo) or (f.hi is not None and a.max() > f.hi):
            raise WireError("bad value", f"{mt.name}.{f.name}: outside [{f.lo}, {f.hi}]")
        if f.transform:
            why = _bad_transforms(a, f.transform == "rigid")
            if why:
                raise WireError("bad value", f"{mt.name}.{f.name}: {why}")


#: names used in byte accounting and reports
TYPE_NAMES = {MsgType.PARTIAL_QUERY: "partial_query", MsgType.PARTIAL_RESPONSE: "partial_response",
              MsgType.VERIFICATION_QUERY: "verification_query",
              MsgType.VERIFICATION_RESPONSE: "verification_response", MsgType.ODOMETRY: "graph_odometry",
              MsgType.CLOSURE: "graph_odometry", MsgType.CONTROL: "control",
              MsgType.ALIGNMENT: "graph_odometry", MsgType.ERROR: "handler_error", MsgType.POSTINGS: "handoff"}


def fleet_id(name: str) -> int:
    """32-bit fleet identifier from the fleet's name (CRC-32)."""
    return zlib.crc32(name.encode("utf-8")) & 0xFFFFFFFF


@dataclass
class Message:
    type: MsgType
    fleet: int
    sender: int
    receiver: int
    seq: int
    fields: dict[str, np.ndarray] = field(default_factory=dict)
    nbytes: int = 0
    signed: bool = False  # (and its signature verified, where the receiver verifies)

    def __getitem__(self, k: str) -> np.ndarray:
        return self.fields[k]

    def scalar(self, k: str):
        return self.fields[k].item()

    def text(self, k: str = "text") -> str:
        return bytes(self.fields[k]).decode("utf-8", errors="replace")


def encode(mtype: MsgType, fleet: int, sender: int, receiver: int, seq: int, sign=None, **values) -> bytes:
    """Serialise one message; ``values`` must match the type's schema (arrays are cast to its dtypes).
    ``sign(bytes) -> 64 bytes``: the sender's Ed25519 signature of header + payload, appended (flag
    :data:`FLAG_SIGNED`)."""
    schema = SCHEMAS[MsgType(mtype)]
    parts, arrays = [], {}
    for name, dtype, ndim, trail in schema:
        if name not in values:
            raise ValueError(f"{MsgType(mtype).name}: missing field {name!r}")
        v = values[name]
        if isinstance(v, str):
            v = v.encode("utf-8")
        if isinstance(v, (bytes, bytearray)):
            v = np.frombuffer(v, np.uint8)
        if dtype in VARINTS:
            arrays[name] = np.asarray(v)
            try:
                v = varint_bytes(v, dtype)
            except ValueError as e:
                raise ValueError(f"{MsgType(mtype).name}.{name}: {e}") from None
            dtype = "u1"
        a = np.asarray(v).astype(dtype, copy=False)
        if not a.flags.c_contiguous:  # (np.ascontiguousarray would turn a 0-d scalar into 1-d)
            a = a.copy(order="C")
        if a.ndim != ndim or tuple(a.shape[1:]) != trail:
            raise ValueError(f"{MsgType(mtype).name}.{name}: shape {a.shape} does not fit ndim {ndim}, "
                             f"trailing {trail}")
        arrays.setdefault(name, a)
        parts.append(struct.pack(f"<B{ndim}I", ndim, *a.shape) + a.tobytes())
    try:
        check_fields(MsgType(mtype), arrays, values=False)
    except WireError as e:
        raise ValueError(str(e)) from None
    payload = b"".join(parts)
    data = HEADER.pack(MAGIC, VERSION, int(mtype), FLAG_SIGNED if sign else 0, fleet & 0xFFFFFFFF, sender, receiver,
                       seq & 0xFFFFFFFF, len(payload)) + payload
    return data + sign(data) if sign else data


def message_size(mtype: MsgType, **shapes: tuple[int, ...]) -> int:
    """Exact encoded size of a message whose array fields have these shapes (scalars need none; a varint
    field's shape is its byte count, :func:`varint_size`)."""
    n = HEADER.size
    for name, dtype, ndim, trail in SCHEMAS[MsgType(mtype)]:
        shape = tuple(shapes.get(name, ())) if ndim else ()
        if len(shape) != ndim or tuple(shape[1:]) != trail:
            raise ValueError(f"{MsgType(mtype).name}.{name}: shape {shape} does not fit ndim {ndim}, "
                             f"trailing {trail}")
        count = 1
        for d in shape:
            count *= int(d)
        n += 1 + 4 * ndim + count * (1 if dtype in VARINTS else np.dtype(dtype).itemsize)
    return n


def peek_header(data: bytes) -> tuple[int, int, int, int, int, int, int]:
    if len(data) < HEADER.size:
        raise WireError("truncated", f"{len(data)} bytes, header needs {HEADER.size}")
    magic, ver, mtype, _flags, fleet, sender, receiver, seq, length = HEADER.unpack_from(data)
    if _flags & ~FLAG_SIGNED:
        raise WireError("unknown flags", f"{_flags:#06x}")
    if magic != MAGIC:
        raise WireError("bad magic", repr(magic))
    if ver != VERSION:
        raise WireError("wrong version", f"{ver} (this build speaks {VERSION})")
    return mtype, fleet, sender, receiver, seq, length, ver


def decode(data: bytes, fleet: int | None = None, max_bytes: int = DEFAULT_MAX_BYTES, verify=None) -> Message:
    """Parse and validate one message. ``verify(sender, signed bytes, signature)``: check the sender's
    signature (raising WireError); with it, an unsigned message is rejected ("unsigned message")."""
    data = bytes(data)
    if len(data) > max_bytes:
        raise WireError("oversized", f"{len(data)} bytes > limit {max_bytes}")
    mtype, fl, sender, receiver, seq, length, _v = peek_header(data)
    if fleet is not None and fl != fleet:
        raise WireError("wrong fleet", f"{fl:#010x}")
    try:
        mt = MsgType(mtype)
    except ValueError:
        raise WireError("unknown type", str(mtype)) from None
    signed = bool(data[6] & FLAG_SIGNED)
    end = HEADER.size + length
    if end + (SIG_BYTES if signed else 0) != len(data):
        raise WireError("length mismatch", f"header says {length} payload bytes"
                                           f"{' and a signature' if signed else ''}, got {len(data) - HEADER.size}")
    if verify is not None:
        if not signed:
            raise WireError("unsigned message", f"from {sender}")
        verify(sender, data[:end], data[end:])  # (before the payload is parsed: a forgery costs one check)
    data = data[:end]
    off = HEADER.size
    out: dict[str, np.ndarray] = {}
    for name, dtype, ndim, trail in SCHEMAS[mt]:
        if off + 1 > len(data):
            raise WireError("truncated", f"{mt.name}.{name}")
        nd = data[off]
        off += 1
        if nd != ndim:
            raise WireError("bad shape", f"{mt.name}.{name}: ndim {nd}, expected {ndim}")
        if off + 4 * nd > len(data):
            raise WireError("truncated", f"{mt.name}.{name} shape")
        shape = struct.unpack_from(f"<{nd}I", data, off)
        off += 4 * nd
        if tuple(shape[1:]) != trail:
            raise WireError("bad shape", f"{mt.name}.{name}: {shape}, trailing dims must be {trail}")
        dt = np.dtype("u1" if dtype in VARINTS else dtype)
        count = 1
        for s in shape:
            count *= s
        size = count * dt.itemsize
        if size > len(data) - off:  # checked before any allocation
            raise WireError("truncated", f"{mt.name}.{name}: {size} bytes declared, {len(data) - off} left")
        out[name] = np.frombuffer(data, dt, count, off).reshape(shape).copy()
        if dtype in VARINTS:
            out[name] = varint_values(out[name], dtype, f"{mt.name}.{name}")
        off += size
    if off != len(data):
        raise WireError("length mismatch", f"{len(data) - off} trailing bytes")
    check_fields(mt, out)
    return Message(mt, fl, sender, receiver, seq, out, len(data) + (SIG_BYTES if signed else 0), signed)


class ByteCounter:
    """Bytes and messages per message type, as seen at the wire; plus rejected messages by reason."""

    def __init__(self) -> None:
        self.bytes: dict[str, int] = {}
        self.messages: dict[str, int] = {}
        self.rejected: dict[str, int] = {}

    def add(self, mtype: MsgType, n: int) -> None:
        k = TYPE_NAMES[MsgType(mtype)]
        self.bytes[k] = self.bytes.get(k, 0) + n
        self.messages[k] = self.messages.get(k, 0) + 1

    def reject(self, reason: str) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1

    def to_dict(self) -> dict:
        return {"bytes": dict(self.bytes), "messages": dict(self.messages), "rejected": dict(self.rejected)}
