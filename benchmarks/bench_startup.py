"""Start-up times of the CLI's processes (issue 38), this code and optionally an older copy (``--baseline-code DIR``:
its mrslam, place_recognition, backend on PYTHONPATH), alternating, the median of ``--repeat`` rounds:

- ``python -m mrslam robot --help`` and ``python -m mrslam vo --help`` (wall time of the process);
- ``mrslam vo`` over one frame of a real KITTI sequence (the process's wall time: imports, one frame, the map);
- ``mrslam robot`` alone (a fleet of one, ``--fast --linger 0``) over one frame: the time to its "mapping"
  line (imports, the endpoint, the vocabulary; its VO starts next) and to its exit (one frame, the alignment,
  the outputs);
- with ``--vo-frames N``: ``mrslam vo`` over frames 0..N-1 as a whole process, and its frames/s.

    python benchmarks/bench_startup.py --kitti ../shared/data/kitti --sequence 01 --vocabulary V.npz \\
        --baseline-code /tmp/old --repeat 5
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _common import ROOT, save

from mrslam.net.transport import free_port


def _timed(cmd: list[str], code: str, until: str | None = None) -> tuple[float, float]:
    """(seconds to the first output line containing ``until`` or to the exit, seconds to the exit)."""
    env = {**os.environ, "PYTHONPATH": code}
    t0 = time.monotonic()
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, cwd=code)
    first = None
    for line in p.stdout:
        if until and first is None and until in line:
            first = time.monotonic() - t0
    rc = p.wait()
    total = time.monotonic() - t0
    if rc != 0:
        raise SystemExit(f"{' '.join(cmd)} exited with {rc}")
    return (first if first is not None else total), total


def measure(code: str, args, tmp: Path, secret: Path) -> dict:
    py = [sys.executable, "-m", "mrslam"]
    out = {"robot --help": _timed(py + ["robot", "--help"], code)[1],
           "vo --help": _timed(py + ["vo", "--help"], code)[1]}
    d = Path(tempfile.mkdtemp(dir=tmp))
    out["vo, one frame (exit)"] = _timed(py + ["vo", "--kitti", args.kitti, "--sequence", args.sequence, "--frames",
                                               "0:1", "--out", str(d / "vo")], code)[1]
    first, total = _timed(py + ["robot", "--id", "0", "--robots", "1", "--kitti", args.kitti, "--sequence",
                                args.sequence, "--frames", "0:1", "--vocabulary", args.vocabulary, "--fleet", "startup",
                                "--secret", str(secret), "--listen", f"127.0.0.1:{free_port()}", "--fast", "--linger",
                                "0", "--out", str(d / "robot")], code, until=": mapping")
    out["robot, to mapping"], out["robot, one frame (exit)"] = first, total
    if args.vo_frames:  # the whole `mrslam vo` process over N frames: its frames/s, imports and the map included
        t = _timed(py + ["vo", "--kitti", args.kitti, "--sequence", args.sequence, "--frames",
                         f"0:{args.vo_frames}", "--out", str(d / "vo_n")], code)[1]
        out[f"vo, {args.vo_frames} frames (exit)"] = t
        out[f"vo, {args.vo_frames} frames: frames/s"] = args.vo_frames / t
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--kitti", required=True)
    ap.add_argument("--sequence", default="01")
    ap.add_argument("--vocabulary", required=True)
    ap.add_argument("--baseline-code")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--name", default="startup")
    ap.add_argument("--vo-frames", type=int, default=0, metavar="N",
                    help="also `mrslam vo` over frames 0..N-1 as a whole process (its frames/s)")
    args = ap.parse_args()
    args.kitti, args.vocabulary = str(Path(args.kitti).resolve()), str(Path(args.vocabulary).resolve())
    codes = {"current": str(ROOT)} | ({"baseline": str(Path(args.baseline_code).resolve())}
                                       if args.baseline_code else {})
    with tempfile.TemporaryDirectory() as t:
        tmp = Path(t)
        secret = tmp / "secret"
        subprocess.run([sys.executable, "-m", "mrslam", "fleet", "secret", str(secret)], check=True,
                       capture_output=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
        rounds: dict[str, list[dict]] = {k: [] for k in codes}
        for _ in range(args.repeat):
            for k, code in codes.items():
                rounds[k].append(measure(code, args, tmp, secret))
    res = {k: {m: statistics.median(r[m] for r in rs) for m in rs[0]} for k, rs in rounds.items()}
    print(f"seconds, median of {args.repeat} rounds" + "".join(f"{k:>12s}" for k in res))
    for m in res["current"]:
        print(f"{m:34s}" + "".join(f"{res[k][m]:12.3f}" for k in res))
    save(args.name, {"kitti": args.kitti, "sequence": args.sequence, "repeat": args.repeat, **res})


if __name__ == "__main__":
    main()
