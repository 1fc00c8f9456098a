"""Render a KITTI-format stereo sequence of the synthetic city along a trajectory.

Output (readable by :class:`mrslam.io.KittiSequence` and any KITTI tool)::

    ROOT/sequences/XX/image_0/NNNNNN.png, image_1/NNNNNN.png   (rendered frames only)
    ROOT/sequences/XX/calib.txt     P0..P3 (P2 = P0, P3 = P1), KITTI 00's by default
    ROOT/sequences/XX/times.txt     10 Hz, one line per trajectory pose
    ROOT/sequences/XX/depth_0/NNNNNN.png  optional: left depth, uint16 metres x 256 (0 = sky)
    ROOT/sequences/XX/sim.json      seed, trajectory checksum, renderer version
    ROOT/poses/XX.txt               the trajectory (ground truth)

Frames are rendered by worker processes (one OpenGL context each), every
image is written atomically, and a rerun skips frames already rendered for
the same world (same trajectory checksum and seed).
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
import os
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from mrslam.errors import DatasetError
from mrslam.io.atomic import write_bytes_atomic, write_json_atomic, write_text_atomic
from mrslam.io.common import StereoCalib
from mrslam.io.trajectory import Trajectory, format_kitti

RENDER_VERSION = 4  # bump whenever the world, textures or renderer change what is drawn
KITTI00_K = np.array([[718.856, 0.0, 607.1928], [0.0, 718.856, 185.2157], [0.0, 0.0, 1.0]])
KITTI00 = StereoCalib(K=KITTI00_K, baseline=386.1448 / 718.856, width=1241, height=376)


def parse_frames(spec: str | None, n: int) -> np.ndarray:
    """'0:300,830:900' -> sorted unique frame numbers (Python slice semantics, clipped to n)."""
    if not spec:
        return np.arange(n)
    out: list[int] = []
    for part in spec.split(","):
        part = part.strip()
        if ":" in part:
            a, b = part.split(":", 1)
            try:
                lo, hi = int(a) if a else 0, int(b) if b else n
            except ValueError:
                raise DatasetError(f"--frames {spec!r}: {part!r} is not a:b") from None
            out.extend(range(max(0, lo), min(n, hi)))
        else:
            try:
                i = int(part)
            except ValueError:
                raise DatasetError(f"--frames {spec!r}: {part!r} is not a frame number") from None
            if 0 <= i < n:
                out.append(i)
    if not out:
        raise DatasetError(f"--frames {spec!r}: selects no frame of the {n}-pose trajectory")
    return np.unique(np.asarray(out, dtype=np.int64))


def calib_text(c: StereoCalib) -> str:
    P0 = np.c_[c.K, np.zeros(3)]
    P1 = P0.copy()
    P1[0, 3] = -c.fx * c.baseline
    rows = []
    for name, P in (("P0", P0), ("P1", P1), ("P2", P0), ("P3", P1)):
        rows.append(f"{name}: " + " ".join(f"{v:.12e}" for v in P.ravel()))
    return "\n".join(rows) + "\n"


def trajectory_digest(poses: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(poses[:, :3, :4], dtype=np.float64).tobytes()).hexdigest()[:16]


#: the frames' PNG encoding: each row predicted from the one above (filter "up"), the residuals Huffman-coded
#: without LZ77 matching (a render's sensor noise leaves deflate's string matching little to find): lossless like
#: every PNG (the same pixels), against zlib level 1 with OpenCV's default filtering 2x faster to encode and to
#: decode and 3 % smaller (benchmarks/bench_render.py); an OpenCV without the filter option keeps its default one
PNG_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY] + (
    [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_UP] if hasattr(cv2, "IMWRITE_PNG_FILTER") else [])


def _png(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", img, PNG_PARAMS)
    if not ok:  # pragma: no cover
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def _worker(args) -> int:
    poses, world, calib, seed, frames, seq_dir, depth, threads, q = args
    os.environ["LP_NUM_THREADS"] = str(threads)
    from mrslam.sim.render import StereoRenderer

    r = StereoRenderer(world, calib, seed=seed)
    for i in frames:
        left, right, z = r.render_stereo(poses[i], depth=depth, frame=int(i))
        name = f"{int(i):06d}.png"
        write_bytes_atomic(seq_dir / "image_1" / name, _png(right))
        if depth:
            zz = np.where(np.isfinite(z), np.clip(z * 256.0, 0, 65535), 0).astype(np.uint16)
            write_bytes_atomic(seq_dir / "depth_0" / name, _png(zz))
        write_bytes_atomic(seq_dir / "image_0" / name, _png(left))  # last: its presence marks the frame done
        if q is not None:
            q.put(1)
    r.release()
    return len(frames)


def simulate(traj: Trajectory, root: str | Path, sequence: str = "00", frames: np.ndarray | None = None,
             seed: int = 0, calib: StereoCalib = KITTI00, depth: bool = False, workers: int = 2,
             threads_per_worker: int = 1, on_progress: Callable[[int, int], None] | None = None,
             replace_stale: bool = False) -> dict:
    """Render ``frames`` of ``traj`` into a KITTI odometry root; returns a summary."""
    import time

    root = Path(root)
    seq_dir = root / "sequences" / sequence
    poses = traj.poses
    n = len(poses)
    frames = np.arange(n) if frames is None else np.asarray(frames, dtype=np.int64)
    _write_sequence_files(traj, root, sequence, seed, calib, depth, replace_stale)
    todo = [int(i) for i in frames if not (seq_dir / "image_0" / f"{int(i):06d}.png").is_file()
            or not (seq_dir / "image_1" / f"{int(i):06d}.png").is_file()
            or (depth and not (seq_dir / "depth_0" / f"{int(i):06d}.png").is_file())]
    t0 = time.perf_counter()
    workers = max(1, min(workers, len(todo))) if todo else 0
    _render(poses, calib, seed, todo, seq_dir, depth, threads_per_worker, workers, on_progress)
    dt = time.perf_counter() - t0
    return {"root": str(root), "sequence": sequence, "frames_rendered": len(todo),
            "frames_skipped": int(len(frames) - len(todo)), "seconds": dt,
            "stereo_fps": len(todo) / dt if dt > 0 and todo else 0.0, "workers": workers}


def _write_sequence_files(traj: Trajectory, root: Path, sequence: str, seed: int, calib: StereoCalib, depth: bool,
                          replace_stale: bool) -> None:
    """The sequence's folders, sim.json, calib.txt, times.txt and ground truth (a different rendering already
    there: DatasetError, or its images deleted with ``replace_stale``)."""
    seq_dir = root / "sequences" / sequence
    poses = traj.poses
    n = len(poses)
    digest = trajectory_digest(poses)
    meta = {"format": "mrslam-sim", "render_version": RENDER_VERSION, "seed": seed, "trajectory_sha": digest,
            "frames_total": n, "calib": calib.to_dict()}
    meta_path = seq_dir / "sim.json"
    if meta_path.is_file():
        old = json.loads(meta_path.read_text())
        keys = ("render_version", "seed", "trajectory_sha", "calib")
        if any(old.get(k) != meta[k] for k in keys):
            if not replace_stale:
                raise DatasetError(f"{seq_dir}: holds a different rendering (seed, trajectory, calibration or "
                                   "renderer version); choose another --out or --sequence, or delete it")
            for sub in ("image_0", "image_1", "depth_0"):
                for f in (seq_dir / sub).glob("*.png") if (seq_dir / sub).is_dir() else []:
                    f.unlink()
    for sub in ("image_0", "image_1") + (("depth_0",) if depth else ()):
        (seq_dir / sub).mkdir(parents=True, exist_ok=True)
    write_json_atomic(meta_path, meta)
    write_text_atomic(seq_dir / "calib.txt", calib_text(calib))
    write_text_atomic(seq_dir / "times.txt", "".join(f"{0.1 * i:.6e}\n" for i in range(n)))
    (root / "poses").mkdir(parents=True, exist_ok=True)
    write_text_atomic(root / "poses" / f"{sequence}.txt", format_kitti(traj))


def _render(poses, calib: StereoCalib, seed: int, todo: list[int], seq_dir: Path, depth: bool,
            threads_per_worker: int, workers: int, on_progress) -> None:
    """Render the frames ``todo``: in this process (one worker) or in a pool of ``workers`` processes (the world
    built once, here, for all of them)."""
    if not workers:
        return
    from mrslam.sim.world import build_world

    world = build_world(poses, seed)
    if workers == 1:
        class _Q:
            def __init__(self):
                self.k = 0

            def put(self, _x):
                self.k += 1
                if on_progress:
                    on_progress(self.k, len(todo))
        _worker((poses, world, calib, seed, todo, seq_dir, depth, threads_per_worker, _Q()))
    elif workers > 1:
        from mrslam.sim.textures import warm_texture_cache
        from mrslam.sim.world import N_CLUTTER, N_FACADES, N_GROUND

        warm_texture_cache(seed, N_FACADES, N_GROUND, N_CLUTTER)  # one bank for all the workers
        chunks = [todo[w::workers] for w in range(workers)]
        ctx = mp.get_context("spawn")
        with ctx.Manager() as mgr:
            q = mgr.Queue()
            with ctx.Pool(workers) as pool:
                res = pool.map_async(_worker, [(poses, world, calib, seed, c, seq_dir, depth, threads_per_worker, q)
                                               for c in chunks])
                done = 0
                while done < len(todo):
                    try:
                        q.get(timeout=1.0)
                        done += 1
                        if on_progress:
                            on_progress(done, len(todo))
                    except Exception:  # noqa: BLE001 - queue.Empty from a manager proxy
                        if res.ready():
                            break
                res.get()
