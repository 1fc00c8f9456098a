"""The lean full query's accuracy against the full payload's, PAIRED: the same keyframe pairs verified with
each payload (issue 17's "accepted closures as accurate as with the full payload").

The protocol grid compares the median closure error of two schemes over the closures each accepted, which at
small n is a few hundred closures (n = 2 on KITTI 00: 182) and so a noisy ratio. Here every pair is verified
with every payload, the candidate's side always complete (its own keyframe) and the query's side as its
robot's full query arrives (:func:`mrslam.keyframes.as_received`); the ratio of median errors is over the pairs
that every payload accepted, with a bootstrap 90 % interval over the pairs.

Pairs come from a protocol run's VO'd parts (``OUT/parts/part_XX/map``, made by ``mrslam bench protocol``):
for each keyframe, the nearest keyframe of another part by ground truth, ``easy`` (under 4 m and 15 deg
apart) or ``wide`` (under 12 m and 45 deg, beyond the easy bounds). Payloads (``--payloads``): ``full`` (every
feature, the paper's), ``default`` (the configured one, progressive: a lean rejection with enough inliers is
verified again on the second round's query, as the fleet does) and ``leanN`` (N features, no second round).

    .venv/bin/python benchmarks/bench_lean_accuracy.py --protocol-out OUT --kitti ROOT --sequence 05
        [--pairs 400] [--payloads full,default,lean800,lean1000] [--tag T]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from _common import save

from mrslam.config import Config
from mrslam.eval.report import gt_error
from mrslam.io import KittiSequence
from mrslam.keyframes import as_received, features_of, payload_of, verification_params, verify_pair
from mrslam.query import FULL, Payload
from mrslam.vo.keyframe import MapStore
from place_recognition.schemes import second_round_due

BOUNDS = {"easy": (4.0, 15.0), "wide": (12.0, 45.0)}


def keyframe_pairs(kfs: list, gt, kind: str, most: int, seed: int = 0) -> list[tuple[int, int]]:
    """(candidate, query) indices into ``kfs`` ([(part, keyframe)]): each keyframe's nearest of another part
    within ``kind``'s bounds (wide: outside the easy ones); at most ``most`` of them, drawn at random."""
    pos = np.array([gt.poses[k.frame][:3, 3] for _p, k in kfs])
    axis = np.array([gt.poses[k.frame][:3, 2] for _p, k in kfs])
    part = np.array([p for p, _k in kfs])
    d_max, a_max = BOUNDS[kind]
    out = []
    for i in range(len(kfs)):
        d = np.linalg.norm(pos - pos[i], axis=1)
        ang = np.degrees(np.arccos(np.clip(axis @ axis[i], -1.0, 1.0)))
        ok = (part != part[i]) & (d < d_max) & (ang < a_max)
        if kind == "wide":
            ok &= (d >= BOUNDS["easy"][0]) | (ang >= BOUNDS["easy"][1])
        if ok.any():
            out.append((int(np.flatnonzero(ok)[np.argmin(d[ok])]), i))
    if len(out) > most:
        keep = np.random.default_rng(seed).choice(len(out), most, replace=False)
        out = [out[k] for k in sorted(keep)]
    return out


def verify_all(kfs, pairs, gt, K, fb, payloads: dict, params) -> dict[str, np.ndarray]:
    """Per payload, per pair: (accepted, inliers, error m, error deg, seconds)."""
    rows = {name: [] for name in payloads}
    for j, i in pairs:
        cand, q = features_of(kfs[j][1], fb), features_of(kfs[i][1], fb)
        for name, pay in payloads.items():
            t = time.perf_counter()
            r = verify_pair(cand, as_received(q, K, pay), K, params)
            if pay.kind == "lean" and second_round_due(r.accepted, r.inliers, pay.second_round):
                r = verify_pair(cand, as_received(q, K, pay.second), K, params)
            e = gt_error(r.T_ab, gt, kfs[j][1].frame, kfs[i][1].frame) if r.accepted else (np.nan, np.nan)
            rows[name].append((float(r.accepted), r.inliers, e[0], e[1], time.perf_counter() - t))
    return {name: np.array(v, dtype=np.float64) for name, v in rows.items()}


def paired_summary(res: dict[str, np.ndarray], ref: str = "full", boot: int = 2000, seed: int = 0) -> dict:
    both = np.all([a[:, 0] > 0 for a in res.values()], axis=0)
    e_ref = res[ref][both, 2]
    rng = np.random.default_rng(seed)
    draws = [rng.integers(0, len(e_ref), len(e_ref)) for _ in range(boot)] if len(e_ref) else []
    out = {"pairs": int(len(both)), "accepted_by_every_payload": int(both.sum())}
    for name, a in res.items():
        e = a[both, 2]
        ratios = [np.median(e[k]) / np.median(e_ref[k]) for k in draws]
        out[name] = {"accepted": int(a[:, 0].sum()), "inliers_median": float(np.median(a[both, 1])),
                     "error_median_mm": float(np.median(e) * 1e3), "error_median_deg": float(np.median(a[both, 3])),
                     "ratio_to_" + ref: float(np.median(e) / np.median(e_ref)) if len(e) else None,
                     "ratio_ci90": [float(np.percentile(ratios, 5)), float(np.percentile(ratios, 95))]
                     if ratios else None,
                     "verify_ms_median": float(np.median(a[:, 4]) * 1e3)}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--protocol-out", required=True, help="a mrslam bench protocol output (its parts/ are used)")
    ap.add_argument("--kitti", required=True, help="the KITTI root the protocol ran on (its ground truth)")
    ap.add_argument("--sequence", required=True)
    ap.add_argument("--parts", type=int, default=20)
    ap.add_argument("--pairs", type=int, default=400, help="pairs per kind (easy, wide)")
    ap.add_argument("--payloads", default="full,default,lean800,lean1000")
    ap.add_argument("--tag", default="")
    a = ap.parse_args()
    cfg = Config()
    seq = KittiSequence.open(a.kitti, a.sequence)
    K, fb = seq.calib.K, float(seq.calib.fx * seq.calib.baseline)
    kfs = [(p, k) for p in range(a.parts) for k in MapStore(f"{a.protocol_out}/parts/part_{p:02d}/map")]
    payloads = {}
    for name in a.payloads.split(","):
        payloads[name] = (FULL if name == "full" else payload_of(cfg) if name == "default"
                          else Payload("lean", int(name.removeprefix("lean"))))
    print(f"KITTI {a.sequence}: {len(kfs)} keyframes of {a.parts} parts; payloads "
          + ", ".join(f"{k} = {v}" for k, v in payloads.items()))
    report = {"sequence": a.sequence, "keyframes": len(kfs), "payloads": {k: str(v) for k, v in payloads.items()}}
    for kind in BOUNDS:
        pairs = keyframe_pairs(kfs, seq.gt, kind, a.pairs)
        t0 = time.perf_counter()
        s = paired_summary(verify_all(kfs, pairs, seq.gt, K, fb, payloads, verification_params(cfg)))
        report[kind] = s
        print(f"\n{kind} pairs (< {BOUNDS[kind][0]:.0f} m, < {BOUNDS[kind][1]:.0f} deg): {s['pairs']}, accepted by "
              f"every payload {s['accepted_by_every_payload']} ({time.perf_counter() - t0:.0f} s)")
        for name in payloads:
            x = s[name]
            ci = x["ratio_ci90"] or [float("nan")] * 2
            print(f"  {name:9s} accepted {x['accepted']:4d}  inliers {x['inliers_median']:5.0f}  median error "
                  f"{x['error_median_mm']:5.2f} mm {x['error_median_deg']:.3f} deg  / full {x['ratio_to_full']:.3f} "
                  f"(90 % {ci[0]:.3f}-{ci[1]:.3f})  verify {x['verify_ms_median']:5.1f} ms")
    save(f"lean_accuracy_kitti{a.sequence}{a.tag}", report)


if __name__ == "__main__":
    main()
