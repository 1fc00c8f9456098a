import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mrslam.errors import TrajectoryError
from mrslam.io.trajectory import Trajectory, read_kitti, read_tum, write_kitti, write_tum


def _random_traj(n=20, seed=0):
    rng = np.random.default_rng(seed)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = Rotation.random(n, random_state=seed).as_matrix()
    poses[:, :3, 3] = rng.normal(size=(n, 3)) * 10
    return Trajectory(poses, np.arange(n) * 0.1 + 1403715273.0)


def test_kitti_roundtrip(tmp_path):
    t = _random_traj()
    write_kitti(tmp_path / "a.txt", t)
    back = read_kitti(tmp_path / "a.txt")
    assert np.allclose(back.poses, t.poses, atol=1e-8)


def test_tum_roundtrip(tmp_path):
    t = _random_traj()
    write_tum(tmp_path / "a.tum", t)
    back = read_tum(tmp_path / "a.tum")
    assert np.allclose(back.poses, t.poses, atol=1e-8)
    assert np.allclose(back.times, t.times, atol=1e-6)


def test_real_kitti_poses_read(kitti_root):
    t = read_kitti(kitti_root / "poses" / "00.txt")
    assert len(t) == 4541
    assert np.allclose(t.poses[0], np.eye(4), atol=1e-6)


@pytest.mark.parametrize("line,msg", [
    ("1 0 0 0 0 1 0 0 0 0 1", "expected 12 numbers"),
    ("1 0 0 0 0 1 0 0 0 0 1 nan", "NaN"),
    ("2 0 0 0 0 1 0 0 0 0 1 0", "not rigid"),
    ("1 0 0 0 0 1 0 0 0 0 1 x", "not a number"),
])
def test_kitti_bad_lines(tmp_path, line, msg):
    p = tmp_path / "p.txt"
    p.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n" + line + "\n")
    with pytest.raises(TrajectoryError, match=msg) as e:
        read_kitti(p)
    assert "p.txt:2" in str(e.value)


def test_write_is_atomic_and_keeps_old_file(tmp_path, monkeypatch):
    p = tmp_path / "t.txt"
    write_kitti(p, _random_traj(3))
    before = p.read_bytes()
    import mrslam.io.trajectory as tr

    def boom(_traj):
        raise RuntimeError("crash while formatting")

    monkeypatch.setattr(tr, "format_kitti", boom)
    with pytest.raises(RuntimeError):
        tr.write_kitti(p, _random_traj(5))
    assert p.read_bytes() == before
    assert [f.name for f in tmp_path.iterdir()] == ["t.txt"]
