"""A recording per robot (issue 39): ``mrslam run --robot-data`` on fleets whose robots each have their own
recording, root and clock. Prints, per fleet, the closures, the relative recall against centralized (``--compare
centralized``) and, where the recordings share a world frame, the ATE per robot and merged.

Fleets:

* ``synthetic``: three renders of one synthetic city (the e2e tests' grid route, seed 4) into three KITTI
  roots: robot 0 frames 0-59, robot 1 frames 3-62 (the same streets 3 frames behind, its clock 1000 s later),
  robot 2 frames 300-359 (elsewhere, its clock 5000 s later); a fleet file names their one world frame.
* ``kitti_bag``: the real KITTI 00 folder (frames 0-10) and a ROS 2 bag (MCAP) of the same frames stamped on
  another clock (1.7e9 s later): two robots, no ground truth (a bag has none).
* ``kitti_bag_mono``: the real KITTI 00 folder (stereo, frames 0-10) and a bag of the same left images only (PNG
  CompressedImage, CameraInfo): a stereo and a monocular robot; printed too: how far apart the two aligned
  trajectories put the same images (no ground truth for the bag, but the same images are the same poses).
* ``three_cameras``: three robots, three cameras: the real KITTI 00 folder (frames 0-10), the real EuRoC V1_01
  micro set (95 frames, another room: no place in common), and KITTI's frames through another camera (both images
  resized by 0.8 and 40 columns cropped: fx, fy, cx, cy differ, the rays do not; a KITTI folder with its
  calib.txt); robots 0 and 2 drove the same images, so the same poses.
* ``kitti_mono`` (``--slow``): the real KITTI 00 left images, frames 500-639 and 560-699, as two recordings of
  one root (monocular robots; ground truth shared).

Usage: ``python benchmarks/bench_recordings.py [--slow] [--work DIR]``
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
from pathlib import Path

from _common import ROOT, mrslam_run, save

DATA = Path(os.environ.get("MRSLAM_DATA", str(ROOT.parent / "shared" / "data")))


def _synthetic(work: Path) -> str:
    """Three roots rendered from one route (one world), their clocks shifted; the fleet file."""
    import numpy as np

    from mrslam.sim.route import grid_route
    from mrslam.sim.simulate import simulate

    traj = grid_route(blocks=2, legs=8, seed=4)
    robots = [((0, 60), 0.0), ((3, 63), 1000.0), ((300, 360), 5000.0)]
    lines = []
    for r, ((a, b), shift) in enumerate(robots):
        root = work / f"sim_robot{r}"
        if not (root / "sequences" / "00" / "image_0").is_dir() or \
                len(list((root / "sequences" / "00" / "image_0").iterdir())) < b - a:
            simulate(traj, root, "00", np.arange(a, b), seed=0, workers=2)
        t = np.arange(len(traj.poses)) * 0.1 + shift  # this robot's own clock
        (root / "sequences" / "00" / "times.txt").write_text("".join(f"{x:.6f}\n" for x in t))
        lines.append(f'[[robot]]\nkitti = "{root}"\nsequence = "00"\nframes = "{a}:{b}"\nworld = "sim-city"\n')
    fleet = work / "synthetic_fleet.toml"
    fleet.write_text("\n".join(lines))
    return str(fleet)


def _kitti_bag(work: Path, mono: bool = False) -> str:
    sys.path.insert(0, str(ROOT))
    from mrslam.io import KittiSequence
    from tests.io.bagwriter import write_bag

    seq = KittiSequence.open(DATA / "kitti", "00")
    bag = work / ("kitti00_bag_mono" if mono else "kitti00_bag")
    if not bag.exists():
        P = seq.projections
        write_bag(bag, "mcap", [(1_700_000_000 * 10**9 + int(round(f.t * 1e9)), f.left, None if mono else f.right)
                                for f in seq.frames()], kind="png" if mono else "mono8",
                  infos=(P["P0"], None if mono else P["P1"], 1241, 376))
    return f"kitti:{DATA / 'kitti'}:00,bag:{bag}"


def _kitti_other_camera(work: Path, scale: float = 0.8, crop: int = 40) -> str:
    """The real KITTI 00 folder and a copy of it through another camera: both images resized by ``scale`` and
    ``crop`` columns cut off the left (fx, fy, cx, cy all change, the rays do not), its calib.txt to match."""
    import cv2

    from mrslam.io import KittiSequence

    seq = KittiSequence.open(DATA / "kitti", "00")
    root = work / f"kitti00_camera_{scale}_{crop}"
    d = root / "sequences" / "00"
    if not (d / "calib.txt").is_file():
        for cam in ("image_0", "image_1"):
            (d / cam).mkdir(parents=True, exist_ok=True)
        for f in seq.frames():
            for cam, im in (("image_0", f.left), ("image_1", f.right)):
                small = cv2.resize(im, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)[:, crop:]
                cv2.imwrite(str(d / cam / f"{f.index:06d}.png"), small)
        lines = []
        for name in ("P0", "P1"):
            P = seq.projections[name].copy()
            P[:2] *= scale
            P[0, 2] -= crop * P[2, 2]
            P[0, 3] -= crop * P[2, 3]
            lines.append(f"{name}: " + " ".join(f"{v:.12e}" for v in P.ravel()))
        (d / "calib.txt").write_text("\n".join(lines) + "\n")
        shutil.copy(DATA / "kitti" / "sequences" / "00" / "times.txt", d / "times.txt")
    return f"kitti:{DATA / 'kitti'}:00,euroc:{DATA / 'euroc' / 'V1_01_micro'},kitti:{root}:00"


def _same_image_gap(out: Path, other: str = "b") -> dict:
    """Robots a and ``other`` drove the same images: the distance between their aligned positions of each."""
    import numpy as np

    a = np.loadtxt(out / "robot_a.kitti.txt").reshape(-1, 3, 4)[:, :, 3]
    b = np.loadtxt(out / f"robot_{other}.kitti.txt").reshape(-1, 3, 4)[:, :, 3]
    d = np.linalg.norm(a - b, axis=1)
    return {"same_image_gap_m_median": float(np.median(d)), "same_image_gap_m_max": float(d.max()),
            "images": int(len(d))}


BAG_FLAGS = ["--left-topic", "/cam0/image_raw", "--right-topic", "/cam1/image_raw",
             "--camera-info-topic", "/cam0/camera_info"]


def _run(name: str, robot_data: str, work: Path, extra=()) -> dict:
    out = work / f"run_{name}"
    argv = ["--robot-data", robot_data, *extra, "--compare", "centralized"]
    rep, wall = mrslam_run(argv, out, what=name)
    run = json.loads((out / "run.json").read_text())
    acc = rep.get("accuracy") or {}
    c = rep["closures"]
    res = {"command": " ".join(["mrslam", "run", *argv, "--out", str(out)]), "wall_s": round(wall, 1),
           "recordings": [x["label"] for x in run["recordings"]], "parts": run["parts"],
           "ground_truth": run["ground_truth"], "frames": rep["frames"], "keyframes": rep["keyframes"],
           "closures_accepted": c["accepted"], "closures_verified": c["verified"],
           "robot_pairs": c["robot_pairs"], "relative_recall": rep.get("relative_recall"),
           "reference_matches": rep.get("reference_matches"), "headline": rep.get("headline"),
           "bytes_per_add_query_kB": round(rep["bytes_per_query"]["total"] / 1e3, 1),
           "monocular_robots": rep.get("monocular_robots"),
           "world_scale": (rep.get("backend") or {}).get("world_scale")}
    for k in ("verified_correct", "accepted_wrong"):
        if k in c:
            res[f"closures_{k}"] = c[k]
    for k in ("ate_keyframes_odometry_only_m", "ate_keyframes_aligned_m", "ate_keyframes_aligned_sim3_m",
              "ate_per_robot_m", "ate_merged_frames_m"):
        if k in acc:
            res[k] = acc[k]
    print(f"{name}: {json.dumps(res, indent=2)}", flush=True)
    return res


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--work", default=str(ROOT / "benchmarks" / "out" / "recordings"))
    ap.add_argument("--slow", action="store_true", help="also the real monocular KITTI fleet (minutes)")
    args = ap.parse_args()
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    results = {"synthetic": _run("synthetic", _synthetic(work), work),
               "kitti_bag": _run("kitti_bag", _kitti_bag(work), work, BAG_FLAGS),
               "kitti_bag_mono": _run("kitti_bag_mono", _kitti_bag(work, mono=True), work,
                                      BAG_FLAGS[:2] + BAG_FLAGS[4:])}
    results["three_cameras"] = _run("three_cameras", _kitti_other_camera(work), work)
    for name, other in (("kitti_bag", "b"), ("kitti_bag_mono", "b"), ("three_cameras", "c")):
        results[name].update(_same_image_gap(work / f"run_{name}", other))
        print(f"{name}: the same images {results[name]['same_image_gap_m_median']:.3f} m apart (median), "
              f"{results[name]['same_image_gap_m_max']:.3f} m at most", flush=True)
    if args.slow:
        mono = DATA / "kitti_mono"
        results["kitti_mono"] = _run("kitti_mono", f"kitti:{mono}:00:500:640,kitti:{mono}:00:560:700", work)
    save("recordings", results)


if __name__ == "__main__":
    main()
