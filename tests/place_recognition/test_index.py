import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from place_recognition.bow import BowVector, bow_from_words, l1_score, sum_score
from place_recognition.candidates import select_candidates
from place_recognition.dii import PartialQuery, PartialResponse, Shard, aggregate, owner_hash, owner_mod, split_query
from place_recognition.errors import PlaceRecognitionError
from place_recognition.index import Exclusion, InvertedIndex


def random_bow(rng, n_words=200, m=30):
    words = rng.integers(0, n_words, m)
    idf = np.linspace(0.5, 3.0, n_words)
    return bow_from_words(words, idf)


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 60), st.integers(1, 60))
def test_l1_score_equals_sum_form(seed, m1, m2):
    rng = np.random.default_rng(seed)
    a, b = random_bow(rng, m=m1), random_bow(rng, m=m2)
    assert l1_score(a, b) == pytest.approx(sum_score(a, b), abs=1e-12)
    assert 0 <= sum_score(a, b) <= 1 + 1e-12
    assert sum_score(a, a) == pytest.approx(1.0)


def test_bow_is_l1_normalised_tfidf():
    idf = np.array([0.0, 1.0, 2.0, 1.0])
    v = bow_from_words(np.array([1, 1, 2, 0, 3]), idf)
    # tf: w1 2/5, w2 1/5, w3 1/5 ; tf*idf: .4 .4 .2 -> normalised .4 .4 .2 (w0 has idf 0)
    assert v.words.tolist() == [1, 2, 3]
    assert np.allclose(v.weights, [0.4, 0.4, 0.2])


def _brute(frames, q):
    return np.array([sum_score(f, q) for f in frames])


def test_index_scores_match_brute_force_across_merges():
    rng = np.random.default_rng(1)
    frames = [random_bow(rng, 500, 40) for _ in range(300)]
    ix = InvertedIndex()
    for i, f in enumerate(frames):
        ix.add(i % 3, i, 0.1 * i, f.words, f.weights)
    q = random_bow(rng, 500, 40)
    f32 = [BowVector(f.words, f.weights.astype(np.float32).astype(np.float64)) for f in frames]
    q32 = BowVector(q.words, q.weights.astype(np.float32).astype(np.float64))
    assert np.allclose(ix.scores(q.words, q.weights), _brute(f32, q32), atol=1e-12)
    assert len(ix._runs) < 12  # merged into a logarithmic number of runs


def test_index_topk_and_exclusions():
    ix = InvertedIndex()
    for i in range(10):
        ix.add(i % 2, i, float(i), np.array([i, 100]), np.array([0.5, 0.5]))
    q = (np.array([3, 100]), np.array([0.5, 0.5]))
    assert ix.query(*q, top_k=1)[0][:2] == (1, 3)
    assert [x[1] for x in ix.query(*q, top_k=3)] == [3, 0, 1]
    assert all(r != 1 for r, _, _ in ix.query(*q, top_k=10, exclusion=Exclusion(robot=1, same_robot=True)))
    near = ix.query(*q, top_k=10, exclusion=Exclusion(robot=1, t=3.0, radius_s=2.5))
    assert {f for _, f, _ in near}.isdisjoint({1, 3, 5})
    with pytest.raises(PlaceRecognitionError, match="already added"):
        ix.add(0, 0, 0.0, np.array([1]), np.array([1.0]))


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 20), st.sampled_from([owner_mod, owner_hash]))
def test_full_partial_responses_sum_to_centralized(seed, n, owner):
    rng = np.random.default_rng(seed)
    frames = [random_bow(rng, 300, int(rng.integers(1, 50))) for _ in range(int(rng.integers(1, 40)))]
    shards = [Shard(r, n, owner) for r in range(n)]
    central = InvertedIndex()
    for i, f in enumerate(frames):
        robot = int(rng.integers(0, n))
        for pq in split_query(f, robot, i, float(i), n, owner):
            shards[pq.target].respond(pq, top_k=0)
        central.add(robot, i, float(i), f.words, f.weights)
    q = random_bow(rng, 300, 40)
    total: dict = {}
    for pq in split_query(q, 0, 10**6, 0.0, n, owner):
        pq.insert = False
        r = shards[pq.target].full_response(pq)
        for key, s in zip(zip(r.robots.tolist(), r.frames.tolist()), r.scores.tolist()):
            total[key] = total.get(key, 0.0) + s
    c = central.scores(q.words, q.weights)
    for slot in range(len(central)):
        assert total.get(central.key(slot), 0.0) == pytest.approx(c[slot], abs=1e-9)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(2, 20))
def test_top1_picks_centralized_best_when_one_word_carries_the_score(seed, n):
    rng = np.random.default_rng(seed)
    nf = int(rng.integers(2, 30))
    # the query holds words 0..nf-1; frame i shares only word i with it (plus private words)
    q = BowVector(np.arange(nf), np.full(nf, 1.0 / nf))
    shards = [Shard(r, n) for r in range(n)]
    central = InvertedIndex()
    for i in range(nf):
        priv = 1000 + 10 * i + np.arange(3)
        w = np.concatenate([[i], priv])
        x = rng.uniform(0.01, 1, 4)
        f = BowVector(w, x / x.sum())
        for pq in split_query(f, 1, i, float(i), n):
            shards[pq.target].respond(pq, top_k=0)
        central.add(1, i, float(i), f.words, f.weights)
    resps = [shards[pq.target].respond(pq, top_k=1) for pq in split_query(q, 0, 999, 0.0, n)]
    best = aggregate(resps)[0]
    cbest = central.query(q.words, q.weights, top_k=1)[0]
    assert best[:2] == cbest[:2]
    assert best[2] == pytest.approx(cbest[2], abs=1e-9)


def test_wire_objects_roundtrip_with_exact_sizes():
    pq = PartialQuery(3, 77, 12.5, 1, np.array([2, 9, 40]), np.array([0.1, 0.2, 0.7]), True, 0.25)
    b = pq.to_bytes()
    # header: magic 2 + version 1 + flags 1 + robot 2 + target 2 + frame 4 + t 8 + ref 4 + count 4 = 28 B,
    # then 4 B word id + 4 B weight per word
    assert len(b) == pq.nbytes == 28 + 3 * 8
    back = PartialQuery.from_bytes(b)
    assert back.words.tolist() == [2, 9, 40] and back.insert and back.ref_score == 0.25 and back.frame == 77
    pr = PartialResponse(1, 3, 77, np.array([0]), np.array([5]), np.array([0.125]))
    assert len(pr.to_bytes()) == pr.nbytes
    assert PartialResponse.from_bytes(pr.to_bytes()).scores.tolist() == [0.125]
    for bad in (b[:10], b[:-1], b"XX" + b[2:], b + b"\0"):
        with pytest.raises(PlaceRecognitionError):
            PartialQuery.from_bytes(bad)
    with pytest.raises(PlaceRecognitionError):
        PartialResponse.from_bytes(pr.to_bytes()[:-3])


def test_shard_rejects_foreign_words():
    s = Shard(0, 2)
    with pytest.raises(PlaceRecognitionError, match="owned by other robots"):
        s.respond(PartialQuery(1, 0, 0.0, 0, np.array([1]), np.array([1.0])))


def test_candidate_selection_islands_and_threshold():
    ix = InvertedIndex()
    # frames 10-12 (t 1.0-1.2) strongly similar, frame 30 a single similar frame, others weak
    for i in range(40):
        s = {10: 0.5, 11: 0.6, 12: 0.5, 30: 0.65}.get(i, 0.05)
        ix.add(2, i, 0.1 * i, np.array([0, 1000 + i]), np.array([s, 1 - s]))
    q = BowVector(np.array([0, 5000]), np.array([1.0, 0.0]) * 0.999 + np.array([0, 0.001]))
    cands = select_candidates(ix, q, ref_score=0.5, alpha=0.3, island_gap_s=0.15, max_candidates=3, rank="sum")
    assert cands[0].frame == 11 and cands[0].island == (10, 12)
    assert cands[0].island_score == pytest.approx(0.5 + 0.6 + 0.5, rel=1e-3)
    assert cands[1].frame == 30
    assert len(cands) == 2  # the 0.05 frames fall below alpha * ref_score
    best = select_candidates(ix, q, ref_score=0.5, alpha=0.3, island_gap_s=0.15, max_candidates=3, rank="max")
    assert [c.frame for c in best] == [30, 11]
    assert len(select_candidates(ix, q, ref_score=0.5, alpha=0.3, island_gap_s=10.0)) == 1  # one island


def test_an_ordered_exclusion_keeps_only_frames_before_the_query_in_the_fleets_order():
    """(time, robot) before the query's: an earlier time, or the same time and a lower robot id."""
    from place_recognition.index import Exclusion, InvertedIndex

    idx = InvertedIndex()
    for r, f, t in ((0, 0, 1.0), (1, 0, 1.0), (2, 0, 1.0), (1, 1, 0.5), (1, 2, 1.5)):
        idx.add(r, f, t, np.array([3, 7]), np.array([0.5, 0.5], np.float32))
    got = {(r, f) for r, f, _s in idx.query(np.array([3, 7]), np.array([0.5, 0.5]), 10,
                                            Exclusion(robot=1, t=1.0, ordered=True))}
    assert got == {(0, 0), (1, 1)}
    assert len(idx.query(np.array([3, 7]), np.array([0.5, 0.5]), 10, Exclusion(robot=9))) == 5
