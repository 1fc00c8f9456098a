"""The fleet runner behind ``mrslam run``: robot processes over zenoh, a replay scheduler, the run directory.

:func:`run_fleet` starts one OS process per robot (``python -m mrslam.fleet.process``, plus a server process for
the centralized scheme). They talk only through zenoh (peer mode, loopback, explicit endpoints, free
ports); the runner is one more zenoh peer that gives orders on ``robot/<r>/ctl`` and listens to
``robot/<r>/status``.

Replay (the default) is deterministic: each robot runs VO on its part as fast as it can and announces its
keyframes; the runner issues the add-queries one at a time in the order of each keyframe's time since its
robot's start (the robots of the paper's protocol drive their parts at the same time; ties by robot id),
an add-query at time t only once every robot has processed its part up to t. ``realtime`` lets every
robot add-query its keyframes as soon as it makes them.

At the end the backend robot (the lowest id) aligns the fleet from the odometry and closures it received
and publishes the alignment; the runner writes the run directory (docs/usage.md, "The run directory").
"""

from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from mrslam.config import Config
from mrslam.errors import FleetError
from mrslam.fleet.prepare import RunOptions, choose_parts, make_spec, open_run_sequence
from mrslam.fleet.scheduler import ReplayScheduler, RobotState
from mrslam.io.atomic import write_json_atomic
from mrslam.io.fleetspec import FleetSpec
from mrslam.net.codec import Message, MsgType
from mrslam.net.messages import ALL_ALIGNMENTS, ALL_STATUS, RUNNER_ID, SERVER_ID, robot_key
from mrslam.net.transport import Endpoint, NetError, write_auth
from mrslam.vocab import default_vocabulary


# ----------------------------------------------------------------------------- the running fleet
class Fleet:
    """The robot processes of one run and the runner's zenoh endpoint."""

    def __init__(self, spec: FleetSpec, run_dir: Path, opts: RunOptions):
        self.spec, self.dir, self.opts = spec, run_dir, opts
        self.n = spec.robots
        self.procs: dict[int, subprocess.Popen] = {}
        self.logs: dict[int, Path] = {}
        self.events: queue.Queue = queue.Queue()
        self.alignment: Message | None = None
        self.ep: Endpoint | None = None
        self.feed = None  # the live view's feed (mrslam.fleet.viewfeed), or None

    def show(self, r: int, ev: dict) -> None:
        """Pass a status event to the live view; a view that fails is dropped, never the run."""
        if self.feed is None:
            return
        try:
            self.feed.on_event(r, ev)
        except Exception as e:  # noqa: BLE001
            self.feed = None
            print(f"warning: the live view stopped: {type(e).__name__}: {e}", flush=True)

    # ----------------------------------------------------------------- start / stop
    def launch(self) -> None:
        spec = self.spec
        spec_path = self.dir / "fleet.json"
        write_json_atomic(spec_path, spec.to_json())
        if spec.auth_file:
            write_auth(spec.auth_file)
        ids = list(range(self.n)) + ([SERVER_ID] if spec.server_port else [])
        keys = None
        if spec.keys_dir:
            from mrslam.net.certs import make_signing_keys, signing_keys_of

            make_signing_keys(spec.keys_dir, [*range(self.n), "runner"] + (["server"] if SERVER_ID in ids else []))
            keys = signing_keys_of(spec.keys_dir, "runner")
        self.ep = Endpoint(spec.fleet, RUNNER_ID, spec.runner_port, [], auth_file=spec.auth_file, keys=keys)
        self.ep.subscribe(ALL_STATUS, self._on_status)
        self.ep.subscribe(ALL_ALIGNMENTS, self._on_alignment)
        self.t_launch = time.perf_counter()
        self.gone_at: dict[str, float] = {}
        self.ep.watch_alive(self._on_alive)
        (self.dir / "logs").mkdir(parents=True, exist_ok=True)
        env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
               "PYTHONUNBUFFERED": "1"}
        for r in ids:
            if self.opts.robot_cmd and r in self.opts.robot_cmd:
                cmd = self.opts.robot_cmd[r]
            else:
                cmd = [sys.executable, "-m", "mrslam.fleet.process", "--spec", str(spec_path)]
                cmd += ["--server"] if r == SERVER_ID else ["--robot", str(r)]
            name = "server" if r == SERVER_ID else f"robot_{r}"
            self.logs[r] = self.dir / "logs" / f"{name}.log"
            with open(self.logs[r], "wb") as log:
                # own session: a Ctrl-C reaches the runner only, which then shuts the fleet down in order
                self.procs[r] = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env,
                                                 start_new_session=True)

    def _on_status(self, m: Message) -> None:
        try:
            self.events.put((int(m.sender), json.loads(m.text())))
        except ValueError:
            pass

    def _on_alive(self, name: str, alive: bool) -> None:
        if not alive:
            self.gone_at.setdefault(name, time.perf_counter() - self.t_launch)

    def _on_alignment(self, m: Message) -> None:
        self.alignment = m

    def last_log_line(self, r: int) -> str:
        try:
            lines = [x for x in self.logs[r].read_text(errors="replace").splitlines() if x.strip()]
        except OSError:
            return ""
        return lines[-1] if lines else ""

    def name(self, r: int) -> str:
        return "server" if r == SERVER_ID else f"robot {r}"

    def control(self, r: int, timeout_s: float = 2.0, **cmd) -> dict | None:
        got = self.ep.request(robot_key(r, "ctl"), r, MsgType.CONTROL, timeout_s, text=json.dumps(cmd))
        if not got:
            return None
        try:
            return json.loads(got[0].text())
        except ValueError:
            return None

    def wait_ready(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        waiting = set(self.procs)
        while waiting:
            for r in sorted(waiting):
                p = self.procs[r]
                if p.poll() is not None:
                    msg = self.last_log_line(r) or f"exit status {p.returncode}"
                    raise FleetError(f"{self.name(r)} failed to start: {msg} (log: {self.logs[r]})")
                rep = self.control(r, 0.3, cmd="ping")
                if rep and rep.get("ready"):
                    waiting.discard(r)
            if waiting and time.monotonic() > deadline:
                names = ", ".join(self.name(r) for r in sorted(waiting))
                raise FleetError(f"{names} did not come up within {timeout_s:.0f} s "
                                 f"(logs in {self.dir / 'logs'})")
            if waiting:
                time.sleep(0.1)

    def alive(self, r: int) -> bool:
        return self.procs[r].poll() is None

    def shutdown(self, grace_s: float = 5.0) -> None:
        """Ask every process to quit, then terminate and kill what is left: no orphans."""
        if self.ep is not None:
            for r, p in self.procs.items():
                if p.poll() is None:
                    try:
                        self.control(r, 0.3, cmd="quit")
                    except Exception:  # noqa: BLE001
                        pass
        deadline = time.monotonic() + grace_s
        for p in self.procs.values():
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.terminate()
        for p in self.procs.values():
            try:
                p.wait(timeout=2.0)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        if self.ep is not None:
            self.ep.close()
            self.ep = None


@dataclass
class SchemeRun:
    scheme: str
    add_results: list[dict]
    stats: dict
    alignment: Message | None
    aligned_summary: dict | None
    robots: dict[int, RobotState]
    warnings: list[str]
    wall_s: float
    interrupted: bool = False
    timeouts: int = 0
    dead: list[int] = field(default_factory=list)
    killed: list[dict] = field(default_factory=list)
    gone_at: dict[str, float] = field(default_factory=dict)


def _pump(fleet: Fleet, sched: ReplayScheduler, log) -> None:
    """Feed the scheduler what happened: status events, exited robots."""
    try:
        r, ev = fleet.events.get(timeout=0.05)
        sched.on_event(r, ev)
        fleet.show(r, ev)
        while True:
            r, ev = fleet.events.get_nowait()
            sched.on_event(r, ev)
            fleet.show(r, ev)
    except queue.Empty:
        pass
    for r, s in sched.st.items():
        if not s.dead and not fleet.alive(r):
            sched.on_exit(r, f"status {fleet.procs[r].returncode}", fleet.last_log_line(r))
            log(f"warning: {sched.warnings[-1]}")


def _carry_out(fleet: Fleet, sched: ReplayScheduler, cmds, t0: float, killed: list[dict], log) -> None:
    for c in cmds:
        if c.kind == "add":
            fleet.control(c.robot, 2.0, cmd="add", kf=c.kf)
        elif c.kind == "kill" and fleet.alive(c.robot):
            fleet.procs[c.robot].send_signal(signal.SIGKILL)
            s = sched.st[c.robot]
            killed.append({"robot": c.robot, "at_fraction": c.fraction, "at_s": time.perf_counter() - t0,
                           "frames_done": s.frames_done, "keyframes": s.keyframes})
            log(f"fault injection: robot {c.robot} killed (SIGKILL) at {100 * sched.fraction:.0f}% of the run")


def _align(fleet: Fleet, sched: ReplayScheduler) -> dict | None:
    """Ask the lowest live robot to align the fleet; wait for its alignment and summary."""
    alive = [r for r in range(fleet.n) if fleet.alive(r)]
    if not alive:
        return None
    summary = None
    fleet.alignment = None
    fleet.control(alive[0], 2.0, cmd="finish", robots=alive, sync_timeout_s=5.0)
    # the backend robot publishes the alignment, then says "aligned" with its summary
    deadline = time.monotonic() + 120.0
    while summary is None and time.monotonic() < deadline and fleet.alive(alive[0]):
        try:
            r, ev = fleet.events.get(timeout=0.1)
        except queue.Empty:
            continue
        if ev.get("ev") == "aligned":
            summary = ev
        else:
            sched.on_event(r, ev)
            fleet.show(r, ev)
    t_end = min(deadline, time.monotonic() + 2.0)
    while fleet.alignment is None and summary is not None and time.monotonic() < t_end:
        time.sleep(0.05)  # (the two come on different keys: the alignment may land just after)
    if fleet.alignment is None:
        sched.warnings.append(f"robot {alive[0]} published no alignment")
    return summary


def _drive(fleet: Fleet, opts: RunOptions, realtime: bool, log, bar) -> SchemeRun:
    """Start the robots, replay their add-queries (:class:`ReplayScheduler`), align, collect statistics."""
    parts = fleet.spec.parts
    sched = ReplayScheduler({r: parts[r][1] - parts[r][0] for r in range(fleet.n)}, realtime, opts.kill,
                            opts.query_deadline_s)
    t0 = time.perf_counter()
    interrupted = False
    killed: list[dict] = []
    for r in fleet.procs:
        fleet.control(r, 2.0, cmd="start")
    if fleet.feed is not None:
        fleet.feed.start()
    try:
        while not sched.finished:
            _pump(fleet, sched, log)
            if SERVER_ID in fleet.procs and not fleet.alive(SERVER_ID):
                raise FleetError(f"the centralized server exited: {fleet.last_log_line(SERVER_ID)}")
            _carry_out(fleet, sched, sched.step(time.perf_counter()), t0, killed, log)
            bar.update(*sched.progress())
    except KeyboardInterrupt:
        interrupted = True
        log("interrupted: stopping the robots, keeping what was done")
    finally:
        bar.close()
    wall = time.perf_counter() - t0
    summary = _align(fleet, sched)
    stats = {}
    for r in fleet.procs:
        if fleet.alive(r):
            rep = fleet.control(r, 2.0, cmd="stats")
            if rep:
                stats[str(r if r != SERVER_ID else "server")] = rep
    run = SchemeRun(fleet.spec.scheme, sched.results, stats, fleet.alignment, summary, sched.st, sched.warnings,
                    wall, interrupted, sched.timeouts, [r for r, s in sched.st.items() if s.dead])
    # both on the clock of the replay (seconds since the robots were told to start)
    run.killed, run.gone_at = killed, {k: v - (t0 - fleet.t_launch) for k, v in fleet.gone_at.items()}
    return run


def _print_flush(msg: str) -> None:
    print(msg, flush=True)  # progress lines reach a pipe (a log, a test) as they happen


def run_fleet(opts: RunOptions, cfg: Config, log=_print_flush) -> dict:
    """``mrslam run``: the whole run; returns the report (also written to ``OUT/report.json``)."""
    seq = open_run_sequence(opts)
    if len(opts.recordings) > 1 and not opts.robot_frames:  # a recording per robot: its block of run frames
        opts.robot_frames = seq.parts()
        opts.robots = len(opts.robot_frames)
    if len(set(getattr(seq, "cameras", list)())) > 1:
        log("cameras: " + "; ".join(seq.cameras()) + " (each full query carries its sender's camera)")
    out = Path(opts.out)
    if (out / "robots").is_dir() and any((out / "robots").iterdir()) and not opts.resume:
        raise FleetError(f"{out} already holds a run; pass --resume to continue it (robots with a complete map "
                         "load it, the others redo their VO) or choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    cfg.place_recognition.scheme = opts.scheme
    cfg_path = out / "config.toml"
    cfg.save(cfg_path)
    parts = choose_parts(seq, cfg, opts)
    for r, f in opts.kill:
        if not 0 <= r < len(parts):
            raise FleetError(f"--kill {r}@{f}: there is no robot {r} in this run (robots 0..{len(parts) - 1})")
    for r in opts.mono_robots:
        if not 0 <= r < len(parts):
            raise FleetError(f"--mono-robots {r}: there is no robot {r} in this run (robots 0..{len(parts) - 1})")
    if opts.mono_robots and (opts.mono or getattr(seq, "monocular", False)):
        raise FleetError("--mono-robots makes a mixed fleet: it needs stereo images and no --mono")
    # the default vocabulary is trained on the frames the run may use (the --frames range, else the robots')
    span = range(*opts.frames) if opts.frames else ([f for a, b in opts.robot_frames for f in range(a, b)]
                                                     if opts.robot_frames else None)
    voc = Path(opts.vocabulary) if opts.vocabulary else default_vocabulary(seq, cfg, out.parent, log, span)
    if not voc.is_file():
        raise FleetError(f"{voc}: vocabulary file not found")
    map_root = out / "robots"
    runs: dict[str, SchemeRun] = {}
    t_all = time.perf_counter()
    feed = None
    try:
        for i, scheme in enumerate([opts.scheme] + [s for s in opts.compare if s != opts.scheme]):
            spec = make_spec(opts, cfg_path, voc, parts, map_root, scheme, cfg.net.fleet, seq)
            if i == 0:
                feed = _open_feed(spec.fleet, len(parts), seq, out, opts)
                spec.view_thumbnails = feed is not None
            if not _run_scheme(opts, spec, out, i, runs, feed, t_all, log):
                break
        from mrslam.eval.outputs import write_run

        return write_run(out, seq, cfg, opts, parts, runs, time.perf_counter() - t_all, feed)
    finally:
        if feed is not None:
            feed.close()


def _open_feed(name: str, n: int, seq, out: Path, opts: RunOptions):
    """The live view of the primary scheme (RUN/run.rrd whenever rerun is installed), or None."""
    from mrslam.fleet.viewfeed import RunViewFeed
    from mrslam.viz import open_view

    view = open_view(name, n, out, opts.record or None, opts.view)
    return RunViewFeed(view, seq, out / "robots") if view is not None else None


def _run_scheme(opts: RunOptions, spec: FleetSpec, out: Path, i: int, runs: dict, feed, t_all: float, log) -> bool:
    """One scheme's fleet from start to shutdown, into ``runs``; False when the run was interrupted."""
    from mrslam.progress import ProgressBar

    scheme = spec.scheme
    sdir = out if i == 0 else out / "compare" / scheme
    sdir.mkdir(parents=True, exist_ok=True)
    fleet = Fleet(spec, sdir, opts)
    fleet.feed = feed if i == 0 else None
    bar = ProgressBar(f"{scheme}: VO + add-queries", 1) if not opts.quiet else ProgressBar("", None)
    try:
        fleet.launch()
        fleet.wait_ready(opts.startup_timeout_s)
        if not opts.quiet:
            log(f"[{time.perf_counter() - t_all:6.1f} s] {scheme}: {spec.robots} robot processes up "
                f"(ports {spec.ports})")
        runs[scheme] = _drive(fleet, opts, opts.realtime, log, bar)
    except NetError as e:
        raise FleetError(str(e)) from None
    finally:
        fleet.shutdown()
    if not opts.quiet:
        r = runs[scheme]
        log(f"[{time.perf_counter() - t_all:6.1f} s] {scheme}: {len(r.add_results)} add-queries, "
            f"{sum(len([v for v in a['verifications'] if v['accepted']]) for a in r.add_results)} verified "
            f"matches in {r.wall_s:.1f} s")
    return not runs[scheme].interrupted


def install_sigterm() -> None:
    """Ctrl-C (SIGINT) and SIGTERM stop the run cleanly, even when the runner was started with SIGINT
    ignored (a background job of a non-interactive shell inherits that), so that a killed runner still
    shuts its fleet down and writes what was done."""
    def h(signum, frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, h)
    signal.signal(signal.SIGINT, signal.default_int_handler)


__all__ = ["Fleet", "FleetError", "RunOptions", "run_fleet", "choose_parts", "open_run_sequence"]
