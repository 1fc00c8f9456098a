"""One add-query over an index of 5000 keyframes x 2000 words, for the whole fleet.

For each n, the same 5000 keyframes are inserted into n DII shards (w mod n);
the figure is the sum over the n robots of the time to compute their partial
scores and minimal (top-1) responses for one query: the fleet's whole
scoring work, to compare with the centralized index (n = 1) in the same run.
Target (issue 5): under 5 ms at every n from 2 to 20.
"""

from __future__ import annotations

import time

import numpy as np
from _common import save

from place_recognition.bow import BowVector
from place_recognition.dii import Shard, split_query
from place_recognition.index import Exclusion

N_FRAMES, N_WORDS_PER_FRAME, VOCAB = 5000, 2000, 10**6


def frames(rng):
    for _ in range(N_FRAMES):
        w = np.unique(rng.integers(0, VOCAB, N_WORDS_PER_FRAME))
        x = rng.uniform(0.1, 1.0, len(w))
        yield BowVector(w, x / x.sum())


def run(n: int, queries: list[BowVector], seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    shards = [Shard(r, n) for r in range(n)]
    t0 = time.perf_counter()
    for i, f in enumerate(frames(rng)):
        for pq in split_query(f, i % max(n, 2), i, 0.1 * i, n):
            pq.insert = True
            shards[pq.target].index.add(pq.robot, pq.frame, pq.t, pq.words, pq.weights)
    build = time.perf_counter() - t0
    per_query = []
    for q in queries:
        pqs = split_query(q, 0, 10**7, 0.0, n)
        total = 0.0
        for pq in pqs:
            pq.insert = False
            t = time.perf_counter()
            shards[pq.target].respond(pq, 1, Exclusion(robot=0, same_robot=True))
            total += time.perf_counter() - t
        per_query.append(total)
    mem = [s.memory_bytes() for s in shards]
    return {"n": n, "fleet_scoring_ms": float(np.median(per_query) * 1e3), "build_s": build,
            "memory_per_robot_MB": float(np.mean(mem) / 1e6), "postings": int(sum(s.index.n_postings for s in shards))}


def main() -> None:
    rng = np.random.default_rng(123)
    queries = []
    for _ in range(30):
        w = np.unique(rng.integers(0, VOCAB, N_WORDS_PER_FRAME))
        queries.append(BowVector(w, np.full(len(w), 1.0 / len(w))))
    rows = []
    for n in (1, 2, 5, 10, 20):
        r = run(n, queries)
        rows.append(r)
        label = "centralized" if n == 1 else f"dii n={n}"
        print(f"{label:>12}: fleet scoring {r['fleet_scoring_ms']:.2f} ms per add-query "
              f"(ratio to centralized {r['fleet_scoring_ms'] / rows[0]['fleet_scoring_ms']:.2f}), "
              f"memory per robot {r['memory_per_robot_MB']:.1f} MB, build {r['build_s']:.1f} s")
    save("index", {"frames": N_FRAMES, "words_per_frame": N_WORDS_PER_FRAME, "vocabulary": VOCAB, "rows": rows})


if __name__ == "__main__":
    main()
