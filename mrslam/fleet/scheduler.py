"""The fleet runner's replay order as a pure object: robots' status events in, commands out.

Replay (the default) is deterministic: each robot runs VO on its part as fast as it can and announces its
keyframes; the scheduler issues the add-queries in the order of each keyframe's time since its robot's start
(ties by robot id), an add-query at time t only once every live robot has processed its part up to t, its
lookup (the partial queries: what reads and fills the fleet's indexes) one at a time. Pipelined: when an
add-query's lookup is done (a ``lookup`` event naming the robots its full queries go to), the next one may
start while the full queries are out, unless it is the same robot's (its byte budget and reference score
follow its previous add-query). The robots' candidate selection takes only frames before the query in this
order (``Selection.ordered``: a robot's own index may already hold its next keyframe when an earlier query's
full query reaches it), so every add-query reads what the one-at-a-time order gives it, and the closures and
bytes are the replay's (:mod:`mrslam.replay`). ``realtime``: robots add-query their own keyframes as they make
them; the scheduler only follows. Fault injection (``kills``: robot r at fraction f of the run's frames) comes
out as commands too. No process, clock or network here: :mod:`mrslam.fleet.launcher` feeds it and carries out
what it says.
"""

from __future__ import annotations

import bisect
import heapq
from dataclasses import dataclass, field


@dataclass
class RobotState:
    frames_total: int
    frames_done: int = 0
    progress_dt: float = -1.0
    vo_done: bool = False
    dead: bool = False
    keyframes: int = 0
    adds: int = 0
    vo: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Command:
    kind: str  # "add" (robot, kf) or "kill" (robot)
    robot: int
    kf: int = -1
    fraction: float = 0.0


class ReplayScheduler:
    def __init__(self, frames_total: dict[int, int], realtime: bool = False, kills=(), deadline_s: float = 60.0):
        self.st = {r: RobotState(frames_total=n) for r, n in frames_total.items()}
        self.realtime, self.deadline_s = realtime, deadline_s
        self.kills = sorted(kills, key=lambda k: k[1])
        self.pending: list[tuple[float, int, int]] = []
        self.in_flight: tuple[int, int, float] | None = None  # the add-query whose lookup is under way
        # add-queries past their lookup, their full queries out: (robot, kf) -> when the add-query started
        self.verifying: dict[tuple[int, int], float] = {}
        self.results: list[dict] = []  # add-query results, in the order they were issued (replay: dataset time)
        self.issued: dict[tuple[int, int], int] = {}
        self._order: list[float] = []  # each result's issue number
        self.warnings: list[str] = []
        self.timeouts = 0

    # ----------------------------------------------------------------- events in
    def on_event(self, r: int, ev: dict) -> None:
        kind = ev.get("ev")
        s = self.st.get(r)
        if s is None:
            return
        if kind == "kf":
            s.keyframes += 1
            if not self.realtime:
                heapq.heappush(self.pending, (float(ev["dt"]), r, int(ev["kf"])))
        elif kind == "progress":
            s.progress_dt, s.frames_done = float(ev["dt"]), int(ev["frames"])
        elif kind == "vo_done":
            s.vo_done, s.frames_done, s.vo = True, s.frames_total, ev
            s.progress_dt = float("inf")
        elif kind == "lookup":
            if self.in_flight and self.in_flight[0] == r and self.in_flight[1] == ev["kf"]:
                self.verifying[(r, int(ev["kf"]))] = self.in_flight[2]
                self.in_flight = None
        elif kind == "add":
            s.adds += 1
            # (pipelined add-queries finish out of order; one never issued, realtime's, goes last)
            order = self.issued.get((r, int(ev["kf"])), float("inf"))
            at = bisect.bisect_right(self._order, order)
            self._order.insert(at, order)
            self.results.insert(at, ev)
            self.verifying.pop((r, int(ev["kf"])), None)
            if self.in_flight and self.in_flight[0] == r and self.in_flight[1] == ev["kf"]:
                self.in_flight = None
        elif kind in ("warning", "error"):
            self.warnings.append(ev.get("msg", ""))
            if kind == "error":
                self._drop(r)

    def on_exit(self, r: int, why: str, detail: str = "") -> None:
        """Robot r's process is gone (``why``: e.g. its exit status; ``detail``: its last words)."""
        s = self.st[r]
        if s.dead:
            return
        s.dead, s.progress_dt = True, float("inf")
        self.warnings.append(f"robot {r} exited ({why}) after {s.frames_done} frames: {detail}")
        self._drop(r)

    def _drop(self, r: int) -> None:
        """Robot r's add-queries under way will not report (it failed or is gone)."""
        if self.in_flight and self.in_flight[0] == r:
            self.in_flight = None
        for k in [k for k in self.verifying if k[0] == r]:
            del self.verifying[k]

    def _busy(self, r: int) -> bool:
        """Whether robot r must wait: its own add-query's full queries are out."""
        return any(k[0] == r for k in self.verifying)

    # ----------------------------------------------------------------- commands out
    @property
    def fraction(self) -> float:
        return sum(s.frames_done for s in self.st.values()) / max(1, sum(s.frames_total for s in self.st.values()))

    def step(self, now: float) -> list[Command]:
        """What to do now (``now``: seconds on any monotonic clock)."""
        out = []
        while self.kills and self.fraction >= self.kills[0][1]:
            r, f = self.kills.pop(0)
            if r in self.st and not self.st[r].dead:
                out.append(Command("kill", r, fraction=f))
        late = ([self.in_flight[:2]] if self.in_flight and now - self.in_flight[2] > self.deadline_s else []) + \
            [k for k, t in self.verifying.items() if now - t > self.deadline_s]
        for r, k in late:
            self.warnings.append(f"add-query of robot {r} keyframe {k} got no result within {self.deadline_s:.0f} s")
            self.timeouts += 1
            self.verifying.pop((r, k), None)
            if self.in_flight and self.in_flight[:2] == (r, k):
                self.in_flight = None
        while not self.realtime and self.in_flight is None and self.pending:
            dt, r, k = self.pending[0]
            if self.st[r].dead:
                heapq.heappop(self.pending)
                continue
            if self._busy(r):  # (the order holds: nothing overtakes it)
                break
            if all(s.dead or s.progress_dt >= dt for s in self.st.values()):
                heapq.heappop(self.pending)
                self.in_flight = (r, k, now)
                self.issued[(r, k)] = len(self.issued)
                out.append(Command("add", r, k))
            break
        return out

    @property
    def finished(self) -> bool:
        return (all(s.vo_done or s.dead for s in self.st.values()) and self.in_flight is None and not self.pending
                and not self.verifying and all(s.dead or s.adds >= s.keyframes for s in self.st.values()))

    def progress(self) -> tuple[int, int]:
        """(done, total) work units: frames and add-queries."""
        done = sum(s.frames_done for s in self.st.values()) + len(self.results)
        return done, sum(s.frames_total + s.keyframes for s in self.st.values())
