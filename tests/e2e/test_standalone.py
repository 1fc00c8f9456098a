"""A fleet without a runner: three ``mrslam robot`` processes, each on its own frames, finding each other over
zenoh (TLS with the fleet's certificates, and its secret), add-querying as they map, each aligning the fleet
itself."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import numpy as np

from mrslam.net.transport import free_port
from tests.e2e.conftest import PARTS


def _robot(world, tmp_path, r, ports, secret, n=3, connect=None, extra=()):
    connect = [f"127.0.0.1:{p}" for p in ports[:r]] if connect is None else connect
    cmd = [sys.executable, "-m", "mrslam", "robot", "--id", str(r), "--robots", str(n), "--kitti",
           str(world / "data"), "--sequence", "00", "--frames", f"{PARTS[r][0]}:{PARTS[r][1]}", "--vocabulary",
           str(world / "voc.npz"), "--fleet", "standalone-test", "--secret", str(secret), "--listen",
           f"127.0.0.1:{ports[r]}", "--out", str(tmp_path / f"r{r}"), *extra]
    if connect:
        cmd += ["--connect", ",".join(connect)]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def test_three_standalone_robots_map_and_align_without_a_runner(world, tmp_path):
    secret = tmp_path / "secret"
    assert subprocess.run([sys.executable, "-m", "mrslam", "fleet", "secret", str(secret)]).returncode == 0
    assert secret.stat().st_mode & 0o777 == 0o600
    # every link over TLS with the fleet's certificates, as between hosts
    certs = tmp_path / "certs"
    made = subprocess.run([sys.executable, "-m", "mrslam", "fleet", "certs", str(certs), "--robots", "3"])
    assert made.returncode == 0
    ports = [free_port() for _ in range(3)]
    procs = [_robot(world, tmp_path, r, ports, secret, extra=("--fast", "--linger", "3", "--tls", str(certs)))
             for r in range(3)]
    # mrslam fleet status, through robot 2's endpoint only, with the observer's certificate, while they map
    st, deadline = None, time.monotonic() + 60
    while time.monotonic() < deadline and all(p.poll() is None for p in procs):
        got = subprocess.run([sys.executable, "-m", "mrslam", "fleet", "status", "--fleet", "standalone-test",
                              "--secret", str(secret), "--connect", f"127.0.0.1:{ports[2]}", "--tls", str(certs),
                              "--json"], capture_output=True, text=True)
        if got.returncode == 0:
            st = json.loads(got.stdout)
            if st["members"] == [0, 1, 2] and [d["robot"] for d in st["robots"]] == [0, 1, 2] and \
                    all(d["keyframes"] > 0 for d in st["robots"]):
                break
        time.sleep(0.5)
    assert st is not None and st["members"] == [0, 1, 2] and [d["robot"] for d in st["robots"]] == [0, 1, 2], st
    assert all(d["vo"] in ("mapping", "lingering") and d["keyframes"] > 0 for d in st["robots"]), st
    outs = [p.communicate(timeout=240)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0, 0], outs
    reps = [json.loads((tmp_path / f"r{r}" / "report.json").read_text()) for r in range(3)]
    for rep in reps:
        assert {e["robot"] for e in rep["membership"] if e["event"] == "joined"} == {0, 1, 2}
        assert rep["add_queries"] > 10 and rep["bytes_per_add_query"]["total"] > 0
        # robots 0 and 1 drive the same streets: every robot heard their closures and aligned them
        assert rep["closures"]["accepted"] >= 10 and rep["aligned_robots"] == [0, 1], rep
        assert rep["ate_merged_keyframes"]["se3_m"] < 0.5, rep["ate_merged_keyframes"]
        assert len(rep["alignments"]) >= 2  # online: realigned while mapping, and at the end
        w = rep["output_writes"]  # every alignment before the last rewrote the outputs or skipped it (write_due)
        assert w["count"] >= 1 and w["count"] + w["skipped"] == len(rep["alignments"]) - 1, (w, rep["alignments"])
    # each robot's own alignment of the fleet: the same keyframes aligned, to a few centimetres
    from mrslam.io.rundir import read_run_dir

    dirs = [read_run_dir(tmp_path / f"r{r}") for r in range(3)]
    kfs = [{(k["robot"], k["keyframe"]): np.array([float(k[f"T{i}3"]) for i in range(3)]) for k in d.keyframes
            if k["aligned"] == "1"} for d in dirs]
    common = set(kfs[0]) & set(kfs[1]) & set(kfs[2])  # (a last keyframe may not have reached every member)
    assert len(common) >= 0.9 * max(len(k) for k in kfs) and {r for r, _k in common} == {"0", "1"}
    assert max(np.abs(k[x] - kfs[0][x]).max() for k in kfs for x in common) < 0.1
    for r, d in enumerate(dirs):  # its own every frame in merged.kitti.txt, the others' keyframes
        mine = d.merged_frames[d.merged_robots == r]
        assert r == 2 or len(mine) == len(np.load(d.map_dir(r) / "frames.npz")["frames"]) == 60


def test_a_standalone_robot_alone_ends_on_sigterm_with_complete_outputs(world, tmp_path):
    secret = tmp_path / "secret"
    subprocess.run([sys.executable, "-m", "mrslam", "fleet", "secret", str(secret)], check=True)
    ports = [free_port(), free_port()]
    # robot 0 of 2: robot 1 never comes; it goes on alone after the startup timeout, at the camera's rate
    p = _robot(world, tmp_path, 0, ports, secret, n=2, extra=("--startup-timeout", "1", "--linger", "60"))
    out = tmp_path / "r0"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not (out / "report.json").is_file():
        time.sleep(0.2)
    time.sleep(1.0)
    p.send_signal(signal.SIGTERM)
    text = p.communicate(timeout=60)[0]
    assert p.returncode == 0, text
    assert "did not come up" in text
    rep = json.loads((out / "report.json").read_text())
    assert rep["robot"] == 0 and rep["fleet_size"] == 2 and rep["closures"]["heard"] == 0
    vo = json.loads((out / "robot_0" / "vo.json").read_text())
    assert vo["done"] is False and 0 < vo["tracked"] < 60  # stopped mid-way, and said so in complete outputs
    pace = rep["camera_pace"]  # at the camera's rate: its lag behind the camera, no frame dropped
    assert pace["rate_hz"] > 0 and pace["drop_policy"] == "none" and pace["frames"] > 0
    assert pace["frames_behind_max"] >= 0 and pace["kept_up"] == ("cannot keep up" not in text)
    assert (out / "merged.kitti.txt").is_file() and (out / "closures.csv").read_text().startswith("query_robot,")


def test_a_restarted_robot_reloads_its_map_and_rejoins(world, tmp_path):
    """Robot 0 finishes and leaves; restarted on the same --out it reloads its map (no VO), rejoins robot 1
    (still serving) and re-queries its keyframes: the closures between them are found again."""
    secret = tmp_path / "secret"
    subprocess.run([sys.executable, "-m", "mrslam", "fleet", "secret", str(secret)], check=True)
    ports = [free_port(), free_port()]
    p1 = _robot(world, tmp_path, 1, ports, secret, n=2, connect=[f"127.0.0.1:{ports[0]}"],
                extra=("--fast", "--linger", "40"))
    p0 = _robot(world, tmp_path, 0, ports, secret, n=2, connect=[], extra=("--fast", "--linger", "1"))
    first = p0.communicate(timeout=120)[0]
    assert p0.returncode == 0, first
    rep0 = json.loads((tmp_path / "r0" / "report.json").read_text())
    assert rep0["closures"]["accepted"] >= 10
    p0 = _robot(world, tmp_path, 0, ports, secret, n=2, connect=[], extra=("--fast", "--linger", "1"))
    again = p0.communicate(timeout=120)[0]
    assert p0.returncode == 0 and "reloaded its map" in again, again
    rep = json.loads((tmp_path / "r0" / "report.json").read_text())
    assert any(e["event"] == "reloaded map" for e in rep["membership"])
    assert rep["add_queries"] == rep0["add_queries"] and rep["closures"]["accepted"] >= 10
    p1.send_signal(signal.SIGTERM)
    out1 = p1.communicate(timeout=120)[0]
    assert p1.returncode == 0, out1
    events = json.loads((tmp_path / "r1" / "report.json").read_text())["membership"]
    assert [e["event"] for e in events if e["robot"] == 0].count("joined") == 2  # it came back


def _viewer_stand_in(tmp_path):
    """rerun's CLI as a headless viewer (``--save``: it writes what it receives), on a free loopback port, its
    analytics off (a config in tmp_path); None without the viz extra (a failure on CI, which installs it)."""
    import os

    import pytest

    from mrslam import viz

    if not viz.available():
        if os.environ.get("CI"):
            pytest.fail("CI installs the viz extra (rerun)")
        return None
    env = {**os.environ, "HOME": str(tmp_path), "XDG_CONFIG_HOME": str(tmp_path / "cfg"),
           "XDG_DATA_HOME": str(tmp_path / "data")}
    exe = viz.rerun_executable()
    subprocess.run([exe, "analytics", "disable"], env=env, capture_output=True, check=True)
    port = free_port()
    p = subprocess.Popen([exe, "--bind", "127.0.0.1", "--port", str(port), "--save", str(tmp_path / "viewer.rrd")],
                         env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    from mrslam.net.transport import port_in_use

    deadline = time.monotonic() + 30
    while not port_in_use(port) and time.monotonic() < deadline:
        time.sleep(0.1)
    return p, f"rerun+http://127.0.0.1:{port}/proxy"


def _stop_viewer(p) -> None:
    """The headless viewer stopped: SIGINT (it closes its file), then SIGTERM and SIGKILL if it hangs (rerun's
    servers sometimes ignore Ctrl-C, rerun-io/rerun#1843; under load a CI-equivalent run saw 30 s pass), to its
    process group (signalled alone, the wrapper left the binary running)."""
    import os

    for sig, wait_s in ((signal.SIGINT, 30), (signal.SIGTERM, 15), (signal.SIGKILL, 15)):
        try:  # its whole process group: the `rerun` on PATH is a Python wrapper around the viewer binary
            os.killpg(p.pid, sig)
        except ProcessLookupError:
            return
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline:  # until the group is empty, not just the wrapper gone
            p.poll()  # (reaps the wrapper: a zombie still counts in its group)
            try:
                os.killpg(p.pid, 0)
            except ProcessLookupError:
                return
            time.sleep(0.1)


def _check_live_recordings(out, received):
    """Each standalone robot's RUNDIR/robot_<r>/run.rrd holds its own entities, counted against its map and
    closures; the viewer got both robots' streams in one recording."""
    import csv
    import warnings

    from mrslam import viz
    from mrslam.vo.keyframe import MapStore

    with warnings.catch_warnings():  # the stand-in was stopped by SIGINT: its file has no footer (rerun warns)
        warnings.simplefilter("ignore")
        both = viz.summary(received)
    queried = 0  # accepted closures of the robots' own queries: which robot queries a shared place first (and
    # so which one finds the closure) depends on the two processes' timing, not on the recording
    for r in (0, 1):
        own = viz.summary(out / f"robot_{r}" / "run.rrd")
        n = len(MapStore(out / f"robot_{r}" / f"robot_{r}" / "map"))
        assert own[f"/world/robot_{r}/camera"] == n and own[f"/world/robot_{r}/camera/image"] == n + 1
        assert not any(p.startswith(f"/world/robot_{1 - r}") for p in own)  # a member logs only itself
        with open(out / f"robot_{r}" / "closures.csv") as fh:
            mine = [c for c in csv.DictReader(fh) if c["status"] == "accepted" and int(c["query_robot"]) == r
                    and int(c["candidate_robot"]) != r]
        strips = viz.last_row(out / f"robot_{r}" / "run.rrd", f"/world/closures/robot_{r}/accepted",
                              "LineStrips3D:strips")
        assert len(strips) == len(mine), (r, len(strips), len(mine))
        queried += len(mine)
        for p in (f"/world/robot_{r}/trajectory", f"/world/robot_{r}/camera", f"/stats/robot_{r}/bytes/total"):
            assert both.get(p) == own[p], p  # the viewer received exactly what the robot recorded
    assert queried > 0


def test_mrslam_run_live_is_standalone_robots_on_one_machine(world, tmp_path):
    """mrslam run --live: the runner's parts, one `mrslam robot` process each (no runner ordering the
    add-queries): both robots align each other, the run directory holds every robot's outputs and the lowest
    one's alignment."""
    from tests.conftest import run_cli

    out = tmp_path / "live"
    viewer = _viewer_stand_in(tmp_path)  # with the viz extra: a headless rerun server saving what it receives
    view = ["--view", viewer[1]] if viewer else []
    try:
        r = run_cli("run", "--live", "--kitti", str(world / "data"), "--sequence", "00", "--robot-frames",
                    f"{PARTS[0][0]}:{PARTS[0][1]},{PARTS[1][0]}:{PARTS[1][1]}", "--vocabulary",
                    str(world / "voc.npz"), "--linger", "2", "--out", str(out), *view)
    finally:
        if viewer:
            _stop_viewer(viewer[0])
    assert r.returncode == 0, r.stdout + r.stderr
    if viewer:
        _check_live_recordings(out, tmp_path / "viewer.rrd")
    rep = json.loads((out / "report.json").read_text())
    assert rep["robots"] == 2 and rep["merged_from_robot"] == 0
    for k in ("0", "1"):
        assert rep["per_robot"][k]["closures"]["accepted"] >= 10 and rep["per_robot"][k]["aligned_robots"] == [0, 1]
        assert (out / f"robot_{k}" / "merged.kitti.txt").is_file()
        # every message signed with a key of the run's own CA, none rejected
        own = json.loads((out / f"robot_{k}" / "report.json").read_text())
        assert own["signed"] and not own["received"].get("rejected"), own["received"]
    assert (out / ".keys" / "robot_1.sign.key.pem").is_file() and not list((out / ".keys").glob("ca.key*"))
    assert (out / "merged.kitti.txt").read_text() == (out / "robot_0" / "merged.kitti.txt").read_text()
    assert len(np.loadtxt(out / "merged.kitti.txt")) == len(np.loadtxt(out / "merged.frames.txt", ndmin=2))
    from mrslam.eval.run_eval import evaluate_run  # the live RUNDIR is a run directory too (every robot's map)

    ev = evaluate_run(out)
    assert ev["kind"] == "live" and ev["relative_recall"] >= 0.5 and ev["trajectories"]["merged"]["ate_se3_m"] < 0.5
    again = run_cli("run", "--live", "--kitti", str(world / "data"), "--sequence", "00", "--robot-frames",
                    "0:60,3:63", "--vocabulary", str(world / "voc.npz"), "--out", str(out))
    assert again.returncode == 2 and "already holds" in again.stderr
