"""``mrslam run --live``: a fleet of standalone robots on one machine, the ``mrslam robot`` code path.

Each robot is its own ``mrslam robot`` process (:mod:`mrslam.fleet.standalone`) with its own loopback endpoint
and part of the sequence, connecting to the others; nothing orders their add-queries (the runner's replay
stays for the paper's protocol: ``mrslam run`` without ``--live``). This module starts them, optionally kills
one or starts one late (fault injection), waits for them and collects their outputs into the run directory::

    RUNDIR/fleet.secret           the run's fleet secret
    RUNDIR/.keys/                 every robot's message-signing key, certified by a CA made for the run (0700)
    RUNDIR/robot_<r>/             robot r's own outputs (its map, report.json, queries.jsonl, its alignment)
    RUNDIR/robot_<r>.log          its log
    RUNDIR/merged.kitti.txt       the alignment of the lowest surviving robot (every robot keeps its own)
    RUNDIR/merged.frames.txt, keyframes.csv, closures.csv, robot_<c>.*   the same robot's
    RUNDIR/run.json, queries.jsonl  kind "live": a run directory of :mod:`mrslam.io.rundir` (every robot's
                                  add-queries), so that ``mrslam eval`` / ``export`` read it
    RUNDIR/report.json            the fleet: parts, wall time, each robot's figures, the lowest one's headline
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from mrslam.errors import FleetError
from mrslam.io.atomic import write_json_atomic, write_text_atomic
from mrslam.net.transport import free_port, write_auth


@dataclass
class LocalFleet:
    root: str
    sequence: str
    parts: list[tuple[int, int]]
    vocabulary: str
    out: str
    fleet: str = "local"
    rate_hz: float | None = 0.0  # 0: --fast; None: the camera's rate
    drop_policy: str = "none"  # at a rate: mrslam robot --drop-policy
    linger_s: float = 15.0
    replicas: int = 1
    sets: list[str] = field(default_factory=list)  # KEY=VALUE configuration for every robot
    mono_robots: list[int] = field(default_factory=list)
    late: tuple[int, float] | None = None  # (robot, seconds): start it that late
    kill: tuple[int, float] | None = None  # (robot, seconds): SIGKILL it then
    alignment: str = "online"
    config: str = ""  # a configuration file every robot reads
    view: str | None = None  # the live view: "spawn" (one viewer for the fleet) or a viewer's URL
    record: bool = False  # each robot records RUNDIR/robot_<r>/run.rrd (mrslam run --live: with the viz extra)
    # each robot's dataset flags for mrslam robot (a recording per robot: --euroc DIR, --bag PATH --left-topic ...,
    # --kitti ROOT --sequence SEQ, with --frames); empty: --kitti root --sequence sequence --frames of its part
    robot_data: list[list[str]] = field(default_factory=list)


def _command(f: LocalFleet, r: int, ports: list[int], secret: Path, up: list[int],
             keys: Path | None = None) -> list[str]:
    a, b = f.parts[r]
    data = f.robot_data[r] if f.robot_data else ["--kitti", f.root, "--sequence", f.sequence, "--frames", f"{a}:{b}"]
    cmd = [sys.executable, "-m", "mrslam", "robot", "--id", str(r), "--robots", str(len(f.parts)), *data,
           "--vocabulary", f.vocabulary, "--fleet", f.fleet,
           "--secret", str(secret), *(["--keys", str(keys)] if keys else []), "--listen", f"127.0.0.1:{ports[r]}",
           "--linger", str(f.linger_s),
           "--out", str(Path(f.out) / f"robot_{r}"), "--replicas", str(f.replicas), "--alignment", f.alignment,
           "--startup-timeout", "10" if f.late else "60", *[x for kv in f.sets for x in ("--set", kv)]]
    cmd += ["--fast"] if f.rate_hz == 0 else ([] if f.rate_hz is None else ["--rate", str(f.rate_hz)])
    if f.drop_policy != "none":
        cmd += ["--drop-policy", f.drop_policy]
    if r in f.mono_robots:
        cmd.append("--mono")
    if f.config:
        cmd += ["--config", f.config]
    if up:
        cmd += ["--connect", ",".join(f"127.0.0.1:{ports[x]}" for x in up)]
    if f.view:
        cmd += ["--view", f.view]
    if f.record:  # every robot's stream in RUNDIR/robot_<r>/run.rrd (a standalone robot records when asked)
        cmd += ["--record", str(Path(f.out) / f"robot_{r}" / "run.rrd")]
    return cmd


def run_local_fleet(f: LocalFleet, log=print) -> dict:
    """Start the fleet, wait for it, collect its outputs; returns ``RUNDIR/report.json``'s content."""
    out = Path(f.out)
    if any(out.glob("robot_*/report.json")):
        raise FleetError(f"{out} already holds a fleet's outputs; choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    n = len(f.parts)
    for what, x in (("late", f.late), ("kill", f.kill)):
        if x is not None and not 0 <= x[0] < n:
            raise FleetError(f"{what} robot {x[0]}: there is no such robot (robots 0..{n - 1})")
    secret = out / "fleet.secret"
    write_auth(secret)
    from mrslam.net.certs import make_signing_keys

    keys = out / ".keys"  # every robot's messages signed with a key of the run's own CA (its key never written)
    make_signing_keys(keys, list(range(n)))
    if f.view == "spawn":  # one viewer for the whole fleet, every robot streams to it
        from mrslam.viz import spawn_viewer

        f.view = spawn_viewer()
    ports = [free_port() for _ in range(n)]
    t0 = time.perf_counter()
    procs, killed = _run_processes(f, out, ports, secret, keys, t0, log)
    wall = time.perf_counter() - t0
    dead = {f.kill[0]} if killed else set()
    bad = [r for r, p in procs.items() if p.returncode != 0 and r not in dead]
    if bad:
        tail = (out / f"robot_{bad[0]}.log").read_text().strip().splitlines()[-3:]
        raise FleetError(f"robots {bad} failed (robot {bad[0]}: {' | '.join(tail)}); see {out}/robot_<r>.log")
    return _collect(f, out, [r for r in range(n) if r not in dead], dead, wall)


def _run_processes(f: LocalFleet, out: Path, ports: list[int], secret: Path, keys: Path, t0: float, log):
    """Start the robots (a late one after its delay), kill the one to kill when due, wait for them all:
    (the processes, whether one was killed)."""
    n = len(f.parts)
    order = [r for r in range(n) if not f.late or r != f.late[0]] + ([f.late[0]] if f.late else [])
    procs: dict[int, subprocess.Popen] = {}
    logs = {r: open(out / f"robot_{r}.log", "w") for r in range(n)}  # noqa: SIM115 - closed below
    killed = False
    try:
        for i, r in enumerate(order):
            if f.late and r == f.late[0]:
                while time.perf_counter() - t0 < f.late[1]:
                    time.sleep(0.1)
            procs[r] = subprocess.Popen(_command(f, r, ports, secret, order[:i], keys), stdout=logs[r],
                                        stderr=subprocess.STDOUT)
        log(f"{n} robots started (ports {ports[0]}..): logs in {out}/robot_<r>.log")
        while any(p.poll() is None for p in procs.values()):
            if f.kill and not killed and time.perf_counter() - t0 >= f.kill[1]:
                procs[f.kill[0]].kill()
                killed = True
                log(f"robot {f.kill[0]} killed at {time.perf_counter() - t0:.0f} s")
            time.sleep(0.1)
    except BaseException:
        for p in procs.values():
            p.kill()
        raise
    finally:
        for fh in logs.values():
            fh.close()
    return procs, killed


def _collect(f: LocalFleet, out: Path, alive: list[int], dead: set[int], wall: float) -> dict:
    """The fleet's run directory from its robots' (the lowest surviving robot's alignment), and its report."""
    n = len(f.parts)
    reps = {r: json.loads((out / f"robot_{r}" / "report.json").read_text()) for r in alive}
    first = out / f"robot_{alive[0]}"
    names = ["merged.kitti.txt", "merged.frames.txt", "keyframes.csv", "closures.csv", "groundtruth.kitti.txt",
             *[p.name for p in first.glob("robot_*.*.txt")]]
    for name in names:
        if (first / name).is_file():
            tmp = out / f".{name}.tmp"
            shutil.copyfile(first / name, tmp)
            tmp.replace(out / name)
    # a run directory of its own (mrslam.io.rundir): every robot's map in RUNDIR/robot_<r>/robot_<r>/, every
    # robot's add-queries, the lowest surviving robot's alignment
    meta = json.loads((first / "run.json").read_text())
    write_json_atomic(out / "run.json", {**meta, "kind": "live", "map_root": "robot_{r}",
                                         "parts": {str(r): list(p) for r, p in enumerate(f.parts)}})
    write_text_atomic(out / "queries.jsonl", "".join((out / f"robot_{r}" / "queries.jsonl").read_text()
                                                     for r in alive))
    report = {"fleet": f.fleet, "robots": n, "parts": f.parts, "replicas": f.replicas, "wall_s": wall,
              "killed": sorted(dead), "late": f.late, "merged_from_robot": alive[0],
              "per_robot": {r: {k: rep.get(k) for k in ("add_queries", "bytes_per_add_query", "closures",
                                                          "aligned_robots", "ate_merged_keyframes",
                                                          "alignment_latency_s_median", "handoff")}
                            for r, rep in reps.items()}}
    report.update({k: reps[alive[0]].get(k) for k in ("headline", "aligned", "segments")})
    write_json_atomic(out / "report.json", report)
    return report
