"""The sweep's verification cache: a hit is the first result (and its time), keyed by both frames' exact
features; a shared dict serves several processes."""

import numpy as np

from mrslam.replay import VerificationCache
from place_recognition.verification import FrameFeatures, VerificationResult


def _f(seed, subset=False):
    rng = np.random.default_rng(seed)
    return FrameFeatures(rng.uniform(0, 100, (20, 2)).astype(np.float32), np.zeros(20, np.int8),
                         rng.integers(0, 256, (20, 32)).astype(np.uint8), rng.uniform(1, 9, (20, 3)), subset=subset)


def test_hits_return_the_first_result_and_only_the_same_features_hit():
    calls = []

    def run(a, b):
        calls.append(1)
        return VerificationResult(len(calls) % 2 == 1, f"call {len(calls)}")

    c = VerificationCache()
    a, b = _f(0), _f(1)
    r1, t1 = c.verify(a, b, run)
    r2, t2 = c.verify(_f(0), _f(1), run)  # equal arrays, new objects: a hit
    assert r2 is r1 and t2 == t1 and len(calls) == 1 and (c.hits, c.misses) == (1, 1)
    c.verify(b, a, run)  # the other direction is another verification
    c.verify(a, _f(1, subset=True), run)  # so is a subset (it is matched the other way)
    b2 = _f(1)
    b2.descriptors[3, 0] ^= 1  # one bit of one descriptor
    c.verify(a, b2, run)
    assert len(calls) == 4 and c.misses == 4


def test_a_shared_dict_serves_another_cache_and_the_size_is_bounded():
    shared = {}
    a, b = _f(0), _f(1)
    VerificationCache(entries=shared).verify(a, b, lambda x, y: VerificationResult(True, "first"))
    other = VerificationCache(entries=shared)
    r, _t = other.verify(a, b, lambda x, y: VerificationResult(False, "second"))
    assert r.reason == "first" and other.hits == 1
    small = VerificationCache(max_entries=1)
    for s in range(5):
        small.verify(_f(10 + s), b, lambda x, y: VerificationResult(False))
    assert len(small.entries) == 1
