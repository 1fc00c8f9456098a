"""What several commands share: dataset flags, frame ranges, the printed summary of a run."""

from __future__ import annotations

import argparse
from pathlib import Path

from mrslam.errors import DatasetError


def add_dataset_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--kitti", metavar="ROOT", help="KITTI odometry root (holds sequences/ and poses/)")
    p.add_argument("--sequence", metavar="SEQ", help="KITTI sequence, e.g. 00")
    p.add_argument("--euroc", metavar="DIR", help="EuRoC ASL folder (holds mav0/)")
    g = p.add_argument_group("ROS 2 bag input (the optional extra ros)")
    g.add_argument("--bag", metavar="PATH", help="a ROS 2 bag (directory with metadata.yaml; mcap or sqlite3)")
    g.add_argument("--left-topic", metavar="T", help="the left (or only) camera: sensor_msgs/msg/Image or "
                                                      "CompressedImage")
    g.add_argument("--right-topic", metavar="T", help="the right camera (stereo); without it: monocular")
    g.add_argument("--camera-info-topic", metavar="T", help="the left camera's sensor_msgs/msg/CameraInfo (rectified "
                   "images: P gives fx, fy, cx, cy; the right one's P the baseline)")
    g.add_argument("--right-camera-info-topic", metavar="T",
                   help="the right camera's CameraInfo (default: the right topic's sibling camera_info)")
    g.add_argument("--calib", metavar="FILE", help="calibration instead of CameraInfo: a KITTI calib.txt (rectified "
                   "images) or EuRoC sensor.yaml files LEFT.yaml,RIGHT.yaml (raw images, rectified on reading)")


def bag_spec(args: argparse.Namespace, cfg=None):
    """The --bag flags as a :class:`mrslam.io.bag.BagSpec` (None without --bag)."""
    from mrslam.io.bag import BagSpec

    bag = getattr(args, "bag", None)
    if not bag:
        for flag in ("left_topic", "right_topic", "camera_info_topic", "right_camera_info_topic", "calib"):
            if getattr(args, flag, None):
                raise DatasetError(f"--{flag.replace('_', '-')} is an option of --bag PATH")
        return None
    if not args.left_topic:
        raise DatasetError(f"--bag {bag}: give the camera's topic, --left-topic T")
    tol = cfg.bag.stereo_tolerance_s if cfg is not None else BagSpec.tolerance_s
    return BagSpec(bag, args.left_topic, args.right_topic or "", args.camera_info_topic or "",
                   args.right_camera_info_topic or "", args.calib or "", tol)


def open_dataset(args: argparse.Namespace, cfg=None):
    """The sequence the dataset flags name (--kitti/--sequence, --euroc or --bag)."""
    from mrslam.io import open_sequence

    return open_sequence(args.kitti, args.sequence, args.euroc, bag_spec(args, cfg))


def add_view_args(p: argparse.ArgumentParser) -> None:
    """--view / --record: the live view (rerun; the optional extra viz)."""
    p.add_argument("--view", nargs="?", const="spawn", metavar="URL",
                   help="live 3D view: spawn rerun's viewer (or reuse one on port 9876), or stream to the viewer at "
                        "URL (rerun+http://HOST:PORT/proxy); needs pip install -e '.[viz]'")
    p.add_argument("--record", metavar="FILE.rrd", help="also save the live view's stream to this file (mrslam "
                                                         "run writes RUNDIR/run.rrd whenever the extra is installed)")


def frame_range(s: str | None, flag: str = "--frames"):
    if not s:
        return None
    a, _, b = s.partition(":")
    try:
        return int(a or 0), int(b)
    except ValueError:
        raise DatasetError(f"{flag} {s!r}: expected A:B") from None


def drop_ranges(s: str | None, flag: str = "--drop-frames") -> list[tuple[int, int, int]]:
    """A:B[,R@C:D...] as [(robot, A, B), ...]: robot -1 (every robot) unless the range says R@."""
    out = []
    for x in (s or "").split(","):
        if not x:
            continue
        r, at, rng = x.rpartition("@")
        if at and not r.isdigit():
            raise DatasetError(f"{flag} {x!r}: expected A:B or ROBOT@A:B")
        a, b = frame_range(rng, flag)
        out.append((int(r) if at else -1, a, b))
    return out


def add_drop_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--drop-frames", metavar="[R@]A:B,...", help="leave frames A..B-1 out (of robot R's part only "
                   "with R@), as if the camera had missed them: a gap that can make the VO lose track")


def print_run(rep: dict, out: Path) -> None:
    b = rep["bytes_per_query"]
    rows = [("robots / frames / keyframes", f"{rep['robots']} / {rep['frames']} / {rep['keyframes']} "
                                           f"({rep['fleet_fps']:.1f} frames/s over the fleet, {rep['wall_s']:.1f} s)"),
            (f"bytes per add-query ({rep['scheme']})",
             f"{b['total'] / 1e3:.1f} kB (partial {(b['partial_query'] + b['partial_response']) / 1e3:.1f} kB, "
             f"full {(b['verification_query'] + b['verification_response']) / 1e3:.1f} kB)")]
    for s, v in rep["schemes"].items():
        if s != rep["scheme"]:
            rows.append((f"bytes per add-query ({s})", f"{v['bytes_per_query']['total'] / 1e3:.1f} kB "
                                                       f"({v['bytes_per_query']['total'] / max(b['total'], 1):.1f}x)"))
    if "relative_recall" in rep:
        rows.append(("relative recall vs centralized", f"{rep['relative_recall']:.3f} "
                                                       f"({rep['reference_matches']} reference matches)"))
    c = rep["closures"]
    correct = f", {c['verified_correct']} right by ground truth, {c['accepted_wrong']} wrong accepted" \
        if "verified_correct" in c else ""
    rows.append(("closures", f"{c['accepted']} accepted of {c['verified']} verified ({c['verifications']} "
                             f"verifications{correct}); robot pairs {[list(p) for p in c['robot_pairs']]}"))
    if "relative_recall_correct" in rep:
        rows.append(("  on right matches only", f"{rep['relative_recall_correct']:.3f} "
                                                f"({rep['reference_matches_correct']} reference matches)"))
    if rep.get("headline"):
        rows.append(("aligned", rep["headline"]))
    a = rep.get("accuracy") or {}
    if "ate_keyframes_aligned_m" in a:
        rows.append(("ATE (keyframes)", f"odometry only {a['ate_keyframes_odometry_only_m']:.2f} m -> aligned "
                                        f"{a['ate_keyframes_aligned_m']:.2f} m; robots aligned {a['robots_aligned']}"))
    if "ate_keyframes_aligned_m" not in a and a.get("ate_per_robot_m"):  # recordings without a shared world
        rows.append(("ATE per robot", ", ".join(f"robot {r} {v:.2f} m" for r, v in a["ate_per_robot_m"].items())
                     + f" ({a.get('note', '')})"))
    world = (rep.get("backend") or {}).get("world_scale", "")
    if "ate_keyframes_aligned_sim3_m" in a and "monocular" in world:  # the SE(3) figure is in a robot's unit
        rows.append(("  after Sim(3)", f"{a['ate_keyframes_aligned_sim3_m']:.2f} m (the world frame is in {world})"))
    cpu = rep.get("cpu_s") or {}
    if cpu.get("robots"):
        r = cpu["robots_by_role_s"]
        served = sum(v for k, v in r.items() if k.startswith("served_"))
        rows.append(("CPU", f"{cpu['total_s']:.0f} s, {cpu['per_frame_ms']:.0f} ms per frame (VO {r['vo_s']:.0f} s, "
                            f"serving queries {served:.0f} s, add-queries {r['add_query_s']:.0f} s, start-up "
                            f"{r['startup_s']:.0f} s, the runner {cpu['runner_s']:.0f} s; report.json cpu_s)"))
    if rep.get("warnings"):
        rows.append(("warnings", f"{len(rep['warnings'])} (see report.json)"))
    rows.append(("outputs", f"{out}/ (merged.kitti.txt, robot_*.kitti.txt, closures.csv, report.json, plots/, "
                            f"map.ply)"))
    w = max(len(k) for k, _ in rows)
    for k, v in rows:
        print(f"  {k:<{w}}  {v}")
