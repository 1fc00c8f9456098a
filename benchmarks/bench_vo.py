"""Stereo VO speed per robot process on one core (OpenCV limited to one thread), and accuracy.

Renders: ``--kitti ROOT`` on a KITTI-format root, e.g. the synthetic KITTI 00 from
``mrslam simulate --trajectory KITTI/poses/00.txt --out ROOT``. Target (issue 4): >= 10 frames/s.

Real KITTI (``--real``; ../shared/data or MRSLAM_DATA): 01 frames 0-50 (the highway ramp) against its ground
truth and 00 frames 0-10 against ORB-SLAM's published estimate (00's ground truth is a constant-speed fill
there): end point (% of the path), heading, ATE, path length, frames/s (images decoded first, one thread, one
CPU). ``--baseline-code DIR`` (a copy of older code: mrslam, place_recognition, backend) measures that
too in the same run, alternating, and prints the speed ratio. ``--jitter N``: only the band of each figure over
N calibrations moved in their last bits (the VO is chaotic: judge a change that is not bit-identical against
it). Targets (issue 35): 01 end point <= 1.5 %,
heading <= 0.3 deg; 00 not worse than 9.3 cm.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

import numpy as np

if "--code" in sys.argv:  # the baseline's own copy of the code, before anything imports mrslam
    sys.path.insert(0, sys.argv[sys.argv.index("--code") + 1])
import cv2  # noqa: E402
from _common import ROOT, save  # noqa: E402

if "--code" in sys.argv:
    sys.path.insert(0, sys.argv[sys.argv.index("--code") + 1])

from mrslam.config import Config  # noqa: E402
from mrslam.io import KittiSequence, read_kitti  # noqa: E402
from mrslam.metrics import ate, rotation_angle_deg  # noqa: E402
from mrslam.vo.tracker import StereoVO  # noqa: E402


def jittered(calib, seed: int, rel: float = 1e-12):
    """The calibration with fx, fy, cx, cy and the baseline each moved by a relative ``rel`` x N(0, 1): a change
    in the last bits that shows how far the VO's figures move from rounding alone (``--jitter``)."""
    import dataclasses

    rng = np.random.default_rng(seed)
    K = calib.K.astype(np.float64).copy()
    for i, j in ((0, 0), (1, 1), (0, 2), (1, 2)):
        K[i, j] *= 1 + rel * rng.standard_normal()
    return dataclasses.replace(calib, K=K, baseline=calib.baseline * (1 + rel * rng.standard_normal()))


def stretch(root: str, name: str, n: int, reference: str | None = None, repeat: int = 1, vo_cfg=None,
            jitter: int | None = None) -> dict:
    """Stereo VO over frames 0..n-1 of a real KITTI sequence against its ground truth (or ``reference``);
    ``jitter``: with the calibration moved in its last bits by this seed (:func:`jittered`)."""
    seq = KittiSequence.open(root, name)
    frames = [seq.read(int(i)) for i in seq.frame_ids[:n]]
    for f in frames:  # decode the (lazy) right images too: VO time only, like the old code's
        _ = f.right
    calib = seq.calib if jitter is None else jittered(seq.calib, jitter)
    secs = []
    for _ in range(repeat):
        vo = StereoVO(calib, vo_cfg or Config().vo)
        P = np.array([vo.process(f).T_odom_cam for f in frames])
        secs.append(vo.stats.seconds)
    G = read_kitti(reference).poses[:n] if reference else seq.groundtruth(np.arange(n)).poses
    G = np.linalg.inv(G[0]) @ G
    path = float(np.linalg.norm(np.diff(G[:, :3, 3], axis=0), axis=1).sum())
    est_path = float(np.linalg.norm(np.diff(P[:, :3, 3], axis=0), axis=1).sum())
    E = np.linalg.inv(G[-1]) @ P[-1]
    return {"frames": n, "reference": "ground truth" if reference is None else os.path.basename(reference),
            "path_m": path, "endpoint_m": float(np.linalg.norm(E[:3, 3])),
            "endpoint_pct": 100 * float(np.linalg.norm(E[:3, 3])) / path, "heading_deg": rotation_angle_deg(E),
            "path_error_pct": 100 * (est_path / path - 1), "ate_m": ate(G[:, :3, 3], P[:, :3, 3]),
            "fps": n / min(secs), "keyframes": vo.stats.keyframes, "losses": vo.stats.lost}


def keyframe_scale(root: str, name: str, n: int, windows=(0, 5), offset_px: float = 0.6) -> dict:
    """Why the scale runs long: per keyframe pair along the stretch, the estimated step over the ground truth's,
    for each local-BA window (0 = off): as tracked (the frames' poses) and as the map holds it after the BA
    (the keyframes' refined poses); beside it the ratio a disparity ``offset_px`` short would give the near
    points (depth under far_point_baselines, the ones that set the translation) that keyframe tracked:
    d / (d - offset), at their median disparity d."""
    seq = KittiSequence.open(root, name)
    frames = [seq.read(int(i)) for i in seq.frame_ids[:n]]
    for f in frames:  # decode the (lazy) right images too: VO time only, like the old code's
        _ = f.right
    G = seq.groundtruth(np.arange(n)).poses
    G = np.linalg.inv(G[0]) @ G
    out = {}
    for w in windows:
        cfg = Config().vo
        cfg.local_ba_keyframes = w
        vo = StereoVO(seq.calib, cfg)
        vo.cfg.relocalise_keyframes = n  # (every keyframe kept in vo.recent: the map's refined poses)
        P, seen = [], {}  # seen: each keyframe's tracked points as it was made (the window drops them later)
        for f in frames:
            P.append(vo.process(f).T_odom_cam)
            if vo.ba_window and id(vo.ba_window[-1]) not in seen:
                seen[id(vo.ba_window[-1])] = list(vo.ba_window[-1].seen)
        P = np.array(P)
        mks = vo.recent
        fb = seq.calib.fx * seq.calib.baseline
        far = cfg.far_point_baselines * seq.calib.baseline
        rows = []
        for a, b in zip(mks[:-1], mks[1:], strict=True):
            g = np.linalg.norm(G[b.kf.frame, :3, 3] - G[a.kf.frame, :3, 3])
            Z = np.concatenate([o.Z[j] for o, j, _f in seen[id(b)]] or [np.zeros(0)])
            d = fb / Z[Z < far] if len(Z) else np.zeros(0)
            rows.append({"frames": [a.kf.frame, b.kf.frame],
                         "tracked": float(np.linalg.norm(P[b.kf.frame, :3, 3] - P[a.kf.frame, :3, 3]) / g),
                         "map": float(np.linalg.norm(b.T[:3, 3] - a.T[:3, 3]) / g),
                         "near_median_disparity_px": float(np.median(d)) if len(d) else None})
        out[f"window_{w}"] = {"pairs": rows, "tracked_mean": float(np.mean([r["tracked"] for r in rows])),
                              "map_mean": float(np.mean([r["map"] for r in rows]))}
        if w:
            out[f"window_{w}"]["near_depth_vs_ground_truth"] = near_depth_check([(b, seen[id(b)]) for b in mks], G,
                                                                                seq.calib, far)
    ds = [r["near_median_disparity_px"] for r in out[f"window_{windows[-1]}"]["pairs"] if r["near_median_disparity_px"]]
    out["offset_px"] = offset_px
    out["offset_predicted_mean"] = float(np.mean([d / (d - offset_px) for d in ds])) if ds else None
    return out


def near_depth_check(tracked: list, G: np.ndarray, calib, far_m: float, min_parallax_deg: float = 2.0) -> dict:
    """The near points the keyframes tracked (their owners' stereo depth under ``far_m``), triangulated again
    from their two keyframes' pixels with the ground-truth motion between them (over ``min_parallax_deg`` of
    parallax): the stereo depth over that depth (median), per disparity range, with the disparity offset
    that ratio implies (d (1 - 1 / ratio))."""
    K, fb = calib.K, calib.fx * calib.baseline
    ratio, disp = [], []
    for b, seen in tracked:  # (keyframe, the earlier keyframes' points it tracked: [(owner, point, feature)])
        for a, j, fk in seen:
            T_ab = np.linalg.inv(G[a.kf.frame]) @ G[b.kf.frame]
            X = cv2.triangulatePoints(K @ np.eye(4)[:3], K @ np.linalg.inv(T_ab)[:3],
                                      a.kf.keypoints[a.feat[j]].T.astype(np.float64),
                                      b.kf.keypoints[fk].T.astype(np.float64))
            X = (X[:3] / X[3]).T
            rb = X - T_ab[:3, 3]
            cos = (X * rb).sum(1) / np.maximum(np.linalg.norm(X, axis=1) * np.linalg.norm(rb, axis=1), 1e-12)
            ok = (X[:, 2] > 0) & (a.Z[j] < far_m) & (cos < np.cos(np.radians(min_parallax_deg)))
            ratio.append(a.Z[j][ok] / X[ok, 2])
            disp.append(fb / a.Z[j][ok])
    r, d = np.concatenate(ratio), np.concatenate(disp)
    out = {"points": len(r), "median_ratio": float(np.median(r)), "by_disparity_px": {}}
    for lo, hi in ((18, 25), (25, 35), (35, 60)):
        m = (d >= lo) & (d < hi)
        if m.sum() >= 20:
            out["by_disparity_px"][f"{lo}-{hi}"] = {"points": int(m.sum()), "median_ratio": float(np.median(r[m])),
                                                    "implied_offset_px": float(np.median(d[m] * (1 - 1 / r[m])))}
    return out


def matcher_check(root: str, name: str, n: int, step: int = 5) -> dict:
    """Our stereo disparities against an independent sub-pixel estimate of the same matches (OpenCV's
    Lucas-Kanade, 11 x 11, from our right column; kept where it moved < 2 px): the median difference overall and
    per disparity range, and the right image's vertical offset at those points (0 for a true rectification)."""
    from mrslam.vo.stereo import stereo_features

    seq = KittiSequence.open(root, name)
    dd, dy, ds = [], [], []
    for i in range(0, n, step):
        f = seq.read(int(seq.frame_ids[i]))
        sf = stereo_features(f.left, f.right, seq.calib)
        pl = sf.keypoints[sf.has_depth].astype(np.float32)
        pr0 = np.c_[sf.right_x[sf.has_depth], pl[:, 1]].astype(np.float32)
        pr, st, _e = cv2.calcOpticalFlowPyrLK(f.left, f.right, pl.reshape(-1, 1, 2), pr0.reshape(-1, 1, 2).copy(),
                                              winSize=(11, 11), maxLevel=0, flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
                                              criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01))
        pr = pr.reshape(-1, 2)
        ok = (st.ravel() == 1) & np.all(np.abs(pr - pr0) < 2, axis=1)
        dd.append(pr0[ok, 0] - pr[ok, 0])  # LK's disparity minus ours
        dy.append(pr[ok, 1] - pl[ok, 1])
        ds.append(pl[ok, 0] - pr0[ok, 0])
    dd, dy, ds = (np.concatenate(x) for x in (dd, dy, ds))
    out = {"points": len(dd), "lk_minus_ours_px": float(np.median(dd)), "vertical_offset_px": float(np.median(dy)),
           "by_disparity_px": {}}
    for lo, hi in ((2, 8), (8, 18), (18, 35), (35, 100)):
        m = (ds >= lo) & (ds < hi)
        if m.sum() >= 30:
            out["by_disparity_px"][f"{lo}-{hi}"] = {"points": int(m.sum()), "lk_minus_ours_px": float(np.median(dd[m])),
                                                    "vertical_offset_px": float(np.median(dy[m]))}
    return out


def disparity_offset(root: str, name: str, n: int, reference: str | None = None, gap: int = 2) -> dict:
    """The cause of a stereo scale error: the disparity offset delta (px) that makes the stereo points of
    frames k and k+gap agree with the reference motion (measured disparity + delta = f b / Z), fitted over
    every matched point of both frames and per disparity range (a constant offset, not a scale, when it is
    the same at every range); and the share of stereo matches with a negative disparity (impossible for a
    true rectification: a point at infinity has disparity 0)."""
    from scipy.optimize import least_squares

    from mrslam.vo.features import detect_orb
    from mrslam.vo.stereo import keypoint_arrays, match_stereo, refine_disparity, stereo_features

    seq = KittiSequence.open(root, name)
    c = seq.calib
    K, fb = c.K, c.fx * c.baseline
    G = read_kitti(reference).poses[:n] if reference else seq.groundtruth(np.arange(n)).poses
    sf = [stereo_features(f.left, f.right, c) for f in (seq.read(int(i)) for i in range(n))]
    rows, neg, tot = [], 0, 0
    for k in range(n - gap):
        a, b = sf[k], sf[k + gap]
        oa, ob = np.flatnonzero(a.has_depth), np.flatnonzero(b.has_depth)
        kn = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(a.descriptors[oa], b.descriptors[ob], k=2)
        pr = np.array([(oa[m[0].queryIdx], ob[m[0].trainIdx]) for m in kn
                       if len(m) == 2 and m[0].distance < 0.7 * m[1].distance and m[0].distance < 40])
        T = np.linalg.inv(G[k + gap]) @ G[k]
        da = a.keypoints[pr[:, 0], 0] - a.right_x[pr[:, 0]]
        db = b.keypoints[pr[:, 1], 0] - b.right_x[pr[:, 1]]
        rows.append(np.c_[a.keypoints[pr[:, 0]], da, b.keypoints[pr[:, 1]], db, np.repeat(T.reshape(1, 16), len(pr), 0),
                          np.full(len(pr), k)])
    for k in range(0, n, 5):  # negative disparities: the matcher without its lower bound
        f = seq.read(k)
        kl, dl = detect_orb(f.left, 2000)
        kr, dr = detect_orb(f.right, 3000)
        (pl, ol), (pr_, orr) = keypoint_arrays(kl), keypoint_arrays(kr)
        m = match_stereo(pl, ol, dl, pr_, orr, dr, -4.0, 200.0, max_hamming=50, ratio=0.8)
        has = m >= 0
        ref, valid = refine_disparity(f.left, f.right, pl[has], pr_[m[has], 0])
        d = (pl[has, 0] - ref)[valid]
        neg, tot = neg + int((d < -0.25).sum()), tot + len(d)
    A = np.concatenate(rows)

    def resid(delta, A):
        Z = fb / (A[:, 2] + delta)
        X = np.c_[(A[:, 0] - K[0, 2]) * Z / K[0, 0], (A[:, 1] - K[1, 2]) * Z / K[1, 1], Z]
        T = A[:, 6:22].reshape(-1, 4, 4)
        Y = np.einsum("nij,nj->ni", T[:, :3, :3], X) + T[:, :3, 3]
        return np.c_[K[0, 0] * Y[:, 0] / Y[:, 2] + K[0, 2] - A[:, 3], K[1, 1] * Y[:, 1] / Y[:, 2] + K[1, 2] - A[:, 4],
                     fb / Y[:, 2] - delta - A[:, 5]]

    A = A[np.all(np.abs(resid(0.0, A)) < 3, axis=1)]

    def fit(m):
        return float(least_squares(lambda p: resid(p[0], A[m]).ravel(), [0.0], loss="soft_l1").x[0])

    out = {"reference": "ground truth" if reference is None else os.path.basename(reference), "points": len(A),
           "offset_px": fit(np.ones(len(A), bool)), "by_disparity_px": {},
           "negative_disparity_share": neg / max(tot, 1)}
    for lo, hi in ((2, 8), (8, 15), (15, 30), (30, 60)):
        m = (A[:, 2] >= lo) & (A[:, 2] < hi)
        if m.sum() >= 50:
            out["by_disparity_px"][f"{lo}-{hi}"] = fit(m)
    # per frame pair, beside the pair's turn (the reference's rotation about the camera's vertical axis): an
    # offset made by the two cameras exposing at slightly different times would follow the turn rate
    out["by_pair"] = []
    for k in np.unique(A[:, 22]).astype(int):
        m = A[:, 22] == k
        if m.sum() >= 50:
            T = A[np.flatnonzero(m)[0], 6:22].reshape(4, 4)
            yaw = float(np.degrees(cv2.Rodrigues(T[:3, :3])[0][1, 0]))
            out["by_pair"].append({"frame": int(k), "offset_px": fit(m), "turn_deg": yaw, "points": int(m.sum())})
    if len(out["by_pair"]) > 2:
        o, y = (np.array([p[x] for p in out["by_pair"]]) for x in ("offset_px", "turn_deg"))
        out["offset_vs_turn_correlation"] = float(np.corrcoef(o, np.abs(y))[0, 1])
    return out


def real(data: str, repeat: int, vo_cfg=None, renders: str | None = None) -> dict:
    """The two real stretches; ``renders``: "ROOT00,ROOT01", ``mrslam simulate`` roots of 00 (150 frames)
    and 01 (51 frames) measured alike."""
    k = os.path.join(data, "kitti")
    out = {"01_0_50": stretch(k, "01", 51, repeat=repeat, vo_cfg=vo_cfg),
           "00_0_10": stretch(k, "00", 11, os.path.join(k, "estimates", "00_orbslam.txt"), repeat=repeat,
                              vo_cfg=vo_cfg)}
    return {**out, **render_stretches(renders, vo_cfg)} if renders else out


def render_stretches(renders: str, vo_cfg=None) -> dict:
    r00, r01 = renders.split(",")
    return {"render_00_0_149": stretch(r00, "00", 150, vo_cfg=vo_cfg),
            "render_01_0_50": stretch(r01, "01", 51, vo_cfg=vo_cfg)}


def show(label: str, r: dict) -> None:
    for key, s in r.items():
        print(f"{label:>8} {key}: end point {s['endpoint_m']:.3f} m = {s['endpoint_pct']:.2f} % of {s['path_m']:.2f} m "
              f"({s['reference']}), path {s['path_error_pct']:+.2f} %, heading {s['heading_deg']:.3f} deg, "
              f"ATE {s['ate_m']:.3f} m, {s['fps']:.1f} frames/s, {s['keyframes']} keyframes, {s['losses']} losses")


def _args() -> argparse.Namespace:
    ap = argparse.ArgumentParser()
    ap.add_argument("--kitti", help="renders: a KITTI-format root")
    ap.add_argument("--sequence", default="00")
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--real", action="store_true", help="the real KITTI 01 and 00 stretches")
    ap.add_argument("--data", default=os.environ.get("MRSLAM_DATA", str(ROOT.parent / "shared" / "data")))
    ap.add_argument("--baseline-code", help="--real: also measure this copy of the code (speed ratio)")
    ap.add_argument("--repeat", type=int, default=3, help="--real: rounds (speed: the fastest of each)")
    ap.add_argument("--render", help="--real: also the disparity offset on this render root of 01 0-50 "
                    "(mrslam simulate --trajectory poses/01.txt --frames 0:51 --sequence 01 --out ROOT)")
    ap.add_argument("--renders", help="--real: also the default and the local BA on these renders, ROOT00,ROOT01 "
                    "(mrslam simulate --trajectory poses/00.txt --frames 0:150 --sequence 00 --out ROOT00; "
                    "01 with --frames 0:51)")
    ap.add_argument("--local-ba", type=int, default=5, help="--real: the local BA's window for the 'BA on' row")
    ap.add_argument("--jitter", type=int, default=0, metavar="N",
                    help="--real: only the numerical band: each stretch unperturbed and with N calibrations moved "
                         "by 1e-12 relative (how far rounding alone moves the figures)")
    ap.add_argument("--code", help=argparse.SUPPRESS)
    ap.add_argument("--json", action="store_true", help=argparse.SUPPRESS)
    return ap.parse_args()


def _rounds(args) -> tuple[dict, dict | None]:
    """The default's real figures, and the baseline code's, each in fresh processes, alternating (the machine's
    load hits both alike); frames/s the best round's."""
    def child(code: str) -> dict:
        out = subprocess.run([sys.executable, __file__, "--real", "--json", "--data", args.data, "--code", code],
                             capture_output=True, text=True, check=True)
        return json.loads(out.stdout.strip().splitlines()[-1])

    def best(rs):
        r = rs[0]
        for key in r:
            r[key]["fps"] = max(x[key]["fps"] for x in rs)
        return r

    rounds, base = [], []
    for _ in range(args.repeat):
        rounds.append(child(str(ROOT)))
        if args.baseline_code:
            base.append(child(args.baseline_code))
    return best(rounds), (best(base) if base else None)


def _variants(args, res: dict) -> None:
    """Far points off, and the local BA on (with the renders), beside the default."""
    far = Config().vo
    far.far_point_baselines = 0.0
    res["far_point_baselines_off"] = real(args.data, 1, far)  # the default without ORB-SLAM2's far points
    show("far off", res["far_point_baselines_off"])
    ba = Config().vo
    ba.local_ba_keyframes = args.local_ba
    res["local_ba_on"] = real(args.data, 1, ba, args.renders)  # the default with the stereo local BA
    show("BA on", res["local_ba_on"])
    res["local_ba_on"]["window"] = args.local_ba


def _scale(args, res: dict) -> None:
    """Why 01's scale runs long: the keyframe steps with and without the BA, the near points' depths."""
    k = os.path.join(args.data, "kitti")
    res["keyframe_scale_01"] = ks = keyframe_scale(k, "01", 51, (0, args.local_ba))
    print("01 keyframe steps over the ground truth's, mean: " + ", ".join(
        f"window {w}: tracked {ks[f'window_{w}']['tracked_mean']:.3f}, map {ks[f'window_{w}']['map_mean']:.3f}"
        for w in (0, args.local_ba)) + f"; a {ks['offset_px']} px disparity offset at the tracked near points' "
        f"median disparity predicts {ks['offset_predicted_mean']:.3f}")
    nd = ks[f"window_{args.local_ba}"]["near_depth_vs_ground_truth"]
    print(f"01 tracked near points' stereo depth over their depth from two keyframes and the ground-truth motion: "
          f"median {nd['median_ratio']:.4f} over {nd['points']} points; by disparity " + ", ".join(
              f"{r} px: {v['median_ratio']:.4f} (offset {v['implied_offset_px']:.2f} px)"
              for r, v in nd["by_disparity_px"].items()))


def _offsets(args, res: dict) -> None:
    k = os.path.join(args.data, "kitti")
    res["disparity_offset"] = {"01_0_50": disparity_offset(k, "01", 51),
                               "00_0_10": disparity_offset(k, "00", 11, os.path.join(k, "estimates", "00_orbslam.txt"))}
    if args.render:
        res["disparity_offset"]["render_01_0_50"] = disparity_offset(args.render, "01", 51)
    res["matcher_vs_lk"] = {"01_0_50": matcher_check(k, "01", 51), "00_0_10": matcher_check(k, "00", 11)}
    if args.renders:
        res["matcher_vs_lk"]["render_01_0_50"] = matcher_check(args.renders.split(",")[1], "01", 51)
    for key, d in res["matcher_vs_lk"].items():
        print(f"stereo matcher {key}: Lucas-Kanade's disparity minus ours {d['lk_minus_ours_px']:+.3f} px over "
              f"{d['points']} points (by disparity " + ", ".join(f"{r}: {v['lk_minus_ours_px']:+.3f}" for r, v in
                                                             d["by_disparity_px"].items())
              + f"); the right image's vertical offset {d['vertical_offset_px']:+.3f} px")
    for key, d in res["disparity_offset"].items():
        print(f"disparity offset {key} (vs {d['reference']}): {d['offset_px']:+.3f} px over {d['points']} points; "
              f"by disparity {({r: round(v, 3) for r, v in d['by_disparity_px'].items()})}; "
              f"{100 * d['negative_disparity_share']:.2f} % of stereo matches below -0.25 px; per frame pair "
              f"{min(p['offset_px'] for p in d['by_pair']):+.2f}..{max(p['offset_px'] for p in d['by_pair']):+.2f}"
              f" px, correlation with the turn rate {d.get('offset_vs_turn_correlation', float('nan')):+.2f}")


def band(args) -> None:
    """``--jitter N``: the real stretches (and ``--renders``) unperturbed and with N calibrations moved by 1e-12
    relative (:func:`jittered`): the spread of each figure from rounding alone, the band a change that is not
    bit-identical has to be judged against."""
    k = os.path.join(args.data, "kitti")
    sets = [("01_0_50", k, "01", 51, None), ("00_0_10", k, "00", 11, os.path.join(k, "estimates", "00_orbslam.txt"))]
    if args.renders:
        r00, r01 = args.renders.split(",")
        sets += [("render_00_0_149", r00, "00", 150, None), ("render_01_0_50", r01, "01", 51, None)]
    res = {}
    for key, root, name, n, ref in sets:
        runs = [stretch(root, name, n, ref)] + [stretch(root, name, n, ref, jitter=s) for s in range(args.jitter)]
        res[key] = {"unperturbed": runs[0], "jittered": runs[1:]}
        line = ", ".join(f"{m} {runs[0][m]:.3f} [{min(r[m] for r in runs):.3f}..{max(r[m] for r in runs):.3f}]"
                         for m in ("endpoint_pct", "heading_deg", "ate_m"))
        print(f"{key}: unperturbed [band over it and {args.jitter} jittered]: {line}", flush=True)
    save("vo_numerical_band", {"jitter_rel": 1e-12, "seeds": args.jitter, **res})


def real_main(args) -> None:
    if args.json:  # a round's child process
        print(json.dumps(real(args.data, 1)))
        return
    if args.jitter:
        band(args)
        return
    current, base = _rounds(args)
    res = {"current": current}
    if args.renders:
        res["current"].update(render_stretches(args.renders))
    show("current", res["current"])
    _variants(args, res)
    _scale(args, res)
    _offsets(args, res)
    if base:
        res["baseline"] = base
        show("baseline", base)
        res["speed_ratio"] = {k: res["current"][k]["fps"] / base[k]["fps"] for k in base}
        print("speed current/baseline:", {k: round(v, 3) for k, v in res["speed_ratio"].items()})
    save("vo_real_kitti", res)


def main() -> None:
    args = _args()
    cv2.setNumThreads(1)
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    if args.real:
        real_main(args)
        return
    seq = KittiSequence.open(args.kitti, args.sequence)
    frames = [seq.read(int(i)) for i in seq.frame_ids[: args.frames]]  # decode first: VO time only
    for f in frames:  # decode the (lazy) right images too: VO time only, like the old code's
        _ = f.right
    vo = StereoVO(seq.calib, Config().vo)
    P = [vo.process(f).T_odom_cam for f in frames]
    fps = len(frames) / vo.stats.seconds
    rep = {}
    if seq.gt is not None and all(p is not None for p in P):
        G = seq.groundtruth(seq.frame_ids[: args.frames]).poses
        G = np.linalg.inv(G[0]) @ G
        path = float(np.linalg.norm(np.diff(G[:, :3, 3], axis=0), axis=1).sum())
        rep = {"endpoint_pct": 100 * float(np.linalg.norm((np.linalg.inv(G[-1]) @ P[-1])[:3, 3])) / path,
               "path_m": path}
        print(f"end point {rep['endpoint_pct']:.2f} % of {path:.1f} m")
    print(f"VO on one core: {fps:.1f} frames/s over {len(frames)} frames ({vo.stats.keyframes} keyframes, "
          f"{vo.stats.lost} losses); target >= 10")
    save("vo", {"frames": len(frames), "fps_one_core": fps, "keyframes": vo.stats.keyframes, **rep})


if __name__ == "__main__":
    main()
