"""One robot, assembled once: its services, its scheme engine and its full-query builder, from the typed
configuration (:mod:`mrslam.config`) in one place.

:class:`RobotAssembly` is what a robot's place recognition is made of: its camera (``K``, ``fb``), the full
query's payload, the byte budget, the partial responses' top-K, the verification and candidate-selection
parameters and the network's timeouts. :meth:`RobotAssembly.of` reads them from the configuration (each key
once, here); the fleet node (:class:`mrslam.fleet.node.RobotNode`, built by the robot process and the
standalone robot), the centralized server and the in-process replay (:mod:`mrslam.replay`) build their
services, engines and queries through it, so a parameter has one path and one name."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from mrslam.keyframes import (
    features_with_local_map,
    payload_of,
    selection_params,
    stereo_fb,
    verification_params,
    verify_pair,
)
from mrslam.query import FULL, Payload, full_query_of
from mrslam.vo.keyframe import Keyframe
from place_recognition.bow import BowVector
from place_recognition.schemes import CentralServices, FullQuery, RobotServices, Scheme, SchemeEngine, Selection
from place_recognition.verification import FrameFeatures, VerificationParams


@dataclass(frozen=True)
class RobotAssembly:
    """A robot's place-recognition parts (see the module docstring). The defaults are a bare node's (the
    paper's full query, no byte budget, top-1, the library's verification); :meth:`of` is the configuration's."""

    K: np.ndarray
    fb: float  # the stereo camera's fx * baseline (px m); a monocular keyframe's is 0 (stereo_fb)
    payload: Payload = FULL
    byte_budget: int = 0  # a lean payload's byte budget per add-query (0: none)
    top_k: int = 1
    verification: VerificationParams = field(default_factory=VerificationParams)
    selection: Selection | None = None
    query_timeout_s: float = 0.5
    verify_timeout_s: float = 5.0
    retries: int = 1
    local_map_keyframes: int = 0  # the candidate's local map: its preceding keyframes (0: none)
    local_map_sigma: tuple[float, float] = (0.01, 0.2)  # the VO's relative pose error per keyframe (m, deg)

    def __post_init__(self):
        object.__setattr__(self, "K", np.asarray(self.K, np.float64))

    @classmethod
    def of(cls, cfg, K: np.ndarray, fb: float, *, payload: Payload | None = None, byte_budget: int | None = None,
           top_k: int | None = None, ordered: bool = False) -> RobotAssembly:
        """The configuration's robot; ``payload``, ``byte_budget``, ``top_k``: a replay's own instead;
        ``ordered``: a runner's robot in replay order (``Selection.ordered``)."""
        pr, net = cfg.place_recognition, cfg.net
        payload = payload or payload_of(cfg)
        budget = pr.byte_budget if byte_budget is None else byte_budget
        return cls(K, float(fb), payload, budget if payload.kind == "lean" else 0, top_k or pr.top_k,
                   verification_params(cfg), selection_params(cfg, ordered), net.query_timeout_s, net.verify_timeout_s,
                   net.retries, cfg.verification.local_map_keyframes,
                   (cfg.verification.local_map_sigma_t_m, cfg.verification.local_map_sigma_deg))

    def own_features(self, kf: Keyframe, get) -> FrameFeatures:
        """One of this robot's own keyframes as it verifies it as a candidate: its features and, with
        ``local_map_keyframes``, its local map from its own keyframe map (``get(index)``: a keyframe or None)."""
        return features_with_local_map(kf, get, self.local_map_keyframes, self.fb, *self.local_map_sigma)

    def verify(self, cand: FrameFeatures, query: FrameFeatures):
        """Geometric verification with this robot's camera and parameters."""
        return verify_pair(cand, query, self.K, self.verification)

    def services(self, robot: int, n: int, lookup: Callable[[int], FrameFeatures], verify=None,
                 bow_of=None, check_owner: bool = True) -> RobotServices:
        """Robot ``robot``'s receiving side (``verify``: instead of :meth:`verify`, e.g. a cached one)."""
        return RobotServices(robot, n, lookup, verify or self.verify, bow_of, top_k=self.top_k,
                             selection=self.selection, check_owner=check_owner)

    def central_services(self, verify=None, bow_of=None) -> CentralServices:
        """The centralized scheme's server."""
        return CentralServices(verify or self.verify, bow_of, self.selection)

    def engine(self, robot: int, n: int, scheme: str | Scheme, transport, own: RobotServices,
               owners=None) -> SchemeEngine:
        """Robot ``robot``'s querying side over ``transport``."""
        return SchemeEngine(robot, n, scheme, transport, own, top_k=self.top_k, owners=owners,
                            second_round_min_inliers=self.payload.second_round, byte_budget=self.byte_budget)

    def wire_transport(self, endpoint, idf: np.ndarray):
        """The engine's transport over a zenoh endpoint, with this robot's timeouts."""
        from mrslam.net.rpc import WireTransport

        return WireTransport(endpoint, idf, self.top_k, self.query_timeout_s, self.verify_timeout_s, self.retries)

    def full_query(self, kf: Keyframe, robot: int, t: float, bow: BowVector | None
                   ) -> Callable[[float, float | None], FullQuery]:
        """The engine's full-query builder of keyframe ``kf`` (sent as robot ``robot``'s, at time ``t``):
        (reference score, a byte budget's room) -> its full query under this robot's payload."""
        fb = stereo_fb(kf, self.fb)

        def build(ref: float, room: float | None) -> FullQuery:
            return full_query_of(robot, kf.index, t, ref, kf.keypoints, kf.octaves, kf.descriptors, kf.points_cam,
                                 fb, bow=bow, payload=self.payload, K=self.K, words=kf.extra.get("words"),
                                 room=room)

        return build

    def replace(self, **changes) -> RobotAssembly:
        return dataclasses.replace(self, **changes)
