import numpy as np

from mrslam.io import read_kitti
from tests.conftest import run_cli


def test_demo_maps_a_generated_city_with_four_robots(tmp_path):
    """The README's first command: render, VO x4, distributed place recognition, verification, alignment."""
    import json

    r = run_cli("demo", "--out", str(tmp_path / "demo"))
    assert r.returncode == 0, r.stderr
    rep = json.loads((tmp_path / "demo" / "report.json").read_text())
    assert rep["accepted"] >= 10 and rep["robots_aligned"] == [0, 1, 2, 3]
    assert rep["ate_aligned_m"] < 0.1 * rep["ate_odometry_only_m"] and rep["ate_aligned_m"] < 3.0
    assert rep["bytes_per_query"]["dii"] < rep["bytes_per_query"]["query_all"]
    merged = read_kitti(tmp_path / "demo" / "merged.kitti.txt")
    assert len(merged) > 500
    assert "bytes per add-query" in r.stdout and "inter-robot closures" in r.stdout
    again = run_cli("demo", "--out", str(tmp_path / "demo"))  # cached: the second run renders nothing
    assert again.returncode == 0 and "0 rendered, 570 cached" in again.stdout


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
