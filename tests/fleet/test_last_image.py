"""The standalone robot's view takes a keyframe's image from the frame the VO just read (no second decode)."""

from types import SimpleNamespace

import numpy as np

from mrslam.fleet.viewfeed import LastLeft


class _Seq:
    def __init__(self):
        self.reads = []
        self.calib = SimpleNamespace(K=np.eye(3))

    def read(self, f):
        self.reads.append(f)
        return SimpleNamespace(left=np.full((4, 6), f, np.uint8), right=None)

    def ids_in(self, a, b):
        return [0, 1, 2]


def test_the_last_frame_read_is_kept_and_everything_else_is_the_sequence():
    seq = _Seq()
    w = LastLeft(seq)
    assert w.frame is None and w.left is None
    fr = w.read(2)
    assert w.frame == 2 and w.left is fr.left and int(w.left[0, 0]) == 2
    w.read(1)
    assert w.frame == 1 and int(w.left[0, 0]) == 1
    assert seq.reads == [2, 1]  # each frame read once, by the VO
    assert w.calib is seq.calib and w.ids_in(None, None) == [0, 1, 2]


def test_a_keyframe_of_an_earlier_frame_is_read_again():
    """A monocular keyframe leaves its BA window after later frames were read: its image comes from the sequence."""
    seq = _Seq()
    w = LastLeft(seq)
    w.read(4)
    assert w.left_of(4) is w.left and seq.reads == [4]  # the frame just read: no second read
    assert int(w.left_of(2)[0, 0]) == 2 and seq.reads == [4, 2]  # (no image files here: read from the recording)
