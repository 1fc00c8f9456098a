"""A standalone robot realigns every tick but rewrites its outputs only while the rewrites take at most a tenth
of its time (the final rewrite always): the outputs of a long map grow, and rewriting them every second took
18 % of a live robot's busy samples (py-spy) on the demo's render."""

from __future__ import annotations

import threading
import types

from mrslam.fleet.standalone import ALIGN_DUTY_BEHIND, WRITE_DUTY, StandaloneRobot, write_due


def test_a_rewrite_is_due_once_nine_times_its_duration_has_passed():
    assert write_due(0.0, None, 0.0)  # the first one always
    assert not write_due(14.4, 10.0, 0.5) and write_due(14.5, 10.0, 0.5)  # (1 - 0.1) / 0.1 x 0.5 s = 4.5 s
    assert write_due(10.001, 10.0, 0.0)  # a rewrite that cost nothing: due at the next tick
    assert not write_due(10.5, 10.0, 0.1, duty=0.1) and write_due(10.9, 10.0, 0.1, duty=0.1)
    assert WRITE_DUTY == 0.1


def _robot(write_s: float):
    """align_and_write's state on a fake clock: an alignment costs nothing, a rewrite ``write_s`` seconds."""
    clock = {"t": 0.0}
    res = types.SimpleNamespace(components=[], closures=[])
    graph = types.SimpleNamespace(add_local=lambda: None, align=lambda online: types.SimpleNamespace(result=res),
                                  closures={}, lock=threading.Lock())
    bot = types.SimpleNamespace(graph=graph, lock=threading.Lock(), aligned_closures=set(), closure_seen={},
                                alignments=[], last_alignment=None, view=None, opts=types.SimpleNamespace(online=True),
                                writes={"count": 0, "s": 0.0, "skipped": 0, "last_end": None, "last_s": 0.0},
                                _now=lambda: clock["t"], written=[])

    def _write(al, final=False):
        clock["t"] += write_s
        bot.written.append(final)

    bot._write = _write
    return bot, clock


def test_slow_rewrites_are_skipped_at_ticks_and_the_final_one_is_written():
    bot, clock = _robot(write_s=0.5)
    for tick in range(1, 21):  # a tick a second for 20 s
        clock["t"] = max(clock["t"], float(tick))
        StandaloneRobot.align_and_write(bot)
    w = bot.writes
    assert len(bot.alignments) == 20  # every tick aligned
    assert w["count"] + w["skipped"] == 20 and 3 <= w["count"] <= 5 and w["s"] == 0.5 * w["count"]
    assert w["s"] <= WRITE_DUTY * clock["t"] + 0.5  # the rewrites' share of the time: a tenth (and the first)
    StandaloneRobot.align_and_write(bot, final=True)  # the last alignment writes whatever the last one cost
    assert bot.written[-1] is True and w["count"] + w["skipped"] == 21


def test_cheap_rewrites_are_written_at_every_tick():
    bot, clock = _robot(write_s=0.01)
    for tick in range(1, 11):
        clock["t"] = float(tick)
        StandaloneRobot.align_and_write(bot)
    assert bot.writes["count"] == 10 and bot.writes["skipped"] == 0


def _ticking(behind_frames: int | None, now: float, last_end: float | None, last_s: float):
    pace = None if behind_frames is None else types.SimpleNamespace(behind=behind_frames, rate=10.0)
    return types.SimpleNamespace(pace=pace, ticks={"deferred": 0, "last_end": last_end, "last_s": last_s},
                                 _now=lambda: now)


def test_a_robot_behind_its_camera_aligns_at_most_a_twentieth_of_its_time():
    due = StandaloneRobot._alignment_due
    assert ALIGN_DUTY_BEHIND == 0.05
    # keeping up (under a second behind), or no camera rate at all: every tick aligns, however long the last took
    assert due(_ticking(9, 10.1, 10.0, 2.0)) and due(_ticking(None, 10.1, 10.0, 2.0))
    # 2 s behind, the last alignment took 0.5 s and ended at 10 s: the next one 19 x 0.5 s after it
    assert not due(_ticking(20, 19.4, 10.0, 0.5)) and due(_ticking(20, 19.5, 10.0, 0.5))
    assert due(_ticking(20, 0.0, None, 0.0))  # the first one always
