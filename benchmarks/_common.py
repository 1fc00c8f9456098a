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


def save(name: str, data: dict) -> Path:
    from mrslam.io.atomic import write_json_atomic

    data = {"benchmark": name, "python": platform.python_version(), "machine": platform.machine(), **data}
    path = OUT / f"{name}.json"
    write_json_atomic(path, data)
    print(f"wrote {path}")
    return path


def dump(obj) -> str:
    return json.dumps(obj, indent=2)
