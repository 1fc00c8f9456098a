"""The synthetic world: exact geometry, determinism, revisits, KITTI layout, bad trajectories."""

import hashlib

import numpy as np
import pytest

from mrslam.io import KittiSequence, read_kitti, write_kitti
from mrslam.sim.checks import revisit_inliers, sampson_errors, stereo_depth_ratio
from mrslam.sim.route import grid_route
from mrslam.sim.simulate import KITTI00, parse_frames, simulate
from tests.conftest import run_cli


@pytest.fixture(scope="module")
def kitti00_renderer():
    from tests.conftest import need_data

    poses = read_kitti(need_data("kitti", "poses", "00.txt")).poses
    from mrslam.sim.render import StereoRenderer
    from mrslam.sim.world import build_world

    r = StereoRenderer(build_world(poses, 0), KITTI00, seed=0)
    yield r, poses
    r.release()


def test_depth_maps_are_consistent_with_poses_and_calibration(kitti00_renderer):
    """Back-project frame a's depth, move it with the true poses, compare with frame b's depth map."""
    r, poses = kitti00_renderer
    K = KITTI00.K
    _, za = r.render(poses[40], depth=True)
    _, zb = r.render(poses[45], depth=True)
    H, W = za.shape
    v, u = np.mgrid[10:H - 10:7, 10:W - 10:7]
    z = za[v, u]
    ok = np.isfinite(z) & (z < 60)
    P = np.c_[(u[ok] - K[0, 2]) * z[ok] / K[0, 0], (v[ok] - K[1, 2]) * z[ok] / K[1, 1], z[ok]]
    T = np.linalg.inv(poses[45]) @ poses[40]
    Q = P @ T[:3, :3].T + T[:3, 3]
    ub = K[0, 0] * Q[:, 0] / Q[:, 2] + K[0, 2]
    vb = K[1, 1] * Q[:, 1] / Q[:, 2] + K[1, 2]
    inside = (ub > 1) & (ub < W - 2) & (vb > 1) & (vb < H - 2) & (Q[:, 2] > 1)
    zb_at = zb[np.round(vb[inside]).astype(int), np.round(ub[inside]).astype(int)]
    rel = np.abs(zb_at - Q[inside, 2]) / Q[inside, 2]
    assert inside.sum() > 1000
    assert np.median(rel) < 0.005  # depth edges and occlusions aside, the two views agree


def test_epipolar_geometry_and_stereo_depth(kitti00_renderer):
    r, poses = kitti00_renderer
    la, ra, za = r.render_stereo(poses[60], depth=True, frame=60)
    lb, _, _ = r.render_stereo(poses[65], frame=65)
    e = sampson_errors(la, lb, poses[60], poses[65], KITTI00.K)
    assert len(e) > 200 and np.median(e) < 0.5
    ratio = stereo_depth_ratio(la, ra, za, KITTI00)
    assert len(ratio) > 300 and abs(np.median(ratio) - 1) < 0.01


def test_revisits_look_alike_and_other_places_do_not(kitti00_renderer):
    r, poses = kitti00_renderer
    near = 4440 + int(np.argmin(np.linalg.norm(poses[4440:4470, :3, 3] - poses[5, :3, 3], axis=1)))
    a = r.render(poses[5], noise_key=(5, 0))[0]
    b = r.render(poses[near], noise_key=(near, 0))[0]
    c = r.render(poses[2000], noise_key=(2000, 0))[0]
    assert revisit_inliers(a, b) >= 150
    assert revisit_inliers(a, c) < 30


def _digest(root):
    h = hashlib.sha256()
    for p in sorted((root / "sequences" / "07").rglob("*.png")):
        h.update(p.read_bytes())
    return h.hexdigest()


def test_simulate_layout_determinism_and_resume(tmp_path):
    traj = grid_route(blocks=2, legs=6, seed=3)
    frames = parse_frames("0:4,40:42", len(traj))
    # (seeds 0 and 1: the texture banks other tests use too, generated once per run)
    a = simulate(traj, tmp_path / "a", "07", frames, seed=0, workers=1)
    assert a["frames_rendered"] == 6
    simulate(traj, tmp_path / "b", "07", frames, seed=0, workers=2)
    assert _digest(tmp_path / "a") == _digest(tmp_path / "b")  # same seed: identical PNG bytes
    simulate(traj, tmp_path / "c", "07", frames, seed=1, workers=1)
    assert _digest(tmp_path / "a") != _digest(tmp_path / "c")
    again = simulate(traj, tmp_path / "a", "07", frames, seed=0, workers=1)
    assert again["frames_rendered"] == 0 and again["frames_skipped"] == 6
    seq = KittiSequence.open(tmp_path / "a", "07")
    assert list(seq.frame_ids) == [0, 1, 2, 3, 40, 41]
    assert seq.calib.fx == pytest.approx(718.856) and seq.calib.baseline == pytest.approx(0.5372, abs=1e-4)
    assert seq.read(41).t == pytest.approx(4.1) and len(seq.gt) == len(traj)
    from mrslam.errors import DatasetError

    with pytest.raises(DatasetError, match="different rendering"):
        simulate(traj, tmp_path / "a", "07", frames, seed=9, workers=1)


@pytest.mark.parametrize("line,msg", [
    ("1 0 0 0 0 1 0 0 0 0 1", "expected 12 numbers"),
    ("1 0 0 0 0 1 0 nan 0 0 1 0", "NaN"),
    ("1 0 0 0 0 1 0 0 0 0 2 0", "not rigid"),
])
def test_bad_trajectory_files(tmp_path, line, msg):
    p = tmp_path / "poses.txt"
    p.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n" + line + "\n")
    r = run_cli("simulate", "--trajectory", str(p), "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "poses.txt:2" in r.stderr and msg in r.stderr
    assert not (tmp_path / "o").exists()


def test_simulate_cli_grid_route(tmp_path):
    r = run_cli("simulate", "--route", "grid", "--legs", "4", "--blocks", "2", "--frames", "0:3", "--out",
                str(tmp_path / "g"), "--workers", "1")
    assert r.returncode == 0, r.stderr
    seq = KittiSequence.open(tmp_path / "g", "00")
    f = seq.read(2)
    assert f.left.shape == (376, 1241) and f.left.std() > 20
    write_kitti(tmp_path / "x.txt", seq.gt)
