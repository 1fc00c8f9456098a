"""A monocular robot's own loop closures fix its scale drift (issue 20): one mono robot over synthetic
KITTI 00 frames 0-1700 (the loop 1550-1648 -> 111-208), its keyframes add-queried through the DII with
intra-robot candidates on, the Sim(3) back end on its own closures; ATE after Sim(3) alignment of the
keyframes with and without them.

    mrslam simulate --trajectory ../shared/data/kitti/poses/00.txt --out ROOT
    python benchmarks/bench_mono_loop.py --kitti ROOT [--frames 0:1700] [--out DIR]

The VO map is cached in DIR (rerun to re-evaluate only).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
from _common import save

from mrslam.config import Config
from mrslam.eval.matches import matches_of
from mrslam.eval.report import align_records
from mrslam.io import KittiSequence
from mrslam.replay import replay
from mrslam.vo.keyframe import MapStore
from mrslam.vo.run import run_vo
from mrslam.vocab import default_vocabulary
from place_recognition.vocabulary import VocabularyTree


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--kitti", required=True)
    ap.add_argument("--sequence", default="00")
    ap.add_argument("--frames", default="0:1700")
    ap.add_argument("--out", default="benchmarks/out/mono_loop")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    a, b = (int(x) for x in args.frames.split(":"))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    seq = KittiSequence.open(args.kitti, args.sequence)
    cfg = Config()
    voc_path = default_vocabulary(seq, cfg, out, print, range(a, b))
    t = time.perf_counter()
    vo_json = out / "vo" / "vo.json"
    if not (vo_json.is_file() and json.loads(vo_json.read_text()).get("done")):
        run_vo(seq, out / "vo", cfg, seq.ids_in(a, b), voc=VocabularyTree.load(voc_path), mono=True, fresh=False)
    vo = json.loads(vo_json.read_text())
    maps = {0: list(MapStore(out / "vo" / "map"))}
    t0 = {0: float(seq.times_all[a])}
    c = seq.calib
    _rp, records, _tm = replay(maps, t0, "dii", cfg, c.K, c.fx * c.baseline)
    kf_time = {(0, k.index): k.t for k in maps[0]}
    intra = matches_of(records, kf_time, intra=True)
    kf_frame = {k.index: k.frame for k in maps[0]}
    pairs = sorted({(kf_frame[r["kf"]], kf_frame[v["cand_kf"]]) for r in records for v in r["verifications"]
                    if v["accepted"]})
    res = {}
    for mode in ("verification", "sigmas"):
        import dataclasses

        res[mode] = align_records(maps, records, dataclasses.replace(cfg.backend, closure_information=mode), seq.gt)
    odo = res["verification"]["ate_odometry_sim3_m"]["0"]
    print(f"mono VO over frames {a}-{b}: {vo['tracked']}/{vo['frames']} tracked, {vo['keyframes']} keyframes, "
          f"{vo['segments']} segment(s), VO ATE (Sim(3)) {vo.get('ate_sim3_m', float('nan')):.2f} m, scale drift "
          f"{vo.get('scale_drift', float('nan')):.3f}")
    print(f"intra-robot matches verified: {len(intra)} (query frame, candidate frame): {pairs[:12]}")
    for mode, r in res.items():
        print(f"back end ({mode}): {r['accepted']} of {r['closures']} closures accepted, {r.get('accepted_wrong')} "
              f"wrong; keyframe ATE (Sim(3)) {odo:.2f} m odometry only -> {r['ate_aligned_sim3_m']:.2f} m with its "
              "own loop closures")
    save("mono_loop", {"frames": [a, b], "vo": {k: v for k, v in vo.items() if k != "events"},
                       "intra_matches": len(intra), "pairs": pairs, "backend": res, "wall_s": time.perf_counter() - t})


if __name__ == "__main__":
    main()
