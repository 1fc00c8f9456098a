"""The renderer's time on `mrslam demo`'s route (issue 38): where one stereo frame's time goes, and `simulate` of
the whole route against a baseline tree in one alternating run, with the decoded frames compared.

* stages (one process, LP_NUM_THREADS=1 as in simulate's workers, CPU time of the process, every --step-th
  frame of the route): world building, renderer start (texture bank load, upload, mipmaps), OpenGL draw +
  read-back (llvmpipe), optics and sensor noise (blur, the seeded Gaussian noise), PNG encoding with the
  baseline's parameters (zlib level 1) and with simulate.PNG_PARAMS, their sizes and decoding times; every
  image decoded from both encodings must equal the rendered array;
* whole: ``simulate`` of the 570-frame route with 2 workers, this tree against ``--baseline`` (a checkout of
  the old code, e.g. ``git archive main | tar -x -C /tmp/base``), alternating, ``--repeat`` times each, each in
  its own process; the last two renders' frames decoded and compared pixel for pixel.

    python benchmarks/bench_render.py --baseline /tmp/base [--repeat 2] [--step 5]
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("LP_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402
from _common import ROOT, save  # noqa: E402

OLD_PNG = [cv2.IMWRITE_PNG_COMPRESSION, 1]  # the encoding before issue 38


def stages(step: int) -> dict:
    from mrslam.sim.render import StereoRenderer
    from mrslam.sim.route import grid_route
    from mrslam.sim.simulate import KITTI00, PNG_PARAMS
    from mrslam.sim.world import build_world

    poses = grid_route(blocks=2, legs=8, seed=4).poses
    c = time.process_time
    t0 = c()
    world = build_world(poses, 0)
    t1 = c()
    r = StereoRenderer(world, KITTI00, seed=0)
    t2 = c()
    idx = range(0, len(poses), step)
    acc = {k: 0.0 for k in ("gl_ms", "post_ms", "png_old_ms", "png_new_ms", "decode_old_ms", "decode_new_ms")}
    size = {"old": 0, "new": 0}
    views = 0
    for i in idx:
        for cam in (0, 1):
            T = poses[i].copy()
            if cam:
                T[:3, 3] += poses[i][:3, 0] * KITTI00.baseline
            blur, noise = r.blur_sigma, r.noise_sigma
            a = c()
            r.blur_sigma = r.noise_sigma = 0.0  # the draw and read-back alone
            raw, _ = r.render(T, noise_key=(int(i), cam))
            b = c()
            r.blur_sigma, r.noise_sigma = blur, noise
            img, _ = r.render(T, noise_key=(int(i), cam))  # the same draw + optics and noise
            d = c()
            acc["gl_ms"] += b - a
            acc["post_ms"] += (d - b) - (b - a)
            for name, params in (("old", OLD_PNG), ("new", PNG_PARAMS)):
                e = c()
                ok, buf = cv2.imencode(".png", img, params)
                f = c()
                back = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
                g = c()
                assert ok and np.array_equal(back, img), f"frame {i} camera {cam}: {name} PNG decodes differently"
                acc[f"png_{name}_ms"] += f - e
                acc[f"decode_{name}_ms"] += g - f
                size[name] += len(buf)
            views += 1
    r.release()
    per_frame = {k: v / views * 2 * 1000 for k, v in acc.items()}  # per stereo frame (two views)
    return {"frames": len(idx), "world_s": t1 - t0, "renderer_start_s": t2 - t1,
            "per_stereo_frame_cpu_ms": per_frame,
            "png_kB_per_image": {k: v / views / 1024 for k, v in size.items()}, "decoded_equal": True}


SIM = """
import sys, time
from mrslam.sim.route import grid_route
from mrslam.sim.simulate import simulate
if __name__ == "__main__":
    t = time.perf_counter()
    simulate(grid_route(blocks=2, legs=8, seed=4), sys.argv[1], "00", seed=0, workers=2)
    print(time.perf_counter() - t)
"""


def whole(tree: Path, out: Path, script: Path) -> tuple[float, float]:
    """(wall s of the simulate call, CPU s of its process and its workers)"""
    import resource

    shutil.rmtree(out, ignore_errors=True)
    env = dict(os.environ, PYTHONPATH=str(tree))
    env.pop("LP_NUM_THREADS", None)
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    r = subprocess.run([sys.executable, str(script), str(out)], env=env, capture_output=True, text=True,
                       check=True)
    ru2 = resource.getrusage(resource.RUSAGE_CHILDREN)
    return float(r.stdout.split()[-1]), (ru2.ru_utime - ru.ru_utime) + (ru2.ru_stime - ru.ru_stime)


def same_frames(a: Path, b: Path) -> tuple[int, int]:
    n = bad = 0
    for cam in ("image_0", "image_1"):
        for p in sorted((a / "sequences" / "00" / cam).glob("*.png")):
            q = b / "sequences" / "00" / cam / p.name
            n += 1
            bad += not np.array_equal(cv2.imread(str(p), cv2.IMREAD_UNCHANGED),
                                      cv2.imread(str(q), cv2.IMREAD_UNCHANGED))
    return n, bad


def du(p: Path) -> float:
    return sum(f.stat().st_size for f in p.rglob("*.png")) / 1e6


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--baseline", help="a tree of the old code (its mrslam/ imported instead of this one's)")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--step", type=int, default=5, help="every STEP-th frame of the route for the stages")
    args = ap.parse_args()
    res = {"stages": stages(args.step)}
    s = res["stages"]
    pf = s["per_stereo_frame_cpu_ms"]
    print(f"stages over {s['frames']} frames of the demo's route (CPU ms per stereo frame): draw + read-back "
          f"{pf['gl_ms']:.1f}, blur + noise {pf['post_ms']:.1f}, PNG encoding {pf['png_old_ms']:.1f} (level 1) -> "
          f"{pf['png_new_ms']:.1f} (PNG_PARAMS), decoding {pf['decode_old_ms']:.1f} -> {pf['decode_new_ms']:.1f}; "
          f"{s['png_kB_per_image']['old']:.0f} -> {s['png_kB_per_image']['new']:.0f} kB per image; world "
          f"{s['world_s']:.2f} s, renderer start {s['renderer_start_s']:.2f} s; decoded images equal")
    if args.baseline:
        tmp = Path(tempfile.mkdtemp(prefix="bench_render-"))
        script = tmp / "sim.py"
        script.write_text(SIM)
        times: dict[str, list[float]] = {"baseline": [], "this": []}
        cpu: dict[str, list[float]] = {"baseline": [], "this": []}
        try:
            for _ in range(args.repeat):
                for name, tree in (("baseline", Path(args.baseline)), ("this", ROOT)):
                    wall, c = whole(tree, tmp / name, script)
                    times[name].append(wall)
                    cpu[name].append(c)
                    print(f"  simulate, 570 frames, 2 workers, {name}: {wall:.1f} s, {c:.1f} CPU s", flush=True)
            n, bad = same_frames(tmp / "baseline", tmp / "this")
            med = {k: (float(np.median(times[k])), float(np.median(cpu[k]))) for k in times}
            res["whole"] = {"seconds": times, "cpu_seconds": cpu,
                            "median_ratio_baseline_over_this": med["baseline"][0] / med["this"][0],
                            "median_cpu_ratio_baseline_over_this": med["baseline"][1] / med["this"][1],
                            "images_compared": n, "images_differing": bad,
                            "png_MB": {"baseline": du(tmp / "baseline"), "this": du(tmp / "this")}}
            w = res["whole"]
            print(f"whole route (median of {args.repeat}): baseline {med['baseline'][0]:.1f} s, "
                  f"{med['baseline'][1]:.1f} CPU s; this {med['this'][0]:.1f} s, {med['this'][1]:.1f} CPU s: "
                  f"{w['median_ratio_baseline_over_this']:.2f}x wall, {w['median_cpu_ratio_baseline_over_this']:.2f}x "
                  f"CPU; {bad} of {n} decoded images differ; PNGs {w['png_MB']['baseline']:.0f} -> "
                  f"{w['png_MB']['this']:.0f} MB")
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    save("render", res)


if __name__ == "__main__":
    main()
