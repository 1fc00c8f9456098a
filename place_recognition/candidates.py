"""Candidate selection at the robot that receives the full query (DBoW2 style).

The querier sends, with the full query, the reference score s_ref of the query
against its own previous keyframe. The receiving robot scores its own frames,
normalises by s_ref (eta = s / s_ref), keeps frames with eta >= alpha and
s >= min_score, groups temporally adjacent survivors into islands (gaps up
to ``island_gap_s``) and returns the best frame of each island, best island
first. Islands are ranked by their best score (``rank="max"``, default) or,
as in DBoW2, by the sum of their scores (``rank="sum"``). With keyframes
dense in time, the sum favours long stretches of weak similarity over a short
true match: on the real RTAB-Map corridor (second pass against the first)
the sum ranks a ground-truth match first for about half of the queries, the
maximum for nearly all of them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from place_recognition.bow import BowVector
from place_recognition.index import Exclusion, InvertedIndex


@dataclass(frozen=True)
class Candidate:
    robot: int
    frame: int
    t: float
    score: float
    island_score: float
    island: tuple[int, int]  # first and last frame of the island


def select_candidates(index: InvertedIndex, bow: BowVector, ref_score: float = 0.0,
                      exclusion: Exclusion | None = None, alpha: float = 0.3, min_score: float = 0.0,
                      island_gap_s: float = 1.0, max_candidates: int = 3, rank: str = "max") -> list[Candidate]:
    if len(index) == 0 or len(bow) == 0:
        return []
    s = index.scores(bow.words, bow.weights)
    ok = index.mask(exclusion) & (s > min_score) & (s > 0)
    if ref_score > 0:
        ok &= s / ref_score >= alpha
    idx = np.flatnonzero(ok)
    if len(idx) == 0:
        return []
    robots, frames, times = index.robots[idx], index.frames[idx], index.times[idx]
    order = np.lexsort((times, robots))
    idx, robots, times, frames = idx[order], robots[order], times[order], frames[order]
    new_island = np.ones(len(idx), bool)
    new_island[1:] = (robots[1:] != robots[:-1]) | (np.diff(times) > island_gap_s)
    labels = np.cumsum(new_island) - 1
    isl_score = np.bincount(labels, weights=s[idx])
    if rank == "sum":
        key = isl_score
    elif rank == "max":
        key = np.full(len(isl_score), -np.inf)
        np.maximum.at(key, labels, s[idx])
    else:
        raise ValueError(f"candidate selection: rank must be 'max' or 'sum', got {rank!r}")
    out = []
    for lab in np.lexsort((-isl_score, -key))[:max_candidates]:
        members = np.flatnonzero(labels == lab)
        best = members[np.argmax(s[idx[members]])]
        out.append(Candidate(int(robots[best]), int(frames[best]), float(times[best]), float(s[idx[best]]),
                             float(isl_score[lab]), (int(frames[members].min()), int(frames[members].max()))))
    return out
