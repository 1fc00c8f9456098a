"""Typed configuration: one dataclass tree whose defaults reproduce the paper.

A TOML file overrides the defaults (``[section] key = value``), ``--set
section.key=value`` CLI overrides override the file, and the resolved tree is
written into every run directory (``config.toml``). Unknown sections or keys,
wrong types and out-of-range values raise :class:`ConfigError` naming the
file (or override) and the key.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mrslam.errors import ConfigError
from mrslam.io.atomic import write_text_atomic


def _range(lo: float | None = None, hi: float | None = None, choices: tuple | None = None) -> dict:
    return {"lo": lo, "hi": hi, "choices": choices}


@dataclass
class VOConfig:
    n_features: int = field(default=2000, metadata=_range(100, 20000))
    fast_threshold: int = field(default=20, metadata=_range(1, 200))
    min_disparity: float = field(default=0.5, metadata=_range(0.0, 1000.0))
    # 0 = automatic: the disparity of a point 0.3 m away, at most half the image width
    max_disparity: float = field(default=0.0, metadata=_range(0.0, 4000.0))
    keyframe_min_tracked_ratio: float = field(default=0.6, metadata=_range(0.0, 1.0))
    keyframe_max_translation_m: float = field(default=2.0, metadata=_range(0.0, 1000.0))
    keyframe_max_rotation_deg: float = field(default=10.0, metadata=_range(0.0, 180.0))
    # stereo: points farther than this many baselines are "far" (ORB-SLAM2 uses 40): their bearings fix the
    # rotation, the translation comes from the near ones (at least min_near_points: the nearest); 0 = off.
    # Measured (benchmarks/bench_vo.py, docs/results.md): better on both real KITTI stretches and the renders
    far_point_baselines: float = field(default=40.0, metadata=_range(0.0, 1e6))
    min_near_points: int = field(default=30, metadata=_range(3, 100000))
    # after a tracking loss, before a new map segment: relocalise on the segment's last this many keyframes
    # (descriptor matches, PnP RANSAC; stereo and monocular), accepted with at least this many inliers; 0 = off
    relocalise_keyframes: int = field(default=10, metadata=_range(0, 1000))
    # (80: a monocular relocalisation on 50 inliers in a real turn, KITTI 00 frame 591 after a 10-frame gap, lost
    # track again on the next frame; the right ones seen here had 144-1159)
    relocalise_min_inliers: int = field(default=80, metadata=_range(6, 100000))
    # stereo: a local bundle adjustment (GTSAM) after each keyframe over the segment's last this many keyframes
    # (the oldest held) and the points they observe; 0 = off. Measured: docs/results.md
    local_ba_keyframes: int = field(default=0, metadata=_range(0, 100))
    local_ba_iterations: int = field(default=5, metadata=_range(1, 100))
    # ... far points (far_point_baselines) enter with their bearings only (projection factors, no disparity)
    local_ba_far_bearing_only: bool = True
    # stereo and monocular tracking: the pose of a frame matched by projection around the motion model's
    # prediction refined from that prediction (rounds of Levenberg-Marquardt on the matches under 8 / 4 / 2.45 px
    # x octave scale) instead of PnP RANSAC, which runs only when that keeps under half the matches; false =
    # RANSAC always
    track_from_prediction: bool = True
    # ... and tracked on the reference keyframe (descriptor matching, no prediction) when the prediction's
    # inliers fall under this share of the last frame's (a turn the motion model did not see coming), if that
    # finds more (monocular: PnP RANSAC on the same matches instead); 0 = only under the minimum of inliers
    track_drop_ratio: float = field(default=0.25, metadata=_range(0.0, 1.0))
    # the motion model's prediction over the frames since the last tracked one (two frames' motion after one
    # frame left out: a robot that drops frames to keep up with its camera, a stream with gaps), by frame
    # index, and a step's plausibility bound over as many frames (monocular: the first frame after the
    # initialisation at its step over the frames between its two views); false = always one step, one frame's
    # bound
    motion_frame_gaps: bool = True
    # stereo: projection matching searches a map point at the pyramid octave its predicted depth gives (its
    # octave where its keyframe saw it, plus log(depth there / predicted depth) / log(1.2), rounded; after
    # ORB-SLAM's predicted scale level), within the radius of that octave, not at the octave it was seen at: a point the
    # camera has moved towards appears larger (a car 2-3 m on, at a turn, or after frames dropped)
    predict_octave: bool = True


@dataclass
class PlaceRecognitionConfig:
    vocabulary: str = ""  # path to a vocabulary; empty = the project's default
    vocab_k: int = field(default=10, metadata=_range(2, 64))
    vocab_levels: int = field(default=6, metadata=_range(1, 10))
    scheme: str = field(default="dii", metadata=_range(choices=("dii", "centralized", "query_all", "query_all_gv1")))
    top_k: int = field(default=1, metadata=_range(1, 100))  # minimal partial responses: top-1
    min_score: float = field(default=0.0, metadata=_range(0.0, 1.0))
    # a robot's own keyframes are candidates too (its own loops), outside this many seconds of the query
    intra_robot: bool = True
    intra_exclusion_s: float = field(default=20.0, metadata=_range(0.0, 1e6))
    # the full (verification) query's payload: "full" = every feature with its descriptor and the 3-D points
    # of those with depth (the paper's Table II); "lean" = at most full_query_features features with depth,
    # spread over the image, depths as float16 (0 = every feature with depth)
    full_query: str = field(default="lean", metadata=_range(choices=("full", "lean")))
    full_query_features: int = field(default=700, metadata=_range(0, 100000))
    # the progressive full query: a lean one the receiver rejects with at least this many inliers (it saw the
    # place, too few features were sent) goes again, larger, to the same robot (0: never) ...
    second_round_min_inliers: int = field(default=10, metadata=_range(0, 100000))
    # ... with a lean query of this many features (0: the complete query, the paper's payload)
    second_round_features: int = field(default=1200, metadata=_range(0, 100000))
    # a byte budget for the lean full query: the mean bytes per add-query (all its messages) each robot aims
    # at, a token bucket; a full query takes what the add-query's partial messages leave of it (with what
    # earlier add-queries saved, or less to pay back a second round), at least full_query_features features,
    # at most second_round_features (0: no budget, always full_query_features; off by default, because the
    # extra features it buys did not make the closures more accurate: docs/results.md)
    byte_budget: int = field(default=0, metadata=_range(0, 10_000_000))


@dataclass
class VerificationConfig:
    ratio: float = field(default=0.9, metadata=_range(0.1, 1.0))
    max_hamming: int = field(default=80, metadata=_range(1, 256))
    min_matches: int = field(default=12, metadata=_range(3, 100000))
    min_inliers: int = field(default=20, metadata=_range(3, 100000))
    # Sim(3) verifications (a monocular side): the scale is free, aliased places fit 7 dof more easily
    min_inliers_sim3: int = field(default=40, metadata=_range(3, 100000))
    stereo_fix_scale: bool = True
    max_scale_deviation: float = field(default=0.05, metadata=_range(0.0, 10.0))
    # reject a pose the verification's own information says is poorly constrained: its predicted error (1 sigma,
    # the square root of the covariance's trace) of the translation, m, when both frames are stereo (a closure
    # is used only when it is known to the precision the back end needs; how well the prediction tracks the
    # real error: docs/results.md); of a Sim(3) closure (a monocular side) in the candidate's map units; of the
    # rotation, deg
    max_sigma_t_m: float = field(default=0.05, metadata=_range(1e-6, 1e6))
    max_sigma_t_sim3: float = field(default=0.5, metadata=_range(1e-6, 1e6))
    max_sigma_r_deg: float = field(default=2.0, metadata=_range(1e-6, 180.0))
    # both frames stereo: the translation's bound is the larger of max_sigma_t_m and this share of the pose's own
    # translation length (a wide-baseline pose's predicted error grows with the distance between the cameras; such
    # a pose stands only when a second search finds it too); 0: off, max_sigma_t_m alone (0.05: the wide-angle
    # renders' targets met, the real pairs' precision and the protocol's accuracy not: benchmarks/results/README.md)
    max_sigma_t_rel: float = field(default=0.0, metadata=_range(0.0, 10.0))
    # a second pose from the matches the accepted one does not explain: reject when it explains >= second_ratio
    # x as many and lies over second_min_t_m / second_min_deg away (second_ratio 0: off)
    second_ratio: float = field(default=0.5, metadata=_range(0.0, 10.0))
    second_min_t_m: float = field(default=0.15, metadata=_range(0.0, 1e6))
    second_min_deg: float = field(default=2.0, metadata=_range(0.0, 180.0))
    # the pose re-estimated on each image half of the inliers: over this chi-square (6 dof) of their difference
    # the covariance is widened by it (a large value: off)
    split_chi2: float = field(default=22.46, metadata=_range(0.0, 1e300))
    # the visibility check: reject when of the points the pose puts in the other image (either way) the larger
    # share matched as inliers is under min_visibility; the coverage check: when the inliers occupy under
    # min_coverage of the 8x6 grid cells the candidate's keypoints occupy (0: off; both from the real tuning half)
    min_visibility: float = field(default=0.035, metadata=_range(0.0, 1.0))
    min_coverage: float = field(default=0.135, metadata=_range(0.0, 1.0))
    # a systematic floor (1 sigma per axis) added to every accepted closure's covariance, the back end's weight
    # (the gate above applies without it; from the real tuning half: its mean unexplained error, rounded up)
    floor_t_m: float = field(default=0.01, metadata=_range(0.0, 1e6))
    floor_deg: float = field(default=0.2, metadata=_range(0.0, 180.0))
    # both frames stereo: in a pose's information at most this many inliers per cell of an 8 x 6 grid over the
    # candidate's keypoints count as independent (one in a cell of n more counts cell_inliers / n: the errors of
    # one dense patch's inliers are partly shared); 0: every inlier counts. 30 from the real tuning pairs
    # (benchmarks/results/README.md, issue 36)
    cell_inliers: int = field(default=30, metadata=_range(0, 10**9))
    # both frames stereo: a match is an inlier of a pose only when the point moved into the other frame also has
    # the disparity that frame measured (within its and the moved depth's errors), not only the keypoints (whose
    # gate never compares the two depths; benchmarks/results/README.md, issue 36)
    disparity_gate: bool = True
    # the candidate's local map (issue 36, deliver 2): the points of the candidate keyframe's this many preceding
    # keyframes of its segment in its robot's own map, placed by its VO poses, matched by projection after the
    # first pose and refined on (0: off; nothing more on the wire); the alias test rejects when of the local
    # map's points the pose puts in the query's view the share matched is under local_map_min_share x the
    # candidate frame's own (0: off)
    local_map_keyframes: int = field(default=0, metadata=_range(0, 100))
    # the expected error (translation m, rotation deg) of the VO's relative pose per keyframe step, placing a
    # neighbour's points in the candidate's frame (the k-th preceding keyframe's: k times these)
    local_map_sigma_t_m: float = field(default=0.01, metadata=_range(0.0, 1e6))
    local_map_sigma_deg: float = field(default=0.2, metadata=_range(0.0, 180.0))
    local_map_min_share: float = field(default=0.0, metadata=_range(0.0, 10.0))


@dataclass
class BackendConfig:
    robust: str = field(default="gnc", metadata=_range(choices=("gnc", "huber", "cauchy", "none")))
    pcm: bool = True
    odometry_sigma_t: float = field(default=0.05, metadata=_range(1e-9, 1e6))
    odometry_sigma_r_deg: float = field(default=0.5, metadata=_range(1e-9, 180.0))
    # how closures are weighted in PCM and the factors: their verification's information matrix, or sigmas
    closure_information: str = field(default="verification", metadata=_range(choices=("verification", "sigmas")))
    # PCM's support between a monocular robot's chain and another counts independent evidence: closures within
    # this many keyframes of each other on both chains (one alias seen from consecutive keyframes) are one
    # piece of it; 0 counts every closure (before). Stereo pairs always count every closure
    pcm_same_place_kf: int = field(default=2, metadata=_range(0, 10**6))
    # a monocular chain's odometry translation sigma as this share of each edge's length (its map's unit is
    # arbitrary, so odometry_sigma_t would be no sigma in metres); 0: odometry_sigma_t in the map's unit (before)
    mono_odometry_sigma_rel: float = field(default=0.02, metadata=_range(0.0, 1e6))
    # a closure with a monocular side: its translation sigma per axis as this share of its length (at least of
    # the candidate chain's median keyframe step), its rotation the verification's; 0: the verification's
    # information (a metric floor in the map's arbitrary unit) or the configured sigmas (before)
    mono_closure_sigma_rel: float = field(default=0.05, metadata=_range(0.0, 1e6))


@dataclass
class NetConfig:
    fleet: str = "mrslam"
    query_timeout_s: float = field(default=0.5, metadata=_range(0.001, 600.0))
    verify_timeout_s: float = field(default=2.0, metadata=_range(0.001, 600.0))  # full queries (verification)
    # re-sends of a query that got no reply (the runner's lossy run: benchmarks/results/lossy_run.json)
    retries: int = field(default=3, metadata=_range(0, 100))
    # once a query of a type went unanswered (or with injected faults), its first attempts wait a measured round
    # trip (srtt + 4 rttvar of that type, at least min_timeout_s), its last the full timeout: a lost message then
    # costs about a round trip instead of the fixed timeout. On clean links nothing is lost and every attempt
    # waits the full timeout (the bytes stay the replay's)
    adaptive_timeouts: bool = True
    min_timeout_s: float = field(default=0.05, metadata=_range(0.001, 600.0))
    # once a partial query went unanswered, each partial query is sent this many times at once and the first
    # copy answered counts (a lost copy costs nothing instead of a timeout and a round trip; the partial queries'
    # bytes grow as many times); once any of its queries went unanswered, a robot also answers partial and full
    # queries in this many copies (small replies; the asker keeps one). 1 = one copy. Clean links never lose a
    # query, so their bytes stay the replay's
    hedged_copies: int = field(default=2, metadata=_range(1, 8))
    drop_rate: float = field(default=0.0, metadata=_range(0.0, 0.99))  # fault injection: message loss
    delay_ms: float = field(default=0.0, metadata=_range(0.0, 60000.0))  # fault injection: link delay
    max_message_bytes: int = field(default=16 * 1024 * 1024, metadata=_range(1024, 1 << 31))
    # a member's queries served per queryable type: at most this many a second after a burst of this many (the
    # rest refused at once with an ERROR, counted as "flood"): full queries (a verification each) and the
    # others (partial queries, graph and status fetches); 0 = no limit. A robot's own add-queries ask one robot
    # for at most two verifications and one or two partial queries each, a few add-queries a second
    verify_rate_per_s: float = field(default=20.0, metadata=_range(0.0, 1e6))
    verify_burst: int = field(default=60, metadata=_range(1, 10**6))
    query_rate_per_s: float = field(default=50.0, metadata=_range(0.0, 1e6))
    query_burst: int = field(default=200, metadata=_range(1, 10**6))


@dataclass
class RevisitConfig:
    max_dist_m: float = field(default=3.0, metadata=_range(0.0, 1e6))
    max_angle_deg: float = field(default=30.0, metadata=_range(0.0, 180.0))
    min_gap_frames: int = field(default=100, metadata=_range(0, 10**9))
    match_window_s: float = field(default=2.0, metadata=_range(0.0, 1e6))  # Table I tolerance


@dataclass
class RunConfig:
    parts: int = field(default=20, metadata=_range(1, 10000))
    robots: int = field(default=2, metadata=_range(1, 1000))
    trial: int = field(default=0, metadata=_range(0, 10**9))
    seed: int = field(default=0, metadata=_range(0, 2**32 - 1))
    overlap_frames: int = field(default=0, metadata=_range(0, 10**6))


@dataclass
class BagConfig:
    # ROS 2 bag input (mrslam.io.bag): a right image belongs to the left one stamped nearest, within this
    stereo_tolerance_s: float = field(default=0.005, metadata=_range(0.0, 10.0))


@dataclass
class Config:
    vo: VOConfig = field(default_factory=VOConfig)
    place_recognition: PlaceRecognitionConfig = field(default_factory=PlaceRecognitionConfig)
    verification: VerificationConfig = field(default_factory=VerificationConfig)
    backend: BackendConfig = field(default_factory=BackendConfig)
    net: NetConfig = field(default_factory=NetConfig)
    revisits: RevisitConfig = field(default_factory=RevisitConfig)
    run: RunConfig = field(default_factory=RunConfig)
    bag: BagConfig = field(default_factory=BagConfig)

    def to_dict(self) -> dict[str, dict[str, Any]]:
        return dataclasses.asdict(self)

    def to_toml(self) -> str:
        lines = ["# mrslam resolved configuration"]
        for sec, vals in self.to_dict().items():
            lines.append(f"\n[{sec}]")
            for k, v in vals.items():
                lines.append(f"{k} = {_toml_value(v)}")
        return "\n".join(lines) + "\n"

    def save(self, path: str | Path) -> None:
        write_text_atomic(path, self.to_toml())


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def _coerce(value: Any, tp: Any, where: str) -> Any:
    if tp is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false", "1", "0", "yes", "no"):
            return value.lower() in ("true", "1", "yes")
        raise ConfigError(f"{where}: expected true or false, got {value!r}")
    if tp is int:
        if isinstance(value, bool):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        if isinstance(value, int):
            return value
        if isinstance(value, str):
            try:
                return int(value)
            except ValueError:
                pass
        raise ConfigError(f"{where}: expected an integer, got {value!r}")
    if tp is float:
        if isinstance(value, bool):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        if isinstance(value, (int, float)):
            return float(value)
        if isinstance(value, str):
            try:
                return float(value)
            except ValueError:
                pass
        raise ConfigError(f"{where}: expected a number, got {value!r}")
    if tp is str:
        if isinstance(value, str):
            return value
        raise ConfigError(f"{where}: expected a string, got {value!r}")
    raise ConfigError(f"{where}: unsupported type {tp}")  # pragma: no cover


def _set(cfg: Config, section: str, key: str, value: Any, where: str) -> None:
    sections = {f.name: f for f in dataclasses.fields(cfg)}
    if section not in sections:
        raise ConfigError(f"{where}: unknown section [{section}] (known: {', '.join(sections)})")
    sub = getattr(cfg, section)
    hints = typing.get_type_hints(type(sub))
    fields = {f.name: f for f in dataclasses.fields(sub)}
    if key not in fields:
        raise ConfigError(f"{where}: unknown key {section}.{key} (known: {', '.join(fields)})")
    tp = hints[key]
    if isinstance(tp, types.UnionType):  # pragma: no cover - no optional fields yet
        tp = [a for a in typing.get_args(tp) if a is not type(None)][0]
    v = _coerce(value, tp, f"{where}: {section}.{key}")
    meta = fields[key].metadata
    if meta.get("choices") and v not in meta["choices"]:
        raise ConfigError(f"{where}: {section}.{key} = {v!r} is not one of {', '.join(meta['choices'])}")
    lo, hi = meta.get("lo"), meta.get("hi")
    if lo is not None and v < lo or hi is not None and v > hi:
        raise ConfigError(f"{where}: {section}.{key} = {v!r} is outside [{lo}, {hi}]")
    setattr(sub, key, v)


def load_config(path: str | Path | None = None, overrides: list[str] | None = None) -> Config:
    """Defaults, then the TOML file at ``path``, then ``section.key=value`` overrides."""
    cfg = Config()
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"{p}: config file not found")
        try:
            data = tomllib.loads(p.read_text(encoding="utf-8"))
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
            raise ConfigError(f"{p}: not valid TOML ({e})") from None
        for section, vals in data.items():
            if not isinstance(vals, dict):
                raise ConfigError(f"{p}: top-level key {section!r} must be a [section]")
            for key, value in vals.items():
                _set(cfg, section, key, value, str(p))
    for item in overrides or []:
        if "=" not in item or "." not in item.split("=", 1)[0]:
            raise ConfigError(f"override {item!r}: expected section.key=value")
        lhs, value = item.split("=", 1)
        section, key = lhs.strip().split(".", 1)
        _set(cfg, section, key, value.strip(), f"override {item!r}")
    return cfg


# --- which keys the code reads (the test suite checks that every key is read somewhere: tests/conftest.py) ---
# Opt-in: track_reads() swaps the sections' attribute lookup for one that records ``section.key`` when code of
# the project outside this module reads it (not the tests, not dataclasses' own asdict/replace/eq); off, the
# sections are plain dataclasses. MRSLAM_CONFIG_READS=<dir> turns it on at import, so the processes a test
# starts record theirs too: each process appends its keys, one a line as first read, to <dir>/<pid>.reads.

_SOURCES = tuple(os.path.join(os.path.dirname(os.path.dirname(os.path.realpath(__file__))), p) + os.sep
                 for p in ("mrslam", "place_recognition", "backend"))
_THIS = os.path.realpath(__file__)
_reads: set[str] | None = None
_reads_out: Any = None
_counted_files: dict[str, bool] = {}


def config_keys() -> list[str]:
    """Every ``section.key`` of the tree."""
    c = Config()
    return [f"{s.name}.{k.name}" for s in dataclasses.fields(c) for k in dataclasses.fields(getattr(c, s.name))]


def _counts(filename: str) -> bool:
    r = _counted_files.get(filename)
    if r is None:
        p = os.path.realpath(filename)
        r = _counted_files[filename] = p.startswith(_SOURCES) and p != _THIS
    return r


def _tracking_getattribute(self: Any, name: str) -> Any:
    value = object.__getattribute__(self, name)
    key = _TRACKED.get(type(self), {}).get(name)
    if key is not None and _reads is not None and key not in _reads \
            and _counts(sys._getframe(1).f_code.co_filename):
        _reads.add(key)
        if _reads_out is not None:
            _reads_out.write(key + "\n")
            _reads_out.flush()
    return value


_TRACKED: dict[type, dict[str, str]] = {}


def track_reads(out_dir: str | Path | None = None) -> set[str]:
    """Record the keys read from now on in this process (and append them to ``out_dir/<pid>.reads``); returns
    the live set."""
    global _reads, _reads_out
    if _reads is None:
        _reads = set()
        for s in dataclasses.fields(Config):
            cls = type(getattr(Config(), s.name))
            _TRACKED[cls] = {k.name: f"{s.name}.{k.name}" for k in dataclasses.fields(cls)}
            cls.__getattribute__ = _tracking_getattribute
    if out_dir is not None and _reads_out is None:
        _reads_out = open(Path(out_dir) / f"{os.getpid()}.reads", "a", buffering=1, encoding="utf-8")
        for key in sorted(_reads):
            _reads_out.write(key + "\n")
    return _reads


if os.environ.get("MRSLAM_CONFIG_READS"):
    track_reads(os.environ["MRSLAM_CONFIG_READS"])
