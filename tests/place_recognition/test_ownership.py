"""Rendezvous ownership of words, replication of the DII's postings and their hand-off when members change."""

from __future__ import annotations

import numpy as np
import pytest

from place_recognition.errors import PlaceRecognitionError
from place_recognition.ownership import HRW, MOD, Ownership
from tests.place_recognition.test_schemes import _same_place, _tagged, _world


def test_every_word_has_its_replicas_among_the_live_members_after_any_joins_and_deaths():
    rng = np.random.default_rng(3)
    words = np.arange(50_000)
    live = set(range(8))
    o = Ownership(live, 2)
    for _ in range(40):
        if len(live) > 1 and rng.random() < 0.5:
            live.discard(int(rng.choice(sorted(live))))
        else:
            live.add(int(rng.integers(0, 30)))
        new = o.with_members(live)
        O, N = o.owners(words), new.owners(words)
        assert N.shape == (len(words), min(2, len(live)))
        assert np.isin(N, sorted(live)).all() and (N.shape[1] < 2 or (N[:, 0] != N[:, 1]).all())
        # minimal movement: a word keeps its primary unless that member left or a newcomer outranks it
        kept = np.isin(O[:, 0], sorted(live)) & (N[:, 0] == O[:, 0])
        newcomers = sorted(set(new.members.tolist()) - set(o.members.tolist()))
        moved = ~kept & np.isin(O[:, 0], sorted(live))
        assert np.isin(N[moved, 0], newcomers).all()
        o = new


def test_mod_is_the_papers_assignment_and_bad_ownerships_are_errors():
    w = np.arange(1000)
    assert np.array_equal(Ownership(range(7), 1, MOD).primary(w), w % 7)
    with pytest.raises(PlaceRecognitionError, match="mod n"):
        Ownership([0, 2, 3], 1, MOD)
    with pytest.raises(PlaceRecognitionError, match="replicas"):
        Ownership(range(3), 0, HRW)
    with pytest.raises(PlaceRecognitionError, match="at least one member"):
        Ownership([], 2)


def _fleet(replicas, kill=None, n=6, seed=0):
    """Robot r visits places r*6..r*6+5, the last robot revisits robot 0's; robot ``kill`` dies after 3 steps."""
    from place_recognition.schemes import InProcessFleet

    rng = np.random.default_rng(seed)
    frame = _world(rng)
    fleet = InProcessFleet(n, "dii", verify=_same_place, replicas=replicas)
    out, moved, inserted = [], 0, []
    for step in range(6):
        if step == 3 and kill is not None:
            moved = fleet.kill(kill)
        for r in range(n):
            if r == kill and step >= 3:
                continue
            p = step if r == n - 1 else r * 6 + step
            bow = frame(p)
            out.append(fleet.add_keyframe(r, step, float(step), bow, _tagged(p)))
            inserted += [(r, step, int(w)) for w in bow.words]
    fleet.inserted = inserted
    return fleet, out, moved


def test_with_two_replicas_a_dead_robot_loses_no_posting():
    n, dead = 6, 2
    fleet, out, moved = _fleet(2, kill=dead)
    assert moved > 0 and fleet.handoff_bytes == 22 * moved
    # every posting of every inserted keyframe is held by both its live owners, once
    live = [r for r in range(n) if r != dead]
    held = {}
    for r in live:
        rb, fr, _t, w, _v = fleet.services[r].shard.index.postings(np.arange(20000))
        keys = list(zip(rb.tolist(), fr.tolist(), w.tolist(), strict=True))
        assert len(keys) == len(set(keys)), r  # no posting twice
        held[r] = set(keys)
    want = set(fleet.inserted)
    words = np.array(sorted({w for _r, _f, w in want}))
    owners = dict(zip(words.tolist(), fleet.ownership.owners(words).tolist(), strict=True))
    for r in live:
        assert held[r] == {k for k in want if r in owners[k[2]]}, r  # exactly the postings of its words
    # the revisits: found after the death as before it, and as without any death
    last = [r for r in out if r.robot == n - 1]
    assert all(res.matches == [(0, res.frame)] for res in last)
    assert all(r.bytes.get("replication", 0) > 0 for r in out)


def test_without_replicas_a_dead_robot_takes_its_postings_with_it():
    n = 6
    ref = _fleet(1)[1]
    _fleet_, out, moved = _fleet(1, kill=2)
    assert moved == 0
    rs = [(r.robot, r.frame, r.best) for r in out if r.robot == n - 1 and r.frame >= 3]
    full = {(r.robot, r.frame): r.best for r in ref}
    # the scores of the later revisits lost the dead robot's words' contributions
    assert any(best[2] < full[(rob, fr)][2] - 1e-9 for rob, fr, best in rs)


def test_until_the_hand_off_completes_queries_go_to_the_previous_owners():
    """Robot 5 joins a fleet of 0..4 (replicas 2) and revisits robot 0's places before any posting was handed
    to it. Routed by the new owners alone, the words it now owns score nothing (its shard is empty): the
    revisit scores drop. Routed by transitional_owners (the settled holders score, the new owners get
    insert-only copies), the scores are those of a fleet without the join; after the hand-off and settling,
    the new owners alone give them too, and no shard holds a posting twice."""
    from place_recognition.ownership import transitional_owners
    from place_recognition.schemes import InProcessFleet

    n = 6
    words = np.arange(20000)
    old, new = Ownership(range(5), 2), Ownership(range(6), 2)
    O = transitional_owners(old, new, words)
    P = old.owners(words)[:, 0]
    assert np.array_equal(O[:, 0], P)  # every member of the old fleet is alive: its primaries score
    for row in O:
        held = row[row >= 0]
        assert len(held) == len(set(held.tolist()))  # nobody twice
    assert all(set(N.tolist()) <= set(row.tolist()) for N, row in zip(new.owners(words), O, strict=True))
    dead = transitional_owners(old, Ownership([0, 1, 3, 4, 5], 2), words)
    assert not np.isin(dead[:, 0], [2]).any()  # a dead settled primary's words score at its copy's holder

    def run(route: str) -> list[float]:
        rng = np.random.default_rng(0)
        frame = _world(rng)
        fleet = InProcessFleet(n, "dii", verify=_same_place, replicas=2)
        fleet.ownership = old
        for step in range(3):  # robots 0..4 map
            for r in range(5):
                fleet.add_keyframe(r, step, float(step), frame(r * 6 + step), _tagged(r * 6 + step))
        if route != "none":
            fleet.ownership = new
        if route == "transitional":
            for e in fleet.engines:
                e.owners = lambda w: transitional_owners(old, new, w)
        scores = [fleet.add_keyframe(5, 10 + s, 10.0 + s, frame(s), _tagged(s)).best[2] for s in range(3)]
        if route == "transitional":  # the hand-off, then settled: the new owners alone
            for r in range(5):
                for dest, postings in fleet.services[r].handoff(old, new).items():
                    fleet.services[dest].on_postings(postings)
            for e in fleet.engines:
                e.owners = lambda w: new.owners(w)
        scores += [fleet.add_keyframe(5, 20 + s, 20.0 + s, frame(s), _tagged(s)).best[2] for s in range(3)]
        if route == "transitional":
            for r in range(n):
                rb, fr, _t, w, _v = fleet.services[r].shard.index.postings(np.arange(20000))
                keys = list(zip(rb.tolist(), fr.tolist(), w.tolist(), strict=True))
                assert len(keys) == len(set(keys)), r
        return scores

    ref, naive, trans = run("none"), run("new"), run("transitional")
    assert all(a < b - 1e-9 for a, b in zip(naive[:3], ref[:3], strict=True)), (naive, ref)
    assert np.allclose(trans, ref), (trans, ref)


def test_a_verification_whose_candidates_robot_is_gone_goes_to_the_next_candidate():
    """Robots 0 and 1 both map place 7 (robot 0's views closer to the revisit's); robot 0 dies; robot 2's
    revisit finds robot 0's frame best by the replicas' postings, but its full query goes to robot 1's."""
    from place_recognition.schemes import InProcessFleet

    rng = np.random.default_rng(5)
    frame = _world(rng)
    fleet = InProcessFleet(3, "dii", verify=_same_place, replicas=2)
    q = frame(7)
    fleet.add_keyframe(0, 0, 0.0, q, _tagged(7))  # robot 0: the revisit's own words, the best candidate
    fleet.add_keyframe(1, 0, 0.0, frame(7), _tagged(7))
    fleet.add_keyframe(2, 0, 0.0, frame(30), _tagged(30))
    fleet.kill(0)
    res = fleet.add_keyframe(2, 1, 10.0, q, _tagged(7))
    assert res.best[0] == 1 and res.contacted == [1] and res.matches == [(1, 0)]
