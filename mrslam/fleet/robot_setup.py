"""What a standalone robot (``mrslam robot``) is given (:class:`RobotOptions`) and what it opens first: its
sequence and its zenoh endpoint. :mod:`mrslam.fleet.standalone` runs it."""

from __future__ import annotations

import copy
from dataclasses import dataclass, field

from mrslam.keyframes import endpoint_limits
from mrslam.net.transport import Endpoint, Faults, TlsFiles


@dataclass
class RobotOptions:
    robot: int
    robots: int  # the fleet's size: ids 0..robots-1
    root: str
    sequence: str
    fleet: str
    secret: str  # the fleet's credentials file (``mrslam fleet secret``)
    listen: str  # HOST:PORT
    out: str
    connect: list[str] = field(default_factory=list)  # HOST:PORT of other members
    frames: tuple[int, int] | None = None
    vocabulary: str = ""
    rate_hz: float | None = None  # frames per second; None = the dataset's camera rate; 0 = as fast as it can
    drop_policy: str = "none"  # at a rate: "none" (every frame, late ones late) or "latest" (mrslam.fleet.pace)
    linger_s: float = 30.0
    align_every_s: float = 1.0
    startup_timeout_s: float = 60.0
    mono: bool | None = None
    # message signing keys without TLS (a directory of <member>.sign.{cert,key}.pem and the CA's ca.pem, e.g. a
    # run's own from mrslam.net.certs.make_signing_keys): every message signed and verified; --tls signs too
    keys: str = ""
    tls: str = ""  # the fleet's TLS directory (mrslam fleet certs): every link TLS with mutual certificates
    replicas: int = 1  # 1: the paper's DII (w mod n, fixed members); >= 2: replicated over the live members
    handoff_settle_s: float = 30.0  # queries go to the previous owners at most this long after a change
    online: bool = True  # while mapping: the incremental alignment (iSAM2; stereo fleets); at exit: batch
    sync_every_s: float = 10.0  # fetch the live members' graphs this often (publications lost on the way)
    view: str | None = None  # the live view (mrslam.viz): "spawn" rerun's viewer, or a viewer's gRPC URL
    record: str = ""  # also save the live view's stream here (with --view or --record, OUT/run.rrd too)
    drop_frames: list[tuple[int, int]] = field(default_factory=list)  # frames [a, b) left out (a forced gap)
    # the robot's recording when it is not a KITTI root / sequence (an EuRoC folder, a ROS 2 bag): a
    # mrslam.io.recordings.Recording dict, its frames numbered as its own
    recording: dict | None = None


def open_sequence(opts: RobotOptions):
    """The robot's sequence, and the one its fleet outputs are numbered in (no ground truth across a fleet of
    robots on recordings of their own)."""
    if not opts.recording:
        from mrslam.io import KittiSequence

        seq = KittiSequence.open(opts.root, opts.sequence, opts.drop_frames)
        return seq, seq  # (every member numbers the frames of the one sequence alike)
    from mrslam.io.recordings import MultiSequence, Recording

    seq = MultiSequence.open([Recording.from_dict(opts.recording)], drop=opts.drop_frames)
    # its frames are numbered as its own recording's, the other members' as theirs: ground truth
    # cannot be looked up across the fleet, so the fleet's outputs have none (its VO's report has its own)
    out = copy.copy(seq)
    out.gt, out.gt_own = None, None
    out.gt_note = "a robot on its own recording: no ground truth across the fleet"
    return seq, out


def open_endpoint(opts: RobotOptions, net) -> tuple[Endpoint, TlsFiles | None]:
    """The robot's zenoh endpoint (the fleet's secret; with ``tls`` mutual certificates; with signing keys
    every message signed and verified), and its TLS files."""
    from mrslam.net.certs import signing_keys_of

    host, port = _host_port(opts.listen, "--listen")
    robot = opts.robot
    tls = TlsFiles.of(opts.tls, robot) if opts.tls else None
    kdir = opts.keys or opts.tls
    keys = signing_keys_of(kdir, robot) if kdir else None  # (every message signed, verified)
    if opts.keys and keys is None:
        from mrslam.net.certs import CertError

        raise CertError(f"{opts.keys}: no signing key of robot {robot} (robot_{robot}.sign.key.pem)")
    ep = Endpoint(opts.fleet, robot, port, list(opts.connect), net.max_message_bytes, set(range(opts.robots)),
                  auth_file=opts.secret, host=host, tls=tls, adaptive_timeouts=net.adaptive_timeouts,
                  min_timeout_s=net.min_timeout_s, faults=Faults(net.drop_rate, net.delay_ms, seed=robot), keys=keys,
                  **endpoint_limits(net))
    return ep, tls


def _host_port(s: str, flag: str) -> tuple[str, int]:
    from mrslam.errors import FleetError

    host, sep, port = s.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise FleetError(f"{flag} {s!r}: expected HOST:PORT, e.g. 127.0.0.1:7447")
    return host, int(port)
