"""Multi-robot pose graph on GTSAM.

One variable per keyframe (key: gtsam.Symbol, one character per robot). Each
robot's keyframes form odometry chains (one per VO segment; a tracking loss
starts a new chain with its own, unknown, frame). Closures (inter- and
intra-robot) are between-factors: Pose3 for stereo, Similarity3 for monocular
(scale drift). Before optimising:

1. inter-chain closures pass a pairwise-consistency check (PCM: each pair of
   closures between the same two chains must close a cycle with the chains'
   odometry; the largest mutually consistent set is kept, and needs at least
   ``min_support`` members; with ``same_place_kf`` > 0 and a monocular chain in the pair, members that are
   pairwise independent evidence: :mod:`backend.pcm`);
2. chains are initialised from a spanning tree over the kept closures: a
   chain's frame T_world_odom comes from its first trusted closure to a chain
   already placed (so graphs whose chains all start at the origin converge);
3. each connected component gets one gauge prior; chains never linked to the
   world (the component with the most keyframes) stay in their own frame and
   are reported as separate components. A robot's VO segments are chains of
   their own: "aligned" is per chain (a robot may have aligned segments and
   others that are not).

Optimisation is GNC (Levenberg-Marquardt inner solver, TLS loss, odometry and
priors as known inliers) by default, or a Huber/Cauchy kernel on closures, or
plain least squares. Rejected closures are reported with the reason.

Conventions: T_a_b maps points from frame b to frame a; a closure's ``T_ab``
maps points of keyframe b's camera into keyframe a's camera, so
``X_b = X_a @ T_ab``. Information matrices follow GTSAM's tangent order
(rotation first, then translation; Sim(3): then log-scale).
"""

from __future__ import annotations

import math
import time
from collections import defaultdict

import gtsam
import numpy as np

from backend.errors import BackendError
from backend.keys import key
from backend.pcm import independent, near_matrix
from backend.records import (  # (re-exported: the graph's records)
    Closure,
    ClosureReport,
    GraphResult,
    _check_info,
    _check_pose,
    _inv,
    _rot_angle,
    max_clique,
)

# chi2.ppf(0.99, dof) for 6 (a pose: PCM's test, the SE(3) factors) and 7 dof (Sim(3) factors): constants, not
# scipy.stats (a second's import in every robot process); tests/backend check them against scipy
CHI2_99 = {6: 16.811893829770927, 7: 18.475306906582357}


class PoseGraph:
    """Batch multi-robot pose graph. Add chains and closures, then :meth:`optimize`."""

    def __init__(self, mode: str = "se3", odom_sigma_t: float = 0.05, odom_sigma_r_deg: float = 0.5,
                 closure_sigma_t: float = 0.1, closure_sigma_r_deg: float = 1.0, min_support: int = 2,
                 drift_t: float = 0.05, drift_r_deg_per_m: float = 0.05, odom_sigma_s: float = 0.01,
                 same_place_kf: int = 0):
        if mode not in ("se3", "sim3"):
            raise BackendError(f"pose graph mode must be 'se3' or 'sim3', got {mode!r}")
        self.mode = mode
        self.sim = mode == "sim3"
        self.dim = 7 if self.sim else 6
        self.odom_sigmas = (odom_sigma_t, math.radians(odom_sigma_r_deg), odom_sigma_s)
        self.closure_sigmas = (closure_sigma_t, math.radians(closure_sigma_r_deg), 0.05)
        self.min_support = min_support
        self.same_place_kf = int(same_place_kf)  # PCM: closures this near on both chains are one piece of evidence
        self.drift_t, self.drift_r = drift_t, math.radians(drift_r_deg_per_m)
        self.chains: dict[int, dict] = {}  # robot -> {frames, poses, segments, index, path}
        self.closures: list[Closure] = []
        self._odom_info: dict[int, np.ndarray] = {}

    # ------------------------------------------------------------------ input
    def add_chain(self, robot: int, frames: np.ndarray, poses: np.ndarray, segments: np.ndarray | None = None,
                  information: np.ndarray | None = None, metric: bool = False) -> None:
        """A robot's keyframes (ids, T_odom_cam) in time order; ``segments`` splits it into chains.

        ``information`` (N-1, d, d), optional: per odometry edge (edges across a
        segment boundary are ignored). ``metric`` (Sim(3) graphs): the chain's scale is known (a stereo
        robot's metres), so each of its segments gets a scale prior of 1 and a component that holds one is
        solved in metres; False for a monocular robot, whose unit is unknown.
        """
        frames = np.asarray(frames, dtype=np.int64)
        poses = np.asarray(poses, dtype=np.float64)
        if robot in self.chains:
            raise BackendError(f"robot {robot}: chain already added")
        if len(frames) == 0 or poses.shape != (len(frames), 4, 4):
            raise BackendError(f"robot {robot}: need N frame ids and (N, 4, 4) poses, got {len(frames)} and "
                               f"{poses.shape}")
        if len(np.unique(frames)) != len(frames):
            raise BackendError(f"robot {robot}: duplicate keyframe ids")
        for i, T in enumerate(poses):
            _check_pose(T, f"robot {robot} keyframe {frames[i]} pose", self.sim)
        segments = np.zeros(len(frames), np.int64) if segments is None else np.asarray(segments, np.int64)
        if segments.shape != frames.shape:
            raise BackendError(f"robot {robot}: segments must have one entry per keyframe")
        step = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
        step[np.diff(segments) != 0] = 0.0
        path = np.concatenate([[0.0], np.cumsum(step)])
        if information is not None:
            information = np.asarray(information, dtype=np.float64)
            if information.shape != (len(frames) - 1, self.dim, self.dim):
                raise BackendError(f"robot {robot}: odometry information must be (N-1, {self.dim}, {self.dim})")
            for i, m in enumerate(information):
                _check_info(m, self.dim, f"robot {robot} odometry edge {frames[i]}-{frames[i + 1]}")
        self.chains[robot] = {"frames": frames, "poses": poses, "segments": segments, "path": path,
                              "index": {int(f): i for i, f in enumerate(frames)}, "information": information,
                              "metric": bool(metric)}

    def _locate(self, robot: int, frame: int, what: str) -> int:
        ch = self.chains.get(robot)
        if ch is None or int(frame) not in ch["index"]:
            raise BackendError(f"{what}: unknown keyframe (robot {robot}, frame {frame})")
        return ch["index"][int(frame)]

    def add_closure(self, c: Closure) -> Closure:
        cid = c.id if c.id >= 0 else len(self.closures)
        what = f"closure {cid} ({c.robot_a},{c.kf_a})-({c.robot_b},{c.kf_b})"
        self._locate(c.robot_a, c.kf_a, what)
        self._locate(c.robot_b, c.kf_b, what)
        if c.robot_a == c.robot_b and c.kf_a == c.kf_b:
            raise BackendError(f"{what}: a closure needs two different keyframes")
        c.T_ab = _check_pose(c.T_ab, what, self.sim)
        if c.information is not None:
            c.information = _check_info(c.information, self.dim, what)
        if c.id < 0:
            c.id = len(self.closures)
        self.closures.append(c)
        return c

    # ------------------------------------------------------------------ helpers
    def chain_of(self, robot: int, frame: int) -> tuple[int, int]:
        ch = self.chains[robot]
        return robot, int(ch["segments"][ch["index"][int(frame)]])

    def all_chains(self) -> list[tuple[int, int]]:
        return sorted({(r, int(s)) for r, ch in self.chains.items() for s in np.unique(ch["segments"])})

    def _odom(self, robot: int, frame: int) -> np.ndarray:
        ch = self.chains[robot]
        return ch["poses"][ch["index"][int(frame)]]

    def _path(self, robot: int, frame: int) -> float:
        ch = self.chains[robot]
        return float(ch["path"][ch["index"][int(frame)]])

    def _sig(self, c: Closure) -> tuple[float, float]:
        if c.information is None:
            return self.closure_sigmas[0], self.closure_sigmas[1]
        cov = np.linalg.inv(c.information)
        return float(math.sqrt(np.trace(cov[3:6, 3:6]) / 3)), float(math.sqrt(np.trace(cov[:3, :3]) / 3))

    def consistent(self, k: Closure, l: Closure) -> bool:
        """PCM test: do closures k and l (between the same two chains) close a cycle with odometry?"""
        return bool(self._consistency_matrix([k, l])[0, 1])

    def _consistency_matrix(self, cl: list[Closure]) -> np.ndarray:
        """Pairwise PCM test for closures between the same two chains, vectorised over all pairs."""
        x = self._pcm_terms(cl)
        every = np.arange(len(cl))
        ok = self._cycle_ok(x, every, every)
        np.fill_diagonal(ok, False)
        return ok & ok.T

    def _consistent_with_first(self, cl: list[Closure]) -> np.ndarray:
        """Whether ``cl[0]`` passes the PCM test with each of ``cl[1:]`` (row 0 of :meth:`_consistency_matrix`
        without the rest of the matrix: O(n), not O(n^2), for a closure checked against the accepted ones)."""
        x = self._pcm_terms(cl)
        every, first = np.arange(len(cl)), np.zeros(1, np.int64)
        return (self._cycle_ok(x, first, every)[0] & self._cycle_ok(x, every, first)[:, 0])[1:]

    def _pcm_terms(self, cl: list[Closure]) -> tuple:
        """Per closure (oriented from the first one's chain a): P = Z inv(OB), Q = OB inv(Z) inv(OA), OA, the
        path lengths at both ends and the closure's sigmas."""
        ca = self.chain_of(cl[0].robot_a, cl[0].kf_a)
        m = len(cl)
        Z, OA, OB = np.empty((m, 4, 4)), np.empty((m, 4, 4)), np.empty((m, 4, 4))
        pa, pb, st, sr = np.empty(m), np.empty(m), np.empty(m), np.empty(m)
        for i, c in enumerate(cl):
            if self.chain_of(c.robot_a, c.kf_a) != ca:
                c = Closure(c.robot_b, c.kf_b, c.robot_a, c.kf_a, _inv(c.T_ab), c.information, c.id)
            Z[i], OA[i], OB[i] = c.T_ab, self._odom(c.robot_a, c.kf_a), self._odom(c.robot_b, c.kf_b)
            pa[i], pb[i] = self._path(c.robot_a, c.kf_a), self._path(c.robot_b, c.kf_b)
            st[i], sr[i] = self._sig(c)
        inv = np.linalg.inv
        return Z @ inv(OB), OB @ inv(Z) @ inv(OA), OA, pa, pb, st, sr

    def _cycle_ok(self, x: tuple, k: np.ndarray, l: np.ndarray) -> np.ndarray:  # noqa: E741 - the k, l of E_kl
        """(len(k), len(l)): the cycle k -> l through both chains within its chi-square bound (not symmetric)."""
        P, Q, OA, pa, pb, st, sr = x
        # E_kl = Z_k inv(OB_k) OB_l inv(Z_l) inv(OA_l) OA_k  (a cycle k -> l through both chains)
        E = np.einsum("kij,ljm->klim", P[k], Q[l]) @ OA[k][:, None]  # (K,L,4,4)
        A = E[..., :3, :3]
        det = np.linalg.det(A)
        sc = np.cbrt(np.where(det > 0, det, 1.0))
        cos = np.clip((np.trace(A, axis1=-2, axis2=-1) / sc - 1) / 2, -1, 1)
        ang2 = np.arccos(cos) ** 2
        t2 = (E[..., :3, 3] ** 2).sum(-1)
        d = np.abs(pa[k][:, None] - pa[l][None]) + np.abs(pb[k][:, None] - pb[l][None])
        s_t2 = st[k][:, None] ** 2 + st[l][None] ** 2 + (self.drift_t * d) ** 2
        s_r2 = sr[k][:, None] ** 2 + sr[l][None] ** 2 + (self.drift_r * d) ** 2
        return (t2 / s_t2 + ang2 / s_r2 < CHI2_99[6]) & (det > 0)

    def pcm(self) -> dict[int, str]:
        """Reject inter-chain closures outside the largest consistent set per chain pair; returns id -> reason.

        With ``same_place_kf`` k > 0, between chains of a Sim(3) graph of which one is monocular (not
        ``metric``), the support counts independent evidence (:mod:`backend.pcm`): closures
        within k keyframes of each other on both chains are one piece of evidence, so the kept set must hold
        ``min_support`` consistent closures that are pairwise not near. When the largest consistent set is one
        place's closures, the largest set of consistent, pairwise independent ones (and every closure
        consistent with all of them) is kept instead; when there is none, the pair's closures are all rejected
        ("pcm: no independent support")."""
        groups: dict[tuple, list[Closure]] = defaultdict(list)
        for c in self.closures:
            a, b = self.chain_of(c.robot_a, c.kf_a), self.chain_of(c.robot_b, c.kf_b)
            if a != b:
                groups[tuple(sorted((a, b)))].append(c)
        rejected: dict[int, str] = {}
        for _pair, cl in groups.items():
            ok = self._consistency_matrix(cl)
            adj = {c.id: {cl[j].id for j in np.flatnonzero(ok[i])} for i, c in enumerate(cl)}
            keep = max_clique(adj) if len(cl) > 1 else {cl[0].id}
            if len(keep) < self.min_support:
                for c in cl:
                    rejected[c.id] = "pcm: no consistent support"
                continue
            if self.same_place_kf > 0 and self.min_support > 1 and self._monocular_pair(_pair):
                keep = self._independent_support(cl, ok, adj, keep)
                if keep is None:
                    for c in cl:
                        rejected[c.id] = "pcm: no independent support"
                    continue
            for c in cl:
                if c.id not in keep:
                    rejected[c.id] = "pcm: inconsistent"
        return rejected

    def _monocular_pair(self, pair) -> bool:
        """Whether a chain pair's closures are Sim(3) with a monocular map (a chain of unknown scale) on a side:
        where the independent-evidence rule applies. Metric (stereo) pairs keep every closure as support: their
        verification is metric, and two parts meeting at one place (a part's first keyframe) give right
        closures of consecutive keyframes to one candidate that the rule would reject."""
        return self.sim and not all(self.chains[r]["metric"] for r, _s in pair)

    def _independent_support(self, cl: list[Closure], ok: np.ndarray, adj: dict[int, set[int]],
                             keep: set[int]) -> set[int] | None:
        """PCM's kept set of one chain pair when it holds ``min_support`` independent closures, else the
        largest consistent set that does (None: there is none). See :mod:`backend.pcm`."""
        ca = self.chain_of(cl[0].robot_a, cl[0].kf_a)
        pos = np.array([(self.chains[c.robot_a]["index"][c.kf_a], self.chains[c.robot_b]["index"][c.kf_b])
                        if self.chain_of(c.robot_a, c.kf_a) == ca else
                        (self.chains[c.robot_b]["index"][c.kf_b], self.chains[c.robot_a]["index"][c.kf_a])
                        for c in cl], np.int64)
        far_ok = ok & ~near_matrix(pos[:, 0], pos[:, 1], self.same_place_kf)
        far = {c.id: {cl[j].id for j in np.flatnonzero(far_ok[i])} for i, c in enumerate(cl)}
        if independent(far, keep, self.min_support):
            return keep
        core = max_clique(far)
        if len(core) < self.min_support:
            return None
        common = set.intersection(*(adj[i] for i in core)) - core
        return core | (max_clique({i: adj[i] & common for i in common}) if common else set())

    def _spanning_tree(self, trusted: list[Closure]) -> tuple[dict[tuple[int, int], np.ndarray], list[list]]:
        chains = self.all_chains()
        edges: dict[tuple[int, int], list[Closure]] = defaultdict(list)
        for c in trusted:
            a, b = self.chain_of(c.robot_a, c.kf_a), self.chain_of(c.robot_b, c.kf_b)
            if a != b:
                edges[a].append(c)
                edges[b].append(c)
        W: dict[tuple[int, int], np.ndarray] = {}
        components = []
        # a component is rooted at a metric chain when it has one: its world is then in metres
        for root in sorted(chains, key=lambda c: (not self.chains[c[0]]["metric"], c)):
            if root in W:
                continue
            W[root] = np.eye(4)
            comp, queue = [root], [root]
            while queue:
                cur = queue.pop(0)
                for c in sorted(edges[cur], key=lambda c: c.id):
                    a, b = self.chain_of(c.robot_a, c.kf_a), self.chain_of(c.robot_b, c.kf_b)
                    if a == cur and b not in W:  # X_b = X_a T_ab
                        Xa = W[a] @ self._odom(c.robot_a, c.kf_a)
                        W[b] = Xa @ c.T_ab @ _inv(self._odom(c.robot_b, c.kf_b))
                        comp.append(b)
                        queue.append(b)
                    elif b == cur and a not in W:
                        Xb = W[b] @ self._odom(c.robot_b, c.kf_b)
                        W[a] = Xb @ _inv(c.T_ab) @ _inv(self._odom(c.robot_a, c.kf_a))
                        comp.append(a)
                        queue.append(a)
            components.append(sorted(comp))
        return W, components

    # ------------------------------------------------------------------ gtsam objects
    def _value(self, T: np.ndarray):
        if self.sim:
            A = T[:3, :3]
            s = float(np.cbrt(np.linalg.det(A)))
            # gtsam.Similarity3(R, t, s) maps p to s (R p + t): our [sR | t] is (R, t / s, s)
            return gtsam.Similarity3(gtsam.Rot3(A / s), gtsam.Point3(T[:3, 3] / s), s)
        return gtsam.Pose3(gtsam.Rot3(T[:3, :3]), gtsam.Point3(T[:3, 3]))

    def _noise(self, info: np.ndarray | None, sigmas: tuple[float, float, float]):
        if info is not None:
            return gtsam.noiseModel.Gaussian.Information(info)
        t, r, s = sigmas
        sig = [r, r, r, t, t, t] + ([s] if self.sim else [])
        return gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sig, dtype=np.float64))

    def _between(self, k1: int, k2: int, T: np.ndarray, noise):
        if self.sim:
            return gtsam.BetweenFactorSimilarity3(k1, k2, self._value(T), noise)
        return gtsam.BetweenFactorPose3(k1, k2, self._value(T), noise)

    def _prior(self, k: int, T: np.ndarray):
        noise = gtsam.noiseModel.Isotropic.Sigma(self.dim, 1e-6)
        if self.sim:
            return gtsam.PriorFactorSimilarity3(k, self._value(T), noise)
        return gtsam.PriorFactorPose3(k, self._value(T), noise)

    def _scale_prior(self, k: int, T: np.ndarray):
        """A prior on a Sim(3) keyframe's scale alone (1, metres): free rotation and translation."""
        A = T[:3, :3] / float(np.cbrt(np.linalg.det(T[:3, :3])))
        value = gtsam.Similarity3(gtsam.Rot3(A), gtsam.Point3(T[:3, 3]), 1.0)
        noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([1e3] * 6 + [1e-4]))
        return gtsam.PriorFactorSimilarity3(k, value, noise)

    def _matrix(self, values: gtsam.Values, k: int) -> np.ndarray:
        if not self.sim:
            return values.atPose3(k).matrix()
        S = values.atSimilarity3(k)
        sc = float(S.scale())
        T = np.eye(4)
        T[:3, :3] = sc * S.rotation().matrix()
        T[:3, 3] = sc * np.asarray(S.translation())
        return T

    # ------------------------------------------------------------------ optimize
    def _factors(self, trusted: list[Closure], robust: str):
        """The factor graph of the chains and the ``trusted`` closures, its initial values from the spanning
        tree: (graph, values, the known inliers' factor indices, closure id -> its factor, components)."""
        W, components = self._spanning_tree(trusted)
        graph = gtsam.NonlinearFactorGraph()
        init = gtsam.Values()
        known: list[int] = []
        for comp in components:
            # the gauge on the component's root: its first metric chain when it has one (see _spanning_tree)
            r, s = next((c for c in comp if self.chains[c[0]]["metric"]), comp[0])
            ch = self.chains[r]
            first = int(np.flatnonzero(ch["segments"] == s)[0])
            known.append(graph.size())
            graph.add(self._prior(key(r, int(ch["frames"][first])), W[(r, s)] @ ch["poses"][first]))
        if self.sim:  # metric chains in a component rooted at one (see _spanning_tree): their scale is 1
            metric_root = {c: any(self.chains[x[0]]["metric"] for x in comp) for comp in components for c in comp}
            for (r, s), T in W.items():
                ch = self.chains[r]
                if ch["metric"] and metric_root[(r, s)]:
                    first = int(np.flatnonzero(ch["segments"] == s)[0])
                    known.append(graph.size())
                    graph.add(self._scale_prior(key(r, int(ch["frames"][first])), T @ ch["poses"][first]))
        for r, ch in self.chains.items():
            fr, P, seg = ch["frames"], ch["poses"], ch["segments"]
            for i in range(len(fr)):
                init.insert(key(r, int(fr[i])), self._value(W[(r, int(seg[i]))] @ P[i]))
                if i and seg[i] == seg[i - 1]:
                    info = None if ch["information"] is None else ch["information"][i - 1]
                    known.append(graph.size())
                    graph.add(self._between(key(r, int(fr[i - 1])), key(r, int(fr[i])), _inv(P[i - 1]) @ P[i],
                                            self._noise(info, self.odom_sigmas)))
        closure_factor: dict[int, int] = {}
        for c in trusted:
            noise = self._noise(c.information, self.closure_sigmas)
            if robust == "huber":
                noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(1.345), noise)
            elif robust == "cauchy":
                noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Cauchy.Create(1.0), noise)
            closure_factor[c.id] = graph.size()
            graph.add(self._between(key(c.robot_a, c.kf_a), key(c.robot_b, c.kf_b), c.T_ab, noise))
        return graph, init, known, closure_factor, components

    def _solve(self, trusted: list[Closure], robust: str, max_iterations: int):
        graph, init, known, closure_factor, components = self._factors(trusted, robust)
        initial_error = float(graph.error(init))
        weights = np.ones(graph.size())
        lm = gtsam.LevenbergMarquardtParams()
        lm.setMaxIterations(max_iterations)
        if robust == "gnc" and closure_factor:
            # Least squares first: if every closure is an inlier at the LS solution (factor error under
            # GNC's own threshold), that solution is GNC's fixed point and GNC is skipped (it costs
            # ten LM solves or more on large graphs).
            ls = gtsam.LevenbergMarquardtOptimizer(graph, init, lm)
            result = ls.optimize()
            thr = 0.5 * CHI2_99[self.dim]
            if all(graph.at(i).error(result) <= thr for i in closure_factor.values()):
                final = float(graph.error(result))
                return (result, weights, closure_factor, components, initial_error, final, int(ls.iterations()),
                        graph)
            params = gtsam.GncLMParams(lm)
            params.setLossType(gtsam.GncLossType.TLS)
            params.setKnownInliers(known)
            opt = gtsam.GncLMOptimizer(graph, init, params)
            opt.setInlierCostThresholdsAtProbability(0.99)
            result = opt.optimize()
            weights = np.asarray(opt.getWeights())
            iterations = -1  # GNC does not expose its inner iteration count
        else:
            opt = gtsam.LevenbergMarquardtOptimizer(graph, init, lm)
            result = opt.optimize()
            iterations = int(opt.iterations())
        final = float(graph.error(result))
        return result, weights, closure_factor, components, initial_error, final, iterations, graph

    def _chi2(self, c: Closure, values: gtsam.Values) -> float:
        """A closure's whitened squared residual at ``values``, in its own information (no robust kernel)."""
        f = self._between(key(c.robot_a, c.kf_a), key(c.robot_b, c.kf_b), c.T_ab,
                          self._noise(c.information, self.closure_sigmas))
        return 2.0 * float(f.error(values))

    def optimize(self, robust: str = "gnc", pcm: bool = True, max_iterations: int = 100) -> GraphResult:
        """PCM, spanning-tree initialisation, then GNC / robust / plain optimisation of all chains."""
        if robust not in ("gnc", "huber", "cauchy", "none"):
            raise BackendError(f"robust must be gnc, huber, cauchy or none, got {robust!r}")
        if not self.chains:
            raise BackendError("pose graph is empty: add at least one robot's keyframes")
        t0 = time.perf_counter()
        rejected = self.pcm() if pcm else {}
        trusted = [c for c in self.closures if c.id not in rejected]
        result, weights, cf, components, e0, e1, iterations, graph = self._solve(trusted, robust, max_iterations)
        resolved = False
        if robust == "gnc":
            for c in trusted:
                if weights[cf[c.id]] < 0.5:
                    rejected[c.id] = "gnc: outlier"
            accepted = [c for c in trusted if c.id not in rejected]
            if len(accepted) < len(trusted):
                _, comps = self._spanning_tree(accepted)
                if comps != components:  # an outlier held a chain in place: solve again without it
                    result, _w, _cf, components, e0, e1, iterations, graph = self._solve(accepted, "none",
                                                                                        max_iterations)
                    resolved = True
        if robust == "gnc" and not resolved:  # the error of the solution over the factors it keeps
            out_f = {cf[c.id] for c in trusted if c.id in rejected and c.id in cf}
            e1 = float(sum(graph.at(i).error(result) for i in range(graph.size()) if i not in out_f))
        reports = []
        for c in self.closures:
            rep = ClosureReport(c.id, c.robot_a, c.kf_a, c.robot_b, c.kf_b, "accepted")
            if c.id in rejected:
                rep.status, rep.reason = "rejected", rejected[c.id]
                rep.weight = float(weights[cf[c.id]]) if c.id in cf else 0.0
            elif c.id in cf:
                rep.weight = float(weights[cf[c.id]])
            Xa = self._matrix(result, key(c.robot_a, c.kf_a))
            Xb = self._matrix(result, key(c.robot_b, c.kf_b))
            E = _inv(c.T_ab) @ _inv(Xa) @ Xb
            sc = float(np.cbrt(np.linalg.det(E[:3, :3])))
            rep.residual_t = float(np.linalg.norm(E[:3, 3]))
            rep.residual_r_deg = math.degrees(_rot_angle(E[:3, :3] / sc))
            rep.chi2 = self._chi2(c, result)
            reports.append(rep)
        # the world is the component with the most keyframes (ties: the one holding the lowest chain), so a
        # short segment cut off by a tracking loss does not make the rest of the fleet "not aligned"
        size = {c: int(np.sum(self.chains[c[0]]["segments"] == c[1])) for c in self.all_chains()}
        components.sort(key=lambda comp: (-sum(size[c] for c in comp), comp[0]))
        poses, scales, T_world_odom = {}, {}, {}
        for r, ch in self.chains.items():
            M = np.asarray([self._matrix(result, key(r, int(f))) for f in ch["frames"]])
            for s_id in np.unique(ch["segments"]):
                first = int(np.flatnonzero(ch["segments"] == s_id)[0])
                T_world_odom[(r, int(s_id))] = M[first] @ _inv(ch["poses"][first])
            if self.sim:
                sc = np.cbrt(np.linalg.det(M[:, :3, :3]))
                scales[r] = sc
                M = M.copy()
                M[:, :3, :3] /= sc[:, None, None]
            poses[r] = (ch["frames"].copy(), M)
        return GraphResult(poses, T_world_odom, components, reports, iterations, e0, e1,
                           time.perf_counter() - t0, scales)
