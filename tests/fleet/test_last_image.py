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


class _View:
    """What the feed hands the view, recorded."""

    def __init__(self):
        self.keyframes, self.closed = [], False

    def time(self, *a):
        pass

    def keyframe(self, r, k, T, pts, image, K, jpeg=None):
        self.keyframes.append((r, k, image, jpeg))

    def close(self):
        self.closed = True
        return []


class _FileSeq:
    """A sequence with image files: every decode of one by the feed is counted."""

    def __init__(self, path):
        self.path, self.decoded = path, 0
        self.calib = SimpleNamespace(K=np.eye(3))

    def image_paths(self, f):
        self.decoded += 1
        return self.path, self.path


def _keyframe_file(map_root, r, k, frame):
    from mrslam.vo.keyframe import Keyframe, keyframe_path

    kf = Keyframe(r, k, frame, 0.1 * frame, np.eye(4), np.zeros((0, 2), np.float32), np.zeros(0, np.int8),
                  np.zeros((0, 32), np.uint8), np.zeros((0, 3), np.float32), np.zeros(0, np.float32),
                  np.zeros(0, np.float32))
    path = keyframe_path(map_root / f"robot_{r}" / "map", k)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(kf.to_bytes())


def test_the_runner_logs_the_robots_thumbnail_without_decoding_the_image(tmp_path):
    """mrslam run's robots write each keyframe's view image from the frame their VO read; the runner's feed logs
    those bytes and removes the file, decoding the dataset's image only for a keyframe without one."""
    import cv2

    from mrslam.fleet.viewfeed import RunViewFeed, thumbnail_path, write_thumbnail
    from mrslam.viz import thumbnail

    img = (np.arange(376 * 1241) % 251).astype(np.uint8).reshape(376, 1241)
    png = tmp_path / "000000.png"
    cv2.imwrite(str(png), img)
    root = tmp_path / "robots"
    _keyframe_file(root, 1, 0, 0)
    _keyframe_file(root, 1, 1, 5)
    s = write_thumbnail(root / "robot_1", 0, img)
    assert s == 0.25 and thumbnail_path(root / "robot_1", 0).is_file()
    seq, view = _FileSeq(png), _View()
    feed = RunViewFeed(view, seq, root)
    feed.on_event(1, {"ev": "kf", "kf": 0, "frame": 0, "dt": 0.0, "view": s})
    (r, k, image, jpeg) = view.keyframes[-1]
    assert (r, k, image) == (1, 0, None) and jpeg == (thumbnail(img)[0], 0.25) and seq.decoded == 0
    assert not thumbnail_path(root / "robot_1", 0).exists()  # logged, removed
    small = cv2.imdecode(np.frombuffer(jpeg[0], np.uint8), cv2.IMREAD_GRAYSCALE)
    assert small.shape == (94, 310) and abs(float(small.mean()) - float(img.mean())) < 3
    # a keyframe event without a thumbnail (a monocular keyframe, a loaded map), or whose file is gone: decoded
    feed.on_event(1, {"ev": "kf", "kf": 1, "frame": 5, "dt": 0.5, "view": 0.25})
    (_r, k, image, jpeg) = view.keyframes[-1]
    assert k == 1 and jpeg is None and image.shape == img.shape and seq.decoded == 1
    write_thumbnail(root / "robot_1", 1, img)  # (never logged)
    assert feed.close() == [] and view.closed and not (root / "robot_1" / "view").exists()
