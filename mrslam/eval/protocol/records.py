"""The protocol's records, defined once: a trial's result (a file under OUT/trials/) and the summary
(OUT/protocol.json), from the replays to the statistics, the figures and the report.

Each record writes the JSON it always wrote (``to_dict``: the same keys, in the same order) and reads the
files earlier runs wrote (``from_dict``: a key an older run did not write is None here and absent again when
written back). A field whose metadata says ``optional`` is left out of the JSON when None; one that says
``flat`` is a record whose keys sit beside its parent's (``relative_recall`` and ``relative_recall_correct``
are a :class:`Recall` in memory, two keys of the scheme's result on disk).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from mrslam.errors import FleetError

OPTIONAL = {"optional": True}  # left out of the JSON when None
FLAT = {"optional": True, "flat": True}  # a record written as its parent's keys; left out when None


def _plain(v: Any) -> Any:
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return to_dict(v)
    if isinstance(v, dict):
        return {str(k) if isinstance(k, int) else k: _plain(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_plain(x) for x in v]
    return v


def to_dict(rec) -> dict:
    """A record as the JSON object the protocol writes (int keys of maps, e.g. n, as strings)."""
    out: dict = {}
    for f in dataclasses.fields(rec):
        v = getattr(rec, f.name)
        if v is None and f.metadata.get("optional"):
            continue
        if f.metadata.get("flat"):
            out.update(to_dict(v))
        else:
            out[f.name] = _plain(v)
    return out


def _kwargs(cls, d: dict, skip: tuple[str, ...] = ()) -> dict:
    """The fields of ``cls`` present in ``d`` (the rest keep their defaults)."""
    return {f.name: d[f.name] for f in dataclasses.fields(cls) if f.name in d and f.name not in skip}


# ----------------------------------------------------------------------------- one trial
@dataclass
class Recall:
    """Relative recall against the centralized run (all its verified matches; only those right by ground
    truth); None for a run that does not verify (query_all)."""

    relative_recall: float | None
    relative_recall_correct: float | None


@dataclass
class SchemeTrial:
    """One scheme's (or variant's) replay in one trial: ``trials/nNN_tKK.json``'s ``schemes[name]``.
    ``bytes_per_query``: mean bytes per add-query by message type and ``total``; ``backend``: per closure
    weighting, :func:`mrslam.eval.report.align_records`; ``t_ld_ms``, ``t_rcs_ms``: None but in timed
    trials. ``t_lp_ms``, ``verifications_per_query``, ``closure_errors``: None in files of older runs."""

    queries: int
    bytes_per_query: dict[str, float]
    full_queries_per_query: float
    matches: int
    intra_matches: int
    matches_correct: int
    memory_per_robot_bytes: list[int]
    memory_mean_bytes: float
    t_rgv_mean_ms: float | None
    verifications: int
    replay_s: float
    t_lp_ms: float | None = field(default=None, metadata=OPTIONAL)
    verifications_per_query: float | None = field(default=None, metadata=OPTIONAL)
    backend: dict = field(default_factory=dict)
    by_viewpoint_angle: dict = field(default_factory=dict)
    closure_errors: dict | None = field(default=None, metadata=OPTIONAL)  # m, deg, keys: eval.report's
    t_ld_ms: float | None = None
    t_rcs_ms: float | None = None
    closure_scale_error: dict | None = field(default=None, metadata=OPTIONAL)  # monocular robots only
    recall: Recall | None = field(default=None, metadata=FLAT)  # (absent without a centralized run)

    @classmethod
    def from_dict(cls, d: dict) -> SchemeTrial:
        rec = cls(**_kwargs(cls, d, ("recall",)))
        if "relative_recall" in d:
            rec.recall = Recall(d["relative_recall"], d.get("relative_recall_correct"))
        return rec

    @property
    def relative_recall(self) -> float | None:
        return self.recall.relative_recall if self.recall else None

    @property
    def relative_recall_correct(self) -> float | None:
        return self.recall.relative_recall_correct if self.recall else None


@dataclass
class TrialRecord:
    """One (n, trial): ``trials/nNN_tKK.json``. ``same_parts_as_trial``: a copy of that trial's result (its
    parts were drawn again). ``t_lp_ms``, ``timed``, ``verification_cache``, ``sweep_scores``: None in files
    of older runs."""

    n: int
    trial: int
    parts: list[int]
    keyframes: int
    schemes: dict[str, SchemeTrial]
    t_lp_ms: float | None = field(default=None, metadata=OPTIONAL)
    timed: bool | None = field(default=None, metadata=OPTIONAL)
    verification_cache: dict | None = field(default=None, metadata=OPTIONAL)
    sweep_scores: dict | None = field(default=None, metadata=OPTIONAL)
    same_parts_as_trial: int | None = field(default=None, metadata=OPTIONAL)

    @property
    def copied(self) -> bool:
        return self.same_parts_as_trial is not None

    def to_dict(self) -> dict:
        return to_dict(self)

    @classmethod
    def from_dict(cls, d: dict, where: str = "a trial") -> TrialRecord:
        """``where``: the file, for the error when ``d`` is not a trial's result."""
        try:
            kw = _kwargs(cls, d, ("schemes",))
            return cls(**kw, schemes={k: SchemeTrial.from_dict(v) for k, v in d["schemes"].items()})
        except (KeyError, TypeError, AttributeError) as e:
            raise FleetError(f"{where}: not a protocol trial's result ({type(e).__name__}: {e})") from None


# ----------------------------------------------------------------------------- the summary
@dataclass
class BackendSummary:
    """The back end on one weighting's closures: decisions summed over the trials, aligned ATE over them."""

    closures: int
    accepted: int
    accepted_wrong: int
    rejected_right: int
    aligned_fraction: float
    ate_aligned_m_mean: float | None
    ate_aligned_m_max: float | None
    ate_aligned_sim3_m_mean: float | None
    ate_aligned_sim3_m_max: float | None
    # the keyframes in the world's component over all keyframes, all trials pooled (None: trials recorded before)
    aligned_keyframe_fraction: float | None = None


@dataclass
class ClosureErrorSummary:
    """Accepted verifications of all trials pooled: their number and median error against ground truth."""

    accepted_verifications: int
    closure_error_median_m: float
    closure_error_median_deg: float


@dataclass
class Matched:
    """The closures a scheme and the reference both accepted (same keyframe pair, same trial): their number
    and the ratio of the two medians (None: the reference's median is 0)."""

    matched_closures: int
    closure_error_matched_ratio: float | None


@dataclass
class AngleBin:
    """Verifications in one viewpoint-angle bin, summed over the trials (the errors: medians over trials)."""

    verifications: int
    accepted: int
    right: int
    median_err_m: float | None
    median_err_deg: float | None


@dataclass
class ScaleErrorSummary:
    """Monocular closures' |relative scale error|, every trial's closures pooled."""

    closures: int
    median_abs: float
    p90_abs: float
    within_5pct: float
    max_abs: float


@dataclass
class SummaryRow:
    """One scheme at one n over its trials: ``protocol.json``'s ``schemes[name][n]``."""

    trials: int
    bytes_per_query: float
    bytes_by_type: dict[str, float]
    relative_recall_mean: float | None
    relative_recall_min: float | None
    relative_recall_max: float | None
    relative_recall_correct_mean: float | None
    relative_recall_correct_min: float | None
    memory_per_robot_mb: float
    t_rgv_ms: float | None
    t_lp_ms: float
    verifications_per_query: float
    t_ld_ms: float | None
    t_rcs_ms: float | None
    timed_trials: int
    backend: dict[str, BackendSummary]
    errors: ClosureErrorSummary | None = field(default=None, metadata=FLAT)
    by_viewpoint_angle: dict[str, AngleBin] | None = field(default=None, metadata=OPTIONAL)
    closure_scale_error: ScaleErrorSummary | None = field(default=None, metadata=OPTIONAL)
    matched: Matched | None = field(default=None, metadata=FLAT)  # set by summary.matched_errors


@dataclass
class PooledAccuracy:
    """A scheme's median closure error over the reference's, every n's distinct draws pooled."""

    trials: int
    closures: int
    ref_closures: int
    own_ratio: float | None
    matched_closures: int
    matched_ratio: float
    matched_ratio_90: list[float]


@dataclass
class ProtocolSummary:
    """``protocol.json``: per scheme and n its :class:`SummaryRow`; the run's fields (sequence .. replay time)
    are None until :func:`mrslam.eval.protocol.run.run_protocol` sets them."""

    robots: list[int]
    schemes: dict[str, dict[int, SummaryRow]]
    accuracy_pooled: dict[str, PooledAccuracy]
    query_all_over_dii: dict[int, float] | None = field(default=None, metadata=OPTIONAL)
    sequence: str | None = field(default=None, metadata=OPTIONAL)
    root: str | None = field(default=None, metadata=OPTIONAL)
    parts: int | None = field(default=None, metadata=OPTIONAL)
    trials: int | None = field(default=None, metadata=OPTIONAL)
    seed: int | None = field(default=None, metadata=OPTIONAL)
    mono: bool | None = field(default=None, metadata=OPTIONAL)
    wall_s: float | None = field(default=None, metadata=OPTIONAL)
    paper: dict[str, str] | None = field(default=None, metadata=OPTIONAL)
    replay_worker_s: float | None = field(default=None, metadata=OPTIONAL)

    def to_dict(self) -> dict:
        return to_dict(self)
