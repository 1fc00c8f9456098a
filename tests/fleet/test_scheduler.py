"""The runner's replay order without processes: events in, commands out."""

from mrslam.fleet.scheduler import Command, ReplayScheduler


def _kf(s, r, k, dt):
    s.on_event(r, {"ev": "kf", "kf": k, "dt": dt})


def _progress(s, r, dt, frames):
    s.on_event(r, {"ev": "progress", "dt": dt, "frames": frames})


def test_add_queries_in_dataset_time_once_everyone_got_there():
    s = ReplayScheduler({0: 10, 1: 10})
    _kf(s, 0, 0, 0.0)
    _kf(s, 1, 0, 0.2)
    _kf(s, 0, 1, 0.5)
    assert s.step(0.0) == []  # robot 1 has not processed its part up to t = 0 yet
    _progress(s, 1, 0.1, 1)
    _progress(s, 0, 0.6, 6)
    assert s.step(0.0) == [Command("add", 0, 0)]
    assert s.step(0.0) == []  # one add-query at a time
    s.on_event(0, {"ev": "add", "kf": 0})
    assert s.step(0.1) == []  # robot 1's keyframe at 0.2 waits: robot 1 is only at 0.1
    _progress(s, 1, 0.3, 3)
    assert s.step(0.2) == [Command("add", 1, 0)]
    s.on_event(1, {"ev": "add", "kf": 0})
    assert s.step(0.3) == []  # robot 0's keyframe at 0.5: robot 1 is at 0.3
    s.on_event(1, {"ev": "vo_done"})
    assert s.step(0.4) == [Command("add", 0, 1)]
    s.on_event(0, {"ev": "add", "kf": 1})
    assert not s.finished
    s.on_event(0, {"ev": "vo_done"})
    assert s.finished and len(s.results) == 3


def test_a_dead_robot_neither_blocks_nor_gets_queries():
    s = ReplayScheduler({0: 10, 1: 10})
    _kf(s, 0, 0, 1.0)
    _kf(s, 1, 0, 0.5)
    _progress(s, 0, 2.0, 5)
    s.on_exit(1, "status -9", "killed")
    assert "robot 1 exited (status -9)" in s.warnings[-1]
    assert s.step(0.0) == [Command("add", 0, 0)]  # robot 1's pending keyframe is dropped, robot 0 goes on


def test_kills_at_their_fraction_and_deadline():
    s = ReplayScheduler({0: 10, 1: 10}, kills=[(1, 0.5)], deadline_s=5.0)
    _progress(s, 0, 1.0, 5)
    assert s.step(0.0) == []
    _progress(s, 1, 1.0, 5)
    assert s.step(0.0) == [Command("kill", 1, fraction=0.5)]
    _kf(s, 0, 0, 0.5)
    assert s.step(1.0) == [Command("add", 0, 0)]
    assert s.step(7.0) == [] and s.timeouts == 1 and "got no result within 5 s" in s.warnings[-1]


def test_realtime_only_follows():
    s = ReplayScheduler({0: 2}, realtime=True)
    _kf(s, 0, 0, 0.0)
    assert s.step(0.0) == []
    s.on_event(0, {"ev": "add", "kf": 0})
    s.on_event(0, {"ev": "vo_done"})
    assert s.finished and s.progress() == (3, 3)


def test_the_next_lookup_starts_while_the_full_queries_are_out_unless_it_is_the_same_robots():
    """Pipelined: after robot 0's lookup (its full query goes to robot 1), robots 2 and 1 start theirs in
    order, each after the previous lookup; robot 2's second keyframe waits for its first add-query to finish,
    and nothing overtakes a waiting add-query (robot 0's next, later in dataset time, waits behind it)."""
    s = ReplayScheduler({0: 10, 1: 10, 2: 10})
    for r in range(3):
        _progress(s, r, 5.0, 5)
    _kf(s, 0, 0, 0.1)
    _kf(s, 2, 0, 0.2)
    _kf(s, 1, 0, 0.3)
    _kf(s, 2, 1, 0.4)
    _kf(s, 0, 1, 0.5)
    assert s.step(0.0) == [Command("add", 0, 0)]
    assert s.step(0.0) == []  # its lookup is under way
    s.on_event(0, {"ev": "lookup", "kf": 0, "dests": [1]})
    assert s.step(0.1) == [Command("add", 2, 0)]
    s.on_event(2, {"ev": "lookup", "kf": 0, "dests": [0]})
    assert s.step(0.2) == [Command("add", 1, 0)]  # (robot 1 is read by robot 0's full query: ordered selection)
    s.on_event(1, {"ev": "lookup", "kf": 0, "dests": []})
    s.on_event(0, {"ev": "add", "kf": 0})
    assert s.step(0.3) == []  # robot 2's own add-query is still out; robot 0's keyframe 1 waits behind it
    s.on_event(2, {"ev": "add", "kf": 0})
    assert s.step(0.4) == [Command("add", 2, 1)]
    s.on_event(2, {"ev": "add", "kf": 1})  # (no lookup event: a centralized scheme's engine sends none)
    assert s.step(0.5) == [Command("add", 0, 1)]
    s.on_event(1, {"ev": "add", "kf": 0})
    s.on_event(0, {"ev": "add", "kf": 1})
    for r in range(3):
        s.on_event(r, {"ev": "vo_done"})
    assert s.finished and len(s.results) == 5


def test_full_queries_that_never_report_time_out_and_a_dead_robots_are_dropped():
    s = ReplayScheduler({0: 10, 1: 10, 2: 10}, deadline_s=5.0)
    for r in range(3):
        _progress(s, r, 5.0, 5)
    _kf(s, 0, 0, 0.1)
    _kf(s, 1, 0, 0.2)
    _kf(s, 2, 0, 0.3)
    assert s.step(0.0) == [Command("add", 0, 0)]
    s.on_event(0, {"ev": "lookup", "kf": 0, "dests": [2]})
    assert s.step(1.0) == [Command("add", 1, 0)]
    s.on_event(1, {"ev": "lookup", "kf": 0, "dests": [0]})
    s.on_exit(1, "status -9", "killed")  # its full queries will not report
    assert s.step(2.0) == [Command("add", 2, 0)]
    s.on_event(2, {"ev": "lookup", "kf": 0, "dests": []})
    assert not s.finished and s.step(6.0) == [] and s.timeouts == 1  # robot 0's never reported
    assert "robot 0 keyframe 0 got no result" in s.warnings[-1]
    s.on_event(2, {"ev": "add", "kf": 0})
    assert not s.verifying and s.in_flight is None


def test_results_are_kept_in_the_order_the_add_queries_were_issued():
    """Pipelined add-queries finish out of order; the run's records (queries.jsonl) stay in issue order."""
    s = ReplayScheduler({0: 10, 1: 10})
    for r in range(2):
        _progress(s, r, 5.0, 5)
    _kf(s, 0, 0, 0.1)
    _kf(s, 1, 0, 0.2)
    assert s.step(0.0) == [Command("add", 0, 0)]
    s.on_event(0, {"ev": "lookup", "kf": 0, "dests": [1]})
    assert s.step(0.1) == [Command("add", 1, 0)]
    s.on_event(1, {"ev": "add", "kf": 0, "tag": "second"})
    s.on_event(0, {"ev": "add", "kf": 0, "tag": "first"})
    assert [e["tag"] for e in s.results] == ["first", "second"]
