"""Incremental alignment with iSAM2 for online use (a closure arrives, the alignment updates).

Tracks the component of the first chain added (the world frame; in a fleet,
the lowest-id robot's). Another chain joins it once ``min_support`` mutually
consistent closures (the PCM test of :class:`backend.graph.PoseGraph`) link
it to a chain already placed: its keyframes are then initialised from the
first of them and enter iSAM2 together with its odometry and those closures,
so iSAM2 never relinearises a chain from its own, unrelated frame. Later
closures between placed chains must be consistent with the majority of the
accepted closures between the same chains; closures are Huber-robust. Batch
optimisation (:meth:`PoseGraph.optimize`) remains the reference for final
results.
"""

from __future__ import annotations

from collections import defaultdict

import gtsam
import numpy as np

from backend.errors import BackendError
from backend.graph import Closure, PoseGraph, _inv, max_clique
from backend.keys import key


class IncrementalPoseGraph:
    def __init__(self, min_support: int = 2, relinearize_skip: int = 10, **graph_kw):
        self.g = PoseGraph(min_support=min_support, **graph_kw)
        if self.g.sim:
            raise BackendError("incremental alignment supports stereo (se3) graphs only")
        p = gtsam.ISAM2Params()
        p.relinearizeSkip = relinearize_skip
        self.isam = gtsam.ISAM2(p)
        self.W: dict[tuple[int, int], np.ndarray] = {}  # placed chains -> T_world_odom (initial)
        self.inserted: dict[tuple[int, int], int] = {}  # (robot, frame) -> already in iSAM2
        self.pending: dict[tuple, list[Closure]] = defaultdict(list)  # chain pair -> closures waiting
        self.accepted: dict[tuple, list[Closure]] = defaultdict(list)
        self.rejected: dict[int, str] = {}
        self.root: tuple[int, int] | None = None
        self._estimate: gtsam.Values | None = None

    # ----------------------------------------------------------------- input
    def add_chain(self, robot: int, frames: np.ndarray, poses: np.ndarray, segments: np.ndarray | None = None):
        """Add a robot's keyframes in bulk (the same as add_keyframe for each, in order)."""
        self.g.add_chain(robot, frames, poses, segments)
        ch = self.g.chains[robot]
        for s in np.unique(ch["segments"]):
            chain = (robot, int(s))
            if self.root is None:
                self.root = chain
                self._place(chain, np.eye(4), [])

    def add_keyframe(self, robot: int, frame: int, T_odom_cam: np.ndarray, segment: int = 0) -> None:
        """Append one keyframe to a robot's chain (online)."""
        if robot not in self.g.chains:
            self.add_chain(robot, np.array([frame]), np.asarray(T_odom_cam)[None], np.array([segment]))
            return
        ch = self.g.chains[robot]
        if frame in ch["index"]:
            raise BackendError(f"robot {robot}: keyframe {frame} already added")
        prev_T, prev_s = ch["poses"][-1], int(ch["segments"][-1])
        T = np.asarray(T_odom_cam, dtype=np.float64)
        ch["frames"] = np.append(ch["frames"], frame)
        ch["poses"] = np.concatenate([ch["poses"], T[None]])
        ch["segments"] = np.append(ch["segments"], segment)
        step = float(np.linalg.norm(T[:3, 3] - prev_T[:3, 3])) if segment == prev_s else 0.0
        ch["path"] = np.append(ch["path"], ch["path"][-1] + step)
        ch["index"][int(frame)] = len(ch["frames"]) - 1
        chain = (robot, segment)
        if chain in self.W:
            graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
            values.insert(key(robot, frame), self.g._value(self.W[chain] @ T))
            if segment == prev_s:
                graph.add(self.g._between(key(robot, int(ch["frames"][-2])), key(robot, frame),
                                          _inv(prev_T) @ T, self.g._noise(None, self.g.odom_sigmas)))
            self.inserted[(robot, frame)] = 1
            self._update(graph, values)
        elif self.root is None:
            self.root = chain
            self._place(chain, np.eye(4), [])

    def add_closure(self, c: Closure) -> str:
        """Add a closure; returns 'accepted', 'pending' (waiting for support) or 'rejected: ...'."""
        c = self.g.add_closure(c)
        a, b = self.g.chain_of(c.robot_a, c.kf_a), self.g.chain_of(c.robot_b, c.kf_b)
        pair = tuple(sorted((a, b)))
        if a == b:
            if a in self.W:
                self._insert_closures([c])
                return "accepted"
            self.pending[pair].append(c)
            return "pending"
        if a in self.W and b in self.W and self.accepted[pair]:
            acc = self.accepted[pair]
            if 2 * int(self.g._consistent_with_first([c, *acc]).sum()) < len(acc):
                self.rejected[c.id] = "pcm: inconsistent"
                return "rejected: pcm: inconsistent"
            acc.append(c)
            self._insert_closures([c])
            return "accepted"
        if a in self.W and b in self.W:  # two placed chains, nothing accepted between them yet: as batch PCM,
            self.pending[pair].append(c)  # their first closures need min_support consistent ones
            support = self._supported(pair)
            if support is None:
                return "pending"
            self.accepted[pair].extend(support)
            self._insert_closures(support)
            return "accepted" if c in support else f"rejected: {self.rejected.get(c.id, 'pcm')}"
        if a not in self.W and b not in self.W:
            self.pending[pair].append(c)
            return "pending"
        self.pending[pair].append(c)
        support = self._supported(pair)
        if support is None:
            return "pending"
        keep = {x.id for x in support}
        placed, new = (a, b) if a in self.W else (b, a)
        first = support[0]
        if self.g.chain_of(first.robot_a, first.kf_a) == placed:
            Xa = self.W[placed] @ self.g._odom(first.robot_a, first.kf_a)
            W_new = Xa @ first.T_ab @ _inv(self.g._odom(first.robot_b, first.kf_b))
        else:
            Xb = self.W[placed] @ self.g._odom(first.robot_b, first.kf_b)
            W_new = Xb @ _inv(first.T_ab) @ _inv(self.g._odom(first.robot_a, first.kf_a))
        self.accepted[pair].extend(support)
        self._place(new, W_new, support)
        return "accepted" if c.id in keep else f"rejected: {self.rejected.get(c.id, 'pcm')}"

    # ----------------------------------------------------------------- internals
    def _supported(self, pair) -> list[Closure] | None:
        """The largest mutually consistent set of a chain pair's pending closures once it has ``min_support``
        of them (they leave pending, the others are rejected), else None."""
        cl = self.pending[pair]
        ok = self.g._consistency_matrix(cl)
        adj = {x.id: {cl[j].id for j in np.flatnonzero(ok[i])} for i, x in enumerate(cl)}
        keep = max_clique(adj)
        if len(keep) < self.g.min_support:
            return None
        for x in cl:
            if x.id not in keep:
                self.rejected[x.id] = "pcm: inconsistent"
        del self.pending[pair]
        return [x for x in cl if x.id in keep]

    def _place(self, chain: tuple[int, int], W: np.ndarray, closures: list[Closure]) -> None:
        r, s = chain
        self.W[chain] = W
        ch = self.g.chains[r]
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        idx = np.flatnonzero(ch["segments"] == s)
        for n, i in enumerate(idx):
            f = int(ch["frames"][i])
            values.insert(key(r, f), self.g._value(W @ ch["poses"][i]))
            self.inserted[(r, f)] = 1
            if n == 0 and chain == self.root:
                graph.add(self.g._prior(key(r, f), W @ ch["poses"][i]))
            if n:
                fp = int(ch["frames"][idx[n - 1]])
                graph.add(self.g._between(key(r, fp), key(r, f), _inv(ch["poses"][idx[n - 1]]) @ ch["poses"][i],
                                          self.g._noise(None, self.g.odom_sigmas)))
        for c in closures:
            graph.add(self._closure_factor(c))
        # intra-chain closures that were waiting for this chain
        for pair in [p for p in self.pending if p[0] == p[1] == chain]:
            for c in self.pending.pop(pair):
                graph.add(self._closure_factor(c))
        self._update(graph, values)
        # other chains waiting on this one may now be placeable
        for pair in [p for p in list(self.pending) if chain in p and p[0] != p[1]]:
            other = pair[0] if pair[1] == chain else pair[1]
            if other not in self.W and self.pending.get(pair):
                waiting = self.pending.pop(pair)
                for c in waiting:
                    self.g.closures.remove(c)
                    self.add_closure(c)

    def _closure_factor(self, c: Closure):
        noise = self.g._noise(c.information, self.g.closure_sigmas)
        noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(1.345), noise)
        return self.g._between(key(c.robot_a, c.kf_a), key(c.robot_b, c.kf_b), c.T_ab, noise)

    def _insert_closures(self, closures: list[Closure]) -> None:
        graph = gtsam.NonlinearFactorGraph()
        for c in closures:
            graph.add(self._closure_factor(c))
        self._update(graph, gtsam.Values())

    def _update(self, graph, values) -> None:
        self.isam.update(graph, values)
        self._estimate = None

    # ----------------------------------------------------------------- output
    def estimate(self) -> gtsam.Values:
        if self._estimate is None:
            self._estimate = self.isam.calculateEstimate()
        return self._estimate

    def T_world_odom(self) -> dict[tuple[int, int], np.ndarray]:
        """Current alignment of every placed chain (from its first keyframe)."""
        est = self.estimate()
        out = {}
        for (r, s) in self.W:
            ch = self.g.chains[r]
            i = int(np.flatnonzero(ch["segments"] == s)[0])
            out[(r, s)] = est.atPose3(key(r, int(ch["frames"][i]))).matrix() @ _inv(ch["poses"][i])
        return out

    def poses(self, robot: int) -> tuple[np.ndarray, np.ndarray]:
        est = self.estimate()
        ch = self.g.chains[robot]
        fr = [int(f) for f in ch["frames"] if (robot, int(f)) in self.inserted]
        return np.asarray(fr), np.asarray([est.atPose3(key(robot, f)).matrix() for f in fr])
