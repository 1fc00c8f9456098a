"""map.ply is written with numpy (no open3d import while a robot maps): the same vertices and colours as open3d
wrote them, read back by open3d to the same points."""

import sys

import numpy as np
import pytest

from mrslam.io.plots import robot_colours
from mrslam.io.rundir import PLY_VERTEX, _ply


def _points():
    rng = np.random.default_rng(3)
    return {0: rng.normal(0, 20, (300, 3)), 2: rng.normal(5, 3, (40, 3)), 1: np.zeros((0, 3))}


def _body(path):
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    return data[:end].decode("ascii"), data[end:]


def test_map_ply_has_the_points_and_the_robots_colours(tmp_path):
    pts = _points()
    _ply(tmp_path, pts)
    head, body = _body(tmp_path / "map.ply")
    assert head.startswith("ply\nformat binary_little_endian 1.0\n") and "element vertex 340\n" in head
    v = np.frombuffer(body, PLY_VERTEX)
    assert len(v) == 340
    xyz = np.stack([v["x"], v["y"], v["z"]], 1)
    np.testing.assert_array_equal(xyz, np.concatenate([pts[0], pts[2]]))
    rgb = np.stack([v["red"], v["green"], v["blue"]], 1)
    # robot 0 tab10 blue (#1f77b4), robot 2 green (#2ca02c)
    assert (rgb[:300] == (0x1F, 0x77, 0xB4)).all() and (rgb[300:] == (0x2C, 0xA0, 0x2C)).all()
    assert not list(tmp_path.glob(".*tmp*"))  # written atomically: no temporary left


def test_open3d_reads_the_map_back_and_wrote_the_same_vertices(tmp_path):
    o3d = pytest.importorskip("open3d", reason="open3d not installed: its read-back is checked where it is")
    pts = _points()
    _ply(tmp_path, pts)
    pc = o3d.io.read_point_cloud(str(tmp_path / "map.ply"))
    xyz = np.concatenate([pts[0], pts[2]])
    np.testing.assert_array_equal(np.asarray(pc.points), xyz)
    palette = np.array([c[:3] for c in robot_colours(3)])
    want = np.concatenate([np.repeat(palette[0][None], 300, 0), np.repeat(palette[2][None], 40, 0)])
    np.testing.assert_allclose(np.asarray(pc.colors), want, atol=0.5 / 255)
    # the vertex records are byte for byte those open3d writes for the same cloud (the previous writer)
    ref = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    ref.colors = o3d.utility.Vector3dVector(want)
    assert o3d.io.write_point_cloud(str(tmp_path / "ref.ply"), ref, write_ascii=False)
    assert _body(tmp_path / "map.ply")[1] == _body(tmp_path / "ref.ply")[1]


def test_colours_round_as_open3d_does(tmp_path):
    o3d = pytest.importorskip("open3d", reason="open3d not installed: its rounding is checked where it is")
    from mrslam.io.rundir import write_atomic_ply

    xyz = np.arange(24, dtype=np.float64).reshape(8, 3)
    rgb = np.array([[0.1, 0.5, 1.0], [25.5 / 255, 127.5 / 255, 0.0], [-0.2, 1.3, 0.002], [0.998, 0.3, 0.7],
                    [0.25, 0.75, 0.125], [1 / 510, 3 / 510, 5 / 510], [0.4, 0.6, 0.8], [0.0, 0.0, 0.0]])
    write_atomic_ply(tmp_path / "a.ply", xyz, rgb)
    ref = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    ref.colors = o3d.utility.Vector3dVector(rgb)
    assert o3d.io.write_point_cloud(str(tmp_path / "b.ply"), ref, write_ascii=False)
    assert _body(tmp_path / "a.ply")[1] == _body(tmp_path / "b.ply")[1]


def test_robot_colours_are_matplotlibs_tab10_without_importing_it():
    matplotlib = pytest.importorskip("matplotlib", reason="matplotlib not installed")
    assert robot_colours(10) == [matplotlib.colormaps["tab10"](i) for i in range(10)]
    assert len(robot_colours(14)) == 14


def test_writing_map_ply_imports_neither_open3d_nor_matplotlib(tmp_path):
    import subprocess

    code = ("import sys, numpy as np\n"
            "from pathlib import Path\n"
            "from mrslam.io.rundir import _ply\n"
            f"_ply(Path({str(tmp_path)!r}), {{0: np.ones((5, 3)), 3: np.zeros((2, 3))}})\n"
            "print(sorted(m for m in ('open3d', 'matplotlib') if m in sys.modules))\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"
    assert (tmp_path / "map.ply").stat().st_size > 7 * 27
