"""The verification's records and constants: a frame's features, the parameters, the result."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

CHI2_1_95 = 3.841  # chi-square, 1 dof, 95 %
CHI2_2_95 = 5.991  # chi-square, 2 dof, 95 % (ORB-SLAM's gate); 99 % (9.21) let aliased poses through
GUIDED_K = 8  # candidates per projected point in guided matching
SCALE_FACTOR = 1.2
#: the depth noise of features with depth (a keyframe's, a received full query's): a matched disparity's std at
#: octave 0 (px, times the octave's scale) for stereo; a share of the depth for a monocular map point
DISPARITY_SIGMA_PX = 0.5
MONO_DEPTH_SIGMA_REL = 0.05


@dataclass
class FrameFeatures:
    keypoints: np.ndarray  # (N, 2)
    octaves: np.ndarray  # (N,)
    descriptors: np.ndarray  # (N, 32) uint8
    points: np.ndarray  # (N, 3), NaN where no depth
    nodes: np.ndarray | None = None  # (N,) vocabulary node per descriptor, optional
    depth_sigma: np.ndarray | None = None  # (N,) std of each point's depth (m); None = exact depth
    fb: float | None = None  # stereo constant fx * baseline (px m): disparity = fb / z; None = not stereo
    # a selection of the image's features (a lean full query): descriptors are matched from it into the other
    # frame, whose complete set makes the ratio test meaningful (into a subset, its second neighbour is far)
    subset: bool = False
    # the pinhole camera (3x3) the keypoints are in; None: the camera the verification is given (one fleet, one
    # camera). :func:`in_camera` re-expresses a frame in another camera.
    camera: np.ndarray | None = None
    # a keypoint's std in these pixels, per unit of its octave's scale (1: the camera's own pixels; a frame
    # re-expressed in a finer camera has proportionally larger pixel noise)
    px_scale: float = 1.0
    # the candidate's local map (:class:`LocalMap`): points of its robot's neighbouring keyframes in this frame's
    # coordinates, projected into the query after the first pose (issue 36, deliver 2); None: none
    local_map: LocalMap | None = None
    # (N,) each keypoint's std as a multiple of its octave's (None: 1): a local-map point's, whose position in
    # this frame carries its placement's error (:func:`place_recognition.verification.with_local_map`)
    kp_sigma: np.ndarray | None = None


@dataclass
class LocalMap:
    """A candidate keyframe's local map: the 3-D points of its neighbouring keyframes in its own map, moved
    into the candidate's camera frame by its robot's relative poses (ORB-SLAM's covisible keyframes' map
    points). The candidate robot holds it; nothing of it goes on the wire. (N, 3) points, (N, 32) uint8
    descriptors, (N,) octaves, (N,) depth stds (m) or None, and (N,) the std (m) of each point's position
    from its neighbour's placement (the relative pose's own error), or None (exact)."""

    points: np.ndarray
    descriptors: np.ndarray
    octaves: np.ndarray
    depth_sigma: np.ndarray | None = None
    placement_sigma: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.points)

    @classmethod
    def of(cls, views: list[tuple]) -> LocalMap:
        """The local map of neighbour frames ``views``: (features, T_a_x: x_a = T_a_x x_x[, sigma_t_m,
        sigma_r_deg]) each, their points with depth moved into a; the optional sigmas are the relative pose's
        expected error (the square root of its covariance's trace, translation and rotation), giving each
        point its placement std sqrt(sigma_t^2 + (sigma_r |x_x|)^2). A view
        without depth stds gives its points none (then all are None)."""
        P, D, O, S, Q = [], [], [], [], []
        for v in views:
            f, T = v[0], np.asarray(v[1], np.float64)
            st, sr = (float(v[2]), math.radians(float(v[3]))) if len(v) > 2 else (0.0, 0.0)
            ok = np.isfinite(f.points).all(1)
            x = f.points[ok].astype(np.float64)
            P.append(x @ T[:3, :3].T + T[:3, 3])
            D.append(f.descriptors[ok])
            O.append(f.octaves[ok])
            s = float(np.cbrt(np.linalg.det(T[:3, :3])))  # (a similarity: its depths scale with it)
            S.append(None if f.depth_sigma is None else f.depth_sigma[ok].astype(np.float64) * s)
            Q.append(s * np.sqrt(st**2 + (sr * np.linalg.norm(x, axis=1)) ** 2))
        if not P:
            return cls(np.zeros((0, 3)), np.zeros((0, 32), np.uint8), np.zeros(0, np.int8), None)
        sig = None if any(x is None for x in S) else np.concatenate(S)
        q = np.concatenate(Q)
        return cls(np.concatenate(P), np.concatenate(D), np.concatenate(O), sig, q if q.any() else None)


def same_camera(K1: np.ndarray | None, K2: np.ndarray | None) -> bool:
    """Whether two pinhole cameras (3x3, or None for 'the verification's') have the same fx, fy, cx, cy."""
    if K1 is None or K2 is None:
        return K1 is None and K2 is None
    i = ([0, 1, 0, 1], [0, 1, 2, 2])
    return bool(np.array_equal(np.asarray(K1, np.float64)[i], np.asarray(K2, np.float64)[i]))


def in_camera(f: FrameFeatures, K: np.ndarray) -> FrameFeatures:
    """Frame ``f`` as seen through pinhole camera ``K``: the same rays (its 3-D points unchanged, in its camera
    frame), its keypoints moved to K's pixels (u' = fx' (u - cx) / fx + cx'), its stereo constant fx * baseline
    and its pixel noise scaled by fx' / fx. ``f`` itself when it has no camera of its own or has K's.
    Both cameras must be undistorted pinholes (the readers rectify)."""
    if f.camera is None or same_camera(f.camera, K):
        return f
    Ks, Kt = np.asarray(f.camera, np.float64), np.asarray(K, np.float64)
    rx, ry = Kt[0, 0] / Ks[0, 0], Kt[1, 1] / Ks[1, 1]
    kp = np.asarray(f.keypoints, np.float64)
    moved = np.stack([(kp[:, 0] - Ks[0, 2]) * rx + Kt[0, 2], (kp[:, 1] - Ks[1, 2]) * ry + Kt[1, 2]], 1)
    return replace(f, keypoints=moved.astype(np.float32), fb=None if f.fb is None else f.fb * rx,
                   camera=Kt.copy(), px_scale=f.px_scale * 0.5 * (rx + ry))


@dataclass
class VerificationResult:
    accepted: bool
    reason: str = ""
    T_ab: np.ndarray = field(default_factory=lambda: np.eye(4))
    scale: float = 1.0
    matches: int = 0
    inliers: int = 0
    inlier_ratio: float = 0.0
    information: np.ndarray | None = None
    pairs: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.int64))  # inlier (ia, ib)
    iterations: int = 0
    time_s: float = 0.0
    checks: dict = field(default_factory=dict)  # diagnostics of the checks (not on the wire)

    def to_dict(self) -> dict:
        return {"accepted": self.accepted, "reason": self.reason, "T_ab": self.T_ab.tolist(), "scale": self.scale,
                "matches": self.matches, "inliers": self.inliers, "inlier_ratio": self.inlier_ratio,
                "iterations": self.iterations, "time_s": self.time_s}


@dataclass
class VerificationParams:
    ratio: float = 0.9
    max_hamming: int = 80
    mutual: bool = True
    min_matches: int = 12
    min_initial_inliers: int = 8  # RANSAC on descriptor matches, before guided matching
    min_inliers: int = 20  # after guided matching and refinement
    # Sim(3) (a monocular side, scale free: 7 dof that aliased places fit more easily): ORB-SLAM's 40
    min_inliers_sim3: int = 40
    guided_radius_px: float = 4.0  # search radius (times the octave scale) for guided matching
    guided_max_hamming: int = 90
    min_inlier_ratio: float = 0.0
    fix_scale: bool = True  # stereo: SE(3), reject when the free scale is far from 1
    max_scale_deviation: float = 0.05
    confidence: float = 0.999
    max_iterations: int = 300
    batch: int = 64
    min_spread_m: float = 0.05  # inlier points must span more than this in 2 directions
    # reject estimates whose predicted error (sqrt of the covariance's trace, 1 sigma) exceeds these: metric
    # SE(3) (both sides stereo: within a closure's 5 cm tolerance), Sim(3) in frame a's units
    max_sigma_t_m: float = 0.05
    max_sigma_t_sim3: float = 0.5
    max_sigma_r_deg: float = 2.0
    # metric SE(3): the translation's bound is the larger of max_sigma_t_m and this share of the pose's own
    # translation length (a wide-baseline pose's error grows with the cameras' distance), such a pose confirmed by
    # a second search; 0: off (the default). 0.05 meets the renders' wide-angle targets but costs the real test
    # half's precision and the protocol's accuracy (benchmarks/results/README.md, issue 36, deliver 3)
    max_sigma_t_rel: float = 0.0
    seed: int = 0
    ba_max_points: int = 600  # the final stereo bundle adjustment uses at most this many inliers
    ba_iterations: int = 4
    # issue 36's checks (place_recognition.verification.checks): a second pose from the matches the first does
    # not explain, rejected when it explains >= second_ratio x as many and lies over second_min_t_m /
    # second_min_deg away (0: off); the pose re-estimated on each half of the inliers, the covariance widened by
    # their disagreement when its chi-square (6 dof) exceeds split_chi2 (inf: off)
    second_ratio: float = 0.5
    second_min_t_m: float = 0.15
    second_min_deg: float = 2.0
    split_chi2: float = 22.46
    # both checks in Sim(3) too (a monocular side): off by default, not yet measured on the monocular protocol
    checks_sim3: bool = False
    # the visibility check: reject when of the candidate's (a's) points the pose puts inside the query's (b's)
    # image and in front of it, and of b's points in a's image, the larger share matched as inliers is under
    # min_visibility (0: off); the coverage check: reject when the inliers occupy under min_coverage of the
    # grid cells a's keypoints occupy (0: off). Both set on the real EuRoC tuning half (how, and the values
    # behind them: benchmarks/results/README.md, issue 36's second pass)
    min_visibility: float = 0.035
    min_coverage: float = 0.135
    # a systematic floor added to every accepted pose's covariance (per axis, 1 sigma): what the measurement
    # model leaves out; the gate above applies to the covariance without it. From the tuning half (every
    # feature, default gate): the mean excess of the squared error over the predicted variance, rounded up
    # (benchmarks/results/README.md, issue 36's second pass)
    floor_t_m: float = 0.01
    floor_deg: float = 0.2
    # metric SE(3): in the pose's information, at most this many inliers per cell of an 8 x 6 grid over the candidate's
    # keypoints count as independent observations (one in a cell of n > cell_inliers counts cell_inliers / n; 0:
    # every inlier). Errors shared by many inliers of one small patch (a checkerboard's corners, one textured
    # plane) do not average down as 1 / N: a pose fixed by one dense patch is less certain than its inlier count
    # says. 30 from the real tuning pairs (benchmarks/results/README.md, issue 36)
    cell_inliers: int = 30
    # both frames stereo (SE(3)): a correspondence is an inlier of a pose only when the point moved into the other
    # frame has that frame's measured disparity too (fitting._disparity_agrees), not only its keypoint
    disparity_gate: bool = True
    # the candidate's local map (FrameFeatures.local_map; issue 36, deliver 2): after the first pose its points
    # are matched by projection and the pose refined on them too; the alias test rejects when, of the local
    # map's points the pose puts in the query's image, the share matched is under local_map_min_share x the
    # candidate frame's own share (0: off), counted when at least local_map_min_view of them are in view
    local_map_min_share: float = 0.0
    local_map_min_view: int = 30
    # a local-map point within this many px (in the candidate's image) of one of its own keypoints with depth,
    # at a depth within 10 %, is that keypoint's point seen again and left out
    local_map_dedup_px: float = 3.0
