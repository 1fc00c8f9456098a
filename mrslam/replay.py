"""Replay persisted keyframe maps through a scheme in one process, with the wire's exact message sizes.

The networked runtime (:mod:`mrslam.fleet`) is the system; this replay is its measuring instrument for
sweeps (the paper's protocol over many n and trials) and for ``mrslam eval``'s centralized reference.
It runs the same engine (:class:`place_recognition.schemes.SchemeEngine`) and the same services as the
robot processes, on :class:`place_recognition.schemes.LoopbackTransport` instead of zenoh, with the full
queries' features exactly as a receiving robot rebuilds them, and counts every message at the size
:mod:`mrslam.net.codec` encodes it (an e2e test checks it against networked runs of every scheme).
"""

from __future__ import annotations

import hashlib
import time

import numpy as np

from mrslam.config import Config
from mrslam.keyframes import (
    features_of,
    keyframe_bow,
    payload_of,
    selection_params,
    stereo_fb,
    verification_params,
    verify_pair,
)
from mrslam.net.messages import SERVER_ID, Payload, WireSizes, full_query_of
from mrslam.vo.keyframe import Keyframe
from place_recognition.schemes import (
    CentralServices,
    LoopbackTransport,
    QueryResult,
    RobotServices,
    SchemeEngine,
)
from place_recognition.index import InvertedIndex
from place_recognition.verification import FrameFeatures, VerificationResult


def _digest(f: FrameFeatures) -> bytes:
    h = hashlib.blake2b(digest_size=16)
    for a in (f.keypoints, f.octaves, f.descriptors, f.points):
        h.update(np.ascontiguousarray(a).tobytes())
    h.update(repr((f.fb, f.subset)).encode())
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


class OwnScores:
    """Scores against each robot's index of its own keyframes, reused across a sweep's trials.

    That index holds one robot's keyframes in their order whatever fleet it is replayed in, and a frame's score
    is the sum of its own postings' terms in the query's word order (:meth:`InvertedIndex.scores`; every
    posting of a frame is in one run), so its scores against a query are the first ``len(index)`` entries of
    the query's scores against the index of all the robot's keyframes, bit for bit. query_all sends every
    full query to every robot's own index, query_all_gv1 every whole vector: n - 1 scorings per add-query
    that every trial drawing the robot's part repeats."""

    def __init__(self, max_entries: int = 1_000_000):
        self.parts: dict[bytes, InvertedIndex] = {}
        self.memo: dict[tuple[bytes, bytes], np.ndarray] = {}
        self.max_entries, self.hits, self.misses = max_entries, 0, 0

    def index(self, kfs: list[Keyframe]) -> OwnIndex:
        h = hashlib.blake2b(repr([(k.index, k.frame, k.t) for k in kfs]).encode(), digest_size=16).digest()
        if h not in self.parts:
            whole = InvertedIndex()
            for k in kfs:
                b = keyframe_bow(k)
                whole.add(0, k.index, k.t, b.words, b.weights.astype(np.float32))
            self.parts[h] = whole
        return OwnIndex(self, h)


class OwnIndex(InvertedIndex):
    """A robot's index of its own keyframes whose scores come from :class:`OwnScores` (the same numbers)."""

    def __init__(self, scores: OwnScores, part: bytes):
        super().__init__()
        self._memo, self._part = scores, part

    def scores(self, words: np.ndarray, weights: np.ndarray) -> np.ndarray:
        whole, n = self._memo.parts[self._part], len(self)
        if n == 0 or n > len(whole) or not np.array_equal(self.frames[:n], whole.frames[:n]):
            return super().scores(words, weights)  # (not the robot's keyframes in order: computed here)
        words, weights = np.asarray(words), np.asarray(weights)
        h = hashlib.blake2b(words.astype(np.int64).tobytes(), digest_size=16)
        h.update(weights.astype(np.float32).tobytes())
        key = (self._part, h.digest())
        s = self._memo.memo.get(key)
        if s is None:
            self._memo.misses += 1
            s = whole.scores(words, weights)
            if len(self._memo.memo) < self._memo.max_entries:
                self._memo.memo[key] = s
        else:
            self._memo.hits += 1
        return s[:n].copy()


class _Replay:
    """Robots' services and engines over the loopback; ``timing`` collects each verification's time."""

    def __init__(self, maps: dict[int, list[Keyframe]], scheme: str, cfg: Config, K: np.ndarray, fb: float,
                 verify_candidates: bool, top_k: int | None, payload: Payload,
                 cache: VerificationCache | None = None, own_scores: OwnScores | None = None):
        self.robots = sorted(maps)
        self.kfs = {(r, k.index): k for r in self.robots for k in maps[r]}
        self.fb, self.payload, self.K = fb, payload, K
        self.results: list[QueryResult] = []
        self.timing = {"t_rgv": [], "verifications": 0}
        params = verification_params(cfg)
        top_k = top_k or cfg.place_recognition.top_k

        def check(cand, query) -> VerificationResult:
            if not verify_candidates:
                return VerificationResult(False, "not verified")
            if cache is not None:
                res, dt = cache.verify(cand, query, lambda a, b: verify_pair(a, b, K, params))
            else:
                t = time.perf_counter()
                res = verify_pair(cand, query, K, params)
                dt = time.perf_counter() - t
            self.timing["t_rgv"].append(dt)
            self.timing["verifications"] += 1
            return res

        n, sel = len(self.robots), selection_params(cfg)
        self.services: dict[int, RobotServices] = {
            i: RobotServices(i, n, (lambda f, r=r: features_of(self.kfs[(r, f)], fb)), check, top_k=top_k,
                             selection=sel) for i, r in enumerate(self.robots)}
        if own_scores is not None:
            for i, r in enumerate(self.robots):
                self.services[i].local = own_scores.index(maps[r])
        if scheme == "centralized":
            self.services[SERVER_ID] = CentralServices(check, selection=sel)
        self.transport = LoopbackTransport(self.services, WireSizes())
        self.engines = {r: SchemeEngine(i, n, scheme, self.transport, self.services[i], top_k=top_k,
                                        second_round_min_inliers=payload.second_round)
                        for i, r in enumerate(self.robots)}

    def add_query(self, r: int, ki: int, dt: float) -> QueryResult:
        kf, i = self.kfs[(r, ki)], self.robots.index(r)
        bow = keyframe_bow(kf)
        return self.engines[r].add_query(ki, dt, bow, lambda ref: full_query_of(
            i, ki, dt, ref, kf.keypoints, kf.octaves, kf.descriptors, kf.points_cam, stereo_fb(kf, self.fb), bow,
            self.payload, self.K, kf.extra.get("words")))

    def memory_per_robot(self) -> list[int]:
        if SERVER_ID in self.services:
            return [self.services[SERVER_ID].memory_bytes()]
        if self.engines[self.robots[0]].scheme == "dii":
            return [self.services[i].shard.memory_bytes() for i in range(len(self.robots))]
        return [self.services[i].local.memory_bytes() for i in range(len(self.robots))]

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


def replay(maps: dict[int, list[Keyframe]], t0: dict[int, float], scheme: str, cfg: Config, K: np.ndarray,
           fb: float, verify_candidates: bool = True, top_k: int | None = None, payload: Payload | None = None,
           cache: VerificationCache | None = None, own_scores: OwnScores | None = None):
    """Add-query every keyframe in dataset-time order (time since its robot's start, ties by robot).

    ``maps``: robot -> its keyframes; ``payload``: the full query's (default: the configuration's);
    ``cache``: verifications to reuse (one parameter set per cache); ``own_scores``: scores against the robots'
    own indices to reuse (:class:`OwnScores`). Returns (the replay: its services, memory
    and timers; add-query records in the runtime's format; verification timings).
    """
    rp = _Replay(maps, scheme, cfg, K, fb, verify_candidates, top_k, payload or payload_of(cfg), cache, own_scores)
    records = []
    for dt, robot, ki in sorted((k.t - t0[r], r, k.index) for r in rp.robots for k in maps[r]):
        q = rp.add_query(robot, ki, dt)
        rp.results.append(q)
        records.append(record_of(rp.robots, robot, q))
    return rp, records, rp.timing
