"""The progress display of long commands when stderr is not a terminal: plain periodic lines with rate and ETA."""

import io
import time

from mrslam.progress import ProgressBar


def test_plain_lines_with_rate_and_eta_when_not_a_terminal():
    out = io.StringIO()
    bar = ProgressBar("vo", 5, "frames", stream=out, every_s=0.0)
    for i in range(1, 6):
        time.sleep(0.01)
        bar.update(i)
    bar.close()
    lines = out.getvalue().splitlines()
    assert len(lines) == 6 and lines[0].startswith("vo: 1/5 frames, ") and "/s, ETA 0:" in lines[3]
    assert lines[3].startswith("vo: 4/5 frames") and lines[-1].endswith(("done in 0:00", "done in 0:01"))
    rate = float(lines[3].split(", ")[1].rstrip("/s"))
    assert 20 < rate < 400  # about 4 frames in 0.04 s


def test_plain_lines_are_rate_limited():
    out = io.StringIO()
    bar = ProgressBar("simulate", 1000, stream=out, every_s=60.0)
    for i in range(1, 1001):
        bar.update(i)
    bar.close()
    assert out.getvalue().count("\n") == 1  # only the final line: the next was due in a minute


def test_no_final_line_when_the_work_stopped_early():
    """An error half-way (a corrupt image): the command's one-line error stays the only line."""
    out = io.StringIO()
    bar = ProgressBar("decoding", 4, stream=out, every_s=60.0)
    bar.update(2)
    bar.close()
    assert out.getvalue() == ""
