"""Place-recognition matches of a run compared with a reference run (the paper's Table I).

A match is a verified inter-robot closure: (query robot, its keyframe's time) <-> (candidate robot, its
keyframe's time). Matches are symmetrised (a <-> b is b <-> a); a match counts as found by the other run
when that run has a match between the same two robots with both times within ``window_s`` (2 s in the
paper) of it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Match:
    robot_a: int
    t_a: float
    robot_b: int
    t_b: float

    def canonical(self) -> Match:
        if (self.robot_a, self.t_a) <= (self.robot_b, self.t_b):
            return self
        return Match(self.robot_b, self.t_b, self.robot_a, self.t_a)


def _covered(m: Match, others: list[Match], window_s: float) -> bool:
    for o in others:
        if {o.robot_a, o.robot_b} != {m.robot_a, m.robot_b}:
            continue
        if o.robot_a == m.robot_a and abs(o.t_a - m.t_a) <= window_s and abs(o.t_b - m.t_b) <= window_s:
            return True
        if o.robot_a == m.robot_b and abs(o.t_a - m.t_b) <= window_s and abs(o.t_b - m.t_a) <= window_s:
            return True
    return False


def relative_recall(test: list[Match], reference: list[Match], window_s: float = 2.0) -> float:
    """Share of the reference's matches that the test run also found (nan when the reference has none)."""
    ref = sorted({m.canonical() for m in reference}, key=lambda m: (m.robot_a, m.t_a, m.robot_b, m.t_b))
    if not ref:
        return float("nan")
    return float(np.mean([_covered(m, test, window_s) for m in ref]))


def relative_precision(test: list[Match], reference: list[Match], window_s: float = 2.0) -> float:
    """Share of the test run's matches that the reference also has (nan when the test run has none)."""
    return relative_recall(reference, test, window_s)


def matches_of(add_results: list[dict], kf_time: dict[tuple[int, int], float], missing: list | None = None,
               intra: bool = False) -> list[Match]:
    """Accepted inter-robot verifications of a run's add-query records (``QueryResult.to_dict``), as the
    paper counts them; ``intra``: a robot's matches with its own keyframes instead. A match whose keyframe
    is not in ``kf_time`` (e.g. of a robot that died before its map reached the disk) is left out, and its
    (robot, keyframe) pair appended to ``missing`` when given."""
    out = []
    for r in add_results:
        for v in r.get("verifications", []):
            if not v["accepted"] or (v["cand_robot"] == r["robot"]) != intra:
                continue
            qa, cb = (r["robot"], r["kf"]), (v["cand_robot"], v["cand_kf"])
            if qa in kf_time and cb in kf_time:
                out.append(Match(qa[0], kf_time[qa], cb[0], kf_time[cb]))
            elif missing is not None:
                missing.append((qa, cb))
    return out
