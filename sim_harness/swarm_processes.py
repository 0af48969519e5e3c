"""A simulated swarm split over worker processes on this host, over Zenoh on loopback.

One Python process runs every agent's decoding, estimation and voting on one core (the interpreter lock),
so a big swarm does not keep up in one process. :class:`ProcessSwarm` splits the agents over ``K`` worker
processes (``uwb-swarm sim --processes K``, ``uwb-swarm bench swarm``):

- Every worker builds the same world, radio and faults from ``(scenario, seed)`` and runs an in-process
  :class:`sim_harness.swarm.Swarm` of its share of the agents. All workers use one clock
  (:class:`agent.sources.MonotonicClock` with the parent's origin: ``CLOCK_MONOTONIC`` is one clock for
  every process of a Linux host) and start their worlds at the same round boundary, so they step the same
  rounds in real time and draw bit-identical measurements; each feeds only its own agents. No world traffic
  crosses processes: only what the agents publish, over Zenoh, as between robots.
- Worker 0's first agent listens on an ephemeral loopback port; every other agent connects to it and finds
  the others by gossip (multicast scouting off). With ``share_session`` the agents of each worker share one
  session instead (worker 0's listens), so only traffic between workers crosses loopback TCP. The run
  starts once every agent of every worker has a session to every other agent (with shared sessions: to
  every other worker) and sees all of them as members.
- The parent opens no Zenoh session. It talks to each worker over a :mod:`multiprocessing` pipe: commands
  go down (``connect``, ``start``, ``stop``, ``close``), and up come the first endpoint, readiness, every
  verdict change as it happens, a snapshot of the agents every ``tick_s`` (for the live table) and, at the
  end, the worker's result (counters, frame times, CPU time, and the recording when it holds the reference
  agent). The parent holds what :class:`sim_harness.swarm.SwarmRun` needs: the analysis (``outcomes``), the
  recording (``write``) and the live table work as for an in-process swarm.
- Workers are started with the ``spawn`` method (or ``forkserver``): Zenoh sessions and their threads do
  not survive ``fork``. (A script that opens a :class:`ProcessSwarm` therefore needs the usual
  ``if __name__ == "__main__":`` guard: each worker imports the script's main module.)
- A worker closes its sessions on every way out (end of run, error, stop, SIGINT or SIGTERM, the parent
  going away); SIGINT and SIGTERM end a worker's run early and it still reports what it recorded. The
  parent never waits for a worker without a deadline and notices a worker that dies (its pipe closes): it
  raises :class:`sim_harness.swarm.SwarmError` naming the worker, its agents and its exit code, and stops the
  others.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import multiprocessing
import signal
import time
import traceback
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any

from agent.core import AgentConfig
from agent.sources import MonotonicClock
from agent.threads import limit_blas_threads
from sim_harness.swarm import AgentSnapshot, Decision, Recording, Swarm, SwarmError, SwarmRun
from sim_harness.swarm_outputs import OutputSpec

log = logging.getLogger(__name__)

START_LEAD_S = 0.3
"""How far ahead of now the parent schedules the worlds' start (the start command must reach every
worker before it)."""


@dataclass(frozen=True)
class WorkerSpec:
    """What one worker process runs (sent to it when it starts)."""

    index: int
    """Worker number (0 holds the first, listening agent)."""
    scenario: Any
    """The scenario (:class:`sim_harness.scenarios.Scenario`)."""
    seed: int
    """Run seed."""
    agent_ids: tuple[str, ...]
    """This worker's agents."""
    members: tuple[str, ...]
    """Every agent of the swarm."""
    reference: str
    """The reference agent of the whole swarm."""
    swarm: str
    """Swarm name."""
    prefix: str
    """Key prefix."""
    config: AgentConfig
    """Agent parameters."""
    drop_probability: float
    """Share of received range reports dropped (loss injection)."""
    record: bool
    """Record the world and the reference agent's frames (the worker holding the reference agent; every
    worker with ``all_frames``)."""
    all_frames: bool
    """Record every agent's frames."""
    share_estimates: bool
    """Share identical frames among this worker's agents."""
    share_session: bool
    """This worker's agents share one Zenoh session."""
    mesh_timeout_s: float
    """How long to wait for the full mesh."""
    clock_origin: float
    """``time.monotonic()`` value of the swarm clock's zero."""
    tick_s: float | None
    """Send a snapshot of the agents this often (None: never)."""
    outputs: OutputSpec | None = None
    """What this worker's agents also publish (a Foxglove view where the reference agent runs)."""


@dataclass
class WorkerResult:
    """What a worker reports at the end of its run."""

    index: int
    """Worker number."""
    counters: dict[str, dict[str, int]]
    """Event counters per agent."""
    frame_times: dict[str, tuple[float, ...]]
    """Recent frame compute times per agent, milliseconds."""
    snapshot: dict[str, AgentSnapshot]
    """The agents' final state."""
    recording: Recording | None
    """The recording (the worker holding the reference agent, or every worker with ``all_frames``)."""
    cpu_s: float
    """Process CPU time while the world ran (every thread of the worker), seconds."""
    wall_s: float
    """Wall time the world ran, seconds."""
    shared_hits: int
    """Frames served from the shared memo."""
    shared_misses: int
    """Frames computed."""
    dropped_rounds: int
    """Round batches dropped because an agent did not take them in time."""


# -------------------------------------------------------------------------------------------- the worker


class _Stopped(Exception):
    """The parent (or a signal) asked the worker to stop before the run."""


class _Control:
    """The worker's end of the pipe, read on the event loop."""

    def __init__(self, conn, loop: asyncio.AbstractEventLoop) -> None:
        self.conn = conn
        self.loop = loop
        self.connect: asyncio.Future[str] = loop.create_future()
        self.start: asyncio.Future[tuple[float, float]] = loop.create_future()
        self.stop = asyncio.Event()
        self.close = asyncio.Event()
        self.parent_gone = False
        loop.add_reader(conn.fileno(), self._readable)

    def _readable(self) -> None:
        try:
            message = self.conn.recv()
        except (EOFError, OSError):
            self.parent_gone = True
            self.loop.remove_reader(self.conn.fileno())
            self.stop.set()
            self.close.set()
            return
        kind = message[0]
        if kind == "connect" and not self.connect.done():
            self.connect.set_result(message[1])
        elif kind == "start" and not self.start.done():
            self.start.set_result((float(message[1]), float(message[2])))
        elif kind == "stop":
            self.stop.set()
        elif kind == "close":
            self.stop.set()
            self.close.set()

    def send(self, message: tuple) -> None:
        if self.parent_gone:
            return
        try:
            self.conn.send(message)
        except (BrokenPipeError, EOFError, OSError):
            self.parent_gone = True

    def detach(self) -> None:
        with contextlib.suppress(Exception):
            self.loop.remove_reader(self.conn.fileno())

    async def unless_stopped(self, awaitable):
        """Await ``awaitable`` unless a stop comes first (then cancel it and raise :class:`_Stopped`)."""
        task = asyncio.ensure_future(awaitable)
        stopper = asyncio.ensure_future(self.stop.wait())
        try:
            await asyncio.wait({task, stopper}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            stopper.cancel()
        if task.done():
            return task.result()
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        raise _Stopped


def _result(index: int, swarm: Swarm, recorded: bool) -> WorkerResult:
    world = swarm._world
    return WorkerResult(
        index=index,
        counters=swarm.agent_counters(),
        frame_times=swarm.agent_frame_times(),
        snapshot=swarm.snapshot(),
        recording=swarm.recording if recorded else None,
        cpu_s=swarm.cpu_s,
        wall_s=swarm.wall_s,
        shared_hits=swarm.shared.hits if swarm.shared is not None else 0,
        shared_misses=swarm.shared.misses if swarm.shared is not None else 0,
        dropped_rounds=world.dropped_rounds if world is not None else 0,
    )


async def _work(conn, spec: WorkerSpec) -> None:
    loop = asyncio.get_running_loop()
    control = _Control(conn, loop)
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(sig, control.stop.set)
    swarm: Swarm | None = None
    try:
        connect = None if spec.index == 0 else await control.unless_stopped(control.connect)
        swarm = Swarm(
            spec.scenario,
            spec.seed,
            agent_ids=spec.agent_ids,
            swarm=spec.swarm,
            prefix=spec.prefix,
            config=spec.config,
            drop_probability=spec.drop_probability,
            record=spec.record,
            all_frames=spec.all_frames,
            on_decision=lambda d: control.send(("decision", d)),
            mesh_timeout_s=spec.mesh_timeout_s,
            share_estimates=spec.share_estimates,
            share_session=spec.share_session,
            clock=MonotonicClock(spec.clock_origin),
            connect=connect,
            members=spec.members,
            reference=spec.reference,
            outputs=spec.outputs,
        )
        await control.unless_stopped(swarm.start_agents())
        if spec.index == 0:
            control.send(("endpoint", swarm.endpoint))
        await control.unless_stopped(swarm.wait_for_mesh())
        control.send(("ready",))
        t0, duration = await control.unless_stopped(control.start)

        def tick(s: Swarm) -> None:
            control.send(("snapshot", s.snapshot()))

        run = asyncio.ensure_future(
            swarm.run(duration, on_tick=tick if spec.tick_s else None, tick_s=spec.tick_s or 1.0, t0=t0)
        )
        with contextlib.suppress(_Stopped):
            await control.unless_stopped(run)
        control.send(("result", _result(spec.index, swarm, spec.record or spec.all_frames)))
        # stay in the mesh until the parent has every worker's result
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(control.close.wait(), timeout=60.0)
    except _Stopped:
        pass
    finally:
        try:
            if swarm is not None:
                await swarm.close()
        finally:
            control.detach()


def worker_main(conn, spec: WorkerSpec) -> None:
    """Entry point of a worker process: run its share of the swarm, report over ``conn``, close everything.

    Exits with code 1 after sending ``("error", text)`` when the run failed.
    """
    limit_blas_threads()
    code = 0
    try:
        asyncio.run(_work(conn, spec))
    except BaseException as exc:  # report any failure (KeyboardInterrupt too) before the process ends
        code = 1
        text = f"{type(exc).__name__}: {exc}"
        if not isinstance(exc, SwarmError | KeyboardInterrupt):
            text += "\n" + "".join(traceback.format_exception(exc)).rstrip()
        with contextlib.suppress(Exception):
            conn.send(("error", text))
    finally:
        with contextlib.suppress(Exception):
            conn.close()
    if code:
        raise SystemExit(code)


# -------------------------------------------------------------------------------------------- the parent


def split_agents(agent_ids: Sequence[str], processes: int) -> list[tuple[str, ...]]:
    """``agent_ids`` in ``processes`` contiguous groups whose sizes differ by at most one."""
    if processes < 1:
        raise SwarmError(f"processes must be >= 1, got {processes}")
    if processes > len(agent_ids):
        raise SwarmError(f"{processes} processes for {len(agent_ids)} agents: at most one process per agent")
    base, extra = divmod(len(agent_ids), processes)
    groups, start = [], 0
    for k in range(processes):
        size = base + (1 if k < extra else 0)
        groups.append(tuple(agent_ids[start : start + size]))
        start += size
    return groups


@dataclass
class _Worker:
    index: int
    agents: tuple[str, ...]
    process: Any
    conn: Any
    ready: bool = False
    result: WorkerResult | None = None
    error: str | None = None
    gone: bool = False
    exitcode: int | None = None


class ProcessSwarm(SwarmRun):
    """A simulated swarm whose agents run in ``processes`` worker processes (see the module docstring).

    Args:
        scenario: a :class:`sim_harness.scenarios.Scenario`.
        seed: run seed.
        processes: number of worker processes (each runs a contiguous share of the agents).
        agent_ids: nodes that run an agent (default: every node).
        swarm: swarm name.
        prefix: key prefix.
        config: agent parameters.
        drop_probability: share of received range reports each agent drops.
        record: keep ranges, truth, labels and the reference agent's frames for :meth:`write` (recorded by the
            worker holding the reference agent).
        all_frames: record every agent's frames; every worker then records the world too (the parent keeps
            the reference worker's copy), which shows that they all stepped the same world.
        on_decision: called with each :class:`sim_harness.swarm.Decision` as the parent receives it.
        mesh_timeout_s: how long each worker waits for the full mesh.
        share_estimates: share identical frames among the agents of each worker.
        share_session: the agents of each worker share one Zenoh session (:class:`sim_harness.swarm.Swarm`).
        start_method: ``spawn`` or ``forkserver`` (never ``fork``).
        startup_timeout_s: how long a worker may take to start (interpreter, imports) on top of the mesh.
        tick_s: how often workers send snapshots for the live table (None: never; then :meth:`snapshot` is
            empty until the results are in).
        outputs: what the workers' agents also publish (the Foxglove view is served by the worker that runs
            the reference agent).
    """

    def __init__(
        self,
        scenario,
        seed: int = 0,
        *,
        processes: int = 2,
        agent_ids: Sequence[str] | None = None,
        swarm: str = "sim",
        prefix: str = "uwb",
        config: AgentConfig | None = None,
        drop_probability: float = 0.0,
        record: bool = True,
        all_frames: bool = False,
        on_decision: Callable[[Decision], None] | None = None,
        mesh_timeout_s: float = 20.0,
        share_estimates: bool = True,
        share_session: bool = False,
        start_method: str = "spawn",
        startup_timeout_s: float = 60.0,
        tick_s: float | None = 1.0,
        outputs: OutputSpec | None = None,
    ) -> None:
        super().__init__(scenario, seed, agent_ids, config)
        if start_method not in ("spawn", "forkserver"):
            raise SwarmError(f"start_method must be spawn or forkserver, got {start_method!r}")
        self.groups = split_agents(self.agent_ids, processes)
        """The agents of each worker."""
        self.processes = processes
        self.swarm = swarm
        self.prefix = prefix
        self.drop_probability = drop_probability
        self.record = record
        self.all_frames = all_frames
        self.on_decision = on_decision
        self.mesh_timeout_s = mesh_timeout_s
        self.share_estimates = share_estimates
        self.share_session = share_session
        self.start_method = start_method
        self.startup_timeout_s = startup_timeout_s
        self.tick_s = tick_s
        self.outputs = outputs
        self.endpoint: str | None = None
        """Worker 0's first agent's endpoint: other sessions (queries, tests) connect here."""
        self.cpu_s = 0.0
        """CPU time of every worker process (all threads) and of this process while the world ran, seconds."""
        self.wall_s = 0.0
        """Wall time of the run, seconds."""
        self.shared_hits = 0
        """Frames served from the workers' shared memos."""
        self.shared_misses = 0
        """Frames the workers computed."""
        self.dropped_rounds = 0
        """Round batches dropped by the workers' worlds."""
        self._workers: list[_Worker] = []
        self._snapshots: dict[str, AgentSnapshot] = {}
        self._changed: asyncio.Event | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._started = False
        self._closed = False

    # -- lifecycle --------------------------------------------------------------------------------------

    async def __aenter__(self) -> ProcessSwarm:
        await self.open()
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        await self.close()

    def _spec(self, index: int, agents: tuple[str, ...], origin: float) -> WorkerSpec:
        return WorkerSpec(
            index=index,
            scenario=self.scenario,
            seed=self.seed,
            agent_ids=agents,
            members=self.agent_ids,
            reference=self.reference,
            swarm=self.swarm,
            prefix=self.prefix,
            config=self.config,
            drop_probability=self.drop_probability,
            record=self.record and (self.reference in agents or self.all_frames),
            all_frames=self.all_frames,
            share_estimates=self.share_estimates,
            share_session=self.share_session,
            mesh_timeout_s=self.mesh_timeout_s,
            clock_origin=origin,
            tick_s=self.tick_s,
            outputs=self.outputs,
        )

    async def open(self) -> None:
        """Start the workers and wait until the mesh over all of them is complete (worlds not running).

        Raises:
            SwarmError: a worker died or failed, or the mesh was not complete in time (every worker
                started is stopped).
        """
        if self._workers:
            raise SwarmError("the process swarm is already open")
        self._loop = asyncio.get_running_loop()
        self._changed = asyncio.Event()
        ctx = multiprocessing.get_context(self.start_method)
        origin = time.monotonic()
        self.clock = MonotonicClock(origin)
        try:
            for k, agents in enumerate(self.groups):
                parent_conn, child_conn = ctx.Pipe(duplex=True)
                process = ctx.Process(
                    target=worker_main,
                    args=(child_conn, self._spec(k, agents, origin)),
                    name=f"uwb-swarm-worker-{k}",
                    daemon=True,
                )
                worker = _Worker(k, agents, process, parent_conn)
                self._workers.append(worker)
                process.start()
                child_conn.close()
                self._loop.add_reader(parent_conn.fileno(), self._readable, worker)
            await self._wait_until(
                lambda: self.endpoint is not None, self.startup_timeout_s, "worker 0's first agent to listen"
            )
            for worker in self._workers[1:]:
                self._send(worker, ("connect", self.endpoint))
            await self._wait_until(
                lambda: all(w.ready for w in self._workers),
                self.startup_timeout_s + self.mesh_timeout_s,
                "the mesh over every worker",
            )
        except BaseException:
            await self.close()
            raise

    def start_world(self) -> None:
        """Tell every worker to start its world at the first round boundary :data:`START_LEAD_S` from now."""
        if self._started:
            return
        t0 = self._first_round(START_LEAD_S)
        self.t_start = t0
        self.t_end = t0 + float(self.scenario.duration_s)
        self._started = True

    async def run(
        self,
        duration_s: float | None = None,
        *,
        on_tick: Callable[[ProcessSwarm], None] | None = None,
        tick_s: float = 1.0,
    ) -> None:
        """Run the worlds for ``duration_s`` seconds of scenario time (default: the scenario's duration)
        and collect every worker's result.

        ``on_tick`` is called every ``tick_s`` seconds. Cancelling the run stops the workers early; what
        they recorded is still collected (for up to 30 s) before the cancellation goes on.

        Raises:
            SwarmError: a worker died, failed or sent no result in time.
        """
        if not self._workers:
            raise SwarmError("the process swarm is not open")
        self.start_world()
        assert self.t_start is not None and self.t_end is not None
        duration = float(duration_s) if duration_s is not None else float(self.scenario.duration_s)
        self.t_end = min(self.t_end, self.t_start + duration)
        for worker in self._workers:
            self._send(worker, ("start", self.t_start, duration))
        cpu0, wall0 = time.process_time(), time.monotonic()
        try:
            deadline = self.t_end + 30.0 + self.mesh_timeout_s
            next_tick = self.clock.now() + tick_s
            while not all(w.result is not None for w in self._workers):
                self._raise_if_failed()
                now = self.clock.now()
                if now > deadline:
                    late = [w.index for w in self._workers if w.result is None]
                    raise SwarmError(f"worker(s) {late} sent no result by {deadline - self.t_start:.1f} s")
                if now >= next_tick:
                    next_tick = max(next_tick + tick_s, now)
                    if on_tick is not None:
                        on_tick(self)
                await self._changed_or(min(next_tick, deadline) - now)
        except asyncio.CancelledError:
            await asyncio.shield(self._stop_and_collect())
            raise
        finally:
            self.wall_s += time.monotonic() - wall0
            self.cpu_s += time.process_time() - cpu0
            self._merge_results()

    async def _stop_and_collect(self, timeout_s: float = 30.0) -> None:
        for worker in self._workers:
            self._send(worker, ("stop",))
        with contextlib.suppress(SwarmError):
            await self._wait_until(
                lambda: all(w.result is not None or w.gone for w in self._workers),
                timeout_s,
                "the workers' results",
            )

    async def close(self) -> None:
        """Stop every worker (each closes its sessions) and wait for them to exit; idempotent.

        A worker that has not exited 15 s after the request is terminated, and killed if that fails too.
        """
        if self._closed:
            return
        self._closed = True
        for worker in self._workers:
            self._send(worker, ("close",))
        deadline = time.monotonic() + 15.0
        for worker in self._workers:
            process = worker.process
            if process.pid is None:
                continue
            await asyncio.to_thread(process.join, max(0.1, deadline - time.monotonic()))
            if process.is_alive():
                log.warning("worker %d did not exit in time: terminating it", worker.index)
                process.terminate()
                await asyncio.to_thread(process.join, 5.0)
            if process.is_alive():
                process.kill()
                await asyncio.to_thread(process.join, 5.0)
        for worker in self._workers:
            self._detach(worker)
            worker.exitcode = worker.process.exitcode
            with contextlib.suppress(Exception):
                worker.process.close()

    # -- the pipes --------------------------------------------------------------------------------------

    def _send(self, worker: _Worker, message: tuple) -> None:
        if worker.gone:
            return
        try:
            worker.conn.send(message)
        except (BrokenPipeError, EOFError, OSError):
            self._gone(worker)

    def _readable(self, worker: _Worker) -> None:
        try:
            message = worker.conn.recv()
        except (EOFError, OSError):
            self._gone(worker)
            return
        except Exception as exc:  # an unpicklable message: the worker is out of step with us
            worker.error = f"unreadable message: {exc!r}"
            self._gone(worker)
            return
        kind = message[0]
        if kind == "endpoint":
            self.endpoint = message[1]
        elif kind == "ready":
            worker.ready = True
        elif kind == "decision":
            decision: Decision = message[1]
            self.decisions.append(decision)
            if self.on_decision is not None:
                try:
                    self.on_decision(decision)
                except Exception:
                    log.exception("on_decision failed")
        elif kind == "snapshot":
            self._snapshots.update(message[1])
        elif kind == "result":
            worker.result = message[1]
            self._snapshots.update(worker.result.snapshot)
        elif kind == "error":
            worker.error = str(message[1])
        if self._changed is not None:
            self._changed.set()

    def _detach(self, worker: _Worker) -> None:
        if self._loop is not None:
            with contextlib.suppress(Exception):
                self._loop.remove_reader(worker.conn.fileno())
        with contextlib.suppress(Exception):
            worker.conn.close()

    def _gone(self, worker: _Worker) -> None:
        if worker.gone:
            return
        worker.gone = True
        self._detach(worker)
        if self._changed is not None:
            self._changed.set()

    def _failure(self) -> SwarmError | None:
        for worker in self._workers:
            if worker.error is not None or (worker.gone and not self._closed and worker.result is None):
                process = worker.process
                with contextlib.suppress(Exception):
                    process.join(1.0)
                code = process.exitcode
                what = worker.error or "its pipe closed"
                return SwarmError(
                    f"worker {worker.index} (agents {','.join(worker.agents)}, pid {process.pid}) "
                    f"failed{'' if code is None else f' with exit code {code}'}: {what}"
                )
        return None

    def _raise_if_failed(self) -> None:
        failure = self._failure()
        if failure is not None:
            raise failure

    async def _changed_or(self, timeout_s: float) -> None:
        assert self._changed is not None
        self._changed.clear()
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(self._changed.wait(), timeout=max(0.0, timeout_s))

    async def _wait_until(self, predicate: Callable[[], bool], timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while not predicate():
            self._raise_if_failed()
            left = deadline - time.monotonic()
            if left <= 0:
                raise SwarmError(f"timed out after {timeout_s:g} s waiting for {what}")
            await self._changed_or(min(left, 0.5))
        self._raise_if_failed()

    # -- results ----------------------------------------------------------------------------------------

    def _merge_results(self) -> None:
        results = [w.result for w in self._workers if w.result is not None]
        self.cpu_s += sum(r.cpu_s for r in results)
        self.shared_hits = sum(r.shared_hits for r in results)
        self.shared_misses = sum(r.shared_misses for r in results)
        self.dropped_rounds = sum(r.dropped_rounds for r in results)
        rec = Recording()
        for r in results:
            if r.recording is None:
                continue
            if self.reference in r.snapshot:
                rec.ranges, rec.truth, rec.labels = r.recording.ranges, r.recording.truth, r.recording.labels
            rec.frames.update(r.recording.frames)
        self._rec = rec

    @property
    def results(self) -> list[WorkerResult]:
        """The workers' results received so far."""
        return [w.result for w in self._workers if w.result is not None]

    def snapshot(self) -> dict[str, AgentSnapshot]:
        """The latest state of every agent the workers reported, by node."""
        return dict(self._snapshots)

    def agent_counters(self) -> dict[str, dict[str, int]]:
        """Every agent's event counters at the end of the run, by node."""
        out: dict[str, dict[str, int]] = {}
        for r in self.results:
            out.update(r.counters)
        return out

    def agent_frame_times(self) -> dict[str, tuple[float, ...]]:
        """Every agent's recent frame compute times (milliseconds) at the end of the run, by node."""
        out: dict[str, tuple[float, ...]] = {}
        for r in self.results:
            out.update(r.frame_times)
        return out

    def _live_agents(self) -> Iterable[str]:
        return self.agent_ids

    @property
    def worker_pids(self) -> list[int | None]:
        """Process ids of the workers (None before they start)."""
        return [w.process.pid for w in self._workers]

    @property
    def exit_codes(self) -> list[int | None]:
        """The workers' exit codes after :meth:`close` (negative: killed by that signal)."""
        return [w.exitcode for w in self._workers]
