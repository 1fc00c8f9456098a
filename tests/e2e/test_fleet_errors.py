"""Bad input to `mrslam run`: clear errors within seconds, and no robot process left behind."""

import socket
import sys
import textwrap
import time

import pytest

from mrslam.config import Config
from mrslam.errors import DatasetError, FleetError
from mrslam.fleet import RunOptions, run_fleet
from tests.conftest import make_kitti, run_cli
from tests.e2e.conftest import fleet_processes


@pytest.fixture
def tiny(tmp_path):
    root = make_kitti(tmp_path / "kitti", n=12, size=(160, 96))
    import cv2

    from mrslam.vo.features import detect_orb
    from place_recognition.vocabulary import VocabularyTree

    img = cv2.imread(str(root / "sequences/00/image_0/000000.png"), 0)
    VocabularyTree.train([detect_orb(img, 500)[1]], k=4, L=2).save(tmp_path / "voc.npz")
    return root, tmp_path / "voc.npz"


def _opts(tiny, out, **kw):
    root, voc = tiny
    kw.setdefault("whole_sequence", True)
    return RunOptions(root=str(root), sequence="00", out=str(out), robots=2, vocabulary=str(voc), quiet=True, **kw)


def test_missing_sequence_is_one_line(tmp_path):
    t = time.monotonic()
    r = run_cli("run", "--kitti", str(tmp_path), "--sequence", "07", "--robots", "2", "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "sequences/07" in r.stderr and r.stderr.count("\n") == 1
    assert time.monotonic() - t < 20


def test_kill_of_a_robot_that_does_not_exist(tiny, tmp_path):
    root, voc = tiny
    r = run_cli("run", "--kitti", str(root), "--sequence", "00", "--robots", "2", "--whole", "--vocabulary", str(voc),
                "--kill", "5@0.5", "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
    assert "--kill 5@0.5" in r.stderr and "no robot 5" in r.stderr and "0..1" in r.stderr
    assert not (tmp_path / "o" / "fleet.json").exists()  # refused before any robot started


def test_port_already_taken(tiny, tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        taken = s.getsockname()[1]
        t = time.monotonic()
        with pytest.raises(FleetError, match=f"127.0.0.1:{taken} is already in use"):
            run_fleet(_opts(tiny, tmp_path / "o", ports=[taken, taken + 1]), Config(), log=lambda *a: None)
        assert time.monotonic() - t < 10


def test_robot_that_never_comes_up(tiny, tmp_path):
    out = tmp_path / "o"
    hang = [sys.executable, "-c", "import time; time.sleep(120)", str(out / "fleet.json")]
    t = time.monotonic()
    with pytest.raises(FleetError, match=r"robot 1 did not come up within 3 s"):
        run_fleet(_opts(tiny, out, robot_cmd={1: hang}, startup_timeout_s=3.0), Config(), log=lambda *a: None)
    assert time.monotonic() - t < 15
    assert not fleet_processes(out / "fleet.json")


def test_robot_pointed_at_a_missing_sequence(tiny, tmp_path):
    out = tmp_path / "o"
    # robot 1 gets the run's real ports but a dataset root that does not exist
    wrapper = textwrap.dedent("""
        import json, sys
        spec = json.load(open(sys.argv[1]))
        spec["root"] = sys.argv[2]
        json.dump(spec, open(sys.argv[3], "w"))
        from mrslam.fleet.process import main
        sys.exit(main(["--spec", sys.argv[3], "--robot", "1"]))
    """)
    cmd = [sys.executable, "-c", wrapper, str(out / "fleet.json"), str(tmp_path / "nowhere"),
           str(tmp_path / "bad.json")]
    t = time.monotonic()
    with pytest.raises(FleetError) as e:
        run_fleet(_opts(tiny, out, robot_cmd={1: cmd}), Config(), log=lambda *a: None)
    msg = str(e.value)
    assert "robot 1 failed to start" in msg and "nowhere/sequences/00" in msg and "\n" not in msg
    assert time.monotonic() - t < 20
    assert not fleet_processes(out / "fleet.json") and not fleet_processes(tmp_path / "bad.json")


def test_bad_inputs_do_not_raise_library_errors_as_tracebacks(tiny, tmp_path):
    with pytest.raises(DatasetError):
        run_fleet(RunOptions(root=str(tmp_path / "none"), sequence="00", out=str(tmp_path / "o")), Config())
    with pytest.raises(FleetError, match="exceeds --parts"):
        run_fleet(_opts(tiny, tmp_path / "o2", whole_sequence=False, parts=1), Config(), log=lambda *a: None)
