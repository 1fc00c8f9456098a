"""The fleet's alignment from odometry chains and verified closures: one place that turns them into a
GTSAM pose graph (:mod:`backend.graph`), used by the backend robot and by the run's in-process check."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from backend.graph import Closure, GraphResult, PoseGraph

#: the largest information entry taken from a verification (1e12: a sigma of 1e-6 m or rad)
MAX_INFORMATION = 1e12


def usable_information(info) -> np.ndarray | None:
    """A verification's 6x6 information matrix when it is one (finite, symmetric, positive definite), else
    None (the back end then uses its configured closure sigmas). All zeros is the wire's 'none'."""
    if info is None:
        return None
    a = np.asarray(info, np.float64)
    if a.shape != (6, 6) or not np.all(np.isfinite(a)) or not np.any(a):
        return None
    if np.abs(a).max() > MAX_INFORMATION:  # a sigma under a micrometre or microradian: no verification's
        return None
    a = 0.5 * a + 0.5 * a.T  # (halved first: the sum of two huge finite entries must not overflow)
    if not np.all(np.isfinite(a)):
        return None
    try:
        np.linalg.cholesky(a)
    except np.linalg.LinAlgError:
        return None
    return a


#: Sim(3) graphs: the log-scale sigma of a stereo robot's odometry edge (metric: the scale is known) and of a
#: monocular one's (its scale drifts), and of a closure's when its verification's information has none
STEREO_SCALE_SIGMA, MONO_SCALE_SIGMA, CLOSURE_SCALE_SIGMA = 1e-4, 0.02, 0.05


def _odometry_information(poses: np.ndarray, b, scale_sigma: float, mono: bool = False) -> np.ndarray:
    """Sim(3) odometry information per edge of a chain of ``poses`` (N, 4, 4): the configured sigmas; a
    monocular chain with ``b.mono_odometry_sigma_rel`` > 0 has a translation sigma of that share of each edge's
    length (at least of a tenth of the chain's median edge), in the chain's own unit: its unit is arbitrary
    (tens to hundreds of metres on KITTI), so a sigma in it is none in metres."""
    n = len(poses)
    r, t = math.radians(b.odometry_sigma_r_deg), b.odometry_sigma_t
    sig = np.tile(np.array([r, r, r, t, t, t, scale_sigma]), (max(n - 1, 0), 1))
    if mono and b.mono_odometry_sigma_rel > 0 and n > 1:
        step = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
        floor = 0.1 * float(np.median(step))
        if floor > 0:
            sig[:, 3:6] = b.mono_odometry_sigma_rel * np.maximum(step, floor)[:, None]
    return np.einsum("ij,jk->ijk", 1.0 / sig**2, np.eye(7))


def _median_step(P: np.ndarray) -> float:
    """The median distance between a chain's consecutive keyframes (its map's unit)."""
    return float(np.median(np.linalg.norm(np.diff(P[:, :3, 3], axis=0), axis=1))) if len(P) > 1 else 0.0


def _mono_closure_information(T_ab: np.ndarray, info: np.ndarray | None, b, step_a: float) -> np.ndarray | None:
    """A closure with a monocular side (6x6, rotation then translation): its verification's rotation block (or
    the configured rotation sigma) with a translation sigma per axis of ``b.mono_closure_sigma_rel`` of the
    closure's length (at least of candidate robot a's median keyframe step), in a's unit. A monocular map's
    unit is arbitrary, so a sigma in it (the verification's metric floor, the configured closure_sigma_t)
    says nothing in metres; a Sim(3) closure's translation is known relative to the views' distance and the
    scene's depth. None when the length is 0 (no unit to scale by)."""
    L = max(float(np.linalg.norm(T_ab[:3, 3])), step_a)
    if L <= 0:
        return info
    if info is not None:
        cov_r = np.linalg.inv(info)[:3, :3]
    else:
        cov_r = np.eye(3) * math.radians(1.0) ** 2
    cov = np.zeros((6, 6))
    cov[:3, :3] = 0.5 * (cov_r + cov_r.T)
    cov[3:, 3:] = np.eye(3) * (b.mono_closure_sigma_rel * L) ** 2
    out = np.linalg.inv(cov)
    return 0.5 * (out + out.T)


def align_graph(odom: dict[int, dict[int, tuple]], closures: list[Closure], backend_cfg, mono=()
                ) -> tuple[list, GraphResult]:
    """``odom``: robot -> keyframe -> (frame, segment, t, T_odom_cam). Closures whose keyframes are missing
    are left out; returns (the closures used, in their graph order, and the optimisation's result).
    ``backend_cfg.closure_information``: "verification" weights each closure by its verification's
    information matrix (PCM's Mahalanobis test and the factor), "sigmas" by the configured sigmas.

    ``mono``: the monocular robots. With any, the graph is Sim(3) (``BetweenFactorSimilarity3``): the
    robots' frames and scales are aligned; stereo chains are metric (a tight scale sigma on their edges and a
    scale prior of 1), so a component with a stereo robot is solved in metres, whichever robot is its root
    (``res.world_scale`` says which)."""
    b = backend_cfg
    sim = bool(set(mono) & set(odom))
    g = PoseGraph(mode="sim3" if sim else "se3", odom_sigma_t=b.odometry_sigma_t,
                  odom_sigma_r_deg=b.odometry_sigma_r_deg, same_place_kf=b.pcm_same_place_kf)
    steps: dict[int, float] = {}  # each chain's median keyframe step (its unit): a monocular closure's floor
    for r in sorted(odom):
        ks = sorted(odom[r])
        if ks:
            P = np.array([odom[r][k][3] for k in ks])
            steps[r] = _median_step(P)
            info = _odometry_information(P, b, MONO_SCALE_SIGMA if r in mono else STEREO_SCALE_SIGMA, r in mono) \
                if sim else None
            g.add_chain(r, np.array(ks), P, np.array([odom[r][k][1] for k in ks]), information=info,
                        metric=r not in mono)
    use_info = b.closure_information == "verification"
    usable = []
    for c in sorted(closures, key=lambda c: (c.robot_b, c.kf_b, c.robot_a, c.kf_a)):
        if c.kf_a in odom.get(c.robot_a, {}) and c.kf_b in odom.get(c.robot_b, {}):
            info = usable_information(c.information) if use_info else None
            if sim and b.mono_closure_sigma_rel > 0 and (c.robot_a in mono or c.robot_b in mono):
                info = _mono_closure_information(c.T_ab, info, b, steps.get(c.robot_a, 0.0))
            if info is not None and sim:
                info = np.pad(info, ((0, 1), (0, 1)))
                info[6, 6] = 1.0 / CLOSURE_SCALE_SIGMA ** 2
            g.add_closure(Closure(c.robot_a, c.kf_a, c.robot_b, c.kf_b, c.T_ab, info, id=len(usable),
                                  inliers=c.inliers))
            usable.append(c)
    res = g.optimize(robust=b.robust, pcm=b.pcm)
    if sim:
        _metric_world(res, mono)
    return usable, res


def _metric_world(res: GraphResult, mono) -> None:
    """Say the scale of a Sim(3) solution: a component holding a stereo robot is solved in metres (the graph
    roots it there and holds every stereo chain's scale at 1), else in its lowest robot's monocular unit."""
    comp = res.components[0] if res.components else []
    stereo = sorted({r for r, _s in comp if r not in mono})
    if stereo:
        res.world_scale = "metric" if comp[0][0] not in mono else f"metric (stereo robot {stereo[0]})"
    else:
        res.world_scale = f"robot {comp[0][0]}'s unit (monocular)" if comp else "none"


def sim3_poses(res: GraphResult, r: int) -> np.ndarray:
    """Robot r's optimised keyframe poses as [sR | t] (Sim(3); plain poses in an SE(3) graph)."""
    _fr, P = res.poses[r]
    if r not in res.scales:
        return P
    out = P.copy()
    out[:, :3, :3] *= np.asarray(res.scales[r])[:, None, None]
    return out


@dataclass
class FleetAlignment:
    """One alignment of the fleet (:meth:`mrslam.fleet.node.GraphCollector.align`): the back end's ``result``,
    the ``robots`` it was given, every aligned keyframe's pose ([sR | t], ``kf_robot`` / ``kf_index`` /
    ``poses`` in the back end's order) and the ``closures`` it used, each matched with its report in
    ``result.closures`` (:meth:`verdicts`)."""

    robots: list[int]
    result: GraphResult
    kf_robot: list[int]
    kf_index: list[int]
    poses: np.ndarray  # (N, 4, 4)
    closures: list[Closure]

    @classmethod
    def of(cls, robots: list[int], usable: list[Closure], res: GraphResult) -> FleetAlignment:
        kr, ki, P = [], [], []
        for r in robots:
            if r in res.poses:
                fr, _poses = res.poses[r]
                kr += [r] * len(fr)
                ki += list(fr)
                P.append(sim3_poses(res, r))  # [sR | t]: a monocular robot's keyframes carry their scale
        return cls(list(robots), res, kr, ki, np.concatenate(P) if P else np.zeros((0, 4, 4)), list(usable))

    @property
    def aligned(self) -> list[int]:
        """1 for each of ``robots`` with an aligned segment, else 0."""
        return [int(self.result.aligned(r)) for r in self.robots]

    def keyframe_poses(self) -> dict[int, dict[int, np.ndarray]]:
        """robot -> keyframe -> its aligned pose."""
        out: dict[int, dict[int, np.ndarray]] = {}
        for r, k, T in zip(self.kf_robot, self.kf_index, self.poses, strict=True):
            out.setdefault(int(r), {})[int(k)] = T
        return out

    def verdicts(self) -> list[tuple[tuple[int, int, int, int], object]]:
        """Each closure the back end used, as its key (robot_a, kf_a, robot_b, kf_b), with its report."""
        return [((int(c.robot_a), int(c.kf_a), int(c.robot_b), int(c.kf_b)), rep)
                for c, rep in zip(self.closures, self.result.closures, strict=True)]

    def fields(self) -> dict:
        """The ALIGNMENT message's fields (:mod:`mrslam.net.codec`)."""
        usable, res = self.closures, self.result
        reasons = "\n".join(rep.reason or rep.status for rep in res.closures)
        return dict(robots=self.robots, aligned=self.aligned, kf_robot=self.kf_robot, kf_index=self.kf_index,
                    poses=self.poses, cl_robot_a=[c.robot_a for c in usable], cl_kf_a=[c.kf_a for c in usable],
                    cl_robot_b=[c.robot_b for c in usable], cl_kf_b=[c.kf_b for c in usable],
                    cl_accepted=[int(rep.status == "accepted") for rep in res.closures],
                    cl_reasons=np.frombuffer(reasons.encode("utf-8"), np.uint8))


class OnlineAligner:
    """The fleet's alignment kept up to date as odometry and closures arrive: iSAM2
    (:class:`backend.incremental.IncrementalPoseGraph`: a chain joins the world once ``min_support``
    PCM-consistent closures tie it in, later closures must agree with the accepted ones, Huber-robust).
    :meth:`update` feeds what is new since the last call and returns the same ``(closures used, GraphResult)``
    as :func:`align_graph`, the world re-expressed in the frame of the lowest robot placed in it. Stereo (SE(3))
    fleets only; the batch :func:`align_graph` stays the reference for final results.

    Keyframes may arrive in any order (publications get lost; a sync re-sends them): a robot's keyframes past a
    missing one go in at once (odometry across the gap), and a keyframe that arrives after later ones of its
    robot (a lost publication re-synced) makes the next update build the graph again from everything known
    (iSAM2 takes a chain's keyframes in order; ``rebuilds`` counts them). A closure waits until both its
    keyframes are in; one the graph refuses (e.g. one keyframe twice) is left out with its reason."""

    def __init__(self, backend_cfg):
        self.b = backend_cfg
        self.rebuilds = 0
        self.poisoned: dict[tuple, str] = {}  # closure key -> what iSAM2 raised on it (kept across rebuilds)
        self._reset()

    def _reset(self) -> None:
        self.g = None
        self.last: dict[int, int] = {}  # robot -> its last keyframe in the graph
        self.kfs: dict[int, set[int]] = {}  # robot -> its keyframes in the graph
        self.fed: dict[tuple, str] = {}  # closure key -> its status
        self.refused: dict[tuple, str] = {}  # closure key -> why the graph refused it
        self.order: list = []  # the closures fed, in order

    def update(self, odom: dict[int, dict[int, tuple]], closures: list[Closure]) -> tuple[list, GraphResult]:
        import time

        from backend.errors import BackendError
        from backend.incremental import IncrementalPoseGraph

        t0 = time.perf_counter()
        b = self.b
        late = any(r in self.last and min(set(odom[r]) - self.kfs[r], default=self.last[r]) < self.last[r]
                   for r in odom)
        if late:  # a keyframe before others of its robot already in: build again, in order
            self._reset()
            self.rebuilds += 1
        if self.g is None:
            self.g = IncrementalPoseGraph(odom_sigma_t=b.odometry_sigma_t, odom_sigma_r_deg=b.odometry_sigma_r_deg)
        for r in sorted(odom):  # the lowest robot first: the first chain is iSAM2's root
            for k in sorted(odom[r]):
                if r in self.last and k <= self.last[r]:
                    continue
                _f, seg, _t, T = odom[r][k]
                self.g.add_keyframe(r, k, T, seg)
                self.last[r] = k
                self.kfs.setdefault(r, set()).add(k)
        use_info = b.closure_information == "verification"
        for c in sorted(closures, key=lambda c: (c.robot_b, c.kf_b, c.robot_a, c.kf_a)):
            ck = (c.robot_a, c.kf_a, c.robot_b, c.kf_b)
            if ck in self.fed or ck in self.refused or ck in self.poisoned or \
                    c.kf_a not in self.kfs.get(c.robot_a, ()) or c.kf_b not in self.kfs.get(c.robot_b, ()):
                continue
            info = usable_information(c.information) if use_info else None
            try:
                self.fed[ck] = self.g.add_closure(Closure(c.robot_a, c.kf_a, c.robot_b, c.kf_b, c.T_ab, info,
                                                          id=len(self.order), inliers=c.inliers))
            except BackendError as e:  # (checked before the graph changes)
                self.refused[ck] = str(e)
                continue
            except RuntimeError as e:  # iSAM2 failed inside its update: the graph is not trusted any more, so
                self.poisoned[ck] = str(e).strip()[:200]  # it is built again from everything but this closure
                self._reset()
                self.rebuilds += 1
                return self.update(odom, closures)
            self.order.append(c)
        return self.order, self._result(odom, time.perf_counter() - t0)

    def _result(self, odom, took: float) -> GraphResult:
        from backend.graph import ClosureReport

        g = self.g
        W = g.T_world_odom()
        placed = sorted(W)
        G = np.linalg.inv(W[placed[0]]) if placed else np.eye(4)  # the lowest placed robot's frame
        poses, T_wo = {}, {}
        for r in sorted(odom):
            if r not in g.g.chains:
                continue
            ch = g.g.chains[r]
            if any((r, int(s)) in W for s in np.unique(ch["segments"])):
                fr, P = g.poses(r)
                poses[r] = (fr, G @ P)
            else:
                poses[r] = (ch["frames"].copy(), ch["poses"].copy())
            for s in np.unique(ch["segments"]):
                T_wo[(r, int(s))] = G @ W[(r, int(s))] if (r, int(s)) in W else np.eye(4)
        others = [[c] for c in sorted(T_wo) if c not in W]
        accepted = {x.id for cl in g.accepted.values() for x in cl}
        reports = []
        for i, c in enumerate(self.order):  # (a closure fed as pending may have been accepted since)
            ok = i in accepted or self.fed[(c.robot_a, c.kf_a, c.robot_b, c.kf_b)] == "accepted"
            reason = "" if ok else g.rejected.get(i, "pending: waiting for support")
            reports.append(ClosureReport(i, c.robot_a, c.kf_a, c.robot_b, c.kf_b, "accepted" if ok else "rejected",
                                         reason))
        return GraphResult(poses, T_wo, [placed, *others] if placed else others, reports, 0, float("nan"),
                           float("nan"), took)
