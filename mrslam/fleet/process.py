"""The process of one fleet member (``python -m mrslam.fleet.process --spec RUN/fleet.json --robot R``, or
``--server`` for the centralized scheme's server).

The process reads the run's ``fleet.json``, runs stereo VO on its part of the sequence (or loads its
persisted map) through the one VO driver (:mod:`mrslam.vo.run`), and takes its orders from the fleet runner
(:mod:`mrslam.fleet.launcher`) over zenoh on ``robot/<r>/ctl``. It reports on ``robot/<r>/status`` as JSON
text. Its place recognition and graph are a :class:`mrslam.fleet.node.RobotNode`.
"""

from __future__ import annotations

import json
import os
import queue
import threading
import time
from pathlib import Path

import numpy as np

from mrslam.assembly import RobotAssembly
from mrslam.fleet.node import CentralNode, GraphCollector, RobotNode
from mrslam.io.fleetspec import FleetSpec
from mrslam.keyframes import endpoint_limits
from mrslam.net.codec import Message, MsgType
from mrslam.net.messages import RUNNER_ID, SERVER_ID, member_id, member_name, robot_key
from mrslam.net.transport import Endpoint, Faults
from mrslam.vo.keyframe import Keyframe


# ----------------------------------------------------------------------------- the process
def _die_with_parent() -> None:
    """Linux: get SIGTERM when the fleet runner dies, so that no robot is ever left orphaned."""
    try:
        import ctypes
        import signal

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


class RobotProcess:
    """State of one ``python -m mrslam.fleet.process`` process."""

    def __init__(self, spec: FleetSpec, robot: int):
        from mrslam.config import load_config
        from mrslam.io.recordings import open_fleet_sequence
        from place_recognition.vocabulary import VocabularyTree

        self.spec, self.robot, self.n = spec, robot, spec.robots
        self.cfg = load_config(spec.config, [])
        drop = [(a, b) for r, a, b in spec.drop_frames if r in (-1, robot)]  # (a forced gap)
        self.seq = open_fleet_sequence(spec, robot, drop)  # (a recording per robot: its own only)
        self.voc = VocabularyTree.load(spec.vocabulary)
        self.dir = Path(spec.map_root) / f"robot_{robot}"
        self.frames = self.seq.keep(np.arange(*spec.parts[robot])) if robot < self.n else np.zeros(0, int)
        c = self.seq.calib
        self.fb = float(c.fx * c.baseline)
        ports = spec.ports
        connect = [spec.runner_port] + ports[:robot] + ([spec.server_port] if spec.server_port else [])
        net = self.cfg.net
        members = set(range(self.n)) | {RUNNER_ID, SERVER_ID}
        faults = Faults(net.drop_rate, net.delay_ms, seed=1000 * int(spec.seed) + robot)
        self.ep = Endpoint(spec.fleet, robot, ports[robot], connect, net.max_message_bytes, members, faults,
                           spec.auth_file, adaptive_timeouts=net.adaptive_timeouts,
                           min_timeout_s=net.min_timeout_s, keys=_keys(spec, robot), **endpoint_limits(net))
        # (replay order: candidates only before the query in it, Selection.ordered; the runner pipelines)
        parts = RobotAssembly.of(self.cfg, c.K, self.fb, ordered=not spec.realtime)
        self.node = RobotNode(robot, self.n, self.ep, self.voc, parts, spec.scheme)
        # every robot can align the fleet from what it received; the runner asks the lowest live id
        self.graph = GraphCollector(self.node, self.cfg)
        self.ep.watch_alive(self._on_alive)
        self.ep.declare_alive(member_name(robot))
        self.expected_peers = len(connect) + (self.n - 1 - robot)
        self.start_evt, self.quit_evt = threading.Event(), threading.Event()
        self.jobs: queue.Queue = queue.Queue()
        self.t0 = float(self.seq.times_all[self.frames[0]]) if len(self.frames) else 0.0
        self.adds = 0
        self.worker_errors = 0  # jobs that failed (reported, counted, the worker goes on)
        # CPU seconds by role (the stats reply's "cpu"): start-up (imports, the configuration, the sequence, the
        # vocabulary, the session: the process's CPU up to here; a saved map is loaded later, under "other"),
        # the VO loop (its thread's), the worker's jobs by kind
        self.cpu = {"startup_s": time.process_time(), "vo_s": 0.0, "add_query_s": 0.0, "align_s": 0.0}
        self.ep.serve(robot_key(robot, "ctl"), self._on_control)
        self.worker = threading.Thread(target=self._work, daemon=True)
        self.worker.start()

    def cpu_report(self) -> dict:
        """This process's CPU seconds so far by role: start-up, the VO loop, the worker's add-queries and
        alignments, the queries served by type, and the rest (zenoh's threads, subscribers, the control)."""
        served = {t.lower(): round(v, 3) for t, v in self.ep.served_cpu_s().items()}
        out = {k: round(v, 3) for k, v in self.cpu.items()}
        total = time.process_time()
        out.update(served=served, process_s=round(total, 3),
                   other_s=round(total - sum(self.cpu.values()) - sum(served.values()), 3))
        return out

    def _on_alive(self, name: str, alive: bool) -> None:
        r = member_id(name)
        if r is not None:
            if alive:
                self.node.gone.discard(r)
            elif r != self.robot:
                self.node.gone.add(r)

    def status(self, **ev) -> None:
        self.ep.publish(robot_key(self.robot, "status"), MsgType.CONTROL, text=json.dumps(ev))

    def _on_control(self, m: Message):
        try:
            cmd = json.loads(m.text())
        except ValueError:
            return None
        c = cmd.get("cmd")
        reply: dict = {"robot": self.robot, "ok": True}
        if c == "ping":
            peers = self.ep.peers()
            reply.update(peers=peers, ready=peers >= self.expected_peers)
        elif c == "start":
            self.start_evt.set()
        elif c == "add":
            self.jobs.put(("add", int(cmd["kf"])))
        elif c == "finish":
            self.jobs.put(("finish", cmd))
        elif c == "stats":
            srv = self.node.services
            reply.update(sent=self.ep.sent.to_dict(), received=self.ep.received.to_dict(), served=srv.served,
                         dii_memory_bytes=int(srv.shard.memory_bytes()),
                         local_index_bytes=int(srv.local.memory_bytes()),
                         t_ld_mean=float(np.mean(srv.t_ld)) if srv.t_ld else 0.0, adds=self.adds,
                         net=dict(self.ep.stats) | {"worker_errors": self.worker_errors},
                         handler_errors=self.ep.handler_errors[-10:],
                         gone=sorted(self.node.gone), cpu=self.cpu_report())
        elif c == "quit":
            self.quit_evt.set()
        else:
            reply.update(ok=False, error=f"unknown command {c!r}")
        return MsgType.CONTROL, dict(text=json.dumps(reply))

    def _work(self) -> None:
        while True:
            job = self.jobs.get()
            c0 = time.thread_time()
            try:
                if job[0] == "add":
                    kf = self.node.keyframes[job[1]]
                    r = self.node.add_query(kf, self.node.dts[job[1]], on_lookup=lambda to, k=job[1]: self.status(
                        ev="lookup", kf=k, dests=to))
                    self.adds += 1
                    self.status(ev="add", **r.to_dict())
                elif job[0] == "finish":
                    self._finish(job[1])
            except Exception as e:  # noqa: BLE001 - reported to the runner, the robot stays up
                self.worker_errors += 1
                try:
                    self.status(ev="error", msg=f"robot {self.robot}: {type(e).__name__}: {e}")
                except Exception:  # noqa: BLE001 - (the session closing): the worker still goes on
                    pass
            finally:
                role = "add_query_s" if job[0] == "add" else "align_s"
                self.cpu[role] += time.thread_time() - c0

    def _finish(self, cmd: dict) -> None:
        missing = self.graph.sync(cmd.get("robots", list(range(self.n))), cmd.get("sync_timeout_s", 5.0))
        al = self.graph.align()
        self.ep.publish(robot_key(self.robot, "alignment"), MsgType.ALIGNMENT, **al.fields())
        self.status(ev="aligned", missing=missing, summary=al.result.summary())

    # ----------------------------------------------------------------- VO or the persisted map
    def _load_map(self) -> bool:
        from mrslam.vo.run import finished_map

        got = finished_map(self.dir)
        if got is None:
            return False
        d, kfs = got
        for kf in kfs:
            self.node.add_keyframe(kf, kf.t - self.t0)
            self.status(ev="kf", kf=kf.index, frame=kf.frame, dt=kf.t - self.t0)
        self.status(ev="vo_done", frames=d["frames"], tracked=d["tracked"], keyframes=len(kfs), vo_s=0.0,
                    loaded=True, events=d.get("events", []))
        return True

    def _run_vo(self) -> None:
        from mrslam.vo.run import run_vo

        realtime = self.spec.realtime
        last = None  # the runner records a view: the VO reads through this, its keyframes' images kept for it
        if self.spec.view_thumbnails:
            from mrslam.fleet.viewfeed import LastLeft, write_thumbnail

            last = LastLeft(self.seq)

        def on_keyframe(kf: Keyframe) -> None:
            dt = kf.t - self.t0
            self.node.add_keyframe(kf, dt)
            self.ep.publish(robot_key(self.robot, "odom"), MsgType.ODOMETRY, **self.node.odometry_fields([kf.index]))
            ev = dict(ev="kf", kf=kf.index, frame=kf.frame, dt=dt)
            img = last.kept(kf.frame) if last is not None else None  # (None for a monocular keyframe: the runner's)
            if img is not None and (s := write_thumbnail(self.dir, kf.index, img)) is not None:
                ev["view"] = s
            self.status(**ev)
            if realtime:
                self.jobs.put(("add", kf.index))

        def on_frame(i: int, f: int, msg: str | None) -> None:
            if msg:
                self.status(ev="warning", msg=f"robot {self.robot}: {msg}")
            if i % 5 == 4 or i == len(self.frames) - 1:
                self.status(ev="progress", dt=float(self.seq.times_all[f]) - self.t0, frames=i + 1)

        c0 = time.thread_time()
        rep = run_vo(self.seq if last is None else last, self.dir, self.cfg, self.frames, self.robot, self.voc,
                     on_keyframe, on_frame, self.quit_evt.is_set, fresh=False,
                     mono=True if self.robot in self.spec.mono_robots else self.spec.mono)
        self.cpu["vo_s"] = time.thread_time() - c0  # (with the keyframes' hooks: BoW, the map, the index)
        self.status(ev="vo_done", frames=rep["frames"], tracked=rep["tracked"], keyframes=rep["keyframes"],
                    vo_s=rep["vo_s"], loaded=False, events=rep["events"])

    def run(self) -> int:
        while not self.start_evt.wait(0.2):
            if self.quit_evt.is_set() or os.getppid() == 1:
                return 0
        self.dir.mkdir(parents=True, exist_ok=True)
        if self.robot < self.n and not self._load_map():
            self._run_vo()
        while not self.quit_evt.wait(0.2):
            if os.getppid() == 1:
                break
        return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m mrslam.fleet.process --spec RUN/fleet.json --robot R`` (or ``--server``): one process of a
    fleet."""
    import argparse
    import sys

    from mrslam.errors import MrslamError

    _die_with_parent()
    ap = argparse.ArgumentParser(prog="mrslam.fleet.process")
    ap.add_argument("--spec", required=True, help="the run's fleet.json (written by mrslam run)")
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--robot", type=int)
    g.add_argument("--server", action="store_true", help="the centralized scheme's server")
    a = ap.parse_args(argv)
    try:
        import cv2

        cv2.setNumThreads(1)
        spec = FleetSpec.load(a.spec)
        if a.server:
            return _serve_central(spec)
        proc = RobotProcess(spec, a.robot)
        try:
            return proc.run()
        finally:
            proc.ep.close()
    except MrslamError as e:
        print(f"mrslam robot {a.robot if not a.server else 'server'}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


def _keys(spec: FleetSpec, member: int | str):
    """This member's signing keys of the run (``spec.keys_dir``, made by the runner), or None (unsigned)."""
    if not spec.keys_dir:
        return None
    from mrslam.net.certs import SigningKeys

    return SigningKeys.load(spec.keys_dir, member)


def _serve_central(spec: FleetSpec) -> int:
    from mrslam.config import load_config
    from mrslam.io.recordings import open_fleet_sequence
    from place_recognition.vocabulary import VocabularyTree

    cfg = load_config(spec.config, [])
    seq = open_fleet_sequence(spec)
    voc = VocabularyTree.load(spec.vocabulary)
    members = set(range(spec.robots)) | {RUNNER_ID}
    ep = Endpoint(spec.fleet, SERVER_ID, spec.server_port, [spec.runner_port], cfg.net.max_message_bytes,
                  members, Faults(cfg.net.drop_rate, cfg.net.delay_ms, seed=1000 * int(spec.seed) + 999),
                  spec.auth_file, adaptive_timeouts=cfg.net.adaptive_timeouts,
                  min_timeout_s=cfg.net.min_timeout_s, keys=_keys(spec, "server"), **endpoint_limits(cfg.net))
    ep.declare_alive(member_name(SERVER_ID))
    srv = CentralNode(ep, voc, RobotAssembly.of(cfg, seq.calib.K, 0.0))  # (fb: the server has no camera)
    quit_evt = threading.Event()

    def ctl(m: Message):
        cmd = json.loads(m.text()).get("cmd")
        reply = {"robot": "server", "ok": True}
        if cmd == "ping":
            reply.update(peers=ep.peers(), ready=True)
        elif cmd == "stats":
            reply.update(sent=ep.sent.to_dict(), received=ep.received.to_dict(), served=srv.served,
                         index_bytes=srv.memory_bytes(), net=dict(ep.stats), handler_errors=ep.handler_errors[-10:])
        elif cmd == "quit":
            quit_evt.set()
        return MsgType.CONTROL, dict(text=json.dumps(reply))

    ep.serve(robot_key(SERVER_ID, "ctl"), ctl)
    try:
        while not quit_evt.wait(0.2):
            if os.getppid() == 1:
                break
    finally:
        ep.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
