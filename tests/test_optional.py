"""A missing optional extra or system library: one line naming what to install, exit code 2, no traceback.

Each test hides a module the way it goes missing on a user's machine (not installed: ``sys.modules[name] =
None`` makes its import raise ModuleNotFoundError; a system library missing: a finder that raises the
loader's ImportError, as open3d's import does without libusb-1.0-0) and runs the real CLI entry.
"""

from __future__ import annotations

import importlib.abc
import sys

import pytest

from mrslam.cli import main
from mrslam.optional import MissingDependencyError, explain, require

LIBUSB = "libusb-1.0.so.0: cannot open shared object file: No such file or directory"


def _hide(monkeypatch, top: str) -> None:
    """Make ``import top`` (and its submodules) fail as when the package is not installed."""
    for name in [m for m in sys.modules if m == top or m.startswith(top + ".")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, top, None)


class _BrokenLoader(importlib.abc.MetaPathFinder):
    """Imports of ``top`` fail like an extension module whose shared library is missing."""

    def __init__(self, top: str, message: str):
        self.top, self.message = top, message

    def find_spec(self, fullname, path=None, target=None):
        if fullname == self.top or fullname.startswith(self.top + "."):
            raise ImportError(self.message, name=f"{self.top}.pybind")
        return None


def _break(monkeypatch, top: str, message: str) -> None:
    for name in [m for m in sys.modules if m == top or m.startswith(top + ".")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setattr(sys, "meta_path", [_BrokenLoader(top, message), *sys.meta_path])


def _one_line(capsys) -> str:
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


def test_export_without_the_ros_extra(tmp_path, monkeypatch, capsys):
    _hide(monkeypatch, "rosbags")
    assert main(["export", str(tmp_path), "--rosbag2", str(tmp_path / "bag")]) == 2
    line = _one_line(capsys)
    assert line.startswith("mrslam: error: mrslam export --rosbag2 needs rosbags")
    assert "pip install -e '.[ros]'" in line
    assert not (tmp_path / "bag").exists()


def test_demo_without_libusb_fails_before_any_work(tmp_path, monkeypatch, capsys):
    _break(monkeypatch, "open3d", LIBUSB)
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out)]) == 2
    line = _one_line(capsys)
    assert "libusb-1.0.so.0" in line and "apt-get install libusb-1.0-0" in line, line
    assert "mrslam demo" in line
    assert not out.exists()  # nothing rendered


def test_run_without_libusb(tmp_path, monkeypatch, capsys):
    _break(monkeypatch, "open3d", LIBUSB)
    rc = main(["run", "--kitti", str(tmp_path), "--sequence", "00", "--out", str(tmp_path / "run")])
    assert rc == 2
    assert "apt-get install libusb-1.0-0" in _one_line(capsys)
    assert not (tmp_path / "run").exists()


def test_view_without_the_viz_extra(tmp_path, monkeypatch, capsys):
    (tmp_path / "run.rrd").write_bytes(b"")
    _hide(monkeypatch, "rerun")
    assert main(["view", str(tmp_path), "--summary"]) == 2
    assert "pip install -e '.[viz]'" in _one_line(capsys)


def test_an_import_error_anywhere_in_a_command_is_named(monkeypatch, capsys):
    """The CLI's last resort: an optional part imported deep inside a command (not through require)."""
    import mrslam.cli.export as export_cli

    def deep(args):
        import rosbags.typesys  # noqa: F401

    _hide(monkeypatch, "rosbags")
    monkeypatch.setattr(export_cli, "export", deep)
    assert main(["export", "RUN", "--rosbag2", "OUT"]) == 2
    line = _one_line(capsys)
    assert "mrslam export needs rosbags" in line and "'.[ros]'" in line


def test_an_import_error_that_is_a_bug_keeps_its_traceback(monkeypatch):
    import mrslam.cli.export as export_cli

    def buggy(args):
        from mrslam.errors import NoSuchName  # noqa: F401

    monkeypatch.setattr(export_cli, "export", buggy)
    with pytest.raises(ImportError, match="NoSuchName"):
        main(["export", "RUN", "--rosbag2", "OUT"])


def test_require_names_package_and_library(monkeypatch):
    _hide(monkeypatch, "rosbags")
    with pytest.raises(MissingDependencyError, match=r"^the export needs rosbags, the optional extra ros"):
        require("rosbags.rosbag2", "the export")
    _break(monkeypatch, "open3d", LIBUSB)
    with pytest.raises(MissingDependencyError, match=r"libusb-1\.0\.so\.0 \(open3d loads it\).*libusb-1\.0-0"):
        require("open3d", "writing map.ply")
    # not an optional part: explain leaves it alone (the CLI re-raises it)
    assert explain(ModuleNotFoundError("No module named 'numpy_typo'", name="numpy_typo")) is None
    # a known system library, whoever loads it
    assert explain(ImportError("libGL.so.1: cannot open shared object file")).args[0].endswith(
        "sudo apt-get install libgl1 (Debian/Ubuntu; `make install` installs every system package)")


def test_require_returns_the_module():
    import json

    assert require("json", "a test") is json


def test_a_bag_without_the_ros_extra(tmp_path, monkeypatch, capsys):
    _hide(monkeypatch, "rosbags")
    (tmp_path / "bag").mkdir()
    assert main(["vo", "--bag", str(tmp_path / "bag"), "--left-topic", "/cam0/image_raw", "--out",
                 str(tmp_path / "vo")]) == 2
    line = _one_line(capsys)
    assert line.startswith("mrslam: error: reading a ROS 2 bag (--bag) needs rosbags, the optional extra ros")
