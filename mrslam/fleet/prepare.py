"""What a run of ``mrslam run`` is before its processes start: its options (:class:`RunOptions`), the robots'
frame ranges (:func:`choose_parts`), its sequence and each scheme's fleet spec (:func:`make_spec`, the
:class:`~mrslam.io.fleetspec.FleetSpec` every process reads). :mod:`mrslam.fleet.launcher` runs it."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mrslam.config import Config
from mrslam.errors import FleetError
from mrslam.io.fleetspec import FleetSpec
from mrslam.net.transport import free_port, port_in_use
from place_recognition.schemes import scheme_of


@dataclass
class RunOptions:
    root: str
    sequence: str
    out: str
    robots: int = 2
    parts: int = 20
    trial: int = 0
    seed: int = 0
    scheme: str = "dii"
    realtime: bool = False
    vocabulary: str = ""
    compare: list[str] = field(default_factory=list)  # further schemes run on the same maps, same run
    ports: list[int] = field(default_factory=list)  # explicit robot ports (default: free ones)
    startup_timeout_s: float = 30.0
    query_deadline_s: float = 60.0
    whole_sequence: bool = False  # one part per robot, the sequence cut into ``robots`` parts
    frames: tuple[int, int] | None = None  # restrict the sequence to frames [a, b) before splitting
    robot_frames: list[tuple[int, int]] = field(default_factory=list)  # explicit [start, stop) per robot
    robot_cmd: dict | None = None  # test hook: replace robot r's command line, {r: [...]}
    quiet: bool = False
    kill: list[tuple[int, float]] = field(default_factory=list)  # fault injection: SIGKILL robot r at fraction f
    resume: bool = False  # continue in an existing RUNDIR: robots with a complete map load it
    # zenoh user/password links with a fresh per-run secret (outsiders cannot join), and every message signed
    # with a key of the run's own (a member cannot speak as another)
    authenticate: bool = True
    mono: bool | None = None  # monocular VO on every robot (None: when the sequence has no right camera)
    mono_robots: list[int] = field(default_factory=list)  # a mixed fleet: monocular VO on these robots only
    view: str | None = None  # the live view (mrslam.viz): "spawn" rerun's viewer, or a viewer's gRPC URL
    record: str = ""  # also save the live view's stream to this .rrd (RUN/run.rrd is written anyway)
    # a forced gap: (robot, a, b), robot r's VO does not see frames [a, b) (robot -1: no robot does)
    drop_frames: list[tuple[int, int, int]] = field(default_factory=list)
    # a recording per robot (mrslam.io.recordings.Recording dicts), or one EuRoC folder / bag cut into parts;
    # empty: the KITTI sequence root / sequence
    recordings: list[dict] = field(default_factory=list)


# ----------------------------------------------------------------------------- preparation
def choose_parts(seq, cfg: Config, opts: RunOptions) -> list[tuple[int, int]]:
    """Frame ranges [start, stop) of the robots: n of P parts drawn so that two share a revisit."""
    from mrslam.splits import find_revisits, part_links, sample_trial, split_sequence

    if opts.robot_frames:
        last = int(seq.frame_ids[-1]) + 1
        for a, b in opts.robot_frames:
            if not 0 <= a < b <= last:
                raise FleetError(f"robot frames {a}:{b} outside the sequence's 0:{last}")
        return [(int(a), int(b)) for a, b in opts.robot_frames]
    lo, hi = opts.frames or (0, len(seq.frame_ids))
    ids = seq.frame_ids[lo:hi]
    if len(ids) < 2 * opts.robots:
        raise FleetError(f"{seq.root}: {len(ids)} frames are too few for {opts.robots} robots")
    if opts.whole_sequence or opts.parts == opts.robots:
        parts = split_sequence(len(ids), opts.robots, cfg.run.overlap_frames)
        chosen = list(range(opts.robots))
    else:
        if opts.robots > opts.parts:
            raise FleetError(f"--robots {opts.robots} exceeds --parts {opts.parts}")
        parts = split_sequence(len(ids), opts.parts, cfg.run.overlap_frames)
        if getattr(seq, "gt", None) is not None:
            rv = cfg.revisits
            pairs = find_revisits(seq.gt.poses[ids], rv.max_dist_m, rv.max_angle_deg, rv.min_gap_frames)
            chosen = sample_trial(part_links(pairs, parts), opts.robots, opts.trial, opts.seed)
        else:
            rng = np.random.default_rng([opts.seed, opts.robots, opts.trial])
            chosen = sorted(rng.choice(len(parts), opts.robots, replace=False).tolist())
    return [(int(ids[parts[c].start]), int(ids[parts[c].stop - 1]) + 1) for c in chosen]


def make_spec(opts: RunOptions, cfg_path: Path, voc: Path, parts, map_root: Path, scheme: str,
               fleet_prefix: str = "mrslam", seq=None) -> FleetSpec:
    import re

    if not re.fullmatch(r"[A-Za-z0-9_.-]{1,64}", fleet_prefix):
        raise FleetError(f"net.fleet = {fleet_prefix!r}: a fleet name is 1-64 letters, digits, '_', '.' or '-' "
                         "(it prefixes zenoh key expressions)")
    n = len(parts)
    ports = list(opts.ports) if opts.ports else []
    if ports and len(ports) != n:
        raise FleetError(f"--ports lists {len(ports)} ports for {n} robots")
    for p in ports:
        if port_in_use(p):
            raise FleetError(f"tcp/127.0.0.1:{p} is already in use; choose another port (or omit --ports)")
    while len(ports) < n:
        p = free_port()
        if p not in ports:
            ports.append(p)
    runner = free_port()
    server = free_port() if scheme_of(scheme).central else 0  # (the full queries go to a server)
    # the fleet's name (its key expressions' prefix and wire id): net.fleet, made unique per run and scheme
    return FleetSpec(
        fleet=f"{fleet_prefix}-{os.getpid()}-{scheme}-{runner}", robots=n, ports=ports, runner_port=runner,
        server_port=server, scheme=scheme, root=str(opts.root), sequence=str(opts.sequence),
        recordings=list(opts.recordings), blocks=[vars(b) for b in getattr(seq, "blocks", [])],
        parts=[list(p) for p in parts], vocabulary=str(voc), config=str(cfg_path), map_root=str(map_root),
        realtime=bool(opts.realtime), seed=int(opts.seed), mono=opts.mono,
        mono_robots=[int(r) for r in opts.mono_robots],
        drop_frames=[[int(r), int(a), int(b)] for r, a, b in opts.drop_frames],
        auth_file=str(Path(cfg_path).parent / f".fleet-{scheme}.auth") if opts.authenticate else "",
        # every member's messages signed with a key of this run's own (mrslam.net.certs.make_signing_keys)
        keys_dir=str(Path(cfg_path).parent / f".keys-{scheme}") if opts.authenticate else "")


def open_run_sequence(opts: RunOptions):
    """The run's sequence: its recordings end to end (mrslam.io.recordings.MultiSequence), else the KITTI one."""
    from mrslam.io import KittiSequence
    from mrslam.io.recordings import MultiSequence, Recording

    if opts.recordings:
        return MultiSequence.open([Recording.from_dict(d) for d in opts.recordings])
    return KittiSequence.open(opts.root, opts.sequence)
