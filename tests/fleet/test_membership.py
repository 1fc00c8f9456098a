"""The standalone robot's membership logic as a pure object (no zenoh): liveliness and status events in,
robots to skip, memberships to apply and the hand-off's settling out."""

from mrslam.fleet.membership import Apply, Membership


def _fleet(replicated=True, settle_s=30.0) -> Membership:
    m = Membership(robot=1, n=3, replicated=replicated, settle_s=settle_s)
    for r in (0, 1, 2):
        m.liveliness(r, True, 0.0)
    m.started = True
    return m


def test_a_death_is_applied_with_a_handoff_and_a_graceful_leave_without():
    m = _fleet()
    assert m.liveliness(2, False, 5.0) == ([], [2], Apply((0, 1), True))  # died: its copies are handed on
    assert m.events[-1] == {"t": 5.0, "robot": 2, "event": "died"}
    assert m.liveliness(2, True, 6.0) == ([2], [], Apply((0, 1, 2), True))  # back: asked again
    assert not m.status(0, "leaving")
    assert m.liveliness(0, False, 7.0) == ([], [0], Apply((1, 2), False))  # its words' next owners hold copies
    assert m.events[-1]["event"] == "left"
    assert m.liveliness(0, False, 8.0) == ([], [], None)  # (no change: nothing to do)
    assert m.liveliness(7, True, 9.0) == ([], [], None) and 7 not in m.alive  # not a member of this fleet


def test_nothing_is_applied_before_the_start_or_in_a_fixed_fleet():
    m = Membership(robot=0, n=2, replicated=True, settle_s=30.0)
    assert m.liveliness(1, True, 0.0) == ([1], [], None)  # (not started: the robot joins with what is up)
    fixed = _fleet(replicated=False)
    assert fixed.liveliness(0, False, 1.0) == ([], [0], None)  # w mod n: its shard is skipped, no one moves
    assert fixed.liveliness(1, False, 1.0) == ([], [], None)  # (itself is never marked gone)
    assert fixed.missing() == [0, 1]


def test_the_handoff_settles_once_every_current_member_said_so_or_after_the_timeout():
    m = _fleet()
    m.applying(10.0)
    assert m.announcement() is None  # (nothing applied yet)
    m.applied((0, 1, 2), [0, 1, 2], 42, 10.5)
    assert m.announcement() == "handed-off 0,1,2"
    assert m.events[-1] == {"t": 10.5, "robot": 1, "event": "members", "members": [0, 1, 2],
                            "postings_handed_off": 42}
    assert m.status(0, "handed-off 0,1,2")
    assert not m.settle_due((0, 1, 2), 11.0)  # robot 2 has not said so
    assert not m.status(2, "mapping")
    assert m.status(2, "handed-off 0,1")  # (another membership's hand-off)
    assert not m.settle_due((0, 1, 2), 12.0)
    assert m.status(2, "handed-off 0,1,2")
    assert m.settle_due((0, 1, 2), 12.5)
    assert m.events[-1] == {"t": 12.5, "robot": 1, "event": "settled", "members": [0, 1, 2], "waited_for": []}
    late = _fleet(settle_s=3.0)
    late.applying(20.0)
    assert not late.settle_due((0, 1, 2), 22.0)
    assert late.settle_due((0, 1, 2), 23.5)  # the silent members held whatever they held
    assert late.events[-1]["waited_for"] == [0, 1, 2]
    assert _fleet().settle_due((0, 1, 2), 0.0, force=True)
