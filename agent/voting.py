"""Pure agreement rules: which nodes the swarm excludes, from the ballots of one epoch.

No I/O and no clock: ballots, epochs and the set of live members are passed in. Every agent runs the
same rule on the ballots it received (its own included) and reaches its own verdict; there is no
leader and no verdict message.

The rule
========

For epoch ``e`` let ``L`` be the live members when the epoch is closed (nodes whose liveliness token
is present — a node whose token was deleted has left and is not a voter), ``X`` the set excluded
before the epoch, and for a candidate node ``x`` let ``E(x) = (L - X) - {x}``: its *eligible voters*.

- A ballot counts only if its voter is in ``L - X`` (excluded nodes' and non-members' ballots do not
  count). A voter naming itself is ignored. One ballot per voter and epoch: **the last one received
  wins** (a voter may revise its ballot as more ranges arrive).
- **Standing ballots**: a voter with no ballot for ``e`` votes with its latest ballot of an earlier epoch
  ``e'``, if ``e - e' <= stand_epochs`` (:attr:`VotingConfig.stand_epochs`; 0 turns this off). Voters
  send a ballot only when what they name changes, and again at least every few epochs (the agent's
  ``ballot_refresh_epochs``), instead of one per epoch: the swarm's ballot traffic shrinks several times
  over while nothing changes, and a ballot that arrives after its epoch was closed still stands for the
  following epochs.
- ``votes(x)`` is the number of counted ballots naming ``x``; ``support[x] = (votes(x), |E(x)|)``.
- **Exclusion**: ``x`` not in ``X`` is excluded in ``e`` iff ``3 * votes(x) > 2 * |E(x)|`` — strictly
  more than two thirds of its eligible voters name it. Voters that sent nothing still count in
  ``|E(x)|``. With no eligible voter nobody is excluded.
- **Re-admission (hysteresis)**: an excluded ``x`` is still voted on. Epoch ``e`` is *clean* for it iff
  ``3 * votes(x) <= |E(x)|`` — at most one third of its eligible voters name it. ``x`` is re-admitted at
  the end of its ``readmit_after``-th consecutive clean epoch. An epoch that is not clean (support
  above one third) restarts the count, and so does a gap in the closed epochs (an epoch that was
  never closed gives no evidence).
- All decisions of one epoch use the excluded set from before the epoch, so they do not depend on the
  order in which candidates are examined; a node excluded in ``e`` stops voting from ``e + 1``, a node
  re-admitted in ``e`` votes again from ``e + 1``.

Guarantees
==========

Assume honest voters never name an honest node. Then, for the ballots an agent received:

- **Safety**: ``f`` lying voters can exclude an honest node ``x`` only if they are more than two thirds
  of ``E(x)``. With ``N >= 3f + 1`` live nodes of which at most ``f`` lie, by induction over epochs no
  honest node is ever excluded: ``|E(x)| >= N - 1 >= 3f`` so ``3 * votes(x) <= 3f < 2 * |E(x)|``. A lost
  or late ballot leaves the voter's previous ballot standing (for at most ``stand_epochs``) or removes
  its vote: it can delay a decision by up to the refresh interval, and it cannot make an honest voter
  name a node it never named while that node was faulty.
- **Liveness**: if every honest voter in ``E(x)`` names ``x`` and the honest voters are more than two
  thirds of ``E(x)``, ``x`` is excluded whatever the others do (silent, lying, voting the opposite). With
  ``N >= 3f + 1`` and ``x`` one of the ``f`` faulty nodes this holds: at least ``2f + 1`` honest voters
  among at most ``3f`` eligible ones.
- **Re-admission**: ``f <= |E(x)| / 3`` liars cannot keep a repaired node out: their votes alone leave
  every epoch clean.

Limits
======

- This is not consensus. Agents tally what they received with their own membership view; message
  loss, ballots arriving after the epoch was closed or different liveliness views can make two agents'
  verdicts differ for an epoch. The rule converges when the inputs do.
- Silent voters count against exclusion: if more than a third of ``E(x)`` are live but silent (e.g. a
  frozen process until its liveliness lease expires), nobody can be excluded until they leave. A voter
  frozen with a standing ballot keeps voting it for up to ``stand_epochs``.
- A voter's ballot that stops naming a repaired node may be lost: its earlier ballot naming the node then
  stands until the voter's next ballot (the refresh interval), which delays re-admission by as much.
- The guarantees are relative to the current eligible set: as nodes leave or are excluded it shrinks,
  and ``f`` liars become a larger fraction of it.
- Nothing here authenticates voters. The shell must bind each ballot to its sender (``voter`` equal to
  the node id in the key it arrived on) and membership must be controlled (Zenoh access control,
  per-node TLS certificates), otherwise one node can vote under many names (a Sybil attack).
- Names are counted, scores are not; the rule is only as good as the honest voters' detectors.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from collections.abc import Set as AbstractSet
from dataclasses import dataclass, field
from enum import Enum, unique

from protocol.messages import Ballot


def is_exclusion_support(votes: int, eligible: int) -> bool:
    """True when ``votes`` out of ``eligible`` voters is strictly more than two thirds (exclusion)."""
    return eligible > 0 and 3 * votes > 2 * eligible


def is_clean_support(votes: int, eligible: int) -> bool:
    """True when ``votes`` out of ``eligible`` voters is at most one third (a clean epoch)."""
    return 3 * votes <= eligible


def max_tolerated_liars(voters: int) -> int:
    """The largest ``f`` with ``voters >= 3f + 1``: how many lying voters the rule tolerates."""
    return max(0, (voters - 1) // 3)


READMIT_AFTER = 2
"""Consecutive clean epochs before an excluded node is re-admitted, unless configured otherwise."""


@dataclass(frozen=True, slots=True)
class VotingConfig:
    """Parameters of the agreement rule and of the ballot buffer of :class:`Tally`."""

    readmit_after: int = READMIT_AFTER
    """Consecutive clean epochs after which an excluded node is re-admitted (>= 1)."""
    future_epochs: int = 2
    """Ballots are kept for the open epoch and this many epochs after it (>= 0); later ones are dropped.
    Absorbs small differences between the agents' epoch clocks."""
    max_ballots_per_epoch: int = 1024
    """Most distinct voters kept for one epoch (>= 1); bounds memory against ballot floods (and the number
    of voters whose standing ballot is kept)."""
    stand_epochs: int = 10
    """A voter's latest ballot counts for it in up to this many later epochs in which it sent none (>= 0;
    0: a ballot counts only in its own epoch)."""

    def __post_init__(self) -> None:
        if self.readmit_after < 1:
            raise ValueError(f"readmit_after must be >= 1, got {self.readmit_after}")
        if self.future_epochs < 0:
            raise ValueError(f"future_epochs must be >= 0, got {self.future_epochs}")
        if self.max_ballots_per_epoch < 1:
            raise ValueError(f"max_ballots_per_epoch must be >= 1, got {self.max_ballots_per_epoch}")
        if self.stand_epochs < 0:
            raise ValueError(f"stand_epochs must be >= 0, got {self.stand_epochs}")


@unique
class BallotDisposition(Enum):
    """What happened to a ballot; :attr:`Tally.counters` counts ballots by disposition."""

    ACCEPTED = "accepted"
    """Stored for its epoch (first ballot of this voter for that epoch)."""
    REPLACED = "replaced"
    """Stored for its epoch, replacing an earlier ballot of the same voter (last wins)."""
    LATE = "late"
    """Dropped: its epoch is already closed."""
    EARLY = "early"
    """Dropped: its epoch is more than ``future_epochs`` after the open epoch."""
    OVERFLOW = "overflow"
    """Dropped: its epoch already holds ``max_ballots_per_epoch`` voters."""
    SKIPPED = "skipped"
    """Not counted: stored for an epoch that was jumped over and never closed (it stands for later epochs)."""
    COUNTED = "counted"
    """At close: the ballot counted."""
    STANDING = "standing"
    """At close: a voter without a ballot for the epoch voted with its latest earlier ballot."""
    NOT_LIVE = "not_live"
    """At close: ignored, its voter is not a live member."""
    EXCLUDED_VOTER = "excluded_voter"
    """At close: ignored, its voter was excluded."""


@dataclass(frozen=True, slots=True)
class Verdict:
    """The outcome of one epoch."""

    epoch: int
    """The epoch decided."""
    excluded: frozenset[str]
    """Nodes excluded after this epoch."""
    newly_excluded: frozenset[str]
    """Nodes excluded in this epoch that were not excluded before."""
    readmitted: frozenset[str]
    """Nodes excluded before this epoch and re-admitted in it."""
    support: dict[str, tuple[int, int]] = field(hash=False)
    """Every node named by a counted ballot or excluded before: ``(votes, eligible voters)``."""
    clean_runs: dict[str, int] = field(hash=False)
    """Every node still excluded: its current run of consecutive clean epochs (0 for newly excluded)."""
    counted_voters: frozenset[str]
    """Voters whose ballots counted."""


def decide(
    epoch: int,
    ballots: Mapping[str, Iterable[str]],
    live: AbstractSet[str],
    excluded_before: AbstractSet[str] = frozenset(),
    clean_runs_before: Mapping[str, int] | None = None,
    readmit_after: int = READMIT_AFTER,
) -> Verdict:
    """Apply the rule of the module docstring to one epoch.

    Args:
        epoch: the epoch decided (only copied into the verdict).
        ballots: voter id -> node ids the voter named in this epoch (one ballot per voter).
        live: the live members when the epoch closes.
        excluded_before: nodes excluded before this epoch.
        clean_runs_before: excluded node -> consecutive clean epochs so far (missing means 0).
        readmit_after: clean epochs needed for re-admission (>= 1).

    Returns:
        The verdict, including the clean-run counts to pass to the next epoch.
    """
    if readmit_after < 1:
        raise ValueError(f"readmit_after must be >= 1, got {readmit_after}")
    excluded_before = frozenset(excluded_before)
    runs_before = clean_runs_before or {}
    voting_members = frozenset(live) - excluded_before

    named: dict[str, set[str]] = {}
    for voter, names in ballots.items():
        if voter in voting_members:
            named[voter] = set(names) - {voter}

    votes: dict[str, int] = dict.fromkeys(excluded_before, 0)
    for names in named.values():
        for node in names:
            votes[node] = votes.get(node, 0) + 1

    support: dict[str, tuple[int, int]] = {}
    newly_excluded: set[str] = set()
    readmitted: set[str] = set()
    clean_runs: dict[str, int] = {}
    for node, count in votes.items():
        eligible = len(voting_members) - (1 if node in voting_members else 0)
        support[node] = (count, eligible)
        if node not in excluded_before:
            if is_exclusion_support(count, eligible):
                newly_excluded.add(node)
                clean_runs[node] = 0
        else:
            run = runs_before.get(node, 0) + 1 if is_clean_support(count, eligible) else 0
            if run >= readmit_after:
                readmitted.add(node)
            else:
                clean_runs[node] = run

    return Verdict(
        epoch=epoch,
        excluded=(excluded_before - readmitted) | newly_excluded,
        newly_excluded=frozenset(newly_excluded),
        readmitted=frozenset(readmitted),
        support=support,
        clean_runs=clean_runs,
        counted_voters=frozenset(named),
    )


class Tally:
    """Collects ballots per epoch and closes epochs with :func:`decide`, keeping the excluded set.

    Epochs are closed in increasing order. Ballots are kept for the open epoch (the next one to be
    closed) and up to ``config.future_epochs`` after it; ballots for closed epochs are late: they do not
    count for their epoch, but one newer than the voter's standing ballot replaces it. The shell feeds
    every received ballot (its own included) to :meth:`add_ballot` and calls :meth:`close_epoch` once per
    epoch with its current liveliness view.
    """

    def __init__(self, config: VotingConfig | None = None, first_epoch: int = 0) -> None:
        """Args:
        config: rule parameters (defaults when None).
        first_epoch: the first epoch that will be closed; earlier ballots are late (>= 0).
        """
        if first_epoch < 0:
            raise ValueError(f"first_epoch must be >= 0, got {first_epoch}")
        self.config = config if config is not None else VotingConfig()
        self._open = first_epoch
        self._ballots: dict[int, dict[str, tuple[str, ...]]] = {}
        self._standing: dict[str, tuple[int, tuple[str, ...]]] = {}
        """Voter -> (epoch, names) of its latest ballot for a closed epoch."""
        self._excluded: frozenset[str] = frozenset()
        self._clean_runs: dict[str, int] = {}
        self._counters: dict[BallotDisposition, int] = dict.fromkeys(BallotDisposition, 0)
        self._last_verdict: Verdict | None = None

    @property
    def open_epoch(self) -> int:
        """The next epoch to be closed."""
        return self._open

    @property
    def excluded(self) -> frozenset[str]:
        """Nodes currently excluded."""
        return self._excluded

    @property
    def clean_runs(self) -> dict[str, int]:
        """Currently excluded node -> its run of consecutive clean epochs (a copy)."""
        return dict(self._clean_runs)

    @property
    def last_verdict(self) -> Verdict | None:
        """The verdict of the last closed epoch, None before the first close."""
        return self._last_verdict

    @property
    def counters(self) -> dict[BallotDisposition, int]:
        """Ballots seen so far by disposition (a copy)."""
        return dict(self._counters)

    def ballots(self, epoch: int) -> dict[str, tuple[str, ...]]:
        """Voter -> node ids named, for the ballots that would count for ``epoch`` if it closed now: those
        held for it and the standing ballots of the other voters (empty once it is closed)."""
        if epoch < self._open:
            return {}
        held = dict(self._standing_for(epoch))
        held.update(self._ballots.get(epoch, {}))
        return held

    def _standing_for(self, epoch: int) -> dict[str, tuple[str, ...]]:
        limit = self.config.stand_epochs
        return {
            voter: names
            for voter, (since, names) in self._standing.items()
            if since < epoch and epoch - since <= limit
        }

    def holds_ballots_from(self, epoch: int, voters: AbstractSet[str]) -> bool:
        """True when a ballot of every one of ``voters`` is held for ``epoch``."""
        held = self._ballots.get(epoch, {})
        return len(held) >= len(voters) and voters <= held.keys()

    def add_ballot(self, ballot: Ballot) -> BallotDisposition:
        """Store ``ballot`` for its epoch, or drop it; returns (and counts) what happened."""
        epoch = ballot.epoch
        if epoch < self._open:
            disposition = BallotDisposition.LATE
            standing = self._standing.get(ballot.voter)
            if standing is None or standing[0] < epoch:
                self._stand(ballot.voter, epoch, tuple(s.node for s in ballot.suspects))
        elif epoch > self._open + self.config.future_epochs:
            disposition = BallotDisposition.EARLY
        else:
            held = self._ballots.setdefault(epoch, {})
            if ballot.voter in held:
                disposition = BallotDisposition.REPLACED
            elif len(held) >= self.config.max_ballots_per_epoch:
                disposition = BallotDisposition.OVERFLOW
            else:
                disposition = BallotDisposition.ACCEPTED
            if disposition is not BallotDisposition.OVERFLOW:
                held[ballot.voter] = tuple(s.node for s in ballot.suspects)
        self._counters[disposition] += 1
        return disposition

    def _stand(self, voter: str, epoch: int, names: tuple[str, ...]) -> None:
        standing = self._standing
        if voter not in standing and len(standing) >= self.config.max_ballots_per_epoch:
            del standing[min(standing, key=lambda v: standing[v][0])]
        standing[voter] = (epoch, names)

    def close_epoch(self, epoch: int, live_members: AbstractSet[str]) -> Verdict:
        """Decide ``epoch`` from the ballots held for it and the live members, and open the next epoch.

        Closing a later epoch than :attr:`open_epoch` jumps over the epochs in between: their ballots
        do not count for them (``SKIPPED``; they stand for the later epochs) and every excluded node's
        clean run restarts.

        Raises:
            ValueError: ``epoch`` is earlier than :attr:`open_epoch` (already closed).
        """
        if epoch < self._open:
            raise ValueError(f"epoch {epoch} is already closed (open epoch is {self._open})")
        if epoch > self._open:
            for skipped in range(self._open, epoch):
                dropped = self._ballots.pop(skipped, {})
                self._counters[BallotDisposition.SKIPPED] += len(dropped)
                for voter, names in dropped.items():  # still the voters' latest word
                    self._stand(voter, skipped, names)
            self._clean_runs = dict.fromkeys(self._clean_runs, 0)

        held = self._ballots.pop(epoch, {})
        standing = {v: names for v, names in self._standing_for(epoch).items() if v not in held}
        verdict = decide(
            epoch,
            {**standing, **held},
            live_members,
            self._excluded,
            self._clean_runs,
            self.config.readmit_after,
        )
        for voter in held:
            if voter in verdict.counted_voters:
                self._counters[BallotDisposition.COUNTED] += 1
            elif voter in live_members:
                self._counters[BallotDisposition.EXCLUDED_VOTER] += 1
            else:
                self._counters[BallotDisposition.NOT_LIVE] += 1
        self._counters[BallotDisposition.STANDING] += sum(1 for v in standing if v in verdict.counted_voters)
        for voter, names in held.items():
            self._stand(voter, epoch, names)

        self._excluded = verdict.excluded
        self._clean_runs = dict(verdict.clean_runs)
        self._open = epoch + 1
        self._last_verdict = verdict
        return verdict
