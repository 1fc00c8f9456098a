"""Start-up: what the entry points load (issue 38). Each check is a fresh interpreter listing ``sys.modules``
after the import, so a heavy library pulled in at module level anywhere along the chain fails it."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("gtsam", "open3d", "matplotlib", "scipy", "cv2", "zenoh", "cryptography", "rerun", "yaml")


def _loaded(stmt: str) -> set[str]:
    """The top-level packages a fresh interpreter has loaded after ``stmt``."""
    code = f"import json, sys\n{stmt}\nprint(json.dumps(sorted({{m.split('.')[0] for m in sys.modules}})))"
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=ROOT, check=True)
    return set(json.loads(out.stdout.strip().splitlines()[-1]))


@pytest.mark.parametrize("stmt", ["import mrslam.cli", "import mrslam.config",
                                  "import mrslam.io.atomic; import mrslam.io", "from mrslam.cli import build_parser; "
                                  "build_parser().parse_args(['robot', '--id', '0', '--robots', '1', '--vocabulary', "
                                  "'v', '--fleet', 'f', '--secret', 's', '--listen', 'h:1', '--out', 'o'])"])
def test_the_cli_and_the_configuration_load_no_heavy_library(stmt):
    # (`mrslam <cmd> --help`, the parser and the configuration: the command's own work imports what it needs)
    assert _loaded(stmt) & set(HEAVY) == set()


def test_the_vo_driver_loads_neither_the_back_end_nor_plotting():
    loaded = _loaded("import mrslam.vo.run; from mrslam.io import KittiSequence")
    assert loaded & {"gtsam", "open3d", "matplotlib", "zenoh", "cryptography", "rerun"} == set()
    assert "cv2" in loaded  # (the check sees imports: the VO's own library is there)


def test_a_standalone_robot_does_not_load_the_runner_the_back_end_nor_plotting():
    # (gtsam loads at its first alignment: the VO starts without waiting for it)
    code = ("import sys, mrslam.fleet.standalone\n"
            "bad = [m for m in ('mrslam.fleet.launcher', 'mrslam.fleet.prepare', 'gtsam', 'open3d', 'matplotlib',"
            " 'rerun') if m in sys.modules]\nassert not bad, bad")
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-500:]


def test_the_lazy_package_names_still_resolve():
    import mrslam.fleet
    import mrslam.io

    assert mrslam.io.KittiSequence.__name__ == "KittiSequence" and callable(mrslam.io.read_kitti)
    assert mrslam.fleet.RunOptions.__name__ == "RunOptions"
    with pytest.raises(AttributeError):
        _ = mrslam.io.NoSuchName
