"""A recording per robot (mrslam.io.recordings): the --robot-data grammar, fleet files, and the recordings laid
end to end in one run numbering, on the real KITTI 00 / 01 and EuRoC V1_01 folders."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mrslam.errors import DatasetError
from mrslam.io import EurocSequence, KittiSequence
from mrslam.io.fleetspec import FleetSpec
from mrslam.io.recordings import Block, MultiSequence, Recording, open_fleet_sequence, parse_robot_data
from tests.conftest import need_data


def test_robot_data_grammar():
    recs = parse_robot_data("kitti:/d/kitti:00,kitti:/d/kitti:05:100:400,euroc:/d/MH_01:10:50,bag:/b/r3",
                            {"left_topic": "/cam0/image_raw", "calib": "/c.txt"})
    assert [r.kind for r in recs] == ["kitti", "kitti", "euroc", "bag"]
    assert (recs[0].path, recs[0].sequence, recs[0].frames) == ("/d/kitti", "00", None)
    assert (recs[1].sequence, recs[1].frames) == ("05", [100, 400])
    assert (recs[2].path, recs[2].frames) == ("/d/MH_01", [10, 50])
    assert recs[3].bag == {"left_topic": "/cam0/image_raw", "calib": "/c.txt"} and recs[3].frames is None
    assert Recording.from_dict(recs[1].to_dict()) == recs[1]


@pytest.mark.parametrize("text, msg", [
    ("kitti:/d", r"expected kitti:ROOT:SEQ or kitti:ROOT:SEQ:A:B"),
    ("kitti:/d:00:5:2", r"need 0 <= A < B"),
    ("euroc:/d:x:y", r"frame range 'x:y': expected A:B"),
    ("bag:/b", r"a bag needs --left-topic T"),
    ("tum:/x", r"expected kitti:ROOT:SEQ\[:A:B\], euroc:DIR\[:A:B\] or bag:PATH\[:A:B\]"),
    (",", r"no recording given"),
])
def test_robot_data_errors(text, msg):
    with pytest.raises(DatasetError, match=msg):
        parse_robot_data(text)


def test_fleet_file(tmp_path):
    f = tmp_path / "fleet.toml"
    f.write_text('[[robot]]\nkitti = "data/kitti"\nsequence = "00"\nframes = "0:6"\n\n'
                 '[[robot]]\neuroc = "/abs/V1_01"\n\n'
                 '[[robot]]\nbag = "bags/r2"\nleft_topic = "/l"\nright_topic = "/r"\ncalib = "c0.yaml,c1.yaml"\n')
    recs = parse_robot_data(str(f), {"tolerance_s": 0.01})
    assert recs[0] == Recording("kitti", str(tmp_path / "data/kitti"), "00", [0, 6])
    assert recs[1] == Recording("euroc", "/abs/V1_01")
    assert recs[2].path == str(tmp_path / "bags/r2")
    assert recs[2].bag == {"tolerance_s": 0.01, "left_topic": "/l", "right_topic": "/r",
                           "calib": f"{tmp_path / 'c0.yaml'},{tmp_path / 'c1.yaml'}"}
    f.write_text('[[robot]]\neuroc = "x"\nrate = 3\n')
    with pytest.raises(DatasetError, match=r"fleet.toml: robot 0: unknown key 'rate'"):
        parse_robot_data(str(f))
    f.write_text('[[robot]]\nkitti = "x"\n')
    with pytest.raises(DatasetError, match=r"robot 0: kitti needs sequence"):
        parse_robot_data(str(f))
    f.write_text("robots = 2\n")
    with pytest.raises(DatasetError, match=r"no \[\[robot\]\] table"):
        parse_robot_data(str(f))


def test_recordings_end_to_end_in_one_numbering():
    kitti = need_data("kitti")
    recs = [Recording("kitti", str(kitti), "00"), Recording("kitti", str(kitti), "01", [5, 25]),
            Recording("euroc", str(need_data("euroc", "V1_01_micro")), "", [0, 12])]
    ms = MultiSequence.open(recs)
    assert ms.parts() == [(0, 11), (11, 31), (31, 43)]
    np.testing.assert_array_equal(ms.frame_ids, np.arange(43))
    k0, k1, e = KittiSequence.open(kitti, "00"), KittiSequence.open(kitti, "01"), EurocSequence.open(recs[2].path)
    # each robot's own clock: its recording's timestamps
    np.testing.assert_array_equal(ms.times_all[:11], k0.times_all[:11])
    np.testing.assert_array_equal(ms.times_all[11:31], k1.times_all[5:25])
    np.testing.assert_array_equal(ms.times_all[31:], e.times[:12])
    for g, (s, f) in ((3, (k0, 3)), (11, (k1, 5)), (30, (k1, 24)), (35, (e, 4))):
        a, b = ms.read(g), s.read(f)
        assert a.index == g and a.t == b.t
        np.testing.assert_array_equal(a.left, b.left)
        np.testing.assert_array_equal(a.right, b.right)
    assert ms.recording_of(31) == 2
    np.testing.assert_array_equal(ms.calib.K, k0.calib.K)
    # three world frames: no ground truth for the run, and it says why
    assert ms.gt is None and "3 world frames" in ms.gt_note
    assert ms.gt_recordings == [0, 1, 2]  # ... but each robot's own, in its own frame
    np.testing.assert_array_equal(ms.gt_own.poses[11:31], k1.gt.poses[5:25])
    np.testing.assert_array_equal(ms.gt_own.poses[31:], e.groundtruth(np.arange(12)).poses)
    with pytest.raises(DatasetError, match="frame 43 is in none of the run's recordings"):
        ms.read(43)


def test_one_sequence_in_pieces_shares_its_ground_truth():
    kitti = need_data("kitti")
    ms = MultiSequence.open([Recording("kitti", str(kitti), "00", [6, 11]),
                             Recording("kitti", str(kitti), "00", [0, 6])])
    k = KittiSequence.open(kitti, "00")
    assert ms.parts() == [(0, 5), (5, 11)] and ms.gt_note == ""
    np.testing.assert_array_equal(ms.gt.poses[:5], k.gt.poses[6:11])
    np.testing.assert_array_equal(ms.gt.poses[5:], k.gt.poses[:6])
    np.testing.assert_array_equal(ms.groundtruth([0, 5]).poses, k.gt.poses[[6, 0]])


def test_a_robot_process_opens_its_own_recording_only(tmp_path):
    kitti = need_data("kitti")
    recs = [Recording("kitti", str(kitti), "00"), Recording("kitti", str(tmp_path / "absent"), "07")]
    blocks = [Block(0, 0, 11), Block(11, 0, 160)]
    spec = FleetSpec(recordings=[r.to_dict() for r in recs], blocks=[vars(b) for b in blocks])
    mine = open_fleet_sequence(spec, robot=0, drop=[(3, 5)])  # robot 1's folder does not exist: not opened
    assert mine.seqs[1] is None
    np.testing.assert_array_equal(mine.frame_ids, [0, 1, 2, 5, 6, 7, 8, 9, 10])
    with pytest.raises(DatasetError, match="dropped"):
        mine.read(3)
    with pytest.raises(DatasetError, match=r"recording 1's .* not opened here"):
        mine.read(20)
    with pytest.raises(DatasetError, match="KITTI sequence folder not found"):
        open_fleet_sequence(spec, robot=1)


def test_a_named_world_frame_and_the_run_directory_account(tmp_path):
    kitti = need_data("kitti")
    f = tmp_path / "fleet.toml"
    f.write_text(f'[[robot]]\nkitti = "{kitti}"\nsequence = "00"\nframes = "0:5"\nworld = "drive"\n\n'
                 f'[[robot]]\nkitti = "{kitti}"\nsequence = "01"\nframes = "0:4"\nworld = "drive"\n')
    ms = MultiSequence.open(parse_robot_data(str(f)))
    assert ms.gt is not None and ms.gt_note == ""  # (named one world: trusted as such)
    from mrslam.io.recordings import run_sequence

    again = run_sequence({"recordings": json.loads(json.dumps(ms.describe()))})
    assert again.parts() == ms.parts() == [(0, 5), (5, 9)]
    np.testing.assert_array_equal(again.times_all, ms.times_all)
    assert len(set(ms.cameras())) == 1


def test_cli_run_robot_data_errors_are_one_line(tmp_path):
    from tests.conftest import run_cli

    r = run_cli("run", "--robot-data", "euroc:/x,euroc:/y", "--robots", "3", "--out", str(tmp_path / "a"))
    assert r.returncode == 2 and r.stderr.count("\n") == 1
    assert "--robot-data gives a robot per recording: no --robots" in r.stderr
    r = run_cli("run", "--robot-data", "euroc:/x", "--kitti", "/k", "--sequence", "00", "--out", str(tmp_path / "b"))
    assert r.returncode == 2 and "give one of --kitti, --euroc, --bag, --robot-data" in r.stderr
    r = run_cli("run", "--robot-data", f"euroc:{tmp_path / 'none'}", "--out", str(tmp_path / "c"))
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "not an EuRoC ASL folder" in r.stderr


def test_robot_flags_give_each_live_robot_its_recording(tmp_path):
    from mrslam.fleet.local import LocalFleet, _command
    from mrslam.io.recordings import robot_flags

    recs = [Recording("kitti", "/k", "05", [100, 400]), Recording("euroc", "/e"),
            Recording("bag", "/b", bag={"left_topic": "/l", "right_topic": "", "calib": "/c.txt", "tolerance_s": 0.01})]
    flags = [robot_flags(r) for r in recs]
    assert flags == [["--kitti", "/k", "--sequence", "05", "--frames", "100:400"], ["--euroc", "/e"],
                     ["--bag", "/b", "--left-topic", "/l", "--calib", "/c.txt"]]
    assert robot_flags(recs[1], (3, 9)) == ["--euroc", "/e", "--frames", "3:9"]
    f = LocalFleet("", "", [(100, 400), (0, 95), (0, 10)], "v.npz", str(tmp_path), robot_data=flags)
    cmd = _command(f, 2, [1, 2, 3], tmp_path / "s", [0, 1])
    i = cmd.index("robot")
    assert cmd[i + 1:i + 5] == ["--id", "2", "--robots", "3"] and cmd[i + 5:i + 11] == flags[2]
    assert "--kitti" not in cmd
