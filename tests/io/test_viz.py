"""The live view's recording (mrslam.viz, rerun): what a run logs, read back with rerun's own reader."""

import os

import cv2
import numpy as np
import pytest

from mrslam import viz


def _need_rerun():
    if not viz.available():
        if os.environ.get("CI"):
            pytest.fail("CI installs the viz extra (rerun)")
        pytest.skip("rerun (the viz extra) is not installed")


def _pose(x, z):
    T = np.eye(4)
    T[0, 3], T[2, 3] = x, z
    return T


def test_a_recording_holds_robots_closures_and_the_alignment_moves_them(tmp_path):
    _need_rerun()
    out = tmp_path / "run.rrd"
    v = viz.FleetView("test-fleet", 2, [out])
    K = np.array([[700.0, 0, 600], [0, 700, 180], [0, 0, 1]])
    img = (np.arange(376 * 1241) % 251).astype(np.uint8).reshape(376, 1241)
    for k in range(4):
        for r in (0, 1):
            v.time(k * 0.1 + r * 0.01, k * 0.1)
            pts = np.array([[0, 0, 5.0], [1, 0, 6], [np.nan, np.nan, np.nan]])
            v.keyframe(r, k, _pose(k, 2 * k), pts, img, K)
    v.add_query(1, {"kf": 3, "bytes": {"partial_query": 900, "verification_query": 30000},
                    "verifications": [{"cand_robot": 0, "cand_kf": 2, "accepted": True},
                                      {"cand_robot": 1, "cand_kf": 0, "accepted": True},  # intra-robot: no line
                                      {"cand_robot": 0, "cand_kf": 1, "accepted": False}]})
    assert not out.exists() and (tmp_path / "run.rrd.part").exists()  # the final name only when complete
    # robot 1 lifted (its own frame, drawn 15 m above robot 0's) until aligned
    before = v._world(1, 3)
    assert np.allclose(before, [3, -viz.LIFT_M, 6])
    T = _pose(10, 0)
    v.alignment({0: np.eye(4), 1: T}, accepted=[(0, 2, 1, 3)], rejected=[])
    assert v.close() == [out] and out.is_file() and not (tmp_path / "run.rrd.part").exists()
    rows = viz.summary(out)
    assert rows["/world/robot_0/trajectory"] == rows["/world/robot_1/trajectory"] == 4
    assert rows["/world/robot_1/camera/image"] == 5  # 4 keyframe images and the static pinhole
    # the thumbnail: a whole factor of the 1241 px image (a quarter), its pinhole scaled alike
    assert viz.last_row(out, "/world/robot_1/camera/image", "Pinhole:resolution") == [[310.0, 94.0]]
    blob = viz.last_row(out, "/world/robot_1/camera/image", "EncodedImage:blob")[0]
    thumb = cv2.imdecode(np.frombuffer(bytes(blob), np.uint8), cv2.IMREAD_GRAYSCALE)
    assert thumb.shape == (94, 310)
    assert abs(float(thumb.mean()) - float(img.mean())) < 3  # the image's content, not a blank
    assert rows["/stats/bytes/total"] == 1 and rows["/stats/bytes/verification_query"] == 1
    assert sum(1 for p in rows if p.startswith("/world/robot_0/landmarks/kf_")) == 4
    pts = viz.last_row(out, "/world/robot_0/landmarks/kf_1", "Points3D:positions")
    assert np.allclose(pts, [[1, 0, 7], [2, 0, 8]])  # camera frame -> odometry frame, the NaN point dropped
    assert rows["/world/closures/verified"] == 2  # the add-query's closure, then again at the alignment
    verified = viz.last_row(out, "/world/closures/verified", "LineStrips3D:strips")
    accepted = viz.last_row(out, "/world/closures/accepted", "LineStrips3D:strips")
    assert len(verified) == len(accepted) == 1  # the intra-robot and the rejected verification drew no line
    for strips in (verified, accepted):  # robot 1's end moved with its alignment
        assert np.allclose(strips[0], [[2, 0, 4], [13, 0, 6]])
    assert viz.last_row(out, "/stats/alignment/aligned_robots", "Scalars:scalars") == [2.0]


def test_optimised_poses_move_a_robot_to_the_back_end(tmp_path):
    _need_rerun()
    v = viz.FleetView("t", 1, [tmp_path / "a.rrd"])
    for k in range(5):
        v.keyframe(0, k, _pose(k, 0))
    R = np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]])  # the back end: rotated 90 deg about y, shifted
    opt = {k: np.block([[R, (R @ [k, 0, 0] + [1, 2, 3])[:, None]], [np.zeros((1, 3)), np.ones((1, 1))]])
           for k in range(5)}
    T = v.optimised(0, opt)
    assert np.allclose(T[:3, :3], R, atol=1e-9) and np.allclose(T[:3, 3], [1, 2, 3], atol=1e-9)
    v.alignment({0: T})
    assert all(np.allclose(v._world(0, k), opt[k][:3, 3]) for k in range(5))
    v.close()


def test_view_command_summarises_and_explains_a_missing_recording(tmp_path):
    _need_rerun()
    from tests.conftest import run_cli

    v = viz.FleetView("t", 1, [tmp_path / "run.rrd"])
    v.keyframe(0, 0, np.eye(4))
    v.close()
    r = run_cli("view", str(tmp_path), "--summary")
    assert r.returncode == 0 and "/world/robot_0/trajectory  1" in r.stdout, r.stdout + r.stderr
    bad = run_cli("view", str(tmp_path / "nothing"), "--summary")
    assert bad.returncode == 2 and "no such run directory" in bad.stderr
    (tmp_path / "empty").mkdir()
    bad = run_cli("view", str(tmp_path / "empty"))
    assert bad.returncode == 2 and "no recording (run.rrd) here" in bad.stderr
    (tmp_path / "junk.rrd").write_bytes(b"not a recording")
    bad = run_cli("view", str(tmp_path / "junk.rrd"), "--summary")
    assert bad.returncode == 2 and "junk.rrd" in bad.stderr and "\n" not in bad.stderr.strip()


def test_asking_for_the_view_without_the_extra_is_a_clear_error(monkeypatch, tmp_path):
    monkeypatch.setattr(viz, "available", lambda: False)
    assert viz.open_view("t", 2, tmp_path, None, None) is None  # no extra, nothing asked: just no run.rrd
    with pytest.raises(viz.ViewError, match=r"pip install -e '\.\[viz\]'"):
        import builtins

        real = builtins.__import__

        def no_rerun(name, *a, **k):
            if name == "rerun":
                raise ImportError(name)
            return real(name, *a, **k)

        monkeypatch.setattr(builtins, "__import__", no_rerun)
        viz.open_view("t", 2, tmp_path, str(tmp_path / "x.rrd"), None)


def test_a_viewer_that_cannot_start_is_a_clear_error(monkeypatch, tmp_path):
    """--view spawns rerun's viewer: without a display it exits, and the error says what to do instead."""
    _need_rerun()
    import subprocess

    from mrslam.net.transport import free_port

    for k in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET"):
        monkeypatch.delenv(k, raising=False)
    for k, d in (("HOME", ""), ("XDG_CONFIG_HOME", "cfg"), ("XDG_DATA_HOME", "data")):
        monkeypatch.setenv(k, str(tmp_path / d))
    subprocess.run([viz.rerun_executable(), "analytics", "disable"], capture_output=True, check=True)
    with pytest.raises(viz.ViewError, match="did not come up.*--view URL"):
        viz.spawn_viewer(port=free_port(), wait_s=20.0)


def test_record_writes_the_same_stream_to_a_second_file(tmp_path):
    """--record FILE: the run's run.rrd and FILE hold the same stream."""
    _need_rerun()
    v = viz.open_view("t", 1, tmp_path / "run", str(tmp_path / "copy.rrd"), None)
    for k in range(3):
        v.keyframe(0, k, _pose(k, 0))
    v.add_query(0, {"kf": 2, "bytes": {"partial_query": 10}, "verifications": []})
    assert sorted(p.name for p in v.close()) == ["copy.rrd", "run.rrd"]
    assert viz.summary(tmp_path / "run" / "run.rrd") == viz.summary(tmp_path / "copy.rrd")
    assert viz.summary(tmp_path / "copy.rrd")["/world/robot_0/trajectory"] == 3
