"""Helpers shared by the benchmarks: timing and JSON output."""

from __future__ import annotations

import json
import platform
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
OUT = ROOT / "benchmarks" / "out"


def timeit(fn, repeat: int = 20, warmup: int = 2) -> dict:
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return {"median_s": statistics.median(ts), "min_s": min(ts), "max_s": max(ts), "repeat": repeat}


def portable(obj, prefixes: dict[str, str] | None = None):
    """``obj`` (JSON-like) with this machine's absolute paths in its strings made portable: the real data folder
    (MRSLAM_DATA, default ../shared/data) as ``../shared/data`` and the project's root as ``.``."""
    import os

    if prefixes is None:
        data = Path(os.environ.get("MRSLAM_DATA", ROOT.parent / "shared" / "data")).resolve()
        prefixes = {str(data): "../shared/data", str(ROOT.parent / "shared" / "data"): "../shared/data",
                    str(ROOT): "."}
    if isinstance(obj, str):
        for a, b in prefixes.items():
            obj = obj.replace(a, b)
        return obj
    if isinstance(obj, dict):
        return {k: portable(v, prefixes) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [portable(v, prefixes) for v in obj]
    return obj


def save(name: str, data: dict) -> Path:
    from mrslam.io.atomic import write_json_atomic

    data = portable({"benchmark": name, "python": platform.python_version(), "machine": platform.machine(), **data})
    path = OUT / f"{name}.json"
    write_json_atomic(path, data)
    print(f"wrote {path}")
    return path


def children_cpu_s() -> float:
    """User + system CPU seconds of this process's finished children so far (``mrslam run`` and every process it
    started): the difference around a run is the run's CPU."""
    import resource

    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def mrslam_run(argv: list[str], out: Path, code: Path = ROOT, what: str = "mrslam run") -> tuple[dict, float]:
    """``python -m mrslam run ARGV --out OUT`` from checkout ``code`` (its own package on PYTHONPATH), OUT emptied
    first: (its report.json, the command's wall time in seconds); SystemExit with its stderr's tail if it fails."""
    import os
    import shutil
    import subprocess

    shutil.rmtree(out, ignore_errors=True)
    env = dict(os.environ, PYTHONPATH=str(code))
    t = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "mrslam", "run", *argv, "--out", str(out)], cwd=code, env=env,
                       capture_output=True, text=True)
    wall = time.perf_counter() - t
    if p.returncode:
        raise SystemExit(f"{what}: mrslam run failed ({p.returncode}):\n{p.stderr[-3000:]}")
    return json.loads((Path(out) / "report.json").read_text()), wall


def dump(obj) -> str:
    return json.dumps(obj, indent=2)
