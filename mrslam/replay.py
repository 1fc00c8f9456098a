"""Replay persisted keyframe maps through a scheme in one process, with the wire's exact message sizes.

The networked runtime (:mod:`mrslam.fleet`) is the system; this replay is its measuring instrument for
sweeps (the paper's protocol over many n and trials) and for ``mrslam eval``'s centralized reference.
It runs the same engine (:class:`place_recognition.schemes.SchemeEngine`) and the same services as the
robot processes, on :class:`place_recognition.schemes.LoopbackTransport` instead of zenoh, with the full
queries' features exactly as a receiving robot rebuilds them, and counts every message at the size
:mod:`mrslam.net.codec` encodes it (an e2e test checks it against networked runs of every scheme).
"""

from __future__ import annotations

import dataclasses
import hashlib
import time
from collections import OrderedDict

import numpy as np

from mrslam.assembly import RobotAssembly
from mrslam.config import Config
from mrslam.keyframes import keyframe_bow
from mrslam.net.messages import SERVER_ID, WireSizes
from mrslam.query import Payload
from mrslam.vo.keyframe import Keyframe
from place_recognition.index import InvertedIndex
from place_recognition.schemes import (
    LoopbackTransport,
    QueryResult,
    RobotServices,
    Scheme,
    scheme_of,
)
from place_recognition.verification import FrameFeatures, VerificationResult


def _digest(f: FrameFeatures) -> bytes:
    h = hashlib.blake2b(digest_size=16)
    for a in (f.keypoints, f.octaves, f.descriptors, f.points):
        h.update(np.ascontiguousarray(a).tobytes())
    h.update(repr((f.fb, f.subset, f.px_scale, f.local_map is not None)).encode())
    if f.local_map is not None:
        for a in (f.local_map.points, f.local_map.descriptors, f.local_map.octaves):
            h.update(np.ascontiguousarray(a).tobytes())
    if f.camera is not None:
        h.update(np.ascontiguousarray(f.camera, np.float64).tobytes())
    return h.digest()


class VerificationCache:
    """Verifications already made, by the exact features of both frames: a sweep (the protocol's trials and
    schemes) meets the same pair of keyframes again and again, and the verification is deterministic. A hit
    returns the first run's result, its time included (the time is the verification's, not the lookup's)."""

    def __init__(self, max_entries: int = 400_000, entries=None):
        # (a dict, or a multiprocessing manager's dict shared by processes)
        self.entries = {} if entries is None else entries
        self.max_entries, self.hits, self.misses, self.full = max_entries, 0, 0, False

    def verify(self, cand: FrameFeatures, query: FrameFeatures, run) -> tuple[VerificationResult, float]:
        k = (_digest(cand), _digest(query))
        got = self.entries.get(k)
        if got is not None:
            self.hits += 1
            return got
        self.misses += 1
        t = time.perf_counter()
        res = run(cand, query)
        got = (res, time.perf_counter() - t)
        if isinstance(self.entries, dict) or self.misses % 1000 == 1:  # (a shared dict's size: now and then)
            self.full = len(self.entries) >= self.max_entries
        if not self.full:
            self.entries[k] = got
        return got


class SweepScores:
    """Scores of queries against every keyframe of a sweep (all the protocol's parts), reused across its
    trials and schemes.

    A frame's score against a query is the sum of its own postings' terms in the query's word order
    (:meth:`InvertedIndex.scores`: every posting of a frame is in one run), so it is the same number, bit for
    bit, in any index that holds the frame's postings for the query's words: a robot's index of its own
    keyframes, a DII shard (a partial query holds only the shard's words, and the shard holds every frame's
    postings of them) or the centralized server's index (of the keyframes' whole vectors: the paper's full
    query). :class:`SweepIndex` takes its scores from here, the query's scores against the sweep's index
    gathered at its frames. Each trial repeats the n - 1 partial queries of each add-query and the full
    vectors' scorings (query_all, query_all_gv1) that every other trial drawing the same parts made.
    ``check``: every score also computed the ordinary way, and a difference is an error (the tests)."""

    def __init__(self, parts: list[list[Keyframe]], max_entries: int = 40_000, check: bool = False):
        self.index = InvertedIndex()
        self.where: dict[bytes, dict[int, int]] = {}  # part -> its keyframe index -> position in the sweep
        for kfs in parts:
            pos = self.where.setdefault(self.part_key(kfs), {})
            for k in kfs:
                if k.index not in pos:
                    b = keyframe_bow(k)
                    pos[k.index] = self.index.add(len(self.where) - 1, k.index, k.t, b.words,
                                                  b.weights.astype(np.float32))
        self.memo: OrderedDict[bytes, np.ndarray] = OrderedDict()
        self.max_entries, self.check, self.hits, self.misses = max_entries, check, 0, 0

    @staticmethod
    def part_key(kfs: list[Keyframe]) -> bytes:
        return hashlib.blake2b(repr([(k.index, k.frame, k.t) for k in kfs]).encode(), digest_size=16).digest()

    def vector(self, words: np.ndarray, weights: np.ndarray) -> np.ndarray:
        """The query's score of every keyframe of the sweep (memoised, least recently used dropped)."""
        words, weights = np.asarray(words), np.asarray(weights)
        h = hashlib.blake2b(words.astype(np.int64).tobytes(), digest_size=16)
        h.update(weights.astype(np.float32).tobytes())
        key = h.digest()
        v = self.memo.get(key)
        if v is not None:
            self.hits += 1
            self.memo.move_to_end(key)
            return v
        self.misses += 1
        v = self.memo[key] = self.index.scores(words, weights)
        if len(self.memo) > self.max_entries:
            self.memo.popitem(last=False)
        return v


class SweepIndex(InvertedIndex):
    """An index of a replay whose scores come from :class:`SweepScores` (the same numbers); ``parts``: the
    replay robot -> its keyframes' positions in the sweep (keyframe index -> position)."""

    def __init__(self, sweep: SweepScores, parts: dict[int, dict[int, int]]):
        super().__init__()
        self._sweep, self._parts = sweep, parts
        self._g = np.zeros(0, np.int64)  # each slot's position in the sweep (-1: not a sweep keyframe)

    def _positions(self) -> np.ndarray:
        n = len(self)
        if len(self._g) < n:
            new = [self._parts.get(int(r), {}).get(int(f), -1)
                   for r, f in zip(self.robots[len(self._g):n], self.frames[len(self._g):n], strict=True)]
            self._g = np.concatenate([self._g, np.asarray(new, np.int64)])
        return self._g[:n]

    def scores(self, words: np.ndarray, weights: np.ndarray) -> np.ndarray:
        g = self._positions()
        if len(g) == 0 or g.min() < 0:
            return super().scores(words, weights)
        s = self._sweep.vector(words, weights)[g]
        if self._sweep.check and not np.array_equal(s, super().scores(words, weights)):
            raise AssertionError("SweepIndex: a score differs from the index's own")
        return s


class _Replay:
    """Robots' services and engines over the loopback; ``timing`` collects each verification's time."""

    def __init__(self, maps: dict[int, list[Keyframe]], scheme: str | Scheme, parts: RobotAssembly,
                 verify_candidates: bool, cache: VerificationCache | None = None, sweep: SweepScores | None = None,
                 signed: bool = False, cameras: dict[int, tuple[np.ndarray, float]] | None = None):
        self.robots = sorted(maps)
        self.cameras = cameras  # robot -> (K, fb) of its own camera (robots with different cameras)
        # each such robot's assembly in its own camera, made once
        self._own_parts = {r: parts.replace(K=K, fb=float(fb)) for r, (K, fb) in (cameras or {}).items()}
        self.kfs = {(r, k.index): k for r in self.robots for k in maps[r]}
        self.parts, self.strategy = parts, scheme_of(scheme)
        self.results: list[QueryResult] = []
        self.timing = {"t_rgv": [], "verifications": 0}

        def check(cand, query) -> VerificationResult:
            if not verify_candidates:
                return VerificationResult(False, "not verified")
            if cache is not None:
                res, dt = cache.verify(cand, query, parts.verify)
            else:
                t = time.perf_counter()
                res = parts.verify(cand, query)
                dt = time.perf_counter() - t
            self.timing["t_rgv"].append(dt)
            self.timing["verifications"] += 1
            return res

        n = len(self.robots)
        self.services: dict[int, RobotServices] = {
            i: parts.services(i, n, (lambda f, r=r: self.own_features(r, f)), check)
            for i, r in enumerate(self.robots)}
        if self.strategy.central:
            self.services[SERVER_ID] = parts.central_services(check)
        if sweep is not None:
            self._sweep_indices(sweep, maps, self.strategy.central and parts.payload.kind == "full")
        self.transport = LoopbackTransport(self.services, WireSizes(signed))
        self.engines = {r: parts.engine(i, n, self.strategy, self.transport, self.services[i])
                        for i, r in enumerate(self.robots)}

    def _sweep_indices(self, sweep: SweepScores, maps: dict[int, list[Keyframe]], central: bool) -> None:
        """Every robot's own index and DII shard (and the server's index when it holds the keyframes' whole
        vectors, i.e. with the paper's full query) scored through the sweep."""
        parts = {i: sweep.where.get(sweep.part_key(maps[r]), {}) for i, r in enumerate(self.robots)}
        for i in range(len(self.robots)):
            self.services[i].local = SweepIndex(sweep, parts)
            self.services[i].shard.index = SweepIndex(sweep, parts)
        if central:
            self.services[SERVER_ID].index = SweepIndex(sweep, parts)

    def robot_parts(self, r: int) -> RobotAssembly:
        """Robot r's assembly: the replay's, in r's own camera when robots differ (``cameras``)."""
        return self._own_parts.get(r, self.parts)

    def own_features(self, r: int, ki: int) -> FrameFeatures:
        """Robot r's keyframe ki as its own robot verifies it (in its own camera when robots differ)."""
        p = self.robot_parts(r)
        f = p.own_features(self.kfs[(r, ki)], lambda i: self.kfs.get((r, i)))
        return dataclasses.replace(f, camera=p.K) if self.cameras else f

    def add_query(self, r: int, ki: int, dt: float) -> QueryResult:
        kf, i = self.kfs[(r, ki)], self.robots.index(r)
        bow = keyframe_bow(kf)
        return self.engines[r].add_query(ki, dt, bow, self.robot_parts(r).full_query(kf, i, dt, bow))

    def memory_per_robot(self) -> list[int]:
        return self.strategy.memory_per_robot(self.services, len(self.robots))

    @property
    def timers(self) -> dict[str, float]:
        """Seconds summed over the replay: DII lookups (t_ld_ms) and candidate selection (t_rcs_ms)."""
        return {"t_ld_ms": sum(sum(s.t_ld) for s in self.services.values()),
                "t_rcs_ms": sum(r.times.get("t_rcs", 0.0) for r in self.results)}


def record_of(robots: list[int], r: int, q: QueryResult) -> dict:
    """An add-query's record in the runtime's format (robot ids, not replay indices)."""
    d = q.to_dict()
    d["robot"] = r
    for v in d["verifications"]:
        v["cand_robot"] = robots[v["cand_robot"]]
    return d


def replay(maps: dict[int, list[Keyframe]], t0: dict[int, float], scheme: str | Scheme, cfg: Config, K: np.ndarray,
           fb: float, verify_candidates: bool = True, top_k: int | None = None, payload: Payload | None = None,
           cache: VerificationCache | None = None, sweep: SweepScores | None = None, budget: int | None = None,
           signed: bool = False, cameras: dict[int, tuple[np.ndarray, float]] | None = None):
    """Add-query every keyframe in dataset-time order (time since its robot's start, ties by robot).

    ``maps``: robot -> its keyframes; ``payload``: the full query's (default: the configuration's);
    ``budget``: a lean payload's byte budget per add-query (default: the configuration's; 0: none);
    ``cache``: verifications to reuse (one parameter set per cache); ``sweep``: scores to reuse
    (:class:`SweepScores`, over keyframes that include these); ``signed``: count each message's signature, as a
    signed fleet's wire does (``mrslam run``'s); ``cameras``: robot -> (K, fb) of robots whose camera is not
    ``K``, ``fb`` (a recording per robot). Returns (the replay: its services, memory
    and timers; add-query records in the runtime's format; verification timings).
    """
    parts = RobotAssembly.of(cfg, K, fb, payload=payload, byte_budget=budget, top_k=top_k)
    rp = _Replay(maps, scheme, parts, verify_candidates, cache, sweep, signed, cameras)
    records = []
    for dt, robot, ki in sorted((k.t - t0[r], r, k.index) for r in rp.robots for k in maps[r]):
        q = rp.add_query(robot, ki, dt)
        rp.results.append(q)
        records.append(record_of(rp.robots, robot, q))
    return rp, records, rp.timing
