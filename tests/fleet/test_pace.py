"""A robot at its camera's rate: the wait when ahead, the lag when behind (no frame dropped), one warning; the
`latest` drop policy: the frames a newer one replaced left out, the lag bounded."""

import pytest

from mrslam.fleet.pace import CameraPace
from mrslam.progress import ProgressBar


def test_ahead_of_the_camera_waits_for_the_next_frame():
    p = CameraPace(10.0, t0=100.0)
    wait, msg = p.after_frame(1, 100.03)  # frame 0 done 30 ms in; frame 1 is due at 100.1
    assert abs(wait - 0.07) < 1e-9 and msg is None and p.behind == 0 and p.note() == ""
    assert p.to_dict()["kept_up"] and p.to_dict()["frames_behind_max"] == 0


def test_behind_the_camera_counts_the_frames_waiting_and_says_so_once():
    p = CameraPace(10.0, t0=0.0, warn_s=1.0)
    msgs = []
    for done in range(1, 31):  # VO at 5 frames/s against a 10 Hz camera: 0.2 s per frame
        wait, msg = p.after_frame(done, 0.2 * done + 0.01)
        assert wait == 0.0
        msgs.append(msg)
    # at t = 6.01 s the camera has taken 61 frames, VO has processed 30
    assert p.behind == 31 and p.behind_max == 31 and p.note() == "31 frames behind"
    said = [m for m in msgs if m]
    assert len(said) == 1 and "frames/s against 10.0" in said[0] and "none dropped" in said[0]
    assert msgs.index(said[0]) == 8  # first >= 10 frames (1 s) behind: 9 done at t = 1.81 s, 19 taken
    d = p.to_dict()
    assert d["drop_policy"] == "none" and not d["kept_up"] and abs(d["vo_fps"] - 30 / 6.01) < 1e-9
    assert d["seconds_behind_max"] == 3.1 and d["late_frames"] == 30


def test_catching_up_clears_the_lag():
    p = CameraPace(10.0, t0=0.0)
    p.after_frame(5, 0.9)  # 10 taken, 5 done
    assert p.behind == 5
    wait, _ = p.after_frame(12, 1.15)  # frame 12 due at 1.2: ahead again
    assert p.behind == 0 and abs(wait - 0.05) < 1e-9 and p.behind_max == 5


def test_the_lag_is_at_most_the_frames_the_camera_has_left():
    # a 20-frame part, VO at 2 frames/s against 10 Hz: the camera stops after 20 frames, so the lag shrinks to 0
    p = CameraPace(10.0, t0=0.0, frames=20)
    behind = []
    for done in range(1, 21):
        p.after_frame(done, 0.5 * done)
        behind.append(p.behind)
    assert behind[0] == 5 and behind[1] == 9  # 6 taken at 0.5 s, 11 at 1.0 s
    assert behind[3] == 16 and behind[4] == 15 and behind[-1] == 0  # from 1.9 s on every frame has been taken
    assert all(b <= 20 - d for d, b in enumerate(behind, 1))
    assert p.behind_max == 16 and p.to_dict()["frames_behind"] == 0
    # without the part's length, the old count: the camera goes on for ever
    q = CameraPace(10.0, t0=0.0)
    for done in range(1, 21):
        q.after_frame(done, 0.5 * done)
    assert q.behind == 81


def test_progress_line_shows_the_note():
    import io

    s = io.StringIO()
    bar = ProgressBar("robot 0: VO", 100, "frames", stream=s, every_s=0.0, tty=False)
    bar.note = "7 frames behind"
    bar.update(40)
    assert "40/100 frames" in s.getvalue() and "7 frames behind" in s.getvalue()


def _simulate(policy: str, frames: int, cost_s: float):
    """A part of ``frames`` at 10 Hz, VO taking ``cost_s`` per frame it processes, on a simulated clock (the
    standalone robot's loop: drop check before a frame, after_frame and its wait after it)."""
    p = CameraPace(10.0, t0=0.0, frames=frames, policy=policy)
    now, done, msgs = 0.0, [], []
    for i in range(frames):
        skip, msg = p.drop(i, now)
        msgs.append(msg)
        if skip:
            continue
        now += cost_s
        done.append(i)
        wait, msg = p.after_frame(i + 1, now)
        msgs.append(msg)
        now += wait
    return p, done, [m for m in msgs if m], now


def test_the_latest_policy_drops_the_frames_a_newer_one_replaced():
    # VO at 8 frames/s against 10 Hz (0.125 s a frame): with every frame processed the lag grows to 20 frames over
    # 100; dropping, VO processes each newest frame, about 8 of every 10, and never more than two frames behind
    p_none, done_none, said_none, t_none = _simulate("none", 100, 0.125)
    assert done_none == list(range(100)) and p_none.behind_max >= 20 and p_none.dropped == 0
    p, done, said, t = _simulate("latest", 100, 0.125)
    assert 75 <= len(done) <= 85 and p.dropped == 100 - len(done) and done[-1] == 99  # never the last frame
    assert max(b - a for a, b in zip(done, done[1:])) == 2  # one frame at most left out between two
    assert p.behind_max <= 2 and t < t_none - 2.0  # (at 0.125 s a frame: two taken while one is processed)
    assert len(said) == 1 and "drop policy latest" in said[0] and "8.0 frames/s against 10.0" in said[0]
    d = p.to_dict()
    assert d["drop_policy"] == "latest" and d["frames_dropped"] == p.dropped and not d["kept_up"]
    assert abs(d["vo_fps"] - len(done) / p.now) < 1e-9 and p.note() in ("", f"1 frames behind, {p.dropped} dropped",
                                                                         f"{p.dropped} dropped")


def test_the_latest_policy_drops_nothing_when_vo_keeps_up():
    p, done, said, _t = _simulate("latest", 50, 0.06)
    assert done == list(range(50)) and p.dropped == 0 and not said and p.to_dict()["kept_up"]


def test_an_unknown_drop_policy_is_refused():
    with pytest.raises(ValueError, match="drop policy 'oldest'"):
        CameraPace(10.0, t0=0.0, policy="oldest")
