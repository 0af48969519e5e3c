"""A simulated arena with static and moving robots and their ground-truth positions.

The world is a pure function of its configuration and seed: :class:`World` precomputes every robot's path
on a fine time grid (``WorldConfig.time_step``) and answers position queries at any time by linear
interpolation between grid points. The grid is generated forward from ``t = 0`` in fixed chunks, only as far
as queries reach, so the answer for a given time never depends on which times were asked before.

Motion model (TurtleBot-like unicycle): each moving robot drives towards a random waypoint inside the arena at
a cruise speed of its own, turning with a bounded yaw rate and changing speed with a bounded acceleration; it
slows down while its heading is far from the waypoint direction and turns on the spot when the waypoint is
behind it. With ``dwell_s``, it stops at each waypoint it reaches (slowing down at the bounded acceleration)
and waits there for a time of its own before it sets off again. A step that would leave the arena (minus
``margin``) or bring two robots closer than ``min_separation`` is not taken: the robot stops there, and after
a near-collision it also picks a new waypoint. Speed never exceeds ``max_speed`` and the heading changes
continuously.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from sim_harness.errors import HarnessError

__all__ = [
    "Arena",
    "TruthRow",
    "UnknownNodeError",
    "World",
    "WorldConfig",
    "WorldConfigError",
    "WorldError",
    "convex_hull",
    "hull_depth",
    "truth_rows",
]


class WorldError(HarnessError):
    """Base class of the errors raised by the simulated world."""


class WorldConfigError(WorldError, ValueError):
    """A world configuration is invalid or cannot be realised (e.g. too many robots for the arena)."""


class UnknownNodeError(WorldError, KeyError):
    """A query named a node id that the world does not contain."""


@dataclass(frozen=True, slots=True)
class Arena:
    """A rectangular arena ``[0, width] x [0, height]`` in metres (default: the paper's 8 m x 9 m)."""

    width: float = 8.0
    """Extent along x in metres."""
    height: float = 9.0
    """Extent along y in metres."""

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise WorldConfigError(f"Arena.{name} must be a positive finite number, got {value!r}")

    def contains(self, points: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Whether points lie inside the arena shrunk by ``margin`` on every side.

        points: (..., 2) in metres. Returns a bool array of shape (...). Points on the border count as inside.
        """
        p = np.asarray(points, dtype=float)
        return (
            (p[..., 0] >= margin)
            & (p[..., 0] <= self.width - margin)
            & (p[..., 1] >= margin)
            & (p[..., 1] <= self.height - margin)
        )


@dataclass(frozen=True, slots=True)
class WorldConfig:
    """Parameters of a simulated world. Node ids are ``"1"`` .. ``str(n_nodes)``."""

    n_nodes: int = 8
    """Number of robots (the paper used 8: two static, six moving)."""
    static_nodes: tuple[str, ...] = ("1", "2")
    """Ids of the robots that never move (the paper's static reference nodes R1 and R2)."""
    arena: Arena = Arena()
    """The arena the robots move in."""
    max_speed: float = 0.3
    """Upper bound on every robot's speed in m/s (TurtleBot 4 Lite drives at up to about 0.3 m/s)."""
    min_speed_fraction: float = 0.5
    """Each leg towards a waypoint is driven at a cruise speed drawn uniformly from
    ``[min_speed_fraction, 1] * max_speed``."""
    max_turn_rate: float = 1.5
    """Upper bound on the yaw rate in rad/s."""
    max_acceleration: float = 0.5
    """Upper bound on the change of speed in m/s^2 while driving (avoiding a collision stops a robot at
    once)."""
    min_separation: float = 0.4
    """Robots are kept at least this far apart in metres (centre to centre), on the time grid."""
    margin: float = 0.3
    """Robot centres stay at least this far from the walls, in metres."""
    waypoint_tolerance: float = 0.25
    """A waypoint counts as reached within this distance in metres."""
    dwell_s: float = 0.0
    """Each moving robot stops at every waypoint it reaches and waits there for a time drawn uniformly from
    ``[0, dwell_s]`` seconds (a robot at a task, or waiting for its planner); 0: it drives on at once."""
    time_step: float = 0.05
    """Spacing of the precomputed trajectory grid in seconds; positions in between are interpolated."""
    horizon: float = 3600.0
    """Latest time in seconds the world can be queried at; later queries raise :class:`WorldError`."""

    def __post_init__(self) -> None:
        if not isinstance(self.n_nodes, int) or isinstance(self.n_nodes, bool) or self.n_nodes < 1:
            raise WorldConfigError(f"WorldConfig.n_nodes must be a positive integer, got {self.n_nodes!r}")
        ids = {str(i) for i in range(1, self.n_nodes + 1)}
        unknown = [s for s in self.static_nodes if s not in ids]
        if unknown:
            raise WorldConfigError(
                f"WorldConfig.static_nodes names ids {unknown} that are not among '1'..'{self.n_nodes}'"
            )
        if len(set(self.static_nodes)) != len(self.static_nodes):
            raise WorldConfigError(f"WorldConfig.static_nodes has duplicates: {self.static_nodes}")
        positive = (
            "max_speed",
            "max_turn_rate",
            "max_acceleration",
            "waypoint_tolerance",
            "time_step",
            "horizon",
        )
        for name in positive:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise WorldConfigError(f"WorldConfig.{name} must be a positive finite number, got {value!r}")
        for name in ("min_separation", "margin", "dwell_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise WorldConfigError(
                    f"WorldConfig.{name} must be a non-negative finite number, got {value!r}"
                )
        if not 0.0 < self.min_speed_fraction <= 1.0:
            raise WorldConfigError(
                f"WorldConfig.min_speed_fraction must be in (0, 1], got {self.min_speed_fraction!r}"
            )
        if 2 * self.margin >= min(self.arena.width, self.arena.height):
            raise WorldConfigError(
                f"WorldConfig.margin {self.margin} m leaves no room in a "
                f"{self.arena.width} m x {self.arena.height} m arena"
            )

    @property
    def ids(self) -> tuple[str, ...]:
        """All node ids in order: ``("1", ..., str(n_nodes))``."""
        return tuple(str(i) for i in range(1, self.n_nodes + 1))


class TruthRow(NamedTuple):
    """One ground-truth sample, a row of ``truth.csv`` (``t,node,x,y``)."""

    t: float
    """Time in seconds."""
    node: str
    """Node id."""
    x: float
    """x in metres."""
    y: float
    """y in metres."""


_CHUNK_STEPS = 400
"""Grid steps generated at a time when a query reaches beyond the grid computed so far."""
_PLACEMENT_ATTEMPTS = 20_000
"""Random draws allowed for placing all robots at ``min_separation`` before giving up."""


def _wrap_angle(a: np.ndarray) -> np.ndarray:
    """Angles wrapped to [-pi, pi)."""
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def _pairwise_distances(p: np.ndarray) -> np.ndarray:
    """(N, 2) -> (N, N) Euclidean distances."""
    return np.sqrt(_squared_distances(p))


def _squared_distances(p: np.ndarray) -> np.ndarray:
    """(N, 2) -> (N, N) squared Euclidean distances."""
    dx = p[:, 0, None] - p[None, :, 0]
    dy = p[:, 1, None] - p[None, :, 1]
    return dx * dx + dy * dy


class World:
    """Ground truth of one simulated run: where every robot is at any time.

    Deterministic in ``(config, seed)``; different seeds give different layouts and paths.
    """

    def __init__(self, config: WorldConfig | None = None, seed: int = 0) -> None:
        self._config = config if config is not None else WorldConfig()
        self._seed = int(seed)
        self._ids = self._config.ids
        self._index = {node: i for i, node in enumerate(self._ids)}
        n = self._config.n_nodes
        self._moving = np.ones(n, dtype=bool)
        for node in self._config.static_nodes:
            self._moving[self._index[node]] = False
        self._rng = np.random.default_rng(self._seed)
        lo, hi = self._inner_box()
        self._lo, self._hi = lo, hi
        self._pos = self._place_initial()
        self._heading = self._rng.uniform(-np.pi, np.pi, n)
        self._speed = np.zeros(n)
        self._waypoint = self._draw_points(n)
        self._cruise = self._draw_cruise(n)
        self._wait = np.zeros(n)  # seconds each robot still waits at the waypoint it reached
        self._max_steps = math.ceil(self._config.horizon / self._config.time_step) + 1
        self._grid = self._pos[None, :, :].copy()

    # -- public API -----------------------------------------------------------------------------------

    @property
    def config(self) -> WorldConfig:
        """The configuration this world was built from."""
        return self._config

    @property
    def seed(self) -> int:
        """The seed this world was built from."""
        return self._seed

    @property
    def ids(self) -> tuple[str, ...]:
        """All node ids, ``("1", ..., "N")``."""
        return self._ids

    @property
    def static_ids(self) -> tuple[str, ...]:
        """Ids of the robots that never move."""
        return tuple(node for node, m in zip(self._ids, self._moving, strict=True) if not m)

    @property
    def moving_ids(self) -> tuple[str, ...]:
        """Ids of the robots that move."""
        return tuple(node for node, m in zip(self._ids, self._moving, strict=True) if m)

    def positions(self, t: float) -> dict[str, np.ndarray]:
        """Every robot's position at time ``t`` (seconds) as ``{id: array([x, y])}`` in metres."""
        arr = self.position_array(t)
        return {node: arr[i].copy() for i, node in enumerate(self._ids)}

    def position_array(self, t: float, ids: Sequence[str] | None = None) -> np.ndarray:
        """Positions at time ``t`` (seconds): (len(ids), 2) in metres, rows in the order of ``ids``
        (default: all ids in order). Times before 0 give the starting layout."""
        return self.trajectory(np.array([t], dtype=float), ids)[0]

    def trajectory(self, times: Iterable[float] | np.ndarray, ids: Sequence[str] | None = None) -> np.ndarray:
        """Positions at many times: times (T,) in seconds -> (T, len(ids), 2) in metres.

        Raises :class:`WorldError` for a non-finite time or one beyond ``config.horizon``, and
        :class:`UnknownNodeError` for an id the world does not contain.
        """
        ts = np.asarray(list(times) if not isinstance(times, np.ndarray) else times, dtype=float).reshape(-1)
        cols = self._columns(ids)
        if ts.size == 0:
            return np.zeros((0, len(cols), 2))
        if not np.all(np.isfinite(ts)):
            raise WorldError("World positions were asked for at a non-finite time")
        if ts.max() > self._config.horizon:
            raise WorldError(
                f"World positions were asked for at t={ts.max():.3f} s, beyond the horizon of "
                f"{self._config.horizon} s (raise WorldConfig.horizon)"
            )
        u = np.clip(ts, 0.0, None) / self._config.time_step
        k = np.floor(u).astype(np.int64)
        frac = (u - k)[:, None, None]
        self._ensure_steps(int(k.max()) + 2)
        k = np.minimum(k, self._grid.shape[0] - 2)
        a = self._grid[k][:, cols, :]
        b = self._grid[k + 1][:, cols, :]
        return a + (b - a) * frac

    # -- construction ----------------------------------------------------------------------------------

    def _columns(self, ids: Sequence[str] | None) -> list[int]:
        if ids is None:
            return list(range(len(self._ids)))
        if isinstance(ids, str):
            raise UnknownNodeError(f"World ids must be a sequence of node ids, got the single string {ids!r}")
        try:
            return [self._index[node] for node in ids]
        except KeyError as exc:
            raise UnknownNodeError(
                f"World has no node {exc.args[0]!r} (ids are '1'..'{self._config.n_nodes}')"
            ) from exc

    def _inner_box(self) -> tuple[np.ndarray, np.ndarray]:
        m = self._config.margin
        arena = self._config.arena
        return np.array([m, m]), np.array([arena.width - m, arena.height - m])

    def _draw_points(self, count: int) -> np.ndarray:
        return self._rng.uniform(self._lo, self._hi, size=(count, 2))

    def _draw_cruise(self, count: int) -> np.ndarray:
        cfg = self._config
        return cfg.max_speed * self._rng.uniform(cfg.min_speed_fraction, 1.0, size=count)

    def _place_initial(self) -> np.ndarray:
        n = self._config.n_nodes
        sep = self._config.min_separation
        placed: list[np.ndarray] = []
        attempts = 0
        while len(placed) < n:
            if attempts >= _PLACEMENT_ATTEMPTS:
                raise WorldConfigError(
                    f"could not place {n} robots {sep} m apart in the arena after {attempts} draws; "
                    "use fewer robots, a larger arena or a smaller min_separation"
                )
            attempts += 1
            candidate = self._draw_points(1)[0]
            if all(np.hypot(*(candidate - q)) >= sep for q in placed):
                placed.append(candidate)
        return np.array(placed)

    def _ensure_steps(self, needed: int) -> None:
        """Extend the grid to at least ``needed`` samples (capped at the horizon), chunk by chunk."""
        needed = min(needed, self._max_steps)
        if self._grid.shape[0] >= needed:
            return
        chunks = [self._grid]
        total = self._grid.shape[0]
        while total < needed:
            steps = min(_CHUNK_STEPS, self._max_steps - total)
            chunk = np.empty((steps, self._config.n_nodes, 2))
            for s in range(steps):
                self._step()
                chunk[s] = self._pos
            chunks.append(chunk)
            total += steps
        self._grid = np.concatenate(chunks, axis=0)

    def _step(self) -> None:
        """Advance the robots by one grid step."""
        cfg = self._config
        dt = cfg.time_step
        moving = self._moving
        pos = self._pos

        to_wp = self._waypoint - pos
        dist = np.hypot(to_wp[:, 0], to_wp[:, 1])
        reached = moving & (dist < cfg.waypoint_tolerance)
        if reached.any():
            self._renew_waypoints(reached)
            if cfg.dwell_s > 0:  # (no draw without it: the worlds without dwelling stay as they were)
                self._wait[reached] = self._rng.uniform(0.0, cfg.dwell_s, int(reached.sum()))
            to_wp = self._waypoint - pos

        desired = np.arctan2(to_wp[:, 1], to_wp[:, 0])
        err = _wrap_angle(desired - self._heading)
        turn = np.clip(err, -cfg.max_turn_rate * dt, cfg.max_turn_rate * dt)
        heading = np.where(moving, _wrap_angle(self._heading + turn), self._heading)
        remaining = _wrap_angle(desired - heading)
        commanded = self._cruise * np.clip(np.cos(remaining), 0.0, None)
        waiting = self._wait > 0.0
        commanded[waiting] = 0.0
        self._wait[waiting] = np.maximum(self._wait[waiting] - dt, 0.0)
        dv = cfg.max_acceleration * dt
        speed = np.clip(commanded, self._speed - dv, self._speed + dv)
        speed = np.where(moving, np.clip(speed, 0.0, cfg.max_speed), 0.0)

        step = speed[:, None] * dt * np.stack([np.cos(heading), np.sin(heading)], axis=1)
        new = pos + step

        blocked = moving & ~cfg.arena.contains(new, cfg.margin)
        new[blocked] = pos[blocked]
        collided = self._resolve_collisions(pos, new)
        speed[blocked | collided] = 0.0
        if collided.any():
            self._renew_waypoints(collided)

        self._pos = new
        self._heading = heading
        self._speed = speed

    def _renew_waypoints(self, mask: np.ndarray) -> None:
        count = int(mask.sum())
        self._waypoint[mask] = self._draw_points(count)
        self._cruise[mask] = self._draw_cruise(count)

    def _resolve_collisions(self, old: np.ndarray, new: np.ndarray) -> np.ndarray:
        """Undo (in place, in ``new``) the moves that bring two robots closer than ``min_separation``.

        A pair is in conflict when its new distance is below the separation and smaller than before; every
        robot of a conflicting pair that moved is put back. Repeats until no conflict is left (putting every
        mover back restores the previous, valid layout, so this ends). Returns the mask of robots put back.
        """
        sep2 = self._config.min_separation**2
        n = len(new)
        reverted = np.zeros(n, dtype=bool)
        if sep2 <= 0 or n < 2:
            return reverted
        off_diagonal = ~np.eye(n, dtype=bool)
        d_new = _squared_distances(new)
        if not np.any((d_new < sep2) & off_diagonal):
            return reverted
        d_old = _squared_distances(old)
        moved = np.any(new != old, axis=1)
        while True:
            conflict = (d_new < sep2) & (d_new < d_old) & off_diagonal
            culprits = np.any(conflict, axis=1) & moved
            if not culprits.any():
                return reverted
            new[culprits] = old[culprits]
            moved &= ~culprits
            reverted |= culprits
            d_new = _squared_distances(new)


def truth_rows(world: World, times: Iterable[float], ids: Sequence[str] | None = None) -> list[TruthRow]:
    """Ground-truth rows for ``truth.csv``: one :class:`TruthRow` per node per time, ordered by time then by
    the order of ``ids`` (default: all of the world's ids)."""
    ts = np.asarray(list(times), dtype=float).reshape(-1)
    nodes = tuple(world.ids if ids is None else ids)
    traj = world.trajectory(ts, nodes)
    return [
        TruthRow(float(t), node, float(traj[k, i, 0]), float(traj[k, i, 1]))
        for k, t in enumerate(ts)
        for i, node in enumerate(nodes)
    ]


def convex_hull(points: np.ndarray) -> np.ndarray:
    """Indices of the vertices of the convex hull of (N, 2) points, counter-clockwise (Andrew's monotone
    chain; points on an edge between two vertices are not vertices). Fewer than three distinct points, or
    all on one line: the extreme points."""
    p = np.asarray(points, dtype=float).reshape(-1, 2)
    order = sorted(range(len(p)), key=lambda k: (p[k, 0], p[k, 1]))
    if len(order) < 3:
        return np.array(order, dtype=np.int64)

    def cross(o: int, a: int, b: int) -> float:
        return float((p[a, 0] - p[o, 0]) * (p[b, 1] - p[o, 1]) - (p[a, 1] - p[o, 1]) * (p[b, 0] - p[o, 0]))

    def chain(indices: list[int]) -> list[int]:
        out: list[int] = []
        for k in indices:
            while len(out) >= 2 and cross(out[-2], out[-1], k) <= 0.0:
                out.pop()
            out.append(k)
        return out

    lower, upper = chain(order), chain(order[::-1])
    return np.array(lower[:-1] + upper[:-1], dtype=np.int64)


def hull_depth(points: np.ndarray) -> np.ndarray:
    """(N, 2) points -> (N,) distance in metres of each point to the boundary of the points' convex hull:
    0 on the hull (its vertices and its edges), positive inside. A point with depth 0 is *on the hull* of
    the swarm: it can move outwards with nothing beyond it."""
    p = np.asarray(points, dtype=float).reshape(-1, 2)
    hull = convex_hull(p)
    if hull.size < 3:
        return np.zeros(len(p))
    a = p[hull]
    b = p[np.roll(hull, -1)]
    ab = b - a
    length2 = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-300)
    ap = p[:, None, :] - a[None, :, :]
    u = np.clip(np.einsum("nhj,hj->nh", ap, ab) / length2, 0.0, 1.0)
    nearest = a[None, :, :] + u[..., None] * ab[None, :, :]
    depth = np.min(np.hypot(*(p[:, None, :] - nearest).transpose(2, 0, 1)), axis=1)
    depth[hull] = 0.0
    return depth
