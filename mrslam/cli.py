"""The ``mrslam`` command line.

Every subcommand turns user errors (:data:`mrslam.errors.USER_ERRORS`) into
one line on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from mrslam import __version__
from mrslam.errors import USER_ERRORS, DatasetError
from mrslam.metrics import rotation_angle_deg
from mrslam.progress import ProgressBar


# --------------------------------------------------------------------------- dataset
def _add_dataset_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--kitti", metavar="ROOT", help="KITTI odometry root (holds sequences/ and poses/)")
    p.add_argument("--sequence", metavar="SEQ", help="KITTI sequence, e.g. 00")
    p.add_argument("--euroc", metavar="DIR", help="EuRoC ASL folder (holds mav0/)")


def dataset_info(seq, verify: bool = False, revisit_cfg=None) -> dict:
    from mrslam.config import RevisitConfig
    from mrslam.io import KittiSequence
    from mrslam.progress import progress
    from mrslam.splits import find_revisits, revisit_segments

    rc = revisit_cfg or RevisitConfig()
    c = seq.calib
    times = seq.times
    info: dict = {
        "dataset": "kitti" if isinstance(seq, KittiSequence) else "euroc",
        "path": str(seq.seq_dir if isinstance(seq, KittiSequence) else seq.path),
        "frames": int(len(seq)),
        "first_frame": int(seq.frame_ids[0]),
        "last_frame": int(seq.frame_ids[-1]),
        "duration_s": float(times[-1] - times[0]),
        "image_size": [c.width, c.height],
        **{k: v for k, v in c.to_dict().items() if k not in ("width", "height")},
    }
    gt = seq.gt if isinstance(seq, KittiSequence) else seq.groundtruth()
    info["poses"] = gt is not None
    if gt is not None:
        info["pose_count"] = len(gt)
        info["trajectory_length_m"] = gt.length()
        pairs = find_revisits(gt.poses, rc.max_dist_m, rc.max_angle_deg, rc.min_gap_frames) \
            if isinstance(seq, KittiSequence) else np.zeros((0, 2), int)
        info["revisit_params"] = {"max_dist_m": rc.max_dist_m, "max_angle_deg": rc.max_angle_deg,
                                  "min_gap_frames": rc.min_gap_frames}
        info["revisit_pairs"] = int(len(pairs))
        info["revisit_segments"] = revisit_segments(pairs)
    if verify:
        n = 0
        for _ in progress(seq.frames(), total=len(seq), desc="decoding"):
            n += 1
        info["verified"] = {"images_decoded": 2 * n, "stereo_frames": n}
        if isinstance(seq, KittiSequence):
            info["verified"]["timestamps"] = int(len(seq.times_all))
            if len(seq.times_all) != len(seq):
                info["verified"]["note"] = (f"times.txt has {len(seq.times_all)} entries for {len(seq)} frames "
                                            "(frames are a subset, indexed by file number)")
    return info


def _print_info(info: dict) -> None:
    rows = [
        ("dataset", info["dataset"]), ("path", info["path"]),
        ("frames", f"{info['frames']} ({info['first_frame']}..{info['last_frame']})"),
        ("duration", f"{info['duration_s']:.2f} s"),
        ("image size", f"{info['image_size'][0]}x{info['image_size'][1]}"),
        ("fx fy", f"{info['fx']:.4f} {info['fy']:.4f}"), ("cx cy", f"{info['cx']:.4f} {info['cy']:.4f}"),
        ("baseline", f"{info['baseline_m']:.4f} m"), ("poses", "yes" if info["poses"] else "no"),
    ]
    if info["poses"]:
        rows += [("pose count", info["pose_count"]), ("trajectory length", f"{info['trajectory_length_m']:.1f} m"),
                 ("revisit pairs", info["revisit_pairs"])]
        for s in info["revisit_segments"]:
            rows.append(("  revisit", f"frames {s['frames'][0]}-{s['frames'][1]} revisit "
                                      f"{s['revisits'][0]}-{s['revisits'][1]} ({s['pairs']} pairs)"))
    if "verified" in info:
        rows.append(("verified", f"{info['verified']['images_decoded']} images decoded"))
    w = max(len(k) for k, _ in rows)
    for k, v in rows:
        print(f"{k:<{w}}  {v}")


def cmd_dataset_info(args: argparse.Namespace) -> int:
    from mrslam.config import load_config
    from mrslam.io import open_sequence

    cfg = load_config(args.config, args.set)
    seq = open_sequence(args.kitti, args.sequence, args.euroc)
    info = dataset_info(seq, verify=args.verify, revisit_cfg=cfg.revisits)
    if args.json:
        print(json.dumps(info, indent=2))
    else:
        _print_info(info)
    return 0


def cmd_dataset_split(args: argparse.Namespace) -> int:
    from mrslam.config import load_config
    from mrslam.io import read_kitti
    from mrslam.splits import find_revisits, part_links, save_split_file, split_sequence

    cfg = load_config(args.config, args.set)
    rc = cfg.revisits
    traj = read_kitti(args.poses)
    parts = split_sequence(len(traj), args.parts, args.overlap)
    pairs = find_revisits(traj.poses, rc.max_dist_m, rc.max_angle_deg, rc.min_gap_frames)
    seq = args.sequence or Path(args.poses).stem
    save_split_file(args.out, seq, len(traj), parts, pairs,
                    {"max_dist_m": rc.max_dist_m, "max_angle_deg": rc.max_angle_deg,
                     "min_gap_frames": rc.min_gap_frames, "overlap": args.overlap})
    links = part_links(pairs, parts)
    print(f"{args.out}: {len(parts)} parts of {len(traj)} frames, "
          f"{int((np.triu(links) > 0).sum())} part pairs linked by revisits")
    return 0


# --------------------------------------------------------------------------- vocab
def cmd_vocab_train(args: argparse.Namespace) -> int:
    import glob

    from mrslam.io import open_sequence, parse_frame_range, read_grey
    from mrslam.io.atomic import write_json_atomic
    from mrslam.progress import progress
    from mrslam.vo.features import detect_orb
    from place_recognition.vocabulary import VocabularyTree

    images: list = []
    if args.images:
        for pattern in args.images:
            hits = sorted(glob.glob(pattern)) or ([pattern] if Path(pattern).is_file() else [])
            if not hits:
                raise DatasetError(f"{pattern}: no image matches")
            images.extend(Path(h) for h in hits)
    if args.kitti or args.euroc:
        seq = open_sequence(args.kitti, args.sequence, args.euroc)
        a, b = parse_frame_range(args.frames, int(seq.frame_ids[-1]) + 1)
        ids = seq.ids_in(a, b)[:: args.every]
        images.extend(("seq", seq, int(i)) for i in ids)
    if not images:
        raise DatasetError("vocab train: give --images GLOB... or --kitti ROOT --sequence SEQ (or --euroc DIR)")
    descs = []
    for item in progress(images, total=len(images), desc="features"):
        img = item[1].read(item[2]).left if isinstance(item, tuple) else read_grey(item)
        descs.append(detect_orb(img, args.features)[1])
    t0 = time.perf_counter()
    voc = VocabularyTree.train(descs, k=args.k, L=args.L, seed=args.seed)
    dt = time.perf_counter() - t0
    voc.save(args.out)
    info = {**voc.info(), "images": len(descs), "descriptors": int(sum(len(d) for d in descs)),
            "train_s": round(dt, 2), "path": str(args.out)}
    write_json_atomic(str(args.out) + ".json", info)
    print(json.dumps(info) if args.json else
          f"{args.out}: k={voc.k} L={voc.L} words={voc.n_words} from {info['descriptors']} descriptors "
          f"of {len(descs)} images in {dt:.1f} s")
    return 0


def cmd_vocab_info(args: argparse.Namespace) -> int:
    from place_recognition.vocabulary import VocabularyTree

    t0 = time.perf_counter()
    voc = VocabularyTree.load(args.vocabulary)
    info = {**voc.info(), "load_s": round(time.perf_counter() - t0, 4), "path": str(args.vocabulary)}
    if args.json:
        print(json.dumps(info))
    else:
        print(f"{args.vocabulary}: format {info['format']}, k={info['k']}, L={info['L']}, "
              f"{info['words']} words, {info['nodes']} nodes (loaded in {info['load_s']:.3f} s)")
    return 0


# --------------------------------------------------------------------------- vo
def cmd_vo(args: argparse.Namespace) -> int:
    from mrslam.config import load_config
    from mrslam.io import open_sequence, parse_frame_range
    from mrslam.vo.run import run_vo

    cfg = load_config(args.config, args.set)
    seq = open_sequence(args.kitti, args.sequence, args.euroc)
    a, b = parse_frame_range(args.frames, int(seq.frame_ids[-1]) + 1)
    ids = seq.ids_in(a, b)
    bar = ProgressBar("vo", len(ids))

    def on_frame(i: int, _f: int, msg: str | None) -> None:
        if msg:
            print(f"vo: {msg}")
        bar.update(i + 1, len(ids))

    try:
        rep = run_vo(seq, args.out, cfg, ids, on_frame=on_frame)
    finally:
        bar.close()
    cfg.save(Path(args.out) / "config.toml")
    line = (f"{args.out}: {rep['tracked']}/{rep['frames']} frames tracked, {rep['keyframes']} keyframes, "
            f"{rep['segments']} segment(s), {rep['fps']:.1f} frames/s")
    if "ate_rmse_m" in rep:
        line += (f"; ATE {rep['ate_rmse_m']:.3f} m, endpoint {rep['endpoint_error_pct']:.2f}% of "
                 f"{rep['path_length_m']:.1f} m")
        if rep["subsequences"]:
            line += f", t_rel {rep['t_rel_pct']:.2f}%, r_rel {rep['r_rel_deg_per_100m']:.3f} deg/100 m"
    print(line)
    return 0


# --------------------------------------------------------------------------- simulate
def cmd_simulate(args: argparse.Namespace) -> int:
    from mrslam.io import read_kitti
    from mrslam.sim.route import grid_route
    from mrslam.sim.simulate import parse_frames, simulate

    if args.viewpoint_pairs is not None:
        return _simulate_viewpoint_pairs(args)
    if bool(args.trajectory) == bool(args.route):
        raise DatasetError("simulate: give exactly one of --trajectory POSES.txt, --route grid or --viewpoint-pairs")
    traj = read_kitti(args.trajectory) if args.trajectory else grid_route(
        blocks=args.blocks, legs=args.legs, seed=args.seed)
    frames = parse_frames(args.frames, len(traj))
    bar = ProgressBar("rendering", len(frames))
    try:
        res = simulate(traj, args.out, args.sequence, frames, seed=args.seed, depth=args.depth,
                       workers=args.workers, on_progress=bar.update)
    finally:
        bar.close()
    print(f"{res['root']}/sequences/{res['sequence']}: rendered {res['frames_rendered']} stereo frames "
          f"({res['frames_skipped']} already there) in {res['seconds']:.1f} s "
          f"({res['stereo_fps']:.1f} stereo frames/s, {res['workers']} workers)")
    return 0


def _simulate_viewpoint_pairs(args: argparse.Namespace) -> int:
    from mrslam.sim.viewpoint import render_viewpoint_pairs

    if args.trajectory or args.route:
        raise DatasetError("simulate: --viewpoint-pairs renders its own scene; drop --trajectory/--route")
    if not args.cameras:
        raise DatasetError("simulate --viewpoint-pairs: give --cameras EUROC_DIR "
                           "(a folder with mav0/cam0|cam1/sensor.yaml)")
    try:
        angles = [float(a) for a in args.viewpoint_pairs.split(",") if a.strip()]
    except ValueError:
        raise DatasetError(f"--viewpoint-pairs {args.viewpoint_pairs!r}: not a comma-separated list of degrees"
                           ) from None
    t = time.perf_counter()
    info = render_viewpoint_pairs(args.out, args.cameras, angles, seed=args.seed,
                                  pairs_per_angle=args.pairs_per_angle)
    print(f"{args.out}: {len(info['pairs'])} stereo pairs (frames 2k, 2k+1) at {angles} deg through the cameras of "
          f"{args.cameras} in {time.perf_counter() - t:.1f} s; verify one with: mrslam verify --euroc {args.out} "
          f"--frames 0 1")
    return 0


# --------------------------------------------------------------------------- verify
def frame_features(seq, i: int, cfg):
    """Stereo features of one frame as the verification library's FrameFeatures."""
    from mrslam.vo.stereo import stereo_features
    from place_recognition.verification import FrameFeatures

    f = seq.read(i)
    sf = stereo_features(f.left, f.right, seq.calib, cfg.vo.n_features, fast_threshold=cfg.vo.fast_threshold)
    return FrameFeatures(sf.keypoints, sf.octaves, sf.descriptors, sf.points, depth_sigma=sf.depth_sigma,
                         fb=seq.calib.fx * seq.calib.baseline)


def _pose_error(G: np.ndarray, T: np.ndarray) -> dict:
    """A verified T_ij against a reference relative pose G_ij."""
    E = np.linalg.inv(G) @ T
    return {"T_ij": G.tolist(), "translation_error_m": float(np.linalg.norm(E[:3, 3])),
            "rotation_error_deg": rotation_angle_deg(E)}


def cmd_verify(args: argparse.Namespace) -> int:
    from mrslam.config import load_config
    from mrslam.io import open_sequence
    from mrslam.keyframes import verification_params
    from place_recognition.verification import verify

    cfg = load_config(args.config, args.set)
    seq = open_sequence(args.kitti, args.sequence, args.euroc)
    i, j = args.frames
    for f in (i, j):
        if f not in set(seq.frame_ids.tolist()):
            raise DatasetError(f"frame {f} is not in the sequence ({seq.frame_ids[0]}..{seq.frame_ids[-1]})")
    t0 = time.perf_counter()
    fi, fj = frame_features(seq, i, cfg), frame_features(seq, j, cfg)
    t_feat = time.perf_counter() - t0
    res = verify(fi, fj, seq.calib.K, verification_params(cfg))
    out = {"frames": [i, j], **res.to_dict(), "features_s": t_feat}
    out["T_ij"] = out.pop("T_ab")
    gt = seq.groundtruth(np.array([i, j]))
    if gt is not None and len(gt) == 2 and res.accepted:
        out["groundtruth"] = _pose_error(np.linalg.inv(gt.poses[0]) @ gt.poses[1], res.T_ab)
    if args.reference:  # another trajectory of the same frames, e.g. a published estimate
        from mrslam.io import read_kitti

        ref = read_kitti(args.reference)
        if max(i, j) >= len(ref):
            raise DatasetError(f"{args.reference}: {len(ref)} poses, frame {max(i, j)} is not among them")
        if res.accepted:
            out["reference"] = {"file": str(args.reference),
                                **_pose_error(np.linalg.inv(ref.poses[i]) @ ref.poses[j], res.T_ab)}
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print(f"frames {i} and {j}: {'ACCEPTED' if res.accepted else 'rejected: ' + res.reason}")
        print(f"  matches {res.matches}, inliers {res.inliers} ({res.inlier_ratio:.0%}), scale {res.scale:.4f}, "
              f"verification {res.time_s * 1e3:.1f} ms (+ features {t_feat * 1e3:.0f} ms for both frames)")
        if res.accepted:
            print("  T_ij (maps points from frame j's camera into frame i's):")
            for row in res.T_ab:
                print("   " + " ".join(f"{v:10.5f}" for v in row))
        if "groundtruth" in out:
            g = out["groundtruth"]
            print(f"  against ground truth: {g['translation_error_m']:.3f} m, {g['rotation_error_deg']:.3f} deg")
        if "reference" in out:
            g = out["reference"]
            print(f"  against {g['file']}: {g['translation_error_m']:.3f} m, {g['rotation_error_deg']:.3f} deg")
    return 0 if res.accepted else 1


# --------------------------------------------------------------------------- optimize
def cmd_optimize(args: argparse.Namespace) -> int:
    from backend.g2o import graph_from_g2o, write_g2o
    from backend.keys import robot_char
    from mrslam.config import load_config
    from mrslam.io import Trajectory, write_kitti, write_tum
    from mrslam.io.atomic import write_json_atomic

    cfg = load_config(args.config, args.set)
    b = cfg.backend
    g, counts = graph_from_g2o(args.graph, odom_sigma_t=b.odometry_sigma_t, odom_sigma_r_deg=b.odometry_sigma_r_deg,
                               min_support=args.min_support)
    res = g.optimize(robust=args.robust or b.robust, pcm=b.pcm and not args.no_pcm)
    out = Path(args.out)
    accepted = {c.id for c in res.closures if c.status == "accepted"}
    write_g2o(out / "optimized.g2o", g, res.poses, accepted)
    merged = []
    for r, (frames, P) in sorted(res.poses.items()):
        t = Trajectory(P, frames.astype(np.float64))
        write_kitti(out / f"robot_{robot_char(r)}.kitti.txt", t)
        write_tum(out / f"robot_{robot_char(r)}.tum.txt", t)
        if res.aligned(r):
            merged.append(t)
    if merged:
        write_kitti(out / "merged.kitti.txt", Trajectory(np.concatenate([t.poses for t in merged])))
    summary = {**counts, **res.summary(), "robust": args.robust or b.robust,
               "robots": {robot_char(r): {"keyframes": int(len(f)), "aligned": res.aligned(r)}
                          for r, (f, _P) in sorted(res.poses.items())},
               "closure_reports": [c.__dict__ for c in res.closures]}
    write_json_atomic(out / "summary.json", summary)
    print(f"{args.graph}: {counts['vertices']} keyframes of {len(res.poses)} robots, "
          f"{summary['closures']} closures: {summary['accepted']} kept, {summary['rejected']} rejected "
          f"{summary['rejected_by']}; {len(res.components)} component(s); error {res.initial_error:.4g} -> "
          f"{res.final_error:.4g} in {res.time_s:.2f} s; wrote {out}")
    return 0


# --------------------------------------------------------------------------- run
def cmd_run(args: argparse.Namespace) -> int:
    from mrslam.config import load_config
    from mrslam.fleet import RunOptions, install_sigterm, run_fleet

    if not args.kitti or args.sequence is None:
        raise DatasetError("mrslam run needs --kitti ROOT and --sequence SEQ")
    cfg = load_config(args.config, args.set)
    install_sigterm()
    opts = RunOptions(root=args.kitti, sequence=args.sequence, out=args.out, robots=args.robots,
                      parts=args.parts if args.parts is not None else cfg.run.parts, trial=args.trial,
                      seed=args.seed, scheme=args.scheme or cfg.place_recognition.scheme, realtime=args.realtime,
                      vocabulary=args.vocabulary or "",
                      compare=[s for s in (args.compare or "").split(",") if s],
                      ports=[int(p) for p in (args.ports or "").split(",") if p],
                      startup_timeout_s=args.startup_timeout, whole_sequence=args.whole,
                      frames=_frame_range(args.frames),
                      robot_frames=[_frame_range(x) for x in (args.robot_frames or "").split(",") if x])
    if opts.robot_frames:
        opts.robots = len(opts.robot_frames)
    opts.resume = args.resume
    for k in args.kill:
        r, _, f = k.partition("@")
        try:
            opts.kill.append((int(r), float(f)))
        except ValueError:
            raise DatasetError(f"--kill {k!r}: expected ROBOT@FRACTION, e.g. 3@0.5") from None
    if args.drop_rate is not None:
        cfg.net.drop_rate = args.drop_rate
    if args.delay is not None:
        cfg.net.delay_ms = args.delay
    report = run_fleet(opts, cfg)
    _print_run(report, Path(args.out))
    return 130 if report.get("interrupted") else 0


def _frame_range(s: str | None):
    if not s:
        return None
    a, _, b = s.partition(":")
    try:
        return int(a or 0), int(b)
    except ValueError:
        raise DatasetError(f"--frames {s!r}: expected A:B") from None


def _print_run(rep: dict, out: Path) -> None:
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
    a = rep.get("accuracy") or {}
    if "ate_keyframes_aligned_m" in a:
        rows.append(("ATE (keyframes)", f"odometry only {a['ate_keyframes_odometry_only_m']:.2f} m -> aligned "
                                        f"{a['ate_keyframes_aligned_m']:.2f} m; robots aligned {a['robots_aligned']}"))
    if rep.get("warnings"):
        rows.append(("warnings", f"{len(rep['warnings'])} (see report.json)"))
    rows.append(("outputs", f"{out}/ (merged.kitti.txt, robot_*.kitti.txt, closures.csv, report.json, plots/, "
                            f"map.ply)"))
    w = max(len(k) for k, _ in rows)
    for k, v in rows:
        print(f"  {k:<{w}}  {v}")


def cmd_eval(args: argparse.Namespace) -> int:
    from mrslam.evaluation import evaluate_run, print_eval

    ev = evaluate_run(args.run, args.reference)
    if args.json:
        print(json.dumps(ev, indent=2, default=float))
    else:
        print_eval(ev)
    return 0


def cmd_bench_protocol(args: argparse.Namespace) -> int:
    from mrslam.config import load_config
    from mrslam.protocol import SCHEMES, VARIANTS, parse_counts, run_protocol

    if not args.kitti or args.sequence is None:
        raise DatasetError("mrslam bench protocol needs --kitti ROOT and --sequence SEQ")
    cfg = load_config(args.config, args.set)
    schemes = tuple(x for x in args.schemes.split(",") if x)
    variants = tuple(x for x in (args.variants or "").split(",") if x)
    for x in schemes:
        if x not in SCHEMES:
            raise DatasetError(f"--schemes: unknown scheme {x!r} (one of {', '.join(SCHEMES)})")
    for x in variants:
        if x not in VARIANTS:
            raise DatasetError(f"--variants: unknown variant {x!r} (one of {', '.join(VARIANTS)})")
    try:
        robots = parse_counts(args.robots)
    except ValueError:
        raise DatasetError(f"--robots {args.robots!r}: expected e.g. 2..20 or 2,5,10,20") from None
    s = run_protocol(args.kitti, args.sequence, args.out, cfg, parts=args.parts, robots=robots, trials=args.trials,
                     seed=args.seed, schemes=schemes, variants=variants, workers=args.workers,
                     vocabulary=args.vocabulary or "")
    print((Path(args.out) / "report.md").read_text())
    print(f"wrote {args.out}/protocol.json, report.md and the figures (PNG) in {s['wall_s'] / 60:.1f} min")
    return 0


# --------------------------------------------------------------------------- demo
def cmd_demo(args: argparse.Namespace) -> int:
    """The embedded default: render a city route with revisits, map it with 4 robot processes, align them."""
    from mrslam.config import load_config
    from mrslam.fleet import RunOptions, install_sigterm, run_fleet
    from mrslam.io import KittiSequence
    from mrslam.sim.route import grid_route
    from mrslam.sim.simulate import RENDER_VERSION, simulate
    from mrslam.vo.features import detect_orb
    from place_recognition.vocabulary import VocabularyTree

    cfg = load_config(args.config, args.set)
    install_sigterm()
    out = Path(args.out)
    t_start = time.perf_counter()
    traj = grid_route(blocks=2, legs=8, seed=4)
    data = out / "data"
    bar = ProgressBar("rendering", len(traj))
    try:
        sim = simulate(traj, data, "00", seed=args.seed, workers=2, on_progress=bar.update, replace_stale=True)
    finally:
        bar.close()
    print(f"[{time.perf_counter() - t_start:5.1f} s] synthetic KITTI-format sequence: {len(traj)} frames, "
          f"{traj.length():.0f} m ({sim['frames_rendered']} rendered, {sim['frames_skipped']} cached) in {data}")
    seq = KittiSequence.open(data, "00")
    voc_path = out / f"vocabulary_r{RENDER_VERSION}.npz"  # retrained when the renderer changes the images
    if not voc_path.is_file():
        descs = [detect_orb(seq.read(int(i)).left, 1000)[1] for i in seq.frame_ids[::10]]
        VocabularyTree.train(descs, k=10, L=4, seed=args.seed).save(voc_path)
        print(f"[{time.perf_counter() - t_start:5.1f} s] vocabulary trained (k=10, L=4) -> {voc_path}")
    run_dir = out / "run"
    if run_dir.exists():  # a fresh run every time (the data and vocabulary above are the cache)
        import shutil

        shutil.rmtree(run_dir)
    opts = RunOptions(root=str(data), sequence="00", out=str(run_dir), robots=args.robots, whole_sequence=True,
                      vocabulary=str(voc_path), compare=["query_all"])
    rep = run_fleet(opts, cfg, log=lambda m: print(f"[{time.perf_counter() - t_start:5.1f} s] {m.split('] ')[-1]}",
                                                     flush=True))
    print(f"[{time.perf_counter() - t_start:5.1f} s] done")
    _print_run(rep, run_dir)
    return 130 if rep.get("interrupted") else 0


# --------------------------------------------------------------------------- main
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mrslam", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"mrslam {__version__}")
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--config", metavar="F.toml", help="configuration file (TOML)")
    common.add_argument("--set", metavar="SECTION.KEY=VALUE", action="append", default=[],
                        help="override one configuration value (repeatable)")
    sub = parser.add_subparsers(dest="command", required=True)

    ds = sub.add_parser("dataset", help="inspect datasets and make splits")
    dsub = ds.add_subparsers(dest="dataset_command", required=True)
    info = dsub.add_parser("info", parents=[common], help="frames, calibration, ground truth, revisits")
    _add_dataset_args(info)
    info.add_argument("--json", action="store_true", help="machine-readable output")
    info.add_argument("--verify", action="store_true", help="decode every image and check counts")
    info.set_defaults(func=cmd_dataset_info)
    sp = dsub.add_parser("split", parents=[common], help="write a split definition file (frame ranges)")
    sp.add_argument("--poses", required=True, help="KITTI ground-truth pose file")
    sp.add_argument("--sequence", help="sequence name written into the file (default: the file stem)")
    sp.add_argument("--parts", type=int, default=20)
    sp.add_argument("--overlap", type=int, default=0, help="frames each part extends into the next")
    sp.add_argument("--out", required=True, help="output JSON")
    sp.set_defaults(func=cmd_dataset_split)

    vc = sub.add_parser("vocab", help="train and inspect vocabulary trees")
    vsub = vc.add_subparsers(dest="vocab_command", required=True)
    vt = vsub.add_parser("train", parents=[common], help="train a vocabulary (hierarchical k-medians)")
    vt.add_argument("--images", nargs="+", metavar="GLOB", help="training images (globs)")
    _add_dataset_args(vt)
    vt.add_argument("--frames", metavar="a:b", help="frame range of the sequence")
    vt.add_argument("--every", type=int, default=5, help="use every N-th frame of a sequence (default 5)")
    vt.add_argument("--k", type=int, default=10, help="branching factor (default 10)")
    vt.add_argument("--L", type=int, default=6, help="depth (default 6)")
    vt.add_argument("--features", type=int, default=1000, help="ORB features per image (default 1000)")
    vt.add_argument("--seed", type=int, default=0)
    vt.add_argument("--json", action="store_true")
    vt.add_argument("--out", required=True, help="output vocabulary (.npz)")
    vt.set_defaults(func=cmd_vocab_train)
    vi = vsub.add_parser("info", help="k, L, words and format of a vocabulary")
    vi.add_argument("vocabulary", help="vocabulary file: .npz, DBoW2/DBoW3 .yml[.gz], ORBvoc.txt")
    vi.add_argument("--json", action="store_true")
    vi.set_defaults(func=cmd_vocab_info)

    vp = sub.add_parser("vo", parents=[common], help="stereo visual odometry: keyframe map + trajectories")
    _add_dataset_args(vp)
    vp.add_argument("--frames", metavar="a:b", help="frame range (default all)")
    vp.add_argument("--out", required=True, help="output folder (map/, trajectories, vo.json)")
    vp.set_defaults(func=cmd_vo)

    si = sub.add_parser("simulate", help="render a KITTI-format stereo sequence of a synthetic city")
    si.add_argument("--trajectory", metavar="POSES.txt", help="KITTI pose file to drive along")
    si.add_argument("--route", choices=["grid"], help="generate a route through a street grid instead")
    si.add_argument("--blocks", type=int, default=3, help="grid route: blocks per side (default 3)")
    si.add_argument("--legs", type=int, default=24, help="grid route: street segments driven (default 24)")
    si.add_argument("--out", required=True, metavar="ROOT", help="KITTI odometry root to write")
    si.add_argument("--sequence", default="00")
    si.add_argument("--frames", metavar="A:B,C:D", help="frames to render (default all)")
    si.add_argument("--seed", type=int, default=0)
    si.add_argument("--depth", action="store_true", help="also write left depth maps (depth_0, uint16 m*256)")
    si.add_argument("--workers", type=int, default=2, help="render processes (default 2)")
    si.add_argument("--viewpoint-pairs", metavar="DEG,DEG,...",
                    help="instead: stereo loop pairs seen this many degrees apart, as a raw EuRoC ASL folder")
    si.add_argument("--cameras", metavar="EUROC_DIR", help="--viewpoint-pairs: the real cameras to render through")
    si.add_argument("--pairs-per-angle", type=int, default=1)
    si.set_defaults(func=cmd_simulate)

    ve = sub.add_parser("verify", parents=[common], help="verify frame J against frame I (matching + RANSAC)")
    _add_dataset_args(ve)
    ve.add_argument("--frames", nargs=2, type=int, required=True, metavar=("I", "J"))
    ve.add_argument("--json", action="store_true")
    ve.add_argument("--reference", metavar="POSES.txt",
                    help="also compare with this KITTI-format trajectory of the sequence (e.g. a published estimate)")
    ve.set_defaults(func=cmd_verify)

    op = sub.add_parser("optimize", parents=[common], help="optimise a multi-robot g2o pose graph")
    op.add_argument("graph", metavar="GRAPH.g2o", help="VERTEX_SE3:QUAT / EDGE_SE3:QUAT, gtsam.Symbol keys")
    op.add_argument("--out", required=True, help="output folder")
    op.add_argument("--robust", choices=["gnc", "huber", "cauchy", "none"], help="default: backend.robust (gnc)")
    op.add_argument("--no-pcm", action="store_true", help="skip the pairwise consistency check")
    op.add_argument("--min-support", type=int, default=2,
                    help="consistent closures needed to link two chains (default 2)")
    op.set_defaults(func=cmd_optimize)

    rn = sub.add_parser("run", parents=[common], help="multi-robot mapping: robot processes over zenoh")
    _add_dataset_args(rn)
    rn.add_argument("--robots", type=int, default=2, help="robots (processes), default 2")
    rn.add_argument("--parts", type=int, help="parts the sequence is cut into (default run.parts = 20); "
                                              "n of them are drawn per trial so that two share a revisit")
    rn.add_argument("--whole", action="store_true", help="cut the sequence into exactly --robots parts")
    rn.add_argument("--trial", type=int, default=0)
    rn.add_argument("--seed", type=int, default=0)
    rn.add_argument("--frames", metavar="A:B", help="use only frames A..B-1 of the sequence")
    rn.add_argument("--robot-frames", metavar="A:B,C:D", help="explicit frame range of each robot (sets --robots)")
    rn.add_argument("--scheme", choices=["dii", "centralized", "query_all", "query_all_gv1"],
                    help="place-recognition scheme (default place_recognition.scheme = dii)")
    rn.add_argument("--compare", metavar="S1,S2", help="also run these schemes on the same maps and queries")
    rn.add_argument("--vocabulary", metavar="FILE", help="vocabulary (default: trained on the sequence, cached)")
    rn.add_argument("--realtime", action="store_true", help="robots add-query freely (not in dataset-time order)")
    rn.add_argument("--ports", metavar="P0,P1,...", help="robot ports (default: free ports)")
    rn.add_argument("--startup-timeout", type=float, default=30.0, help="seconds for every robot to come up")
    rn.add_argument("--resume", action="store_true", help="continue in an existing RUNDIR (complete maps load)")
    rn.add_argument("--kill", action="append", default=[], metavar="ROBOT@FRACTION",
                    help="fault injection: SIGKILL a robot when the fleet has processed this fraction of its frames")
    rn.add_argument("--drop-rate", type=float, help="fault injection: probability that a data message is lost")
    rn.add_argument("--delay", type=float, metavar="MS", help="fault injection: delay of every data message")
    rn.add_argument("--out", required=True, metavar="RUNDIR")
    rn.set_defaults(func=cmd_run)

    ev = sub.add_parser("eval", help="relative precision/recall, closures, ATE/RPE, bytes of a run directory")
    ev.add_argument("run", metavar="RUNDIR")
    ev.add_argument("--reference", metavar="RUNDIR_CENTRALIZED",
                    help="reference run (default: centralized, replayed from the run's persisted keyframes)")
    ev.add_argument("--json", action="store_true")
    ev.set_defaults(func=cmd_eval)

    be = sub.add_parser("bench", help="the paper's evaluation protocol")
    bsub = be.add_subparsers(dest="bench_command", required=True)
    bp = bsub.add_parser("protocol", parents=[common], help="all schemes over the paper's trials, with figures")
    _add_dataset_args(bp)
    bp.add_argument("--parts", type=int, default=20)
    bp.add_argument("--robots", default="2..20", help="robot counts: 2..20 or 2,5,10,20 (default 2..20)")
    bp.add_argument("--trials", type=int, default=10)
    bp.add_argument("--seed", type=int, default=0)
    bp.add_argument("--schemes", default="dii,centralized,query_all,query_all_gv1")
    bp.add_argument("--variants", help="beyond the paper: dii_k2,dii_k4,dii_compact,centralized_compact")
    bp.add_argument("--vocabulary", metavar="FILE")
    bp.add_argument("--workers", type=int, default=2, help="processes (default 2)")
    bp.add_argument("--out", required=True, metavar="DIR", help="output (resumable: finished trials are kept)")
    bp.set_defaults(func=cmd_bench_protocol)

    demo = sub.add_parser("demo", parents=[common], help="run the embedded default on generated data")
    demo.add_argument("--out", default="mrslam-demo", help="output folder (default: ./mrslam-demo)")
    demo.add_argument("--robots", type=int, default=4)
    demo.add_argument("--seed", type=int, default=0)
    demo.set_defaults(func=cmd_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except USER_ERRORS as e:
        print(f"mrslam: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("mrslam: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
