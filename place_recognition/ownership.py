"""Who owns which vocabulary word in a fleet whose members change: rendezvous (highest-random-weight) hashing.

Every (word, member) pair gets a pseudo-random weight; a word's owners are the ``replicas`` live members of
highest weight, the first of them its primary (the one that scores its partial queries; the others hold
copies of its postings). A member that leaves only moves the words it owned (each to the next member in that
word's order), one that joins only takes the words it now ranks in the top ``replicas`` for: the minimal
movement that hand-off relies on. With one replica and the fixed membership 0..n-1, :data:`MOD` is the
paper's own assignment, h(w) = w mod n.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from place_recognition.errors import PlaceRecognitionError

HRW, MOD = "hrw", "mod"
_M1, _M2 = np.uint64(0xBF58476D1CE4E5B9), np.uint64(0x94D049BB133111EB)


def _mix(x: np.ndarray) -> np.ndarray:
    """splitmix64's finaliser: a well-spread 64-bit hash of 64-bit integers (vectorised)."""
    with np.errstate(over="ignore"):
        x = (x ^ (x >> np.uint64(30))) * _M1
        x = (x ^ (x >> np.uint64(27))) * _M2
        return x ^ (x >> np.uint64(31))


class Ownership:
    """The owners of words among ``members`` (robot ids), ``replicas`` each (fewer when fewer members)."""

    def __init__(self, members: Iterable[int], replicas: int = 1, mode: str = HRW):
        self.members = np.array(sorted({int(m) for m in members}), np.int64)
        if not len(self.members):
            raise PlaceRecognitionError("ownership: a fleet needs at least one member")
        if replicas < 1:
            raise PlaceRecognitionError(f"ownership: replicas must be >= 1, got {replicas}")
        if mode not in (HRW, MOD):
            raise PlaceRecognitionError(f"ownership: mode must be {HRW!r} or {MOD!r}, got {mode!r}")
        if mode == MOD and (replicas != 1 or not np.array_equal(self.members, np.arange(len(self.members)))):
            raise PlaceRecognitionError("ownership: w mod n needs one replica and the members 0..n-1")
        self.replicas, self.mode = int(replicas), mode
        self.r = min(self.replicas, len(self.members))
        self._salt = _mix(self.members.astype(np.uint64) + np.uint64(0x9E3779B97F4A7C15))

    def with_members(self, members: Iterable[int]) -> Ownership:
        return Ownership(members, self.replicas, self.mode)

    def owners(self, words) -> np.ndarray:
        """(W, r) owner ids of each word, primary first."""
        w = np.asarray(words, dtype=np.int64)
        if self.mode == MOD:
            return (w % len(self.members))[:, None]
        h = _mix(w.astype(np.uint64)[:, None] ^ self._salt[None, :])
        keys = (h >> np.uint64(11)).astype(np.int64)  # 53 bits: exact, ties (rare) broken by member order
        return self.members[np.argsort(-keys, axis=1, kind="stable")[:, : self.r]]

    def primary(self, words) -> np.ndarray:
        return self.owners(words)[:, 0]

    def __call__(self, words, _n: int = 0) -> np.ndarray:
        """As a :data:`place_recognition.dii.Owner`: the primary owners (``n`` is ignored)."""
        return self.primary(words)


def transitional_owners(settled: Ownership, current: Ownership, words) -> np.ndarray:
    """Owners of ``words`` while a hand-off from the ``settled`` membership to the ``current`` one is under
    way: (W, r + 1), column 0 the word's scoring owner, the others insert-only holders (-1: none).

    Until every member has handed its postings on, a word's postings are still where the settled membership
    put them: its scoring owner is its settled primary among the current members (a dead one's words fall to
    the next settled holder, which has the copies); the current owners hold new postings from now on, so they
    get insert-only copies (not the scoring owner twice)."""
    T = current.owners(words)
    alive = np.intersect1d(settled.members, current.members)
    S = settled.with_members(alive) if len(alive) else current
    P = S.owners(words)[:, 0]
    T = np.where(T == P[:, None], -1, T)
    return np.concatenate([P[:, None], T], axis=1)
