"""The full query's payloads as they travel: the paper's full one and mrslam's lean one."""

import numpy as np
import pytest

from mrslam.net.codec import MsgType, decode, encode
from mrslam.net.messages import WireSizes, full_query_fields, full_query_from
from mrslam.query import FULL, LEAN_GRID, Payload, full_query_of, lean_features_within, lean_subset
from place_recognition.bow import bow_from_words
from place_recognition.schemes import FullQuery, VerificationReply
from place_recognition.verification import FrameFeatures

K = np.array([[718.856, 0, 607.19], [0, 718.856, 185.22], [0, 0, 1]])


def _frame(n=2000, seed=0):
    rng = np.random.default_rng(seed)
    kp = rng.uniform([0, 0], [1241, 376], (n, 2)).astype(np.float32)
    z = rng.uniform(2, 60, n)
    z[rng.random(n) < 0.3] = np.nan
    pts = np.stack([(kp[:, 0] - K[0, 2]) * z / K[0, 0], (kp[:, 1] - K[1, 2]) * z / K[1, 1], z], 1).astype(np.float32)
    octv = rng.integers(0, 8, n).astype(np.int8)
    desc = rng.integers(0, 256, (n, 32)).astype(np.uint8)
    idf = rng.uniform(0.5, 3, 5000)
    words = rng.integers(0, 5000, n)
    return kp, octv, desc, pts, words, idf


def _wire(fq, K_rx=K):
    data = encode(MsgType.VERIFICATION_QUERY, 1, 0, 1, 0, **full_query_fields(fq))
    return data, full_query_from(decode(data, 1), K_rx)


def test_the_lean_query_is_what_the_receiver_rebuilds_and_under_a_third_of_the_full_one():
    kp, octv, desc, pts, words, idf = _frame()
    bow = bow_from_words(words, idf)
    full = full_query_of(0, 5, 1.0, 0.2, kp, octv, desc, pts, 386.0, bow=bow)
    lean = full_query_of(0, 5, 1.0, 0.2, kp, octv, desc, pts, 386.0, bow=bow, payload=Payload("lean", 600), K=K,
                         words=words)
    for fq in (full, lean):
        data, back = _wire(fq)
        assert len(data) == WireSizes().full_query(fq)  # the replay's sizes are the wire's
        f, g = fq.features, back.features
        assert np.array_equal(f.keypoints, g.keypoints) and np.array_equal(f.descriptors, g.descriptors)
        assert np.array_equal(f.points, g.points, equal_nan=True)  # the sender models the receiver exactly
        assert np.allclose(f.depth_sigma, g.depth_sigma, equal_nan=True) and back.lean == fq.lean
    f = lean.features
    assert len(f.keypoints) == 600 and np.isfinite(f.points).all()
    # float16 depth and 1/16 px keypoints: the back-projected points within 0.05 % of the sender's
    src = {tuple(np.round(k * 16).astype(int)): p for k, p in zip(kp, pts, strict=True)}
    rel = [np.linalg.norm(p - src[tuple(np.round(k * 16).astype(int))]) / np.linalg.norm(p)
           for k, p in zip(f.keypoints, f.points, strict=True)]
    assert max(rel) < 5e-4
    # the subset's BoW vector, as the receiver derives it from the descriptors it gets
    sel = lean_subset(kp, octv, pts[:, 2], 600)
    ref = bow_from_words(words[sel], idf)
    assert np.array_equal(lean.bow.words, ref.words) and np.allclose(lean.bow.weights, ref.weights)
    assert WireSizes().full_query(lean) < WireSizes().full_query(full) / 3
    # what the querier verifies itself (its own frames) uses every feature, as the full query has them
    assert lean.complete is not None and np.array_equal(lean.complete.features.points, full.features.points,
                                                        equal_nan=True)


def test_the_lean_subset_is_spread_over_the_image_and_only_has_depth():
    kp, octv, _desc, pts, _w, _idf = _frame()
    z = pts[:, 2]
    sel = lean_subset(kp, octv, z, 320)
    assert len(sel) == 320 and np.isfinite(z[sel]).all() and np.all(np.diff(sel) > 0)
    gx, gy = LEAN_GRID
    cell = (np.minimum((kp[sel, 0] / 1241 * gx).astype(int), gx - 1) + gx *
            np.minimum((kp[sel, 1] / 376 * gy).astype(int), gy - 1))
    counts = np.bincount(cell, minlength=gx * gy)
    assert counts.min() >= 8 and counts.max() <= 12  # 320 over 32 cells, round-robin
    # every feature with depth when there are fewer than asked, or with 0
    assert np.array_equal(lean_subset(kp, octv, z, 0), np.flatnonzero(np.isfinite(z)))
    assert np.array_equal(lean_subset(kp, octv, z, 5000), np.flatnonzero(np.isfinite(z)))


def test_a_full_query_travels_with_its_senders_camera_and_a_lean_one_is_back_projected_through_it():
    """The receiver rebuilds a lean query's points through the SENDER's camera, whatever its own; a sender
    naming no camera (all 0 on the wire) is taken in the receiver's, and then a lean query needs one."""
    import dataclasses

    from place_recognition.verification import same_camera

    kp, octv, desc, pts, words, idf = _frame(50)
    lean = full_query_of(0, 5, 1.0, 0.2, kp, octv, desc, pts, 386.0, payload=Payload("lean", 20), K=K, words=words)
    K2 = np.array([[458.0, 0, 367.2], [0, 457.0, 248.4], [0, 0, 1]])  # another robot's (EuRoC-like) camera
    for rx in (None, K, K2):
        _d, back = _wire(lean, rx)
        assert same_camera(back.features.camera, K)
        assert np.array_equal(back.features.points, lean.features.points, equal_nan=True)
    anon = dataclasses.replace(lean, features=dataclasses.replace(lean.features, camera=None))
    with pytest.raises(ValueError, match="camera"):
        _wire(anon, None)
    _d, back = _wire(anon, K2)
    assert back.features.camera is None
    assert not np.allclose(back.features.points, lean.features.points)  # (through K2: other rays)
    _data, back = _wire(full_query_of(0, 5, 1.0, 0.2, kp, octv, desc, pts, 386.0, payload=FULL), None)
    assert len(back.features.keypoints) == 50 and back.features.camera is None
    _data, back = _wire(full_query_of(0, 5, 1.0, 0.2, kp, octv, desc, pts, 386.0, payload=FULL, K=K2), None)
    assert same_camera(back.features.camera, K2)
    from mrslam.net.codec import WireError

    bad = full_query_fields(lean) | {"cam_fx": 0.5}
    with pytest.raises(WireError, match="camera"):
        full_query_from(decode(encode(MsgType.VERIFICATION_QUERY, 1, 0, 1, 0, **bad), 1), K)
    with pytest.raises(ValueError, match="payload"):
        Payload("tiny", 10)


def test_a_byte_budgets_room_sizes_the_lean_query_to_the_byte_between_its_floor_and_its_second_round():
    """Under a budget the lean query carries the most features whose encoding, with the largest reply, fits
    the room it is given: exactly (one more feature would not fit), never under the payload's count, never
    over its second round's; without a room (no budget) it keeps the payload's count."""
    kp, octv, desc, pts, words, idf = _frame()
    bow = bow_from_words(words, idf)
    pay = Payload("lean", 600, 10, 1100)
    sizes = WireSizes()

    def lean(room):
        return full_query_of(0, 5, 1.0, 0.2, kp, octv, desc, pts, 386.0, bow=bow, payload=pay, K=K, words=words,
                             room=room)

    reply = sizes.verification_response(VerificationReply(0, 0, True, np.eye(4), information=np.eye(6),
                                                          reason="x" * 300))
    assert sizes.full_query(lean(None)) == _size_of(600) and 30 < _size_of(701) - _size_of(700) < 60  # B a feature
    for room in (30_000.0, 34_567.0, 38_001.0, 41_000.0):
        fq = lean(room)
        n = len(fq.features.keypoints)
        assert 600 < n < 1100, room
        assert sizes.full_query(fq) + reply <= room
        data, back = _wire(fq)  # the size is the wire's
        assert len(data) == sizes.full_query(fq) and len(back.features.keypoints) == n
        assert lean_features_within(room - reply) == n and _size_of(n + 1) + reply > room
    assert len(lean(None).features.keypoints) == 600  # no budget
    assert len(lean(-5_000.0).features.keypoints) == 600  # in debt: the floor
    assert len(lean(1e9).features.keypoints) == 1100  # never past the second round's
    assert len(full_query_of(0, 5, 1.0, 0.2, kp, octv, desc, pts, 386.0, bow=bow, payload=Payload("lean", 600, 10, 0),
                             K=K, words=words, room=1e9).features.keypoints) == int(np.isfinite(pts[:, 2]).sum())
    assert full_query_of(0, 5, 1.0, 0.2, kp, octv, desc, pts, 386.0, bow=bow, payload=FULL, K=K,
                         words=words, room=1e3).features is not None


def _size_of(n: int) -> int:
    return WireSizes().full_query(FullQuery(0, 0, 0.0, 0.0, FrameFeatures(
        np.zeros((n, 2), np.float32), np.zeros(n, np.int8), np.zeros((n, 32), np.uint8),
        np.ones((n, 3), np.float32)), None, lean=True))
