"""The agent core, sans-IO: one robot's range table, estimation frames, ballots and tally.

:class:`AgentCore` owns no socket, no clock and no task. The shell (:mod:`agent.node`) hands it raw
payloads with the key they arrived on, its own radio measurements, membership changes and the current
time, and performs the :data:`Action` values it gets back (publish a report or a ballot; frames and
verdicts are handed out for logging and recording). Everything that can be wrong with a received message
is counted in :attr:`AgentCore.counters` and dropped; nothing a peer sends can raise out of the core.

Schedule
========

With frame period ``P`` (:attr:`AgentConfig.frame` ``.period_s``, default 0.1 s) and phase ``phi``
(:attr:`AgentConfig.frame_phase_s`, default 0.02 s), frame slot ``k`` is due at ``k * P + phi``. All
agents of a swarm share a time base (wall clock, or the simulator's clock), so they run their frames in
the same slots. The phase keeps frames away from the slot boundaries, where simulated and TDMA radios
deliver their rounds: a round that ends at ``k * P`` has reached every agent when the frame at
``k * P + phi`` looks at the range table.

A voting epoch is ``epoch_frames`` consecutive slots (default 1): epoch ``e`` holds slots
``e * epoch_frames .. (e + 1) * epoch_frames - 1``. At its first frame in an epoch the agent casts its
ballot for that epoch — the nodes its own estimator excluded in that frame or in the
``suspect_hold_frames - 1`` frames before (default 1: that frame only; None holds 3 frames with
per-frame estimation, whose estimator sometimes explains a large node fault as two or three bad links of
that node for a frame or two) — into its own tally, and
publishes it when the nodes it names changed or ``ballot_refresh_epochs`` epochs (default 5) passed since
it last published one; in the epochs between, the peers count its last ballot for it (standing ballots,
:mod:`agent.voting`). The epoch is closed as soon as a ballot for it from every live, non-excluded member
is in, and at the latest ``ballot_wait_s`` after the epoch's first frame slot (default: at the next frame
slot); the tally's verdict becomes the agent's excluded set. A verdict is first used by the frame after
the close, so waiting until that frame costs no frame of latency, and it leaves every peer a whole period
to publish its ballot: peers that take their frame late (a slow robot computer, a loaded machine running
many agents) still reach the same verdict. Closing earlier splits verdicts instead (README, Measured).

One epoch per frame gives decisions right after the evidence: a fault that starts inside round ``k`` is in
every range of round ``k + 1``; every honest agent names it at the frame after that round, and the epoch
closes as soon as the ballots are in — two or three frame slots after the onset when that frame's
estimator sees the fault. Re-admission takes ``suspect_hold_frames`` frames without local exclusion plus
``voting.readmit_after`` clean epochs (about 0.3 s with the defaults) after the ranges turn clean.
Ballots that arrive after the close count as late (:class:`agent.voting.BallotDisposition`) and only
delay a decision.

Estimation
==========

The range table keeps the latest range of each unordered pair, whoever initiated it
(:attr:`AgentConfig.latest_per_pair`), so a fault is in full view after one round. Each frame estimates
every node with at least :attr:`AgentConfig.min_links` fresh ranges (a peer named in a single report
cannot drag fake nodes into the estimate), warm-started from the previous frame. The swarm's verdict is
applied in the estimate itself: the excluded nodes are passed to :func:`agent.estimation.estimate` as
``exclude``, so the others' positions are computed from the others' ranges only, and each excluded node is
placed afterwards with a free range bias of its own. This agent names (in its ballots) the nodes its
estimator newly excluded, and keeps naming a swarm-excluded node while its fitted bias is significant
(``|bias| * sqrt(links - 2) / sigma`` above the estimator's own Bonferroni threshold): re-admission rests
on each agent's own evidence, not on the verdict feeding itself.

A shell may split a tick in two (:meth:`AgentCore.prepare`, then :meth:`AgentCore.tick`): the frame's
snapshot is taken and its estimator call handed out first, so that the estimate can be computed elsewhere
(:class:`sim_harness.estimate_pool.EstimatePool`) while messages keep being handled; the frame then runs from
the inputs taken at ``prepare``, as it would have run at once.
"""

from __future__ import annotations

import math
import time
from collections import Counter, deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from agent.errors import AgentError
from agent.estimation import Estimate, EstimationError, EstimatorConfig, RangeTable
from agent.estimation.pipeline import node_threshold
from agent.estimation.rangetable import ReportColumns
from agent.tracker import (
    EstimateCall,
    FrameConfig,
    FrameEstimator,
    OffsetPool,
    StartGauge,
    WarmStarts,
    canonical_start,
    estimate_frame,
)
from agent.voting import BallotDisposition, Tally, Verdict, VotingConfig
from protocol.codec import MAX_MEASUREMENTS, SequenceGuard, decode, encode
from protocol.errors import ProtocolError
from protocol.keys import Channel, SwarmKeys
from protocol.logs import FrameRecord, natural_key
from protocol.messages import AgentState, Ballot, Measurement, Message, RangeReport, Suspect
from protocol.signing import Roster, Sealer, SigningKey, Verifier, is_signed, unwrap_unverified
from protocol.signing import screen as screen_envelope
from protocol.types import MAX_RANGE_M, RangeMeasurement, is_valid_node_id

_FRAME_ERRORS = (EstimationError, np.linalg.LinAlgError, ValueError, FloatingPointError)
"""Errors a frame's estimation may raise on bad input: counted as a failed frame, never raised."""

_MAX_KEYS_REMEMBERED = 4096
"""Most distinct message keys whose parse the core remembers (bounded against floods of made-up keys)."""


class AgentConfigError(AgentError, ValueError):
    """An agent configuration value is out of its allowed range."""


@dataclass(frozen=True)
class AgentConfig:
    """Timing, voting and hygiene parameters of one agent."""

    frame: FrameConfig = field(default_factory=FrameConfig)
    """Frame period, range age limit and estimator configuration."""
    frame_phase_s: float = 0.02
    """Offset of the frame slots from multiples of the period, seconds, in ``[0, period)``."""
    epoch_frames: int = 1
    """Frame slots per voting epoch (>= 1)."""
    ballot_wait_s: float | None = None
    """How long after an epoch's first frame slot the epoch is closed at the latest, seconds, at most one
    epoch; None: at the next frame slot (the latest that delays no frame's use of the verdict)."""
    suspect_hold_frames: int | None = 1
    """A node stays in this agent's ballots until its estimator has not excluded it for this many frames
    (>= 1; 1, the default, names exactly the latest frame's exclusions). More absorbs frames in which a
    per-frame estimator explains a node's fault as a few bad links of that node instead. None: 3 for
    per-frame estimation, 1 when ``frame.evidence`` accumulates evidence over frames (it has its own
    hysteresis)."""
    voting: VotingConfig = field(default_factory=VotingConfig)
    """The agreement rule's parameters (re-admission hysteresis, ballot buffer, standing ballots)."""
    ballot_refresh_epochs: int = 5
    """A ballot naming the same nodes as the last one published is published again only after this many
    epochs (>= 1; 1: every epoch); at most ``voting.stand_epochs + 1``, so that the peers' standing
    ballot for this agent never lapses while it runs."""
    latest_per_pair: bool = True
    """Keep the latest range of each unordered pair, whichever node initiated it (a fault shows in full after
    one round); False keeps the latest of each direction and averages the two (noise lower by about
    sqrt(2), but an onset shows in full only after both directions were measured again)."""
    min_links: int = 2
    """A node takes part in a frame only with at least this many fresh ranges to distinct peers."""
    forget_after_s: float = 5.0
    """A node that is not a live member and has sent or been measured in nothing for this long is
    forgotten (range table, sequence numbers, warm start)."""
    max_future_s: float = 1.0
    """Measurements stamped more than this far ahead of the receiver's clock are dropped, seconds."""
    restart_after_s: float = 2.0
    """A sender silent this long may restart its sequence numbers (:class:`protocol.codec.SequenceGuard`)."""
    frame_stats_window: int = 1000
    """Frames over which the compute-time statistics are taken."""

    def __post_init__(self) -> None:
        period = self.frame.period_s
        if not (math.isfinite(period) and period > 0):
            raise AgentConfigError(f"frame period must be positive, got {period!r}")
        if not 0.0 <= self.frame_phase_s < period:
            raise AgentConfigError(f"frame_phase_s must be in [0, {period}), got {self.frame_phase_s!r}")
        if (
            isinstance(self.epoch_frames, bool)
            or not isinstance(self.epoch_frames, int)
            or self.epoch_frames < 1
        ):
            raise AgentConfigError(f"epoch_frames must be an integer >= 1, got {self.epoch_frames!r}")
        wait = self.ballot_wait_s
        if wait is not None and (
            isinstance(wait, bool) or not (isinstance(wait, float | int) and 0 <= wait <= self.epoch_s)
        ):
            raise AgentConfigError(
                f"ballot_wait_s must be None or between 0 and one epoch ({self.epoch_s} s), got {wait!r}"
            )
        refresh = self.ballot_refresh_epochs
        if isinstance(refresh, bool) or not isinstance(refresh, int) or refresh < 1:
            raise AgentConfigError(f"ballot_refresh_epochs must be an integer >= 1, got {refresh!r}")
        if refresh > self.voting.stand_epochs + 1:
            raise AgentConfigError(
                f"ballot_refresh_epochs ({refresh}) must be at most voting.stand_epochs + 1 "
                f"({self.voting.stand_epochs + 1}): the peers would stop counting this agent's ballot"
            )
        if self.suspect_hold_frames is not None and self.suspect_hold_frames < 1:
            raise AgentConfigError(f"suspect_hold_frames must be >= 1, got {self.suspect_hold_frames!r}")
        if self.min_links < 1:
            raise AgentConfigError(f"min_links must be >= 1, got {self.min_links!r}")
        for name in ("forget_after_s", "max_future_s", "restart_after_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise AgentConfigError(f"{name} must be positive and finite, got {value!r}")
        if self.frame_stats_window < 1:
            raise AgentConfigError(f"frame_stats_window must be >= 1, got {self.frame_stats_window!r}")

    @property
    def period_s(self) -> float:
        """Frame period, seconds."""
        return self.frame.period_s

    @property
    def hold_frames(self) -> int:
        """The suspect hold in effect (see :attr:`suspect_hold_frames`)."""
        if self.suspect_hold_frames is not None:
            return self.suspect_hold_frames
        return 1 if getattr(self.frame, "evidence", None) is not None else 3

    @property
    def epoch_s(self) -> float:
        """Length of one voting epoch, seconds."""
        return self.epoch_frames * self.frame.period_s


# ------------------------------------------------------------------------------------------------ actions


@dataclass(frozen=True, slots=True)
class PublishRanges:
    """Publish this agent's range report on its ranges key."""

    report: RangeReport
    """The report."""
    payload: bytes
    """Its wire form."""


@dataclass(frozen=True, slots=True)
class PublishBallot:
    """Publish this agent's ballot on its ballot key."""

    ballot: Ballot
    """The ballot."""
    payload: bytes
    """Its wire form."""


@dataclass(frozen=True)
class FrameDone:
    """An estimation frame ran (for logging and recording; nothing to send)."""

    t: float
    """Time of the frame (its slot's nominal time), in the agent's time base."""
    epoch: int
    """Epoch of the frame."""
    estimate: Estimate
    """The frame's estimate, with the swarm-excluded nodes passed to the estimator as excluded."""
    record: FrameRecord
    """The frame as a ``frames.jsonl`` record: positions after the swarm's exclusions, ``excluded`` the
    swarm's verdict known at ``t``, this agent's scores (for a swarm-excluded node, the z value of its
    fitted bias)."""
    compute_ms: float
    """Compute time of the frame, milliseconds."""


@dataclass(frozen=True)
class VerdictReached:
    """An epoch was closed."""

    t: float
    """Time of the close, in the agent's time base."""
    verdict: Verdict
    """The tally's verdict."""


Action = PublishRanges | PublishBallot | FrameDone | VerdictReached
"""Anything :meth:`AgentCore.tick` or :meth:`AgentCore.on_own_measurements` hands back."""


class Estimator(Protocol):
    """What the core estimates its frames with: :func:`agent.tracker.estimate_frame` by default.

    ``(dist (N, N), ids, config, init (N, 2) or None, exclude) -> Estimate``, as
    :func:`agent.estimation.estimate`. An injected estimator may also have a ``frame_evidence`` method with
    the signature of :func:`agent.estimation.temporal.frame_evidence`, which the core then uses for the
    evidence over frames (a memo shared by the agents of one process:
    :class:`sim_harness.shared_estimates.SharedEstimates`).
    """

    def __call__(
        self,
        dist: np.ndarray,
        ids: tuple[str, ...],
        config: EstimatorConfig,
        init: np.ndarray | None,
        exclude: tuple[str, ...] = (),
        /,
    ) -> Estimate: ...


@dataclass(frozen=True, slots=True)
class _FrameInputs:
    """What a frame estimates from: its nodes and snapshot, the swarm's exclusions, the warm start."""

    ids: tuple[str, ...]
    dist: np.ndarray
    forced: tuple[str, ...]
    init: np.ndarray | None
    gauge: StartGauge | None
    latest: tuple[np.ndarray, np.ndarray] | None = None
    """The newest measurement of each pair (evidence over frames only)."""


@dataclass(frozen=True, slots=True)
class _Prepared:
    """A frame begun by :meth:`AgentCore.prepare`: its slot and time, inputs (None: fewer than three nodes)
    or the error taking them raised, and the compute time spent on it so far."""

    slot: int
    t_frame: float
    inputs: _FrameInputs | None
    error: Exception | None
    compute_ms: float


# --------------------------------------------------------------------------------------------------- core


def _percentile(values: np.ndarray, q: float) -> float:
    return float(np.percentile(values, q)) if values.size else 0.0


def _bias_z(
    result: Estimate, dist: np.ndarray, ids: tuple[str, ...], node: str, forced: set[str], sigma: float
) -> float | None:
    """Significance of a swarm-excluded node's fitted range bias, in standard deviations.

    The estimator places an excluded node with a free bias ``b`` against the placed, non-excluded nodes.
    With unit vectors ``u_j`` from those nodes to it, the Jacobian of its ranges with respect to
    ``(x, y, b)`` has rows ``[u_j, 1]``; ``var(b) = sigma^2 [(J^T J)^-1]_bb``. The geometry matters: at
    the edge of the swarm the bias and the distance outward are hard to tell apart, and ``var(b)`` says so.

    Returns:
        ``|b| / sd(b)``, or None when the node has no bias estimate or too few links (fewer than four).
    """
    bias = result.biases.get(node)
    k = ids.index(node)
    p = result.positions[k]
    if bias is None or not (math.isfinite(bias) and np.isfinite(p).all()):
        return None
    peers = np.array([j != k and other not in forced for j, other in enumerate(ids)], dtype=bool)
    peers &= np.isfinite(dist[k]) & np.isfinite(result.positions).all(axis=1)
    diff = p - result.positions[peers]
    d = np.hypot(diff[:, 0], diff[:, 1])
    far = d > 1e-6
    if np.count_nonzero(far) < 4:
        return None
    jac = np.column_stack((diff[far, 0] / d[far], diff[far, 1] / d[far], np.ones(np.count_nonzero(far))))
    try:
        var_b = float(np.linalg.inv(jac.T @ jac)[2, 2]) * sigma * sigma
    except np.linalg.LinAlgError:
        return None
    if not (math.isfinite(var_b) and var_b > 0):
        return None
    return abs(float(bias)) / math.sqrt(var_b)


class AgentCore:
    """One robot's agent logic, driven by the shell.

    Args:
        node_id: this robot's node id.
        config: agent parameters.
        now: current time, seconds, in the swarm's shared time base.
        keys: the swarm's key scheme, used to bind every message to the node in its key.
        timer: monotonic clock for measuring compute time only (never for scheduling).
        estimator: the estimation function (:class:`Estimator`; default :func:`agent.tracker.estimate_frame`;
            a :class:`sim_harness.shared_estimates.SharedEstimates` in an in-process swarm).
        decoder: the payload decoder (default :func:`protocol.codec.decode`; a shared
            :class:`protocol.codec.DecodeMemo` in an in-process swarm).
        sealer: signs this agent's reports and ballots (:mod:`protocol.signing`); None: sent unsigned.
        verifier: checks every received report and ballot against the swarm's roster before it is decoded,
            and keeps members and voters to the roster; None: an open swarm (signed messages from signing
            peers are taken unverified, as unsigned ones).

    Signed swarms
    =============

    With a verifier, a received payload is taken apart in this order, each failure counted as
    ``invalid.<reason>`` and dropped: the key (``bad_key``), the signed envelope and its signature
    (:meth:`protocol.signing.Verifier.open`: ``unsigned``, ``unknown_signer``, ``signer_mismatch``,
    ``not_permitted``, ``unknown_key``, ``stale_boot``, ``replayed``, ``stale``, ``bad_signature``, ...),
    then the message inside (:func:`protocol.codec.decode`); a ballot for an epoch too old to count
    (older than the open epoch less ``voting.stand_epochs``) is ``stale_epoch``. Liveliness tokens of
    nodes not on the roster are ignored (``invalid.not_in_roster``), and only the roster's voters are
    voters.

    Raises:
        AgentConfigError: ``node_id`` is not a valid node id.
    """

    def __init__(
        self,
        node_id: str,
        config: AgentConfig | None = None,
        now: float = 0.0,
        *,
        keys: SwarmKeys,
        timer: Callable[[], float] = time.perf_counter,
        estimator: Estimator | None = None,
        decoder: Callable[..., Message] | None = None,
        sealer: Sealer | None = None,
        verifier: Verifier | None = None,
    ) -> None:
        if not is_valid_node_id(node_id):
            raise AgentConfigError(f"invalid node id {node_id!r}")
        self.node = node_id
        self.config = config if config is not None else AgentConfig()
        self.keys = keys
        self._timer = timer
        self._estimator: Estimator = estimator if estimator is not None else estimate_frame
        self._decode = decoder if decoder is not None else decode
        cfg = self.config
        evidence = getattr(cfg.frame, "evidence", None)
        self._tracker = (
            FrameEstimator(
                cfg.frame,
                estimator=self._estimator,
                evidence=getattr(self._estimator, "frame_evidence", None),
            )
            if evidence is not None
            else None
        )
        self.table = (
            self._tracker.table
            if self._tracker is not None
            else RangeTable(heights=dict(cfg.frame.antenna_heights))
        )
        self._offsets = self._tracker.offsets if self._tracker is not None else OffsetPool()
        self._guard = SequenceGuard(
            restart_after_s=cfg.restart_after_s, forget_after_s=max(300.0, cfg.restart_after_s)
        )
        self._counters: Counter[str] = Counter()
        self._senders: dict[str, tuple[str, Channel | None]] = {}
        self._members: set[str] = {node_id}
        self._tokens: set[str] = set()
        """Nodes whose liveliness token is present, on the roster or not."""
        self._sealer = sealer
        self._verifier = verifier
        self._ranges_key = keys.ranges(node_id)
        self._ballot_key = keys.ballot(node_id)
        self._last_seen: dict[str, float] = {}
        self._starts = WarmStarts()
        self._frame_ms: deque[float] = deque(maxlen=cfg.frame_stats_window)
        self._seq = max(0, int(now * 1000.0))
        slot = self._slot(now)
        self._next_slot = slot + 1
        self._epoch = slot // cfg.epoch_frames
        self.tally = Tally(cfg.voting, first_epoch=max(0, self._epoch + 1))
        self._ballot_epoch = self._epoch
        self._published: tuple[int, tuple[str, ...]] | None = None
        """Epoch and names of the last ballot published."""
        self._pending_close: int | None = None
        self._ready_at: float | None = None
        self._last_estimate: Estimate | None = None
        self._last_record: FrameRecord | None = None
        self._last_ballots: dict[str, tuple[str, ...]] = {}
        self._suspects: dict[str, tuple[int, float]] = {}
        self._state_t = now
        self._prepared: _Prepared | None = None

    # -- time -------------------------------------------------------------------------------------------

    def _slot(self, t: float) -> int:
        # the tolerance makes a slot's own start time (k * P + phase, rounded) fall into slot k
        return math.floor((t - self.config.frame_phase_s) / self.config.period_s + 1e-9)

    def _slot_time(self, slot: int) -> float:
        return slot * self.config.period_s + self.config.frame_phase_s

    def _close_time(self, epoch: int) -> float:
        first = epoch * self.config.epoch_frames
        wait = self.config.ballot_wait_s
        return self._slot_time(first + 1) if wait is None else self._slot_time(first) + wait

    def next_deadline(self) -> float:
        """When :meth:`tick` has something to do next (a frame slot or an epoch close), seconds."""
        due = self._slot_time(self._next_slot)
        if self._pending_close is not None:
            due = min(due, self._close_due())
        return due

    def _close_due(self) -> float:
        assert self._pending_close is not None
        close = self._close_time(self._pending_close)
        return close if self._ready_at is None else min(close, self._ready_at)

    def _check_ready(self, now: float) -> None:
        """The open epoch may close early once every live, non-excluded member's ballot is in: nothing that
        arrives later could change its verdict."""
        epoch = self._pending_close
        if epoch is None or self._ready_at is not None:
            return
        if self.tally.holds_ballots_from(epoch, self._voters() - self.tally.excluded):
            self._ready_at = now

    # -- views ------------------------------------------------------------------------------------------

    @property
    def excluded(self) -> frozenset[str]:
        """The swarm's verdict as this agent tallied it: the nodes it treats as excluded."""
        return self.tally.excluded

    @property
    def members(self) -> frozenset[str]:
        """Live members (liveliness), this node included."""
        return frozenset(self._members)

    @property
    def epoch(self) -> int:
        """The epoch of the latest frame slot."""
        return self._epoch

    @property
    def counters(self) -> dict[str, int]:
        """Event counters, including the tally's ballot dispositions as ``ballots.<disposition>`` and, in a
        signed swarm, ``signed.reboots`` (peers' restarts seen: envelopes with a newer boot id)."""
        merged = dict(self._counters)
        if self._verifier is not None and self._verifier.reboots:
            merged["signed.reboots"] = self._verifier.reboots
        for disposition, n in self.tally.counters.items():
            if n:
                merged[f"ballots.{disposition.value}"] = n
        return merged

    @property
    def last_estimate(self) -> Estimate | None:
        """The estimate of the latest frame (None before the first)."""
        return self._last_estimate

    @property
    def last_record(self) -> FrameRecord | None:
        """The latest frame as a record (None before the first)."""
        return self._last_record

    def count(self, name: str, n: int = 1) -> None:
        """Add ``n`` to counter ``name`` (for events the shell sees, e.g. transport drops)."""
        self._counters[name] += n

    @property
    def signed(self) -> bool:
        """Whether received messages are verified against a roster (else the swarm is open)."""
        return self._verifier is not None

    @property
    def roster(self) -> Roster | None:
        """The roster in force (None: an open swarm)."""
        return self._verifier.roster if self._verifier is not None else None

    def set_roster(self, roster: Roster) -> None:
        """Verify against ``roster`` from now on (a reloaded roster file): members and voters follow it.

        Raises:
            AgentConfigError: the core has no verifier (an open swarm stays open).
        """
        if self._verifier is None:
            raise AgentConfigError("an open agent has no roster to replace: start it with one")
        self._verifier.set_roster(roster)
        self._members = {self.node} | (self._tokens & roster.nodes)
        self._counters["roster.reloaded"] += 1

    @property
    def signing_key(self) -> SigningKey | None:
        """The key this agent signs with (None: it signs nothing)."""
        return self._sealer.key if self._sealer is not None else None

    def set_signing_key(self, key: SigningKey) -> None:
        """Sign with ``key`` from now on (key rotation).

        Raises:
            AgentConfigError: the core signs nothing.
        """
        if self._sealer is None:
            raise AgentConfigError("an agent without a key cannot change it: start it with one")
        self._sealer.rekey(key)
        self._counters["key.reloaded"] += 1

    def screen(self, payload: object) -> str | None:
        """The counter a received report or ballot would be dropped under, judged from its size and first
        and last bytes alone (in a signed swarm: not a signed envelope), or None. Reads only immutable
        state: the shell may call it on the thread that received the payload, to drop a flood of garbage
        there (it then counts it with :meth:`count`)."""
        if self._verifier is None:
            return None
        reason = screen_envelope(payload)
        return None if reason is None else f"invalid.{reason.value}"

    def _voters(self) -> set[str]:
        """Live members that may vote (with a roster: its voters only)."""
        if self._verifier is None:
            return self._members
        return self._members & self._verifier.roster.voters

    def _seal(self, payload: bytes, key: str) -> bytes:
        return payload if self._sealer is None else self._sealer.seal(payload, key)

    def _open(self, payload: bytes, key: str, node: str, channel: Channel, now: float) -> bytes | None:
        """The encoded message in ``payload``, verified when the swarm has a roster; None when dropped
        (the reason is counted)."""
        try:
            if self._verifier is not None:
                inner = self._verifier.open(payload, key, node, channel, now)
                self._counters["rx.verified"] += 1
                return inner
            if is_signed(payload):
                self._counters["rx.unverified"] += 1
                return unwrap_unverified(payload)
        except ProtocolError as exc:
            self._rejected(exc)
            return None
        return payload

    def frame_times_ms(self) -> tuple[float, ...]:
        """Compute times of the last ``frame_stats_window`` frames, milliseconds, oldest first."""
        return tuple(self._frame_ms)

    def frame_stats(self) -> dict[str, float]:
        """Compute time per frame in milliseconds: ``median``, ``p99``, ``max``, ``mean``, ``last``."""
        values = np.fromiter(self._frame_ms, dtype=float)
        if values.size == 0:
            return {}
        return {
            "median": _percentile(values, 50),
            "p99": _percentile(values, 99),
            "max": float(values.max()),
            "mean": float(values.mean()),
            "last": float(values[-1]),
        }

    def state(self, now: float) -> AgentState:
        """This agent's view of the swarm, as its state queryable answers."""
        record = self._last_record
        members = sorted(self._members, key=natural_key)
        return AgentState(
            node=self.node,
            t=float(now),
            positions={
                k: (float(v[0]), float(v[1])) for k, v in (record.positions if record else {}).items()
            },
            excluded=tuple(sorted(self.tally.excluded, key=natural_key)),
            scores=dict(record.scores) if record else {},
            ballots={
                voter: tuple(sorted(set(names), key=natural_key))
                for voter, names in self._last_ballots.items()
            },
            members=tuple(members),
            counters=self.counters,
            frame_ms=self.frame_stats(),
            epoch=max(0, self._epoch),
        )

    # -- inputs -----------------------------------------------------------------------------------------

    def on_member_joined(self, node: str, now: float) -> None:
        """A liveliness token of ``node`` appeared (ignored, and counted, for a node not on the roster)."""
        if not is_valid_node_id(node):
            self._counters["invalid.member"] += 1
            return
        self._tokens.add(node)
        if self._verifier is not None and node not in self._verifier.roster.entries:
            self._counters["invalid.not_in_roster"] += 1
            return
        if node not in self._members:
            self._members.add(node)
            self._counters["members.joined"] += 1
        self._last_seen[node] = now

    def on_member_left(self, node: str, now: float) -> None:
        """The liveliness token of ``node`` went away (never removes this node itself)."""
        self._tokens.discard(node)
        if node == self.node or node not in self._members:
            return
        self._members.discard(node)
        self._counters["members.left"] += 1
        self._last_seen[node] = now

    def on_own_measurements(
        self, measurements: Iterable[RangeMeasurement], now: float
    ) -> PublishRanges | None:
        """Record this node's own radio measurements and build the report to publish.

        Measurements where this node is ``dst`` are turned around (both directions measure the same
        distance). Invalid ones (NaN, negative or absurd ranges, bad ids, stamped in the future or older than
        the range age limit) are counted as ``own.rejected`` and left out.

        Returns:
            The report (with the next sequence number) and its payload, or None when nothing was valid.
        """
        cfg = self.config
        kept: list[Measurement] = []
        for m in measurements:
            if m.src == self.node:
                peer = m.dst
            elif m.dst == self.node:
                peer = m.src
            else:
                self._counters["own.foreign"] += 1
                continue
            r, t = m.range_m, m.t
            valid = (
                is_valid_node_id(peer)
                and peer != self.node
                and isinstance(r, float | int)
                and math.isfinite(r)
                and 0.0 <= r <= MAX_RANGE_M
                and isinstance(t, float | int)
                and math.isfinite(t)
                and now - cfg.frame.max_age_s <= t <= now + cfg.max_future_s
            )
            if not valid:
                self._counters["own.rejected"] += 1
                continue
            kept.append(Measurement(peer=peer, range_m=float(r), t=float(t)))
        if not kept:
            return None
        if len(kept) > MAX_MEASUREMENTS:
            self._counters["own.truncated"] += len(kept) - MAX_MEASUREMENTS
            kept = sorted(kept, key=lambda x: x.t)[-MAX_MEASUREMENTS:]
        for m in kept:
            self._record(m.t, self.node, m.peer, m.range_m)
            self._last_seen[m.peer] = now
        self._counters["own.ranges"] += len(kept)
        self._seq += 1
        report = RangeReport(node=self.node, seq=self._seq, t=float(now), measurements=tuple(kept))
        try:
            payload = self._seal(encode(report), self._ranges_key)
        except ProtocolError as exc:
            self._counters[f"own.{exc.reason.value}"] += 1
            return None
        self._counters["tx.ranges"] += 1
        self._counters["tx.bytes"] += len(payload)
        return PublishRanges(report, payload)

    def _record(self, t: float, src: str, dst: str, range_m: float) -> None:
        if self.config.latest_per_pair and dst < src:
            src, dst = dst, src
        self.table.add_range(t, src, dst, range_m)

    def _sender(self, key: str, channel: Channel) -> str | None:
        found = self._senders.get(key) if type(key) is str else None
        if found is None:
            parsed = self.keys.parse(key)
            found = (parsed.node, parsed.channel) if parsed is not None else ("", None)
            if type(key) is str and len(self._senders) < _MAX_KEYS_REMEMBERED:
                self._senders[key] = found
        node, kind = found
        if kind is not channel:
            self._counters["invalid.bad_key"] += 1
            return None
        return node

    def _rejected(self, exc: ProtocolError) -> None:
        self._counters[f"invalid.{exc.reason.value}"] += 1

    def on_range_report(self, payload: bytes, key: str, now: float) -> RangeReport | None:
        """A payload received on a ranges key: validate, bind to the key's node, check freshness, record.

        Returns:
            The accepted report, or None when it was dropped (the reason is counted).
        """
        self._counters["rx.ranges.bytes"] += len(payload) if isinstance(payload, (bytes, bytearray)) else 0
        if self._verifier is not None or is_signed(payload):  # the key first: it names the signer
            sender = self._sender(key, Channel.RANGES)
            if sender is None:
                return None
            inner = self._open(payload, key, sender, Channel.RANGES, now)
            if inner is None:
                return None
            try:
                report = self._decode(inner, RangeReport)
            except ProtocolError as exc:
                self._rejected(exc)
                return None
        else:
            try:
                report = self._decode(payload, RangeReport)
            except ProtocolError as exc:
                self._rejected(exc)
                return None
            sender = self._sender(key, Channel.RANGES)
            if sender is None:
                return None
        if report.node != sender:
            self._counters["invalid.key_mismatch"] += 1
            return None
        if sender == self.node:
            self._counters["rx.self"] += 1
            return None
        try:
            self._guard.check(sender, report.seq, now)
        except ProtocolError as exc:
            self._rejected(exc)
            return None
        cfg = self.config
        oldest = now - cfg.frame.max_age_s
        newest = now + cfg.max_future_s
        used, future = self.table.add_columns(
            ReportColumns.of(sender, report.measurements), oldest, newest, unordered=cfg.latest_per_pair
        )
        old = len(report.measurements) - len(used) - future
        if future:
            self._counters["measurements.future"] += future
        if old:
            self._counters["measurements.old"] += old
        seen = self._last_seen
        seen.update(dict.fromkeys(used, now))
        seen[sender] = now
        self._counters["rx.ranges"] += 1
        self._counters["rx.measurements"] += len(used)
        return report

    def on_ballot(self, payload: bytes, key: str, now: float) -> BallotDisposition | None:
        """A payload received on a ballot key: validate, bind the voter to the key's node, hand to the tally.

        Returns:
            What the tally did with the ballot, or None when it was dropped before (the reason is counted).
        """
        if self._verifier is not None or is_signed(payload):  # the key first: it names the signer
            sender = self._sender(key, Channel.BALLOT)
            if sender is None:
                return None
            inner = self._open(payload, key, sender, Channel.BALLOT, now)
            if inner is None:
                return None
            try:
                ballot = self._decode(inner, Ballot)
            except ProtocolError as exc:
                self._rejected(exc)
                return None
        else:
            try:
                ballot = self._decode(payload, Ballot)
            except ProtocolError as exc:
                self._rejected(exc)
                return None
            sender = self._sender(key, Channel.BALLOT)
            if sender is None:
                return None
        if ballot.voter != sender:
            self._counters["invalid.key_mismatch"] += 1
            return None
        if sender == self.node:
            self._counters["rx.self"] += 1
            return None
        oldest = self.tally.open_epoch - self.config.voting.stand_epochs
        if self._verifier is not None and ballot.epoch < oldest:
            self._counters["invalid.stale_epoch"] += 1
            return None
        self._counters["rx.ballots"] += 1
        disposition = self.tally.add_ballot(ballot)
        if ballot.epoch == self._pending_close:
            self._check_ready(now)
        return disposition

    # -- the clock --------------------------------------------------------------------------------------

    def tick(self, now: float) -> list[Action]:
        """Do what is due at ``now``: close an epoch whose ballot wait is over, run a due frame (publishing
        the ballot at an epoch's first frame), forget departed nodes."""
        actions = self._close_if_due(now)
        prepared, self._prepared = self._prepared, None
        slot = prepared.slot if prepared is not None else self._slot(now)
        if slot >= self._next_slot:
            missed = slot - self._next_slot
            if missed > 0:
                self._counters["frames.missed"] += missed
            self._next_slot = slot + 1
            actions.extend(self._frame(now, slot, prepared))
            self._forget_departed(now)
        return actions

    def prepare(self, now: float) -> tuple[list[Action], EstimateCall | None]:
        """The first half of :meth:`tick`, for a shell that has frames estimated elsewhere: close an epoch
        that is due and, when a frame is due, take its snapshot and return the estimator call the frame
        will make, with what its frame evidence needs when it accumulates evidence over frames (None: no
        frame due, fewer than three nodes, or ranges repaired by tracked biases). The next
        :meth:`tick` runs that frame from the inputs taken now, whenever it comes; messages handled in
        between count for the frames after it. ``prepare(now)`` then ``tick(now)`` does what ``tick(now)``
        does.
        """
        actions = self._close_if_due(now)
        slot = self._slot(now)
        if self._prepared is not None or slot < self._next_slot:
            return actions, None
        t_frame = min(now, self._slot_time(slot))
        start = self._timer()
        inputs, error = None, None
        try:
            inputs = self._frame_inputs(t_frame)
        except _FRAME_ERRORS as exc:
            error = exc
        self._prepared = _Prepared(slot, t_frame, inputs, error, (self._timer() - start) * 1000.0)
        if inputs is None:
            return actions, None
        if self._tracker is not None:
            return actions, self._tracker.prepare(inputs.ids, inputs.forced, inputs.dist, inputs.latest)
        config = self._offsets.config(self.config.frame.estimator)
        call = EstimateCall(inputs.dist, inputs.ids, config, inputs.init, inputs.forced)
        return actions, call

    def _close_if_due(self, now: float) -> list[Action]:
        """The close of the pending epoch when its time has come (else nothing)."""
        if self._pending_close is not None and now >= self._close_due():
            return [self._close(now)]
        return []

    def _close(self, now: float) -> VerdictReached:
        epoch = self._pending_close
        assert epoch is not None
        if self._ready_at is not None and now < self._close_time(epoch):
            self._counters["epochs.closed_early"] += 1
        self._pending_close = None
        self._ready_at = None
        self._last_ballots = self.tally.ballots(epoch)
        verdict = self.tally.close_epoch(epoch, frozenset(self._voters()))
        self._counters["epochs.closed"] += 1
        if verdict.newly_excluded:
            self._counters["verdict.excluded"] += len(verdict.newly_excluded)
        if verdict.readmitted:
            self._counters["verdict.readmitted"] += len(verdict.readmitted)
        return VerdictReached(now, verdict)

    def _frame(self, now: float, slot: int, prepared: _Prepared | None = None) -> list[Action]:
        actions: list[Action] = []
        cfg = self.config
        # The frame is taken at its slot's nominal time, not at the (slightly later) moment the tick ran:
        # agents with the same ranges then estimate from the same matrix, whatever their scheduling.
        t_frame = prepared.t_frame if prepared is not None else min(now, self._slot_time(slot))
        start = self._timer()
        try:
            if prepared is None:
                frame = self._estimate(t_frame, self._frame_inputs(t_frame))
            elif prepared.error is not None:
                raise prepared.error
            else:
                frame = self._estimate(t_frame, prepared.inputs)
        except _FRAME_ERRORS as exc:
            self._counters["frames.failed"] += 1
            self._counters[f"frames.failed.{type(exc).__name__}"] += 1
            frame = None
        compute_ms = (self._timer() - start) * 1000.0 + (prepared.compute_ms if prepared is not None else 0.0)
        self._frame_ms.append(compute_ms)
        self._counters["frames"] += 1
        self._update_suspects(slot, frame[1] if frame is not None else {})
        epoch = slot // cfg.epoch_frames
        self._epoch = epoch
        if epoch > self._ballot_epoch and epoch >= self.tally.open_epoch:
            if self._pending_close is not None:
                actions.append(self._close(now))
            self._ballot_epoch = epoch
            suspects = tuple(Suspect(n, score) for n, (_, score) in sorted(self._suspects.items()))
            ballot = Ballot(voter=self.node, epoch=epoch, suspects=suspects)
            names = tuple(s.node for s in suspects)
            last = self._published
            if last is not None and last[1] == names and epoch - last[0] < cfg.ballot_refresh_epochs:
                self.tally.add_ballot(ballot)
                self._counters["tx.ballots_unchanged"] += 1
            else:
                try:
                    payload = self._seal(encode(ballot), self._ballot_key)
                except ProtocolError as exc:
                    self._counters[f"own.{exc.reason.value}"] += 1
                else:
                    self.tally.add_ballot(ballot)
                    self._published = (epoch, names)
                    self._counters["tx.ballots"] += 1
                    self._counters["tx.bytes"] += len(payload)
                    actions.append(PublishBallot(ballot, payload))
            self._pending_close = epoch
            self._check_ready(now)

        if frame is not None:
            result, _, scores = frame
            record = FrameRecord(
                t=t_frame,
                positions=result.position_map(),
                excluded=tuple(sorted(self.tally.excluded, key=natural_key)),
                scores=scores,
                links=tuple(result.links),
                biases=dict(result.biases) or None,
                offset=float(result.offset),
            )
            self._last_estimate = result
            self._last_record = record
            actions.append(FrameDone(t_frame, epoch, result, record, compute_ms))
        return actions

    def _update_suspects(self, slot: int, named: dict[str, float]) -> None:
        """Keep the nodes this agent judged faulty within the last ``suspect_hold_frames`` slots."""
        for node, score in named.items():
            self._suspects[node] = (slot, score)
        hold = self.config.hold_frames
        self._suspects = {n: v for n, v in self._suspects.items() if slot - v[0] < hold}

    def _frame_ids(self, now: float) -> tuple[tuple[str, ...], np.ndarray]:
        everyone = self.table.ordered_nodes()
        dist = self.table.snapshot(now, self.config.frame.max_age_s, everyone)
        links = np.isfinite(dist).sum(axis=1) - 1
        if not len(links) or links.min() >= self.config.min_links:
            return everyone, dist
        keep = np.flatnonzero(links >= self.config.min_links)
        ids = tuple(everyone[k] for k in keep)
        return ids, dist[np.ix_(keep, keep)]

    def _frame_inputs(self, now: float) -> _FrameInputs | None:
        """The snapshot of a frame at ``now`` and what else it starts from; None with fewer than three
        nodes."""
        ids, dist = self._frame_ids(now)
        self.table.prune(now, self.config.frame.max_age_s)
        if len(ids) < 3:
            return None
        forced = tuple(node for node in ids if node in self.tally.excluded)
        if self._tracker is not None:  # the frame estimator keeps its own warm starts
            latest = self.table.latest(now, self.config.frame.max_age_s, ids)
            return _FrameInputs(ids, dist, forced, None, None, latest)
        init, gauge = canonical_start(self._starts.start(ids))
        return _FrameInputs(ids, dist, forced, init, gauge)

    def _estimate(
        self, now: float, inputs: _FrameInputs | None
    ) -> tuple[Estimate, dict[str, float], dict[str, float]] | None:
        """One frame from its ``inputs``: the estimate with the swarm's exclusions applied, the nodes this
        agent judges faulty (node -> score) and the per-node scores; None with fewer than three nodes."""
        if inputs is None:
            return None
        cfg = self.config.frame
        ids, dist, forced = inputs.ids, inputs.dist, inputs.forced
        if self._tracker is not None:
            return self._estimate_with_evidence(now, ids, forced, dist, inputs.latest)
        result = self._estimator(dist, ids, self._offsets.config(cfg.estimator), inputs.init, forced)
        self._offsets.add(result, dist)
        if inputs.gauge is not None:
            result = inputs.gauge.restore(result)
        self._starts.keep(result)
        scores = result.score_map()
        named = {node: float(scores.get(node, 0.0)) for node in result.excluded if node not in forced}
        if forced:
            sigma = result.sigma if result.sigma > 0 else (cfg.estimator.sigma or 0.05)
            threshold = node_threshold(len(ids), cfg.estimator.false_alarm)
            for node in forced:
                z = _bias_z(result, dist, ids, node, set(forced), sigma)
                if z is None:
                    continue
                scores[node] = z
                if z > threshold:
                    named[node] = z
        return result, named, scores

    def _estimate_with_evidence(
        self,
        now: float,
        ids: tuple[str, ...],
        forced: tuple[str, ...],
        dist: np.ndarray,
        latest: tuple[np.ndarray, np.ndarray] | None,
    ) -> tuple[Estimate, dict[str, float], dict[str, float]]:
        """A frame of :class:`agent.tracker.FrameEstimator` (on the snapshot ``dist`` of ``ids``) with its
        evidence accumulated over frames: the swarm's exclusions go in as ``exclude``; this agent names its
        detector's alarmed nodes (which it keeps tracking while they are excluded) and the nodes the frame
        excluded on its own (not the alarmed nodes it holds, :attr:`EvidenceDetector.held`)."""
        assert self._tracker is not None
        result = self._tracker.frame(now, ids, exclude=forced, dist=dist, latest=latest)
        scores = result.score_map()
        detector = self._tracker.detector
        alarmed = (set(detector.shown) if detector is not None else set()) & set(ids)
        named = {node: float(scores.get(node, 0.0)) for node in result.excluded if node not in forced}
        for node in alarmed:
            named[node] = float(scores.get(node, 0.0))
        return result, named, scores

    def _forget_departed(self, now: float) -> None:
        limit = now - self.config.forget_after_s
        stale = [n for n, seen in self._last_seen.items() if seen < limit and n not in self._members]
        for node in stale:
            del self._last_seen[node]
            self.table.forget(node)
            self._guard.forget(node)
            if self._tracker is not None:
                self._tracker.forget(node)
            self._starts.forget(node)
            self._counters["nodes.forgotten"] += 1
