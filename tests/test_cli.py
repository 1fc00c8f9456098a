import numpy as np

from mrslam.io import read_kitti
from tests.conftest import run_cli


def test_demo_runs_on_generated_data(tmp_path):
    r = run_cli("demo", "--out", str(tmp_path / "demo"))
    assert r.returncode == 0, r.stderr
    traj = read_kitti(tmp_path / "demo" / "poses" / "00.txt")
    assert len(traj) > 1000
    assert "revisit" in r.stdout


def test_dataset_split_command(tmp_path):
    from mrslam.io import write_kitti
    from mrslam.sim.route import grid_route

    write_kitti(tmp_path / "00.txt", grid_route(seed=2))
    r = run_cli("dataset", "split", "--poses", str(tmp_path / "00.txt"), "--parts", "5", "--out",
                str(tmp_path / "s.json"))
    assert r.returncode == 0, r.stderr
    from mrslam.splits import load_split_file

    parts = load_split_file(tmp_path / "s.json")
    assert len(parts) == 5 and parts[-1].stop == len(read_kitti(tmp_path / "00.txt"))


def test_bad_config_is_one_line(tmp_path):
    (tmp_path / "c.toml").write_text("[vo]\nbogus = 1\n")
    r = run_cli("demo", "--config", str(tmp_path / "c.toml"), "--out", str(tmp_path / "d"))
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.count("\n") == 1 and "c.toml" in r.stderr
    assert not np.any([p.exists() for p in (tmp_path / "d",)])
