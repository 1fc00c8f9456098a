"""Multi-robot mapping in one process: VO per robot, place recognition by scheme, verification,
pose-graph alignment. The reference for the networked runtime and the engine behind ``mrslam demo``.

Add-queries are replayed in the order of each keyframe's time since its robot's start (the robots
of the paper's protocol drive their parts at the same time), ties by robot id, so results are
deterministic.
"""

from __future__ import annotations

import csv
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from backend.graph import Closure, PoseGraph
from mrslam.config import Config
from mrslam.io import Trajectory, write_kitti, write_tum
from mrslam.io.atomic import atomic_open, write_json_atomic
from mrslam.metrics import ate
from mrslam.vo.keyframe import Keyframe
from mrslam.vo.tracker import StereoVO
from place_recognition.bow import BowVector, bow_from_words
from place_recognition.candidates import Candidate
from place_recognition.schemes import InProcessFleet
from place_recognition.verification import FrameFeatures, VerificationParams, VerificationResult, verify
from place_recognition.vocabulary import VocabularyTree

#: bytes per feature of a verification query: keypoint 2 x f32, octave u8, descriptor 32 B,
#: landmark 3 x f32, depth sigma f32 (the paper's model: 52 B; see Table II)
FEATURE_BYTES = 8 + 1 + 32 + 12 + 4
VQ_HEADER = 64


def verification_query_bytes(kf: Keyframe) -> int:
    return VQ_HEADER + FEATURE_BYTES * len(kf.keypoints)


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


def features_of(kf: Keyframe) -> FrameFeatures:
    return FrameFeatures(kf.keypoints, kf.octaves, kf.descriptors, kf.points_cam, depth_sigma=kf.depth_sigma)


@dataclass
class RobotRun:
    robot: int
    frames: np.ndarray  # dataset frame numbers it was given
    keyframes: list[Keyframe]
    frame_poses: dict[int, np.ndarray]  # frame -> T_odom_cam
    frame_kf: dict[int, int]  # frame -> index of its reference keyframe (for non-keyframe placement)
    t0: float
    vo_seconds: float
    events: list = field(default_factory=list)


def run_robot_vo(seq, robot: int, frames: np.ndarray, cfg: Config, voc: VocabularyTree) -> RobotRun:
    vo = StereoVO(seq.calib, cfg.vo, robot=robot, on_keyframe=bow_hook(voc))
    poses, ref = {}, {}
    for i in frames:
        r = vo.process(seq.read(int(i)))
        if r.T_odom_cam is not None:
            poses[int(i)] = r.T_odom_cam
            ref[int(i)] = len(vo.keyframes) - 1
    t0 = float(seq.times_all[frames[0]]) if hasattr(seq, "times_all") else float(seq.times[frames[0]])
    return RobotRun(robot, frames, vo.keyframes, poses, ref, t0, vo.stats.seconds, vo.stats.events)


@dataclass
class ClosureRecord:
    query_robot: int
    query_kf: int
    cand_robot: int
    cand_kf: int
    result: VerificationResult
    status: str = "verified"  # verified | rejected-verification | accepted | rejected-backend
    reason: str = ""


def run_place_recognition(runs: list[RobotRun], cfg: Config, K: np.ndarray, scheme: str | None = None,
                          verify_candidates: bool = True) -> tuple[InProcessFleet, list[ClosureRecord], dict]:
    """Replay every keyframe as an add-query; verify the candidates where the scheme sends the full query."""
    pr = cfg.place_recognition
    kfs = {(r.robot, k.index): k for r in runs for k in r.keyframes}
    vparams = VerificationParams(ratio=cfg.verification.ratio, max_hamming=cfg.verification.max_hamming,
                                 min_matches=cfg.verification.min_matches, min_inliers=cfg.verification.min_inliers,
                                 fix_scale=cfg.verification.stereo_fix_scale,
                                 max_scale_deviation=cfg.verification.max_scale_deviation)
    records: list[ClosureRecord] = []
    timing = {"verify_s": 0.0, "verifications": 0}

    def verifier(qr: int, qk: int, c: Candidate) -> bool:
        if not verify_candidates:
            return False
        t = time.perf_counter()
        res = verify(features_of(kfs[(c.robot, c.frame)]), features_of(kfs[(qr, qk)]), K, vparams)
        timing["verify_s"] += time.perf_counter() - t
        timing["verifications"] += 1
        records.append(ClosureRecord(qr, qk, c.robot, c.frame, res,
                                     "verified" if res.accepted else "rejected-verification", res.reason))
        return res.accepted

    fleet = InProcessFleet(len(runs), scheme or pr.scheme, top_k=pr.top_k, verifier=verifier,
                           min_score=pr.min_score)
    order = sorted((k.t - r.t0, r.robot, k.index) for r in runs for k in r.keyframes)
    index_of = {r.robot: i for i, r in enumerate(runs)}
    for _dt, robot, ki in order:
        kf = kfs[(robot, ki)]
        fleet.add_keyframe(index_of[robot], ki, _dt, keyframe_bow(kf), verification_query_bytes(kf))
    return fleet, records, timing


def align(runs: list[RobotRun], records: list[ClosureRecord], cfg: Config):
    b = cfg.backend
    g = PoseGraph(odom_sigma_t=b.odometry_sigma_t, odom_sigma_r_deg=b.odometry_sigma_r_deg)
    for r in runs:
        if r.keyframes:
            g.add_chain(r.robot, np.array([k.index for k in r.keyframes]),
                        np.array([k.T_odom_cam for k in r.keyframes]), np.array([k.segment for k in r.keyframes]))
    ok = [c for c in records if c.status == "verified"]
    for i, c in enumerate(ok):
        # verify(a = candidate, b = query): T_ab maps the query's camera into the candidate's
        g.add_closure(Closure(c.cand_robot, c.cand_kf, c.query_robot, c.query_kf, c.result.T_ab, None, id=i,
                              inliers=c.result.inliers))
    res = g.optimize(robust=b.robust, pcm=b.pcm)
    for rep, c in zip(res.closures, ok, strict=True):
        c.status = "accepted" if rep.status == "accepted" else "rejected-backend"
        c.reason = rep.reason
    return g, res


def place_frames(run: RobotRun, kf_poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every tracked frame in the optimised frame: its VO pose relative to its keyframe, applied to the
    keyframe's optimised pose."""
    frames = sorted(run.frame_poses)
    out = []
    for f in frames:
        k = run.keyframes[run.frame_kf[f]]
        out.append(kf_poses[run.frame_kf[f]] @ np.linalg.inv(k.T_odom_cam) @ run.frame_poses[f])
    return np.asarray(frames), np.asarray(out)


def write_outputs(out: Path, seq, runs: list[RobotRun], res, records: list[ClosureRecord], report: dict) -> None:
    from backend.keys import robot_char

    merged_f, merged_P = [], []
    for r in runs:
        if r.robot not in res.poses:
            continue
        fr, P = place_frames(r, res.poses[r.robot][1])
        t = Trajectory(P, seq.times_all[fr] if hasattr(seq, "times_all") else seq.times[fr])
        write_kitti(out / f"robot_{robot_char(r.robot)}.kitti.txt", t)
        write_tum(out / f"robot_{robot_char(r.robot)}.tum.txt", t)
        if res.aligned(r.robot):
            merged_f.append(fr)
            merged_P.append(P)
    if merged_f:
        f = np.concatenate(merged_f)
        P = np.concatenate(merged_P)
        o = np.argsort(f, kind="stable")
        write_kitti(out / "merged.kitti.txt", Trajectory(P[o]))
        np.savetxt(out / "merged.frames.txt", f[o], fmt="%d")
    with atomic_open(out / "closures.csv") as fh:
        w = csv.writer(fh)
        w.writerow(["query_robot", "query_keyframe", "candidate_robot", "candidate_keyframe", "status", "reason",
                    "inliers", "matches", *[f"T{i}{j}" for i in range(3) for j in range(4)]])
        for c in records:
            T = c.result.T_ab
            w.writerow([c.query_robot, c.query_kf, c.cand_robot, c.cand_kf, c.status, c.reason, c.result.inliers,
                        c.result.matches, *[f"{v:.6f}" for v in T[:3, :4].ravel()]])
    write_json_atomic(out / "report.json", report)


def evaluate_alignment(seq, runs: list[RobotRun], res) -> dict:
    """ATE of keyframes: odometry only (every robot from its own origin) and aligned (merged)."""
    if getattr(seq, "gt", None) is None:
        return {}
    gt_all = seq.gt.poses
    est_al, gt_al, est_odo = [], [], []
    aligned = [r for r in runs if r.keyframes and res.aligned(r.robot)]
    for r in aligned:
        fr = np.array([k.frame for k in r.keyframes])
        est_al.append(res.poses[r.robot][1][:, :3, 3])
        gt_al.append(gt_all[fr, :3, 3])
        est_odo.append(np.array([k.T_odom_cam[:3, 3] for k in r.keyframes]))
    if not aligned:
        return {"robots_aligned": []}
    G = np.concatenate(gt_al)
    return {"robots_aligned": [r.robot for r in aligned],
            "ate_aligned_m": ate(G, np.concatenate(est_al)),
            "ate_odometry_only_m": ate(G, np.concatenate(est_odo))}


def _vo_job(args):
    root, sequence, robot, frames, cfg, voc_path = args
    from mrslam.io import KittiSequence

    seq = KittiSequence.open(root, sequence)
    return run_robot_vo(seq, robot, frames, cfg, VocabularyTree.load(voc_path))


def run_fleet_vo(root, sequence: str, parts: list, cfg: Config, voc_path, workers: int = 2) -> list[RobotRun]:
    """VO of every robot's part, in worker processes."""
    import multiprocessing as mp

    jobs = [(str(root), sequence, r, np.arange(p.start, p.stop), cfg, str(voc_path)) for r, p in enumerate(parts)]
    if workers <= 1:
        return [_vo_job(j) for j in jobs]
    with mp.get_context("spawn").Pool(workers) as pool:
        return pool.map(_vo_job, jobs)
