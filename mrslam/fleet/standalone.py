"""``mrslam robot``: one robot of a fleet without a runner, on its own data and its own host.

A standalone robot is a :class:`mrslam.fleet.node.RobotNode` (its DII shard, its own keyframes' index,
verification, its odometry and closures on the wire) driven by its own VO instead of a runner's orders:

1. it opens its zenoh endpoint (peer, explicit endpoints, the fleet's secret authenticating every link;
   with ``tls``, every link TLS with mutual certificates of the fleet's CA),
   declares its liveliness token and waits until the fleet's ``robots`` members are up (or
   ``startup_timeout_s``);
2. runs VO on its frames at the camera's rate (``rate_hz``; 0 = as fast as it can), add-querying each
   keyframe as it is made (a worker thread: the VO does not wait for the network); behind the camera it
   drops no frame (drop policy ``none``, the default; ``latest`` leaves out the frames a newer one replaced),
   shows its lag in its progress line, says once when it is a second behind (or drops its first frame), and
   reports the lag (:class:`mrslam.fleet.pace.CameraPace`) in report.json and robot/<r>/info as ``camera_pace``;
3. aligns the fleet from the odometry and closures it heard every ``align_every_s`` seconds (a second or more
   behind its camera, less often: :data:`ALIGN_DUTY_BEHIND`) and rewrites its
   outputs atomically (an intermediate rewrite at most :data:`WRITE_DUTY` of its time: :func:`write_due`):
   incrementally (iSAM2 fed what is new, :class:`mrslam.alignment.OnlineAligner`) in a
   stereo fleet, else (a monocular member, or ``online`` off) with the batch back end (PCM + GNC); every
   ``sync_every_s`` it first fetches the live members' graphs (what lost publications missed);
   (a restart on the ``out`` of a previous life whose VO finished reloads that map instead);
4. keeps serving ``linger_s`` seconds after its last add-query (others still query its shard), then aligns
   once more, with the batch back end, after fetching every live member's graph, writes its outputs and
   exits. SIGTERM or Ctrl-C end it the same way, with complete outputs. At its start and at that last
   alignment it also asks the live members for all they heard of the others (``robot/<r>/fleet``; not with
   ``tls``, where a robot's graph is taken from that robot alone): a late joiner gets the graphs of members
   that died before it came.

Membership: with ``replicas`` = 1, the fixed fleet of ``robots`` ids, word w owned by robot w mod n (the
paper's scheme); a member whose liveliness token vanishes is skipped from then on and its shard's postings
are lost with it. With ``replicas`` >= 2, words are owned by rendezvous hashing over the LIVE members, each
by ``replicas`` of them (the primary scores, the others hold copies): when a member dies or joins late, the
words' owners move and each word's first surviving holder hands its postings on to its new owners
(:meth:`mrslam.fleet.node.RobotNode.set_members`), so no posting is lost while a replica lives. Until every
member has said its hand-off to the new members is done ("handed-off" on its status key, repeated every
``align_every_s``; at most ``handoff_settle_s``), queries are scored by the words' previous holders and the new
owners get insert-only copies (:func:`place_recognition.ownership.transitional_owners`). Outputs in
``out``::

    OUT/robot_<r>/            this robot's keyframe map (map/), frames.npz, vo.json
    OUT/...                   the run directory of :mod:`mrslam.io.rundir`, the same schema as ``mrslam run``'s
                              (run.json says kind "robot"): merged.kitti.txt holds this robot's every aligned
                              frame and the other members' aligned keyframes (what it heard of them);
                              closures.csv its add-queries' verifications and every closure it heard;
                              queries.jsonl its add-queries; report.json also membership events, bytes per
                              add-query, alignments; plots/ and map.ply at the final alignment
"""

from __future__ import annotations

import json
import queue
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from mrslam.assembly import RobotAssembly
from mrslam.fleet.membership import Membership
from mrslam.fleet.node import GraphCollector, RobotNode
from mrslam.fleet.pace import CameraPace
from mrslam.fleet.robot_setup import RobotOptions, open_endpoint, open_sequence
from mrslam.net.codec import MsgType
from mrslam.net.messages import ALL_CLOSURES, ALL_STATUS, member_id, member_name, robot_key
from mrslam.progress import ProgressBar
from mrslam.vo.keyframe import Keyframe

if TYPE_CHECKING:
    from mrslam.alignment import FleetAlignment

#: an intermediate rewrite of a standalone robot's outputs takes at most this share of its time (the final one
#: is always written): a long map's outputs grow, and rewriting them every second took 18 % of a live robot's
#: busy samples (py-spy) on the demo's render
WRITE_DUTY = 0.1
#: while its VO is at least a second behind its camera, a robot's next intermediate alignment waits until its
#: last one (sync, alignment, rewrite, view) would be this share of the time since it began: the VO first (no
#: frame is dropped for it and the final alignment always runs; on 4 robots per 2 cores at 10 Hz the alignments
#: and rewrites took ~20 % of each robot's wall time)
ALIGN_DUTY_BEHIND = 0.05


def write_due(now: float, last_end: float | None, last_s: float, duty: float = WRITE_DUTY) -> bool:
    """Whether an intermediate rewrite of the outputs is due at ``now``: the first always; after that once the
    time since the last one ended (``last_end``) is at least (1 - duty) / duty times what it took (``last_s``),
    so that the rewrites take at most ``duty`` of the robot's time."""
    return last_end is None or now - last_end >= last_s * (1.0 - duty) / duty


class StandaloneRobot:
    """One robot of a fleet without a runner (see the module docstring)."""

    def __init__(self, opts: RobotOptions, cfg, log=print):
        from mrslam.errors import FleetError
        from place_recognition.vocabulary import VocabularyTree

        if not 0 <= opts.robot < opts.robots:
            raise FleetError(f"--id {opts.robot}: not a member of a fleet of {opts.robots} robots "
                             f"(0..{opts.robots - 1})")
        self.opts, self.cfg, self.log = opts, cfg, log
        self.robot, self.n = opts.robot, opts.robots
        self.seq, self.seq_out = open_sequence(opts)
        ids = self.seq.frame_ids
        a, b = opts.frames if opts.frames else (int(ids[0]), int(ids[-1]) + 1)
        self.frames = np.array([f for f in ids if a <= f < b], np.int64)
        if not len(self.frames):
            raise FleetError(f"--frames {a}:{b}: no frame of sequence {opts.sequence} in that range")
        if not opts.vocabulary:
            raise FleetError("mrslam robot needs --vocabulary FILE: every member of a fleet uses the same one")
        self.voc = VocabularyTree.load(opts.vocabulary)
        self.out = Path(opts.out)
        self.out.mkdir(parents=True, exist_ok=True)
        c = self.seq.calib
        self.ep, tls = open_endpoint(opts, cfg.net)
        self.node = RobotNode(self.robot, self.n, self.ep, self.voc, RobotAssembly.of(cfg, c.K, c.fx * c.baseline),
                              "dii", replicas=opts.replicas if opts.replicas > 1 else None)
        self.graph = GraphCollector(self.node, cfg)
        # others' graphs relayed by a member: only where every holder of the secret may speak as any id anyway
        # (with --tls a robot's graph is taken from that robot alone)
        self.relays = tls is None
        self.membership_jobs: queue.Queue = queue.Queue()  # live-member sets to apply (replicated DII)
        self.handed_off = 0
        self.t_start = time.time()
        # membership (joined / left, the hand-off), with times since this robot started
        self.roster = Membership(self.robot, self.n, opts.replicas > 1, opts.handoff_settle_s)
        self.closure_seen: dict[tuple, float] = {}  # closure -> when this robot first heard of it
        self.alignments: list[dict] = []
        # the intermediate rewrites of the outputs: how many, their time, how many were skipped (write_due)
        self.writes = {"count": 0, "s": 0.0, "skipped": 0, "last_end": None, "last_s": 0.0}
        # the intermediate alignments left out while the VO was behind its camera (ALIGN_DUTY_BEHIND), and the
        # last alignment's end and duration (with its rewrite)
        self.ticks = {"deferred": 0, "last_end": None, "last_s": 0.0}
        self.aligned_closures: set[tuple] = set()  # closures some alignment already used
        self.queries: list[dict] = []
        self.merged_ate: dict | None = None
        self.jobs: queue.Queue = queue.Queue()
        self.worker_errors = 0  # add-queries that failed (the worker goes on with the next)
        self.stop = threading.Event()
        self.lock = threading.Lock()
        self.last_sync = 0.0
        self.ep.subscribe(ALL_CLOSURES, self._on_closures)
        self.ep.subscribe(ALL_STATUS, self._on_status)
        self.ep.serve(robot_key(self.robot, "info"), self._on_info)
        self.vo_state = "starting"
        self.pace: CameraPace | None = None  # set by the VO at the camera's rate: its lag
        self.last_alignment: dict | None = None
        self.ep.watch_alive(self._on_alive)
        self.ep.declare_alive(member_name(self.robot))
        # a standalone robot records (OUT/run.rrd) only when asked: importing rerun costs it seconds of startup
        self.view = None
        if opts.view or opts.record:
            from mrslam.viz import open_view

            self.view = open_view(opts.fleet, self.n, self.out, opts.record or None, opts.view, member=self.robot)

    def _show(self, what: str, *args, data_s: float | None = None) -> None:
        """Call the live view (its method ``what``) on this robot's clock; a view that fails is dropped."""
        if self.view is None:
            return
        try:
            self.view.time(self._now(), data_s)
            getattr(self.view, what)(*args)
        except Exception as e:  # noqa: BLE001 - the view must never stop the robot
            self.view = None
            self.log(f"robot {self.robot}: the live view stopped: {type(e).__name__}: {e}")

    # ----------------------------------------------------------------- membership and the wire
    def _now(self) -> float:
        return time.time() - self.t_start

    def _on_alive(self, name: str, alive: bool) -> None:
        r = member_id(name)
        if r is None:
            return
        with self.lock:
            back, gone, todo = self.roster.liveliness(r, alive, self._now())
            for x in back:
                self.node.gone.discard(x)
            for x in gone:
                self.node.gone.add(x)
            if todo is not None:
                self.membership_jobs.put((list(todo.live), todo.handoff))

    def _on_status(self, m) -> None:
        with self.lock:
            due = self.roster.status(int(m.sender), m.text())
        if due:
            self._settle()

    def _on_info(self, _m):
        """``robot/<r>/info`` (mrslam fleet status): this robot's state now, as JSON text."""
        with self.lock:
            info = {"robot": self.robot, "t": self._now(), "vo": self.vo_state, "keyframes": len(self.node.keyframes),
                    "add_queries": len(self.queries), "closures_found": len(self.node.closures),
                    "closures_heard": len(self.closure_seen), "members": sorted(self.roster.alive),
                    "replicas": self.opts.replicas, "settled": self.node.settled is self.node.ownership,
                    "alignment": self.last_alignment,
                    "camera_pace": self.pace.to_dict() if self.pace is not None else None}
        return MsgType.CONTROL, dict(text=json.dumps(info))

    def _announce(self) -> None:
        """Say (again: publications are not kept) that this robot's hand-off to the current members is done."""
        with self.lock:
            text = self.roster.announcement()
        if text:
            self.ep.publish(robot_key(self.robot, "status"), MsgType.CONTROL, text=text)

    def _settle(self, force: bool = False) -> None:
        """Queries go by the current owners once every current member handed its postings on to them (or
        ``handoff_settle_s`` after the change, whatever the silent members held)."""
        node = self.node
        if node.ownership is None or node.settled is node.ownership:
            return
        with self.lock:
            due = self.roster.settle_due(tuple(node.members), self._now(), force)
        if due:
            node.settle()

    def _membership(self) -> None:
        """Apply membership changes in order (not in zenoh's callback): owners move, postings are handed off."""
        while True:
            job = self.membership_jobs.get()
            if job is None:
                return
            live, handoff = job
            with self.lock:
                self.roster.applying(self._now())
            try:
                lost = self.node.handoff_lost
                n = self.node.set_members(live, handoff)
                lost = self.node.handoff_lost - lost
            except Exception as e:  # noqa: BLE001 - a failed hand-off must not end the robot
                self.log(f"robot {self.robot}: hand-off failed: {type(e).__name__}: {e}")
                continue
            with self.lock:
                self.handed_off += n
                self.roster.applied(tuple(self.node.members), live, n, self._now())
            self.log(f"robot {self.robot}: members {list(live)} ({n} postings handed off"
                     + (f", {lost} of them never acknowledged after every retry)" if lost else ")"))
            self._announce()
            self._settle()

    def _on_closures(self, m) -> None:
        t = self._now()
        with self.lock:
            for i in range(len(m["robot_a"])):
                k = (int(m["robot_a"][i]), int(m["kf_a"][i]), int(m["robot_b"][i]), int(m["kf_b"][i]))
                self.closure_seen.setdefault(k, t)

    def wait_for_fleet(self) -> list[int]:
        """Until every member's liveliness token is up (or the startup timeout): the members missing."""
        deadline = time.monotonic() + self.opts.startup_timeout_s
        while time.monotonic() < deadline and not self.stop.is_set():
            with self.lock:
                if len(self.roster.alive) >= self.n:
                    return []
            time.sleep(0.1)
        with self.lock:
            missing = self.roster.missing()
        for r in missing:
            self.node.gone.add(r)
        return missing

    # ----------------------------------------------------------------- VO and add-queries
    def _worker(self) -> None:
        while True:
            job = self.jobs.get()
            if job is None:
                return
            try:
                kf = self.node.keyframes[job]
                res = self.node.add_query(kf, self.node.dts[job])
            except Exception as e:  # noqa: BLE001 - one failed add-query must not stop the robot's querying
                with self.lock:
                    self.worker_errors += 1
                self.log(f"robot {self.robot}: add-query of keyframe {job} failed: {type(e).__name__}: {e}")
                continue
            self._show("add_query", self.robot, res.to_dict(), data_s=self.node.dts[job])
            t = self._now()
            with self.lock:
                for v in res.verifications:
                    if v.accepted:
                        self.closure_seen.setdefault((v.cand_robot, v.cand_kf, self.robot, kf.index), t)
                self.queries.append(res.to_dict())

    def _run_vo(self) -> dict:
        from mrslam.vo.run import run_vo

        t0 = float(self.seq.times_all[self.frames[0]])
        rate = self.opts.rate_hz
        if rate is None:  # the camera's rate
            dts = np.diff(self.seq.times_all[self.frames])
            rate = 1.0 / float(np.median(dts)) if len(dts) and np.median(dts) > 0 else 0.0
        wall0 = time.monotonic()
        bar = ProgressBar(f"robot {self.robot}: VO", len(self.frames), "frames")
        self.pace = (CameraPace(rate, wall0, frames=len(self.frames), policy=self.opts.drop_policy) if rate > 0
                     else None)

        from mrslam.fleet.viewfeed import LastLeft

        seq = LastLeft(self.seq)

        def on_keyframe(kf: Keyframe) -> None:
            self.node.add_keyframe(kf, kf.t - t0)
            self.ep.publish(robot_key(self.robot, "odom"), MsgType.ODOMETRY, **self.node.odometry_fields([kf.index]))
            self.jobs.put(kf.index)
            if self.view is not None:
                self._show("keyframe", self.robot, kf.index, kf.T_odom_cam, kf.points_cam, seq.left_of(kf.frame),
                           self.seq.calib.K, data_s=kf.t - t0)

        def on_frame(i: int, _f: int, msg: str | None) -> None:
            wait, late = 0.0, None
            if self.pace is not None:  # at the camera's pace: frame i is due i / rate seconds after the first
                wait, late = self.pace.after_frame(i + 1, time.monotonic())
                bar.note = self.pace.note()
            bar.update(i + 1)
            if msg:
                self.log(f"robot {self.robot}: {msg}")
            if late:  # once: the robot is a second behind its camera
                self.log(f"robot {self.robot}: {late}")
            if wait > 0:
                self.stop.wait(wait)

        def skip(i: int) -> bool:  # (drop policy latest: a frame a newer one replaced is left out)
            if self.pace is None:
                return False
            gone, msg = self.pace.drop(i, time.monotonic())
            if msg:
                self.log(f"robot {self.robot}: {msg}")
            return gone

        try:
            return run_vo(seq, self.out / f"robot_{self.robot}", self.cfg, self.frames, self.robot, self.voc,
                          on_keyframe, on_frame, self.stop.is_set, fresh=False, mono=self.opts.mono, skip=skip)
        finally:
            bar.close()

    def _load_map(self) -> dict | None:
        """A restart on the ``out`` of a previous life whose VO finished: its keyframes, loaded instead of
        redone, are published and add-queried again (the shards keep no posting twice). None: no such map."""
        from mrslam.vo.run import finished_map

        d = self.out / f"robot_{self.robot}"
        got = finished_map(d)
        if got is None:
            return None
        info, kfs = got
        t0 = float(self.seq.times_all[self.frames[0]])
        for kf in kfs:
            self.node.add_keyframe(kf, kf.t - t0)
            self.ep.publish(robot_key(self.robot, "odom"), MsgType.ODOMETRY, **self.node.odometry_fields([kf.index]))
            self.jobs.put(kf.index)
        self.log(f"robot {self.robot}: reloaded its map from {d} ({info['keyframes']} keyframes)")
        with self.lock:
            self.roster.events.append({"t": self._now(), "robot": self.robot, "event": "reloaded map",
                                "keyframes": info["keyframes"]})
        return info

    # ----------------------------------------------------------------- alignment and outputs
    def align_and_write(self, sync: bool = False, final: bool = False) -> FleetAlignment:
        """Align the fleet and rewrite the outputs. ``sync``: first fetch every live member's odometry and
        closures (what lost publications missed); ``final``: with the batch back end (else online when set)."""
        if sync:
            with self.lock:
                live = sorted(self.roster.alive - {self.robot})
            self.graph.sync(live, self.cfg.net.verify_timeout_s, fleet=final and self.relays)
            self.last_sync = self._now()
        else:
            self.graph.add_local()
        t_begin = self._now()
        al = self.graph.align(online=not final and self.opts.online)
        res = al.result
        t_done = self._now()
        used = set(self.graph.closures)
        with self.lock:  # latency: from a closure first heard to the first alignment that used it
            new = [k for k in used - self.aligned_closures if k in self.closure_seen]
            self.aligned_closures |= used
            self.alignments.append({"t": t_done, "s": t_done - t_begin, "closures": len(used),
                                    "new_closures": len(new), "latency_s": [t_done - self.closure_seen[k]
                                                                            for k in new]})
        comps = [sorted({r for r, _s in comp}) for comp in res.components]
        with self.lock:
            self.last_alignment = {"t": t_done, "components": comps,
                                   "accepted": sum(1 for c in res.closures if c.status == "accepted")}
        w = self.writes
        if final or write_due(self._now(), w["last_end"], w["last_s"]):
            t_w = self._now()
            self._write(al, final)
            w["last_end"] = self._now()
            w["last_s"] = w["last_end"] - t_w
            w["count"] += 1
            w["s"] += w["last_s"]
        else:
            w["skipped"] += 1
        if self.view is not None:
            self._show_alignment(al)
        return al

    def _show_alignment(self, al: FleetAlignment) -> None:
        """The live view of an alignment: this robot's keyframes of its aligned segments moved to the back end's
        poses, the closures it found with the back end's verdicts."""
        kr, ki, P, res = np.asarray(al.kf_robot, int), np.asarray(al.kf_index, int), al.poses, al.result
        me = self.robot
        T = {}
        world = {(int(r), int(s)) for r, s in res.components[0]} if res.components else set()
        with self.node.lock:
            seg = {k: int(kf.segment) for k, kf in self.node.keyframes.items()}
        sel = (kr == me) & np.array([(me, seg.get(int(k), -1)) in world for k in ki], bool).reshape(-1)
        if sel.any():
            T = {me: self.view.optimised(me, {int(k): p for k, p in zip(ki[sel], P[sel], strict=True)})}
        for r, k, p in zip(kr, ki, P, strict=True):
            if r != me:
                self.view.place(int(r), int(k), p[:3, 3])
        verdict = {"accepted": [], "rejected": []}
        for c, rep in al.verdicts():
            if c[2] == me and c[0] != me:  # found by this robot's add-queries (it is the query side)
                verdict["accepted" if rep.status == "accepted" else "rejected"].append(c)
        self._show("alignment", {r: t for r, t in T.items() if t is not None}, verdict["accepted"],
                   verdict["rejected"], int(sum(al.aligned)))

    def _write(self, al: FleetAlignment, final: bool = False) -> None:
        """The run directory (:mod:`mrslam.io.rundir`, the schema of ``mrslam run``'s) from this alignment: this
        robot's every frame, the others' keyframes as heard; plots and map.ply at the final alignment."""
        from mrslam.eval.outputs import load_robot, robot_outputs, run_meta, with_keyframes
        from mrslam.io.rundir import write_run_dir

        own = load_robot(self.out, self.robot, keyframes=False)  # (frames.npz: saved every 100 frames and at the end)
        with self.node.lock:
            own = with_keyframes(own, [self.node.keyframes[k] for k in sorted(self.node.keyframes)])
        with self.graph.lock:
            odom = {r: dict(d) for r, d in self.graph.odom.items()}
            mono = set(self.graph.mono)
            heard = dict(self.graph.closures)
        with self.lock:
            queries = list(self.queries)
        a, b = int(self.frames[0]), int(self.frames[-1]) + 1
        meta = run_meta("robot", self.seq_out, self.n, {self.robot: (a, b)}, "dii", ".", robot=self.robot,
                        fleet=self.opts.fleet, drop_frames=[list(x) for x in self.opts.drop_frames])
        dropped = self.pace.dropped if self.pace is not None else 0  # (never given to the VO)
        frames_given = len(self.frames) - dropped + sum(len(d) for r, d in odom.items() if r != self.robot)
        o = robot_outputs(self.robot, own, odom, mono, al, heard, queries, self.seq_out, meta,
                          self.report(al.result), frames_given, final)
        self.merged_ate = o.report["ate_merged_keyframes"]
        write_run_dir(self.out, o)

    def report(self, res) -> dict:
        """This robot's own figures in report.json (:func:`mrslam.eval.outputs.robot_outputs` adds the segments,
        the headline, the accuracy and ``aligned_robots``: robots with an aligned segment)."""
        from mrslam.eval.report import MESSAGE_TYPES

        with self.lock:
            qs = list(self.queries)
            events = list(self.roster.events)
            al = list(self.alignments)
        nq = max(1, len(qs))
        by_type = {t: sum(q["bytes"].get(t, 0) for q in qs) / nq for t in (*MESSAGE_TYPES, "replication")}
        lat = [x for a in al for x in a["latency_s"]]
        return {"robot": self.robot, "fleet_size": self.n, "fleet": self.opts.fleet, "membership": events,
                "replicas": self.opts.replicas, "handoff": {"postings_sent": self.handed_off,
                                                            "bytes_sent": self.node.handoff_bytes,
                                                            "postings_lost": self.node.handoff_lost},
                "add_queries": len(qs), "bytes_per_add_query": {**by_type, "total": float(sum(by_type.values()))},
                "sent": self.ep.sent.to_dict(), "received": self.ep.received.to_dict(),
                "signed": self.ep.keys is not None,  # (every message sent signed, every one received verified)
                "net": dict(self.ep.stats) | {"worker_errors": self.worker_errors},
                "closures": {"heard": len(self.graph.closures),
                             "accepted": sum(1 for r in res.closures if r.status == "accepted"),
                             "found_by_this_robot": len(self.node.closures)},
                "alignments": al, "alignment_latency_s_median": float(np.median(lat)) if lat else None,
                "output_writes": {k: self.writes[k] for k in ("count", "s", "skipped")},  # (before this one)
                "alignments_deferred": self.ticks["deferred"],
                "world_scale": res.world_scale, "backend": res.summary(), "wall_s": self._now(),
                "camera_pace": self.pace.to_dict() if self.pace is not None else None}

    # ----------------------------------------------------------------- the whole life
    def run(self) -> dict:
        missing = self.wait_for_fleet()
        with self.lock:
            self.roster.started = True
            live = sorted(self.roster.alive)
        self.node.join(live)  # (nothing indexed yet: no hand-off; the others hand theirs to this robot)
        with self.lock:
            self.roster.applied_members = tuple(self.node.members)
        self._announce()
        self._settle()
        # a late joiner: what the fleet mapped before it came (publications are not kept)
        self.graph.sync([r for r in live if r != self.robot], self.cfg.net.verify_timeout_s, fleet=self.relays)
        members = threading.Thread(target=self._membership, daemon=True)
        members.start()
        if missing:
            self.log(f"robot {self.robot}: members {missing} did not come up within "
                     f"{self.opts.startup_timeout_s:.0f} s; going on without them")
        worker = threading.Thread(target=self._worker, daemon=True)
        worker.start()
        ticker = threading.Thread(target=self._tick, daemon=True)
        ticker.start()
        self.vo_state = "mapping"
        self.log(f"robot {self.robot}: mapping, members {live}")
        vo = self._load_map() or self._run_vo()
        self.vo_state = "lingering"
        self.jobs.put(None)
        worker.join()
        self.log(f"robot {self.robot}: {vo['frames']} frames, {vo['keyframes']} keyframes, "
                 f"{len(self.queries)} add-queries; lingering {self.opts.linger_s:.0f} s")
        self.stop.wait(self.opts.linger_s)
        self.stop.set()
        ticker.join()
        self.ep.publish(robot_key(self.robot, "status"), MsgType.CONTROL, text="leaving")
        self.membership_jobs.put(None)
        members.join(timeout=30)
        al = self.align_and_write(sync=True, final=True)
        return json.loads((self.out / "report.json").read_text()) | {"vo": vo, "aligned": al.aligned}

    def _tick(self) -> None:
        while not self.stop.wait(self.opts.align_every_s):
            self._announce()
            self._settle()
            if not self._alignment_due():
                self.ticks["deferred"] += 1
                continue
            t = self._now()
            try:
                self.align_and_write(sync=self._now() - self.last_sync >= self.opts.sync_every_s)
            except Exception as e:  # noqa: BLE001 - a failed intermediate alignment must not end the robot
                self.log(f"robot {self.robot}: alignment failed: {type(e).__name__}: {e}")
            self.ticks["last_end"] = self._now()
            self.ticks["last_s"] = self.ticks["last_end"] - t

    def _alignment_due(self) -> bool:
        """An intermediate alignment at this tick: always while the VO keeps up with its camera (or has none);
        at least a second behind it, once (1 - ALIGN_DUTY_BEHIND) / ALIGN_DUTY_BEHIND times the last one's
        duration has passed since it ended (the first always)."""
        behind_s = self.pace.behind / self.pace.rate if self.pace is not None else 0.0
        return behind_s < 1.0 or write_due(self._now(), self.ticks["last_end"], self.ticks["last_s"],
                                           duty=ALIGN_DUTY_BEHIND)

    def close(self) -> None:
        self.ep.close()
        if self.view is not None:
            self.view.close()
            self.view = None


__all__ = ["RobotOptions", "StandaloneRobot"]
