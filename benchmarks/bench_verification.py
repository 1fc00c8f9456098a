"""One geometric verification (matching + RANSAC + refinement) on real KITTI features, 2000 per frame.

Target (issue 6): under 15 ms. Also times the stereo front end (features + stereo matching) per frame, and
(issue 36) the verification with its checks (second hypothesis, split halves, visibility, coverage, the
covariance floor) against the same verification with them off (``CHECKS_OFF``: the verification before them),
interleaved in one run, on these KITTI pairs and on the real EuRoC V1_01 revisit pairs (every feature); and
the verification with the candidate's local map (issue 36, deliver 2: its two preceding KITTI frames, its
adjacent EuRoC sparse frames, each placed by our own stereo verification) against it without, interleaved;
and (issue 36, deliver 3) the relative precision gate (the configured ``max_sigma_t_rel``, 0.05 when it is off)
against ``max_sigma_t_rel`` 0, interleaved; and (issue 36) the disparity gate (``disparity_gate``) against the
keypoint gate alone and the cell cap (``cell_inliers``) against every inlier counted, together, interleaved, on
the same pairs.
"""

from __future__ import annotations

import dataclasses
import os
import time
from pathlib import Path

import numpy as np
from _common import ROOT, save, timeit

from mrslam.io import KittiSequence
from mrslam.vo.stereo import stereo_features
from place_recognition.verification import FrameFeatures, LocalMap, VerificationParams, match_descriptors, verify

CHECKS_OFF = dict(second_ratio=0.0, split_chi2=float("inf"), min_visibility=0.0, min_coverage=0.0, floor_t_m=0.0,
                  floor_deg=0.0)


def checks_ratio(jobs, params: VerificationParams, repeat: int = 3, off_changes: dict | None = None) -> dict:
    """Time ``verify(a, b, K, params)`` over ``jobs`` [(a, b, K)] with the checks on and off (``off_changes``:
    what 'off' changes, default ``CHECKS_OFF``), interleaved."""
    off = dataclasses.replace(params, **(CHECKS_OFF if off_changes is None else off_changes))
    ts = {"on": [], "off": []}
    for _ in range(repeat):
        for a, b, K in jobs:
            for name, p in (("off", off), ("on", params)):
                t0 = time.perf_counter()
                verify(a, b, K, p)
                ts[name].append(time.perf_counter() - t0)
    return {"on_ms_total": 1e3 * sum(ts["on"]), "off_ms_total": 1e3 * sum(ts["off"]),
            "ratio_of_totals": sum(ts["on"]) / sum(ts["off"]),
            "median_ratio": float(np.median(ts["on"]) / np.median(ts["off"])), "verifications": len(ts["on"])}


def local_map_ratio(jobs, params: VerificationParams, repeat: int = 3) -> dict:
    """Time ``verify(a, b, K, params)`` over ``jobs`` [(a, b, K, local map)] with and without the local map,
    interleaved (the local map's construction is the candidate robot's lookup, not timed here)."""
    ts = {"on": [], "off": []}
    for _ in range(repeat):
        for a, b, K, lm in jobs:
            for name, m in (("off", None), ("on", lm)):
                t0 = time.perf_counter()
                verify(a, b, K, params, local_map=m)
                ts[name].append(time.perf_counter() - t0)
    return {"on_ms_total": 1e3 * sum(ts["on"]), "off_ms_total": 1e3 * sum(ts["off"]),
            "ratio_of_totals": sum(ts["on"]) / sum(ts["off"]),
            "median_ratio": float(np.median(ts["on"]) / np.median(ts["off"])), "verifications": len(ts["on"])}


def placed(cand: FrameFeatures, neighbours: list[FrameFeatures], K, params) -> LocalMap:
    """The local map of ``neighbours``, each placed by our own verification of the candidate against it."""
    views = []
    for f in neighbours:
        r = verify(cand, f, K, params)
        if r.accepted:
            cov = np.linalg.inv(r.information)
            views.append((f, r.T_ab, float(np.sqrt(np.trace(cov[3:6, 3:6]))),
                          float(np.degrees(np.sqrt(np.trace(cov[:3, :3]))))))
    return LocalMap.of(views)


def euroc_jobs(data: str, local_map: bool = False) -> list:
    from mrslam.config import load_config
    from mrslam.io import EurocSequence
    from mrslam.keyframes import frame_features

    d = Path(data) / "euroc" / "V1_01_sparse"
    cfg = load_config(None, [])
    seq = EurocSequence.open(d)
    pairs = [tuple(int(x) for x in ln.split()[:2]) for ln in (d / "revisit_pairs.txt").read_text().splitlines()
             if ln.strip() and not ln.startswith("#")]
    if not local_map:
        F = {i: frame_features(seq, i, cfg) for p in pairs for i in p}
        return [(F[i], F[j], seq.calib.K) for i, j in pairs]
    from mrslam.keyframes import verification_params

    ids = [int(i) for i in seq.frame_ids]
    F = {i: frame_features(seq, i, cfg) for i in ids}
    params = verification_params(cfg)
    out = []
    for i, j in pairs:
        x = ids.index(i)
        nb = [F[ids[y]] for y in (x - 1, x + 1) if 0 <= y < len(ids)]
        out.append((F[i], F[j], seq.calib.K, placed(F[i], nb, seq.calib.K, params)))
    return out


def main() -> None:
    data = os.environ.get("MRSLAM_DATA", str(ROOT.parent / "shared" / "data"))
    seq = KittiSequence.open(f"{data}/kitti", "00")
    frames = {i: seq.read(i) for i in (0, 3, 4, 5, 8, 9, 10)}
    feat_t = timeit(lambda: stereo_features(frames[0].left, frames[0].right, seq.calib), repeat=10)
    F = {}
    for i, f in frames.items():
        sf = stereo_features(f.left, f.right, seq.calib)
        F[i] = FrameFeatures(sf.keypoints, sf.octaves, sf.descriptors, sf.points, depth_sigma=sf.depth_sigma,
                              fb=seq.calib.fx * seq.calib.baseline)
    rows = {}
    for i, j in ((0, 5), (0, 10)):
        r = verify(F[i], F[j], seq.calib.K)
        t = timeit(lambda i=i, j=j: verify(F[i], F[j], seq.calib.K), repeat=50)
        # the OpenCV descriptor matching alone (knn + ratio + mutual), in the same run: a machine-speed yardstick
        da = np.flatnonzero(np.isfinite(F[i].points[:, 2]))
        db = np.flatnonzero(np.isfinite(F[j].points[:, 2]))
        tm = timeit(lambda da=da, db=db, i=i, j=j: match_descriptors(F[i].descriptors[da], F[j].descriptors[db],
                                                                      0.9, 80), repeat=50)
        rows[f"{i}-{j}"] = {"accepted": r.accepted, "matches": r.matches, "inliers": r.inliers,
                            "verify_ms": t["median_s"] * 1e3, "verify_min_ms": t["min_s"] * 1e3,
                            "matching_ms": tm["median_s"] * 1e3, "ratio_to_matching": t["median_s"] / tm["median_s"]}
        print(f"frames {i}-{j}: {'accepted' if r.accepted else r.reason}, {r.matches} matches, {r.inliers} inliers,"
              f" verification {t['median_s'] * 1e3:.1f} ms median, {t['min_s'] * 1e3:.1f} ms min (target < 15 ms);"
              f" descriptor matching alone {tm['median_s'] * 1e3:.1f} ms (verification = "
              f"{t['median_s'] / tm['median_s']:.2f}x matching)")
    print(f"stereo features (2000 ORB left + right, stereo matching, sub-pixel): {feat_t['median_s'] * 1e3:.1f} ms "
          f"per frame; {int(np.isfinite(F[0].points[:, 2]).sum())} of {len(F[0].keypoints)} with depth")
    from mrslam.config import load_config
    from mrslam.keyframes import verification_params

    params = verification_params(load_config(None, []))
    checks = {"kitti": checks_ratio([(F[i], F[j], seq.calib.K) for i, j in ((0, 5), (0, 10))], params, repeat=20),
              "euroc_revisits": checks_ratio(euroc_jobs(data), params)}
    for k, c in checks.items():
        print(f"issue 36 checks, {k}: {c['verifications']} verifications, {c['on_ms_total']:.0f} ms with the checks "
              f"against {c['off_ms_total']:.0f} ms without (ratio {c['ratio_of_totals']:.2f}; of the medians "
              f"{c['median_ratio']:.2f}; target <= 1.5)")
    # issue 36, deliver 3: the gate relative to the pose's length against the absolute one alone (a pose it
    # accepts runs the checks after the gate, one it rejects may be searched again near first)
    rel = dataclasses.replace(params, max_sigma_t_rel=params.max_sigma_t_rel or 0.05)  # (off by default)
    gate = {"kitti": checks_ratio([(F[i], F[j], seq.calib.K) for i, j in ((0, 5), (0, 10))], rel, repeat=20,
                                  off_changes={"max_sigma_t_rel": 0.0}),
            "euroc_revisits": checks_ratio(euroc_jobs(data), rel, off_changes={"max_sigma_t_rel": 0.0})}
    for k, c in gate.items():
        print(f"issue 36 relative gate, {k}: {c['verifications']} verifications, {c['on_ms_total']:.0f} ms with "
              f"max_sigma_t_rel {rel.max_sigma_t_rel} against {c['off_ms_total']:.0f} ms with 0 (ratio "
              f"{c['ratio_of_totals']:.2f}; of the medians {c['median_ratio']:.2f}; target <= 1.5)")
    # issue 36: the inlier gate with the disparity and the cell cap (the default) against the keypoints alone and
    # every inlier counted
    dg_on = dataclasses.replace(params, disparity_gate=True, cell_inliers=params.cell_inliers or 30)
    dg_off = {"disparity_gate": False, "cell_inliers": 0}
    dgate = {"kitti": checks_ratio([(F[i], F[j], seq.calib.K) for i, j in ((0, 5), (0, 10))], dg_on, repeat=20,
                                   off_changes=dg_off),
             "euroc_revisits": checks_ratio(euroc_jobs(data), dg_on, off_changes=dg_off)}
    for k, c in dgate.items():
        print(f"issue 36 disparity gate and cell cap {dg_on.cell_inliers}, {k}: {c['verifications']} verifications, "
              f"{c['on_ms_total']:.0f} ms with them against {c['off_ms_total']:.0f} ms without (ratio "
              f"{c['ratio_of_totals']:.2f}; of the medians {c['median_ratio']:.2f}; target <= 1.5)")
    # the candidate (5, 10) with its two preceding frames as its local map, the query 0
    kitti_lm = [(F[c], F[0], seq.calib.K, placed(F[c], [F[c - 2], F[c - 1]], seq.calib.K, params)) for c in (5, 10)]
    lmt = {"kitti": local_map_ratio(kitti_lm, params, repeat=20),
           "euroc_revisits": local_map_ratio(euroc_jobs(data, local_map=True), params)}
    for k, c in lmt.items():
        print(f"issue 36 local map, {k}: {c['verifications']} verifications, {c['on_ms_total']:.0f} ms with the "
              f"candidate's local map against {c['off_ms_total']:.0f} ms without (ratio {c['ratio_of_totals']:.2f}; "
              f"of the medians {c['median_ratio']:.2f}; target <= 1.5)")
    save("verification", {"pairs": rows, "stereo_features_ms": feat_t["median_s"] * 1e3, "checks_time": checks,
                          "relative_gate_time": gate, "local_map_time": lmt, "disparity_gate_time": dgate})


if __name__ == "__main__":
    main()
