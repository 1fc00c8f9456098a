"""The worker threads of a standalone robot (add-queries) and of a runner's robot process survive a failing item,
count it, and go on with the next (a bad item used to end the standalone robot's querying silently)."""

from __future__ import annotations

import queue
import threading
import types

from mrslam.fleet.process import RobotProcess
from mrslam.fleet.standalone import StandaloneRobot
from place_recognition.schemes import QueryResult


class _Node:
    def __init__(self):
        self.keyframes = {k: types.SimpleNamespace(index=k) for k in range(4)}
        self.dts = {k: 0.1 * k for k in range(4)}
        self.done = []

    def add_query(self, kf, dt, on_lookup=None):
        if kf.index == 1:
            raise IndexError("a reply the querier could not use")
        if on_lookup is not None:
            on_lookup([])
        self.done.append(kf.index)
        return QueryResult(0, kf.index, dt)


def _run(target, obj):
    t = threading.Thread(target=target, args=(obj,), daemon=True)
    t.start()
    return t


def test_the_standalone_add_query_worker_survives_a_failing_item_and_counts_it():
    logs = []
    robot = types.SimpleNamespace(node=_Node(), jobs=queue.Queue(), lock=threading.Lock(), worker_errors=0,
                                  log=logs.append, _show=lambda *a, **k: None, _now=lambda: 0.0, robot=0,
                                  queries=[], closure_seen={})
    for k in [0, 1, 2, 99, 3, None]:  # 99: a keyframe it does not have
        robot.jobs.put(k)
    _run(StandaloneRobot._worker, robot).join(10)
    assert robot.node.done == [0, 2, 3] and len(robot.queries) == 3
    assert robot.worker_errors == 2 and "keyframe 1 failed: IndexError" in logs[0]


def test_the_robot_process_worker_survives_a_failing_item_and_counts_it():
    sent = []
    proc = types.SimpleNamespace(node=_Node(), jobs=queue.Queue(), adds=0, worker_errors=0, robot=3,
                                 status=lambda **ev: sent.append(ev), _finish=lambda cmd: None,
                                 cpu={"add_query_s": 0.0, "align_s": 0.0})
    for k in (0, 1, 2):
        proc.jobs.put(("add", k))
    t = _run(RobotProcess._work, proc)
    for _ in range(200):
        if proc.adds + proc.worker_errors == 3:
            break
        t.join(0.05)
    assert proc.node.done == [0, 2] and proc.adds == 2 and proc.worker_errors == 1
    assert [e["ev"] for e in sent] == ["lookup", "add", "error", "lookup", "add"]
    assert proc.cpu["add_query_s"] > 0 and proc.cpu["align_s"] == 0  # (each job's thread time, the failed one too)
