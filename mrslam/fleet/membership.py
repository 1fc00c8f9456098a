"""A standalone robot's view of its fleet's membership, as a pure object (events in, actions out, like
:class:`mrslam.fleet.scheduler.ReplayScheduler`): no zenoh, no threads, no clock of its own.

Events: a member's liveliness token appeared or vanished (:meth:`Membership.liveliness`), a member's status
text ("leaving", "handed-off 0,1,3": :meth:`Membership.status`), this robot applied a new membership
(:meth:`Membership.applying`, :meth:`Membership.applied`). Actions: a robot to mark gone or back (its shard
skipped or asked again), a live-member set to apply to the replicated DII (and whether to hand postings
off), whether the hand-off under the current members has settled (:meth:`Membership.settle_due`), the
status text that says this robot's own hand-off is done (:meth:`Membership.announcement`). Every event is
kept in :attr:`Membership.events` (report.json's ``membership``), with the caller's times."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class Apply:
    """Apply the live members ``live`` to the replicated DII; ``handoff``: hand postings on (not when the
    member that left said it was leaving: its words' next owners already hold copies)."""

    live: tuple[int, ...]
    handoff: bool


@dataclass
class Membership:
    robot: int
    n: int
    replicated: bool  # words owned over the live members (replicas >= 2): membership changes are applied
    settle_s: float  # queries go to the previous owners at most this long after a change
    alive: set[int] = field(default_factory=set)
    leaving: set[int] = field(default_factory=set)  # members that announced a graceful departure
    handed: dict[tuple, set[int]] = field(default_factory=dict)  # members -> who said its postings went to them
    applied_members: tuple = ()  # the membership this robot applied last
    changed_at: float = 0.0
    started: bool = False  # (before: the robot has not joined; changes are not applied)
    events: list[dict] = field(default_factory=list)

    def liveliness(self, r: int, alive: bool, t: float) -> tuple[list[int], list[int], Apply | None]:
        """Robot r's liveliness token appeared (``alive``) or vanished at time t: (robots to mark back,
        robots to mark gone, the membership to apply or None)."""
        if not 0 <= r < self.n:
            return [], [], None
        back, gone = [], []
        if alive and r not in self.alive:
            self.alive.add(r)
            self.events.append({"t": t, "robot": r, "event": "joined"})
            back.append(r)
        elif not alive and r in self.alive:
            self.alive.discard(r)
            self.events.append({"t": t, "robot": r, "event": "left" if r in self.leaving else "died"})
            if r != self.robot:
                gone.append(r)
        else:
            return [], [], None
        todo = None
        if self.started and self.replicated:  # (a leaver's words are not re-replicated)
            todo = Apply(tuple(sorted(self.alive)), not (not alive and r in self.leaving))
        return back, gone, todo

    def status(self, sender: int, text: str) -> bool:
        """A member's status text; True when the hand-off may have settled (ask :meth:`settle_due`)."""
        if text == "leaving":
            self.leaving.add(int(sender))
        elif text.startswith("handed-off "):  # "handed-off 0,1,3": its hand-off to those members is done
            members = tuple(int(x) for x in text.split()[1].split(","))
            self.handed[members] = self.handed.get(members, set()) | {int(sender)}
            return True
        return False

    def applying(self, t: float) -> None:
        """A membership change starts being applied at time t (the settle timeout counts from here)."""
        self.changed_at = t

    def applied(self, members: tuple, live, postings: int, t: float) -> None:
        """This robot now owns words under ``members`` (``live`` asked for), ``postings`` handed off."""
        self.applied_members = tuple(members)
        self.events.append({"t": t, "robot": self.robot, "event": "members", "members": list(live),
                            "postings_handed_off": postings})

    def announcement(self) -> str | None:
        """The status text saying this robot's hand-off to the members it applied is done (None: none yet)."""
        m = self.applied_members
        return "handed-off " + ",".join(str(r) for r in m) if m else None

    def settle_due(self, current: tuple, t: float, force: bool = False) -> bool:
        """Whether queries may go by the ``current`` owners alone at time t: every current member handed its
        postings on to them (this robot: once it applied them), or ``settle_s`` passed since the change, or
        ``force``. When it is, the event is recorded."""
        cur = tuple(current)
        done = set(self.handed.get(cur, set())) | ({self.robot} if self.applied_members == cur else set())
        late = t - self.changed_at > self.settle_s
        if done >= set(cur) or force or late:
            self.events.append({"t": t, "robot": self.robot, "event": "settled", "members": list(cur),
                                "waited_for": sorted(set(cur) - done)})
            return True
        return False

    def missing(self) -> list[int]:
        """The members whose liveliness token is not up."""
        return sorted(set(range(self.n)) - self.alive)
