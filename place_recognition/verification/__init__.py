"""Geometric verification of a loop candidate: descriptor matching + Sim(3)/SE(3) RANSAC.

Inputs are two frames' features as plain arrays: keypoints (N, 2) px,
octaves (N,), descriptors (N, 32) uint8, 3-D points (N, 3) in the camera
frame (stereo-triangulated; NaN where no depth), and the camera matrix K.

1. Matching: Hamming nearest neighbours (OpenCV), ratio test, mutual check,
   optionally only between descriptors that share a vocabulary node
   (DBoW2's direct index); only points with depth in both frames take part.
2. RANSAC: minimal 3-point Umeyama hypotheses (batched), inliers by
   reprojection into BOTH images with a threshold from each keypoint's octave
   (chi-square 2 dof at 0.95 times the octave's variance, widened by each
   point's stereo depth uncertainty), adaptive iteration count; each new best
   hypothesis is refit on its inliers while that gains inliers (LO-RANSAC).
3. Refinement: depth-weighted Umeyama on the inliers (then PnP in stereo mode),
   one round of guided matching by projection, then a pose refinement minimising the
   reprojection error: when both frames are stereo (``fb`` known), a two-view
   stereo bundle adjustment (the pose and every inlier's 3-D point, observed
   as (u_left, u_right, v) in both frames, Huber-robust; depth errors of the
   single-frame triangulations would otherwise bias the pose) with its Schur
   complement as the information matrix; in Sim(3) (a monocular side) the
   similarity minimising the reprojection errors in both images with the map
   points fixed (ORB-SLAM's Sim3 optimisation), at least ``min_inliers_sim3``
   inliers, and J^T J of those residuals as the information.
4. A pose whose information predicts an error (1 sigma, the square root of the covariance's trace) over
   ``max_sigma_t_m`` (metric, both frames stereo, or ``max_sigma_t_rel`` of the pose's translation length
   when that is larger; ``max_sigma_t_sim3`` in Sim(3)) or ``max_sigma_r_deg`` is rejected as poorly
   constrained. A pose accepted over ``max_sigma_t_m`` stands only when a second search, its samples near
   points first, finds it too (within ``second_min_t_m`` / ``second_min_deg``; else rejected as unstable).
5. Checks (``checks``; SE(3) between stereo frames, Sim(3) only with ``checks_sim3``): the pose re-estimated
   on each image half of the inliers widens the covariance by their disagreement when it exceeds their own
   covariances (before step 4's bound); RANSAC again on the descriptor matches the pose does not explain
   rejects the place as ambiguous when a clearly different pose explains nearly as many.

6. The candidate's local map (``FrameFeatures.local_map``, :class:`LocalMap`: its robot's neighbouring
   keyframes' points in its coordinates; ORB-SLAM's loop-closing local map): after the first pose (RANSAC and
   its refit) its points join the guided matching by projection, and the refinement, the information and the
   checks run on a's own and the local map's inliers together; the alias test (``local_map_min_share``) rejects
   a pose under which the local map's points in the query's view match far less often than a's own.

``T_ab`` maps points from frame b's camera into frame a's: x_a = T_ab x_b.
Rejections carry a reason and never raise on degenerate data.

Modules, one concern each: ``records`` (the features, parameters and result), ``matching`` (descriptor and
guided matching), ``fitting`` (Umeyama, the inlier gate, LO-RANSAC), ``checks`` (step 5), ``stereo_ba`` (the
two-view stereo BA and its information), ``sim3`` (the Sim(3) refinement), ``pipeline`` (:func:`verify`).
"""

from place_recognition.verification.fitting import umeyama_batch
from place_recognition.verification.matching import guided_pairs, hamming_distances, match_descriptors
from place_recognition.verification.pipeline import POORLY_CONSTRAINED, verify, with_local_map
from place_recognition.verification.records import (
    CHI2_2_95,
    DISPARITY_SIGMA_PX,
    GUIDED_K,
    MONO_DEPTH_SIGMA_REL,
    SCALE_FACTOR,
    FrameFeatures,
    LocalMap,
    VerificationParams,
    VerificationResult,
    in_camera,
    same_camera,
)
from place_recognition.verification.sim3 import _information, sim3_refine
from place_recognition.verification.stereo_ba import stereo_pose_information, stereo_two_view_ba

__all__ = ["CHI2_2_95", "DISPARITY_SIGMA_PX", "GUIDED_K", "MONO_DEPTH_SIGMA_REL", "POORLY_CONSTRAINED",
           "SCALE_FACTOR", "FrameFeatures", "LocalMap", "VerificationParams",
           "VerificationResult", "_information", "in_camera", "same_camera", "guided_pairs", "hamming_distances",
           "match_descriptors",
           "sim3_refine",
           "stereo_pose_information", "stereo_two_view_ba", "umeyama_batch", "verify", "with_local_map"]
