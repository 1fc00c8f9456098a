"""Shared fixtures: the real data folder and small KITTI-layout folders made on the fly.

Real data lives in ../shared/data (override with MRSLAM_DATA). Tests that need
it skip with a reason when it is absent, except under CI=true, where they fail.
"""

from __future__ import annotations

import fcntl
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
# the renderers' texture banks (mrslam.sim.textures.cached_texture_bank): one cache for the test run and the
# processes it starts, outside the user's own (content-addressed, so sharing it between runs is safe)
os.environ.setdefault("MRSLAM_CACHE_DIR", str(Path(tempfile.gettempdir()) / f"mrslam-test-cache-{os.getuid()}"))


def data_root() -> Path:
    return Path(os.environ.get("MRSLAM_DATA", ROOT.parent / "shared" / "data"))


def need_data(*parts: str) -> Path:
    p = data_root().joinpath(*parts)
    if not p.exists():
        if os.environ.get("CI"):
            pytest.fail(f"real data {p} is missing under CI (set MRSLAM_DATA)")
        pytest.skip(f"real data {p} not present (set MRSLAM_DATA or provide ../shared/data)")
    return p


@pytest.fixture
def kitti_root() -> Path:
    return need_data("kitti")


@pytest.fixture
def euroc_dir() -> Path:
    return need_data("euroc", "V1_01_micro")


KITTI_CALIB = (
    "P0: 7.188560e+02 0 6.071928e+02 0 0 7.188560e+02 1.852157e+02 0 0 0 1 0\n"
    "P1: 7.188560e+02 0 6.071928e+02 -3.861448e+02 0 7.188560e+02 1.852157e+02 0 0 0 1 0\n"
)


def make_kitti(root: Path, n: int = 4, seq: str = "00", size=(64, 48), poses: bool = True) -> Path:
    """Write a tiny valid KITTI layout with n random stereo frames."""
    d = root / "sequences" / seq
    rng = np.random.default_rng(0)
    for cam in ("image_0", "image_1"):
        (d / cam).mkdir(parents=True, exist_ok=True)
        for i in range(n):
            cv2.imwrite(str(d / cam / f"{i:06d}.png"), rng.integers(0, 255, (size[1], size[0]), dtype=np.uint8))
    (d / "calib.txt").write_text(KITTI_CALIB)
    (d / "times.txt").write_text("".join(f"{0.1 * i:.6e}\n" for i in range(n)))
    if poses:
        (root / "poses").mkdir(exist_ok=True)
        (root / "poses" / f"{seq}.txt").write_text(
            "".join(f"1 0 0 0 0 1 0 0 0 0 1 {0.8 * i}\n" for i in range(n)))
    return root


def run_cli(*args: str, cwd: Path | None = None, timeout: float = 300) -> subprocess.CompletedProcess:
    """Run the real `mrslam` entry point in a subprocess (``timeout``: a guard against a hang, seconds)."""
    return subprocess.run([sys.executable, "-m", "mrslam", *args], capture_output=True, text=True,
                          cwd=cwd or ROOT, timeout=timeout)


def shared_dir(tmp_path_factory, name: str, build) -> Path:
    """A directory ``build(path)`` fills once per test run, shared by pytest-xdist's workers (a file lock: the
    first one builds, the others wait for it); read-only to the tests that use it."""
    base = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        base = base.parent  # (each worker's base temp is a folder of the run's)
    d = base / name
    with open(base / f"{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not (d / ".built").is_file():
            shutil.rmtree(d, ignore_errors=True)
            d.mkdir()
            build(d)
            (d / ".built").touch()
    return d


# --- the synthetic city: `mrslam demo`'s route and seed, the frames the suite's tests use, rendered once per run ---
CITY_ROUTE = {"blocks": 2, "legs": 8, "seed": 4}
#: test_protocol_small's frames 0-119; the end-to-end tests' world (tests/e2e/conftest.py) 0-62 and 300-359
CITY_FRAMES = (range(0, 120), range(300, 360))


@pytest.fixture(scope="session")
def city(tmp_path_factory) -> Path:
    """A KITTI root holding CITY_FRAMES of the city (read-only: a test takes the frames it needs with
    :func:`city_view`); rendered once per test run, shared by pytest-xdist's workers."""
    def build(d: Path) -> None:
        from mrslam.sim.route import grid_route
        from mrslam.sim.simulate import simulate

        frames = np.concatenate([np.arange(r.start, r.stop) for r in CITY_FRAMES])
        simulate(grid_route(**CITY_ROUTE), d, "00", frames, seed=0, workers=2)

    return shared_dir(tmp_path_factory, "city", build)


def city_view(city: Path, dest: Path, frames) -> Path:
    """A KITTI root at ``dest`` holding exactly ``frames`` of ``city``: what `simulate` writes for those frames
    (its sequence files copied, its images hard-linked: the same bytes, no second rendering)."""
    src, seq = city / "sequences" / "00", dest / "sequences" / "00"
    for cam in ("image_0", "image_1"):
        (seq / cam).mkdir(parents=True)
        for f in frames:
            name = f"{int(f):06d}.png"
            if not (src / cam / name).is_file():
                raise ValueError(f"frame {f} is not among the city's CITY_FRAMES")
            try:
                os.link(src / cam / name, seq / cam / name)
            except OSError:  # (another file system)
                shutil.copy2(src / cam / name, seq / cam / name)
    for name in ("calib.txt", "times.txt", "sim.json"):
        shutil.copy2(src / name, seq / name)
    (dest / "poses").mkdir(parents=True, exist_ok=True)
    shutil.copy2(city / "poses" / "00.txt", dest / "poses" / "00.txt")
    return dest


# --- every config key is read somewhere in the suite (mrslam.config.track_reads) ---
# Every process of the run records the keys the project's code reads: pytest and its xdist workers (they inherit
# MRSLAM_CONFIG_READS) and the processes the tests start (mrslam.config turns tracking on at import). When the
# whole suite ran and passed, the controller merges them and fails the run on a key nothing read
# (MRSLAM_CHECK_CONFIG_READS=1: check whatever ran, e.g. to see which keys a subset reads).

def _whole_suite(config) -> bool:
    o = config.option
    args = {Path(a.split("::")[0]).resolve() for a in config.args}
    return (args <= {ROOT, ROOT / "tests"} and not any("::" in a for a in config.args)
            and not o.keyword and not o.markexpr and not getattr(o, "deselect", None)
            and not getattr(o, "lf", False) and not o.collectonly)


def pytest_configure(config):
    if getattr(config.option, "maxschedchunk", 0) is None:  # (pytest-xdist's; see LONGEST_FIRST below)
        config.option.maxschedchunk = 1
    if not hasattr(config, "workerinput"):
        os.environ["MRSLAM_CONFIG_READS"] = tempfile.mkdtemp(prefix="mrslam-config-reads-")
    from mrslam.config import track_reads

    track_reads(os.environ["MRSLAM_CONFIG_READS"])


def pytest_sessionfinish(session, exitstatus):
    config = session.config
    d = Path(os.environ.get("MRSLAM_CONFIG_READS", ""))
    if hasattr(config, "workerinput") or not d.name or not d.is_dir():
        return
    from mrslam.config import config_keys

    read = {line.strip() for f in d.glob("*.reads") for line in f.read_text().splitlines()}
    shutil.rmtree(d, ignore_errors=True)
    if exitstatus != 0 or not (_whole_suite(config) or os.environ.get("MRSLAM_CHECK_CONFIG_READS") == "1"):
        return
    unread = [k for k in config_keys() if k not in read]
    if unread:
        session.exitstatus = pytest.ExitCode.TESTS_FAILED
    config.stash[_UNREAD] = unread


_UNREAD = pytest.StashKey[list]()


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    unread = config.stash.get(_UNREAD, None)
    if unread:
        terminalreporter.write_line(f"FAILED: config keys nothing in the suite read: {', '.join(unread)}", red=True)
    elif unread is not None:
        terminalreporter.write_line("config keys: every one read by the suite")


# The longest tests first, handed out one at a time (each a minute or more on 2 cores; `--durations` of the whole
# suite). pytest-xdist's load scheduling sends each worker a first batch of consecutive tests, a quarter of its
# share (53 of 426 each), and more only when a batch runs low: with these first in the order, ALL of them went to
# the first worker in its first batch (about 460 s of CI's 561 s run, one after the other), the balance left to
# the luck of the next batches. With --maxschedchunk 1 (set below unless given) every worker starts with two
# tests and then takes the next one whenever it finishes one: the longest first onto whichever worker is free,
# the short ones filling in around them. The longest starts with a short test as its worker's second (a worker
# holds two: the one behind it waits until it ends), so the second longest goes to the other worker at once.
LONGEST_FIRST = ("test_demo_maps_a_generated_city_with_four_robots", "test_protocol_small",
                 "test_three_robot_processes_find_verify_and_align",
                 "test_members_join_die_and_leave_across_namespaces",
                 "test_two_mono_robots_close_loops_between_real_images",
                 "test_both_kinds_of_fleet_write_one_run_directory_and_a_lost_robot_stays_aligned",
                 "test_mrslam_run_live_is_standalone_robots_on_one_machine",
                 "test_a_kitti_folder_and_a_bag_as_two_robots", "test_ctrl_c_stops_the_fleet_and_keeps_what_was_done",
                 "test_eval_against_a_reference_when_a_robot_died",
                 "test_a_restarted_robot_reloads_its_map_and_rejoins",
                 "test_three_standalone_robots_map_and_align_without_a_runner")


def _name(item) -> str:
    return getattr(item, "originalname", item.name)


def pytest_collection_modifyitems(session, config, items):
    first = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda it: first.get(_name(it), len(first)))  # (stable sort)
    short = next((k for k, it in enumerate(items) if _name(it) not in first), None)
    if short is not None and short > 1 and _name(items[0]) == LONGEST_FIRST[0]:
        items.insert(1, items.pop(short))  # the first short test: the longest one's worker's second
