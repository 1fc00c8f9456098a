"""The fleet spec: what ``mrslam run``'s runner tells each robot process (and the centralized server) about
the run, written once as ``RUN/fleet.json`` (:meth:`FleetSpec.to_json`) and read back by the processes and by
the run directory's reader (:meth:`FleetSpec.from_json`). Code reads its fields, not the file's keys."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

from mrslam.errors import FleetError

#: the keys a fleet.json must have (the others have defaults: older runs' files read back)
REQUIRED = ("fleet", "robots", "ports", "runner_port", "scheme", "parts")


@dataclass
class FleetSpec:
    fleet: str = ""  # the fleet's name: its key expressions' prefix and wire id, unique per run and scheme
    robots: int = 0
    ports: list[int] = field(default_factory=list)  # robot r's zenoh port
    runner_port: int = 0
    server_port: int = 0  # the centralized server's (0: no server)
    scheme: str = "dii"
    root: str = ""  # the KITTI sequence (when there are no recordings)
    sequence: str = ""
    recordings: list[dict] = field(default_factory=list)  # mrslam.io.recordings.Recording dicts
    blocks: list[dict] = field(default_factory=list)  # mrslam.io.recordings.Block dicts (run frame numbering)
    parts: list[list[int]] = field(default_factory=list)  # robot r's frames [start, stop)
    vocabulary: str = ""
    config: str = ""  # the run's config.toml
    map_root: str = ""  # robot r's map under map_root/robot_<r>
    realtime: bool = False
    seed: int = 0
    mono: bool | None = None
    mono_robots: list[int] = field(default_factory=list)
    drop_frames: list[list[int]] = field(default_factory=list)  # (robot, a, b): frames [a, b) not seen (-1: all)
    auth_file: str = ""  # the zenoh user/password file ("" : no authentication)
    keys_dir: str = ""  # the members' signing keys ("": unsigned)
    # the runner records a live view: each robot writes its keyframes' view images (mrslam.viz.thumbnail, from
    # the image its VO read) as map_root/robot_<r>/view/kf_<k>.jpg for the runner to log without decoding them
    view_thumbnails: bool = False

    def to_json(self) -> dict:
        """fleet.json's content (the keys in this order)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, d: dict, where: str = "fleet spec") -> FleetSpec:
        """A fleet spec from fleet.json's content; :class:`FleetError` naming ``where`` when it is not one."""
        if not isinstance(d, dict):
            raise FleetError(f"{where}: not a JSON object")
        missing = [k for k in REQUIRED if k not in d]
        if missing:
            raise FleetError(f"{where}: no {', '.join(missing)}")
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})

    @classmethod
    def load(cls, path: str | Path) -> FleetSpec:
        try:
            d = json.loads(Path(path).read_text())
        except (OSError, ValueError) as e:
            raise FleetError(f"{path}: cannot read the fleet spec ({e})") from None
        return cls.from_json(d, str(path))
