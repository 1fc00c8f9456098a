"""A replicated fleet whose members join, die and leave, each robot in a network namespace of its own (a hub
namespace bridges their veth pairs, addresses 10.213.78.1-3, ours): robots 0 and 1 start, robot 2 joins
late and takes its words' postings by hand-off, robot 1 is SIGKILLed, robot 0 finishes and leaves. Where
the kernel or the user does not allow namespaces the same fleet runs on loopback (the test says which)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
import uuid

import pytest

from mrslam.net.transport import free_port
from tests.e2e.conftest import PARTS


def _ip(*args, check=True):
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check)


@pytest.fixture
def hosts():
    """[(command prefix, address, port)] of three robots: namespaces on a bridge, else loopback."""
    tag = uuid.uuid4().hex[:6]
    spaces = [f"mrs{i}{tag}" for i in range(3)]
    hub = f"mrsH{tag}"
    made: list[str] = []
    try:
        if os.geteuid() != 0 or shutil.which("ip") is None:
            raise RuntimeError("needs root and iproute2")
        for ns in (hub, *spaces):
            _ip("netns", "add", ns)
            made.append(ns)
        _ip("-n", hub, "link", "add", "br0", "type", "bridge")
        _ip("-n", hub, "link", "set", "br0", "up")
        for i, ns in enumerate(spaces):
            h, r = f"vh{i}{tag}", f"vr{i}{tag}"
            _ip("link", "add", h, "type", "veth", "peer", "name", r)
            _ip("link", "set", h, "netns", hub)
            _ip("link", "set", r, "netns", ns)
            _ip("-n", hub, "link", "set", h, "master", "br0")
            _ip("-n", hub, "link", "set", h, "up")
            _ip("-n", ns, "addr", "add", f"10.213.78.{i + 1}/24", "dev", r)
            _ip("-n", ns, "link", "set", r, "up")
            _ip("-n", ns, "link", "set", "lo", "up")
        yield [(["ip", "netns", "exec", ns], f"10.213.78.{i + 1}", 7447) for i, ns in enumerate(spaces)]
    except (RuntimeError, subprocess.CalledProcessError) as e:
        why = e.stderr.strip() if isinstance(e, subprocess.CalledProcessError) else str(e)
        print(f"network namespaces unavailable ({why}): the fleet runs on loopback")
        yield [([], "127.0.0.1", free_port()) for _ in range(3)]
    finally:
        for ns in made:
            _ip("netns", "del", ns, check=False)


def _robot(world, tmp_path, r, hosts, secret, *extra):
    prefix, host, port = hosts[r]
    others = [f"{h}:{p}" for i, (_c, h, p) in enumerate(hosts) if i != r]
    cmd = [*prefix, sys.executable, "-m", "mrslam", "robot", "--id", str(r), "--robots", "3", "--kitti",
           str(world / "data"), "--sequence", "00", "--frames", f"{PARTS[r][0]}:{PARTS[r][1]}", "--vocabulary",
           str(world / "voc.npz"), "--fleet", "netns-test", "--secret", str(secret), "--listen", f"{host}:{port}",
           "--connect", ",".join(others), "--replicas", "2", "--startup-timeout", "3", "--align-every", "0.5",
           "--out", str(tmp_path / f"r{r}"), *extra]
    with open(tmp_path / f"r{r}.log", "w") as log:  # (the child keeps its own descriptor)
        return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, text=True)


def _wait_for(tmp_path, r, text, until, what):
    """Until robot r's log has ``text`` and the monotonic clock passed ``until`` (120 s at most)."""
    t_end = time.monotonic() + 120
    while time.monotonic() < t_end:
        if text in (tmp_path / f"r{r}.log").read_text() and time.monotonic() >= until:
            return
        time.sleep(0.1)
    raise AssertionError(f"robot {r} never logged {text!r} ({what}): {(tmp_path / f'r{r}.log').read_text()}")


def _events(tmp_path, r):
    return json.loads((tmp_path / f"r{r}" / "report.json").read_text())


def test_members_join_die_and_leave_across_namespaces(world, tmp_path, hosts):
    secret = tmp_path / "secret"
    assert subprocess.run([sys.executable, "-m", "mrslam", "fleet", "secret", str(secret)]).returncode == 0
    t0 = time.monotonic()
    procs = {r: _robot(world, tmp_path, r, hosts, secret, "--rate", "5", "--linger", "6") for r in (0, 1)}
    # (a robot is up ~4 s after its start, imports done, more on a loaded machine; 0 and 1 wait 3 s for 2, then
    # map 12 s at 5 Hz). By their logs, not the clock alone: 2 starts once both are mapping (a late join, at
    # ~9 s), and 1 dies once both have taken 2 in (at 14 s at the earliest) and said so (every 0.5 s: 1 s more)
    try:
        for r in (0, 1):
            _wait_for(tmp_path, r, f"robot {r}: mapping, members [0, 1]", t0 + 5, "mapping without 2")
        # (2 must outlive 0 to see it leave: 0 maps at the camera's rate, lingers, aligns and writes its outputs
        # first; on a loaded machine that took longer than 2's 14 s linger once)
        procs[2] = _robot(world, tmp_path, 2, hosts, secret, "--fast", "--linger", "30")
        for r in (0, 1):
            _wait_for(tmp_path, r, f"robot {r}: members [0, 1, 2]", t0 + 14, "2 taken in")
        time.sleep(1.0)
        procs[1].kill()  # a death
        for r in (0, 2):
            procs[r].wait(timeout=240)
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()
    outs = {r: (tmp_path / f"r{r}.log").read_text() for r in (0, 2)}
    assert procs[0].returncode == 0 and procs[2].returncode == 0, outs
    rep0, rep2 = _events(tmp_path, 0), _events(tmp_path, 2)
    ev0, ev2 = rep0["membership"], rep2["membership"]

    def had(ev, **kw):
        return any(all(e.get(k) == v for k, v in kw.items()) for e in ev)

    # robot 0: 2 joined late (its words' postings handed to it), 1 died (re-replicated), queries settled
    assert had(ev0, event="joined", robot=2) and had(ev0, event="died", robot=1), ev0
    joined = [e for e in ev0 if e["event"] == "members" and e["members"] == [0, 1, 2]]
    assert joined and joined[0]["postings_handed_off"] > 0, ev0
    assert had(ev0, event="members", members=[0, 2]), ev0
    assert had(ev0, event="settled", members=[0, 2], waited_for=[]), ev0
    # robot 2: found the fleet mapping, got the hand-off before its queries went by its own words, saw 1 die
    # and 0 leave gracefully
    assert had(ev2, event="settled", members=[0, 1, 2], waited_for=[]), ev2
    assert had(ev2, event="died", robot=1) and had(ev2, event="left", robot=0), ev2
    assert rep0["handoff"]["bytes_sent"] > 0 and rep0["bytes_per_add_query"]["replication"] > 0
    # robots 0 and 1 drove the same streets (1 until it died): their closures are in both survivors' alignments
    # (how many depends on when 1 dies; 4-6 under the 5 cm precision gate)
    for rep in (rep0, rep2):
        assert rep["closures"]["accepted"] >= 3 and rep["aligned_robots"][:2] == [0, 1], rep
