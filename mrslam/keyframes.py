"""Keyframe helpers shared by the robot processes and the tools: the BoW hook on VO keyframes, a
keyframe's BoW vector and its features for verification."""

from __future__ import annotations

import numpy as np

from mrslam.query import Payload
from mrslam.vo.keyframe import Keyframe
from place_recognition.bow import BowVector, bow_from_words
from place_recognition.schemes import Selection
from place_recognition.verification import FrameFeatures, LocalMap, VerificationParams
from place_recognition.vocabulary import VocabularyTree


def keyframe_bow(kf: Keyframe) -> BowVector:
    return BowVector(kf.extra["bow_words"], kf.extra["bow_weights"])


def bow_hook(voc: VocabularyTree):
    """A VO keyframe hook that adds word ids and the BoW vector (place recognition's input)."""

    def hook(kf: Keyframe) -> None:
        words = voc.quantize(kf.descriptors) if len(kf.descriptors) else np.zeros(0, np.int64)
        bow = bow_from_words(words, voc.weights)
        kf.extra["words"] = words.astype(np.int32)
        kf.extra["bow_words"] = bow.words
        kf.extra["bow_weights"] = bow.weights

    return hook


def is_mono(kf: Keyframe) -> bool:
    """A monocular keyframe: its points are in its segment's unknown scale."""
    return bool(kf.extra.get("mono", False))


def stereo_fb(kf: Keyframe, fb: float | None) -> float:
    """The stereo constant fx * baseline to use with this keyframe's points: 0 for a monocular one."""
    return 0.0 if is_mono(kf) or not fb else float(fb)


def features_of(kf: Keyframe, fb: float | None = None) -> FrameFeatures:
    """A keyframe's features for verification; ``fb`` = fx * baseline of its stereo camera (ignored for a
    monocular keyframe)."""
    return FrameFeatures(kf.keypoints, kf.octaves, kf.descriptors, kf.points_cam, depth_sigma=kf.depth_sigma,
                         fb=stereo_fb(kf, fb) or None)


def local_map_of(kf: Keyframe, get, k: int, fb: float | None = None, sigma_t_m: float = 0.01,
                 sigma_deg: float = 0.2) -> LocalMap | None:
    """Keyframe ``kf``'s local map in its robot's own map: the points of its ``k`` preceding keyframes of the
    same segment (``get(index)``: a keyframe of that map or None), moved into kf's camera frame by the VO poses
    (a monocular segment's in its own unit), the j-th placed with j x (``sigma_t_m``, ``sigma_deg``) of error.
    Only preceding keyframes: they exist wherever kf does, so a networked robot and the replay build the same
    map. None when there are none (or ``k`` is 0)."""
    views = []
    inv = np.linalg.inv(np.asarray(kf.T_odom_cam, np.float64))
    for j, i in enumerate(range(kf.index - 1, kf.index - 1 - k, -1), 1):
        n = get(i) if i >= 0 else None
        if n is None or n.segment != kf.segment or is_mono(n) != is_mono(kf):
            break
        views.append((features_of(n, fb), inv @ np.asarray(n.T_odom_cam, np.float64), j * sigma_t_m, j * sigma_deg))
    return LocalMap.of(views) if views else None


def features_with_local_map(kf: Keyframe, get, k: int, fb: float | None = None, sigma_t_m: float = 0.01,
                            sigma_deg: float = 0.2) -> FrameFeatures:
    """:func:`features_of` with the keyframe's local map (:func:`local_map_of`) when ``k`` > 0."""
    f = features_of(kf, fb)
    if k > 0:
        f.local_map = local_map_of(kf, get, k, fb, sigma_t_m, sigma_deg)
    return f


def verification_params(cfg) -> VerificationParams:
    """The configuration's [verification] section as the library's parameters."""
    v = cfg.verification
    return VerificationParams(ratio=v.ratio, max_hamming=v.max_hamming, min_matches=v.min_matches,
                              min_inliers=v.min_inliers, min_inliers_sim3=v.min_inliers_sim3,
                              fix_scale=v.stereo_fix_scale,
                              max_scale_deviation=v.max_scale_deviation, max_sigma_t_m=v.max_sigma_t_m,
                              max_sigma_t_sim3=v.max_sigma_t_sim3, max_sigma_r_deg=v.max_sigma_r_deg,
                              max_sigma_t_rel=v.max_sigma_t_rel,
                              second_ratio=v.second_ratio, second_min_t_m=v.second_min_t_m,
                              second_min_deg=v.second_min_deg, split_chi2=v.split_chi2,
                              min_visibility=v.min_visibility, min_coverage=v.min_coverage,
                              floor_t_m=v.floor_t_m, floor_deg=v.floor_deg,
                              cell_inliers=v.cell_inliers, disparity_gate=v.disparity_gate,
                              local_map_min_share=v.local_map_min_share)


def payload_of(cfg, *, kind: str | None = None, features: int | None = None,
               second_round: int | None = None) -> Payload:
    """The configuration's full-query payload (``kind``, ``features``, ``second_round``: a protocol variant's
    own instead of the configuration's). The progressive second round is a lean query's only."""
    pr = cfg.place_recognition
    kind = pr.full_query if kind is None else kind
    lean = kind == "lean"
    second = pr.second_round_min_inliers if second_round is None else second_round
    return Payload(kind, pr.full_query_features if features is None else features, second if lean else 0,
                   pr.second_round_features if lean else 0)


def as_received(f: FrameFeatures, K: np.ndarray, payload: Payload) -> FrameFeatures:
    """A query keyframe's features as the receiver of its full query rebuilds them under ``payload`` (the
    lean subset, float16 depths, 1/16 px keypoints): what the candidate's robot verifies against."""
    from mrslam.query import full_query_of

    return full_query_of(0, 0, 0.0, 0.0, f.keypoints, f.octaves, f.descriptors, f.points, f.fb or 0.0,
                         payload=payload, K=K).features


def selection_params(cfg, ordered: bool = False) -> Selection:
    """The configuration's candidate selection (at the receiver of a full query); ``ordered``: a runner's
    robot in replay order, whose next add-queries may start while full queries are out (Selection.ordered)."""
    pr = cfg.place_recognition
    return Selection(min_score=pr.min_score, intra_robot=pr.intra_robot, intra_exclusion_s=pr.intra_exclusion_s,
                     ordered=ordered)


def frame_features(seq, i: int, cfg):
    """Stereo features of one frame as the verification library's FrameFeatures."""
    from mrslam.vo.stereo import stereo_features

    f = seq.read(i)
    if f.right is None:
        from mrslam.errors import DatasetError

        raise DatasetError(f"{getattr(seq, 'seq_dir', seq)}: no right camera (image_1): verifying single frames needs "
                           "stereo depth; monocular keyframes are verified by mrslam run --mono")
    sf = stereo_features(f.left, f.right, seq.calib, cfg.vo.n_features, cfg.vo.min_disparity, cfg.vo.max_disparity,
                         cfg.vo.fast_threshold)
    return FrameFeatures(sf.keypoints, sf.octaves, sf.descriptors, sf.points, depth_sigma=sf.depth_sigma,
                         fb=seq.calib.fx * seq.calib.baseline)


def verify_pair(cand: FrameFeatures, query: FrameFeatures, K: np.ndarray, params: VerificationParams):
    """Geometric verification of a candidate against a query: SE(3) with metric depth when both frames are
    stereo, Sim(3) (scale estimated, the paper's method) when either is monocular (no ``fb``): a stereo
    side's metric scale then anchors the mono one's."""
    import dataclasses

    from place_recognition.verification import verify

    if not (cand.fb and query.fb) and params.fix_scale:
        params = dataclasses.replace(params, fix_scale=False)
    return verify(cand, query, K, params)


def endpoint_limits(net) -> dict:
    """:class:`~mrslam.net.transport.Endpoint`'s query rate limits from ``net`` (``net.*_rate_per_s``, ``*_burst``)
    and its hedged copies (``net.hedged_copies``)."""
    return {"query_limit": (net.query_rate_per_s, net.query_burst),
            "verify_limit": (net.verify_rate_per_s, net.verify_burst), "hedge": net.hedged_copies}
