import numpy as np

from mrslam.io import read_kitti
from tests.conftest import run_cli


def test_demo_maps_a_generated_city_with_four_robots(tmp_path):
    """The README's first command: render, 4 robot processes (VO, distributed place recognition,
    verification over zenoh), alignment."""
    import json

    r = run_cli("demo", "--out", str(tmp_path / "demo"), timeout=900)  # about 4 min alone on 2 cores
    assert r.returncode == 0, r.stderr
    run = tmp_path / "demo" / "run"
    rep = json.loads((run / "report.json").read_text())
    assert rep["closures"]["accepted"] >= 10 and rep["accuracy"]["robots_aligned"] == [0, 1, 2, 3]
    acc = rep["accuracy"]
    assert acc["ate_keyframes_aligned_m"] < 0.1 * acc["ate_keyframes_odometry_only_m"]
    assert acc["ate_keyframes_aligned_m"] < 3.0
    # measured at the wire in the same run: query_all sends the full query to all 3 others
    assert rep["bytes_ratios"]["query_all_over_dii"] > 1.5
    merged = read_kitti(run / "merged.kitti.txt")
    assert len(merged) > 500
    assert "bytes per add-query (dii)" in r.stdout and "closures" in r.stdout
    # mrslam eval on the demo's run: our ATE agrees with evo's on the same files
    e = run_cli("eval", str(run), "--json")
    assert e.returncode == 0, e.stderr
    ev = json.loads(e.stdout)
    assert ev["relative_recall"] >= 0.8 and ev["queries"] == rep["queries"]
    from evo.core import metrics
    from evo.tools import file_interface

    ref_t = file_interface.read_kitti_poses_file(str(run / "groundtruth.kitti.txt"))
    est_t = file_interface.read_kitti_poses_file(str(run / "merged.kitti.txt"))
    est_t.align(ref_t, correct_scale=False)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref_t, est_t))
    assert abs(ape.get_statistic(metrics.StatisticsType.rmse) - ev["trajectories"]["merged"]["ate_se3_m"]) < 1e-6
    assert "570 rendered, 0 cached" in r.stdout
    # a second demo renders nothing: its render call finds every frame of this one (the fleet is not rerun)
    from mrslam.sim.route import grid_route
    from mrslam.sim.simulate import simulate

    again = simulate(grid_route(blocks=2, legs=8, seed=4), tmp_path / "demo" / "data", "00", seed=0, workers=2,
                     replace_stale=True)
    assert again["frames_rendered"] == 0 and again["frames_skipped"] == 570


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


def test_fleet_status_of_an_unreachable_fleet_is_one_line(tmp_path):
    from mrslam.net.transport import free_port

    assert run_cli("fleet", "secret", str(tmp_path / "s")).returncode == 0
    port = free_port()  # nobody listens there
    r = run_cli("fleet", "status", "--fleet", "f", "--secret", str(tmp_path / "s"), "--connect",
                f"127.0.0.1:{port}", "--timeout", "1")
    assert r.returncode == 2 and "Traceback" not in r.stderr and r.stderr.count("\n") == 1
    assert f"127.0.0.1:{port}" in r.stderr and "reachable" in r.stderr


def test_export_of_a_directory_that_is_not_a_run_is_one_line(tmp_path):
    r = run_cli("export", str(tmp_path), "--rosbag2", str(tmp_path / "bag"))
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "not a finished run directory" in r.stderr
    assert not (tmp_path / "bag").exists()


def test_camera_rate_flags_of_the_runners_replay_are_one_line(kitti_root, tmp_path):
    """--rate and --drop-policy pace standalone robots (--live); the runner's replay refuses them, not ignores;
    a drop policy without a camera's rate is refused too."""
    for flags in (["--rate", "10"], ["--drop-policy", "latest"]):
        r = run_cli("run", "--kitti", str(kitti_root), "--sequence", "01", *flags, "--out", str(tmp_path / "r"))
        assert r.returncode == 2 and r.stderr.count("\n") == 1 and "Traceback" not in r.stderr, r.stderr
        assert f"{flags[0]} is an option of --live" in r.stderr and not (tmp_path / "r").exists()
    # a drop policy is for robots at a camera's rate: not with --live alone (as fast as they can), nor --fast
    r = run_cli("run", "--kitti", str(kitti_root), "--sequence", "01", "--live", "--drop-policy", "latest",
                "--out", str(tmp_path / "r"))
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "needs --rate" in r.stderr, r.stderr
    r = run_cli("robot", "--id", "0", "--robots", "1", "--kitti", str(kitti_root), "--sequence", "01", "--vocabulary",
                "v.npz", "--fleet", "f", "--secret", "s", "--listen", "127.0.0.1:1", "--fast", "--drop-policy",
                "latest", "--out", str(tmp_path / "r"))
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "not --fast" in r.stderr, r.stderr
    r = run_cli("run", "--kitti", str(kitti_root), "--sequence", "01", "--live", "--rate", "0", "--drop-policy",
                "latest", "--out", str(tmp_path / "r"))
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "needs --rate HZ > 0" in r.stderr, r.stderr
    assert not (tmp_path / "r").exists()


def test_verify_command_against_ground_truth_and_a_published_estimate(kitti_root):
    import json

    est = kitti_root / "estimates" / "00_orbslam.txt"
    r = run_cli("verify", "--kitti", str(kitti_root), "--sequence", "00", "--frames", "0", "5", "--json",
                "--reference", str(est))
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["accepted"] and out["scale"] == 1.0
    assert out["reference"]["translation_error_m"] < 0.05 and out["reference"]["rotation_error_deg"] < 0.2
    assert out["groundtruth"]["translation_error_m"] > 0.3  # the ground truth of these frames (see test_vo)
    bad = run_cli("verify", "--kitti", str(kitti_root), "--sequence", "00", "--frames", "0", "5",
                  "--reference", str(kitti_root / "sequences" / "00" / "times.txt"))
    assert bad.returncode == 2 and "times.txt:1" in bad.stderr and "Traceback" not in bad.stderr


def test_simulate_viewpoint_pairs_then_verify_them(euroc_dir, tmp_path):
    """The CLI route to the wide-viewpoint figure: render a 0-deg and a 10-deg pair through the real EuRoC
    cameras, verify the 10-deg one with `mrslam verify --euroc` against its ground truth."""
    import json

    out = tmp_path / "vp"
    r = run_cli("simulate", "--viewpoint-pairs", "0,10", "--cameras", str(euroc_dir), "--out", str(out), "--seed", "4")
    assert r.returncode == 0, r.stderr
    v = run_cli("verify", "--euroc", str(out), "--frames", "2", "3", "--json")
    assert v.returncode == 0, v.stderr
    g = json.loads(v.stdout)["groundtruth"]
    # (the 5 cm figure holds for ~90 % of 10-deg pairs, benchmarks/bench_viewpoint.py; this draw is 7.3 cm)
    assert g["translation_error_m"] < 0.10 and g["rotation_error_deg"] < 1.5
    bad = run_cli("simulate", "--viewpoint-pairs", "10,abc", "--cameras", str(euroc_dir), "--out", str(out))
    assert bad.returncode == 2 and "--viewpoint-pairs" in bad.stderr and "Traceback" not in bad.stderr


def test_run_summary_of_a_monocular_fleet_gives_the_sim3_ate(capsys):
    """A monocular fleet's world is in a robot's unit: the summary adds the ATE after Sim(3), in metres."""
    from pathlib import Path

    from mrslam.cli._common import print_run

    zero = dict.fromkeys(("partial_query", "partial_response", "verification_query", "verification_response"), 0)
    rep = {"robots": 2, "frames": 280, "keyframes": 71, "fleet_fps": 3.5, "wall_s": 79.2, "scheme": "dii",
           "bytes_per_query": {**zero, "total": 19100}, "schemes": {"dii": {}},
           "closures": {"accepted": 22, "verified": 27, "verifications": 50, "robot_pairs": [[0, 1]]},
           "accuracy": {"ate_keyframes_aligned_m": 29.66, "ate_keyframes_odometry_only_m": 29.55,
                        "ate_keyframes_aligned_sim3_m": 0.51, "robots_aligned": [0, 1]},
           "backend": {"world_scale": "robot 0's unit (monocular)"}}
    print_run(rep, Path("RUN"))
    out = capsys.readouterr().out
    import re

    assert re.search(r"after Sim\(3\)\s+0\.51 m", out) and "robot 0's unit (monocular)" in out
    rep["backend"]["world_scale"] = "metric"
    print_run(rep, Path("RUN"))
    assert "after Sim(3)" not in capsys.readouterr().out
