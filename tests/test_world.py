"""Tests of the simulated world: motion bounds, arena, static nodes, determinism and scale."""

from __future__ import annotations

import numpy as np
import pytest

from protocol.logs import read_truth, write_truth
from sim_harness.world import (
    Arena,
    TruthRow,
    UnknownNodeError,
    World,
    WorldConfig,
    WorldConfigError,
    WorldError,
    truth_rows,
)

DURATION_S = 120.0


@pytest.fixture(scope="module")
def world() -> World:
    return World(WorldConfig(), seed=7)


@pytest.fixture(scope="module")
def fine_path(world: World) -> tuple[np.ndarray, np.ndarray]:
    times = np.arange(0.0, DURATION_S, 0.013)
    return times, world.trajectory(times)


def _segment_speeds(times: np.ndarray, path: np.ndarray) -> np.ndarray:
    return np.linalg.norm(np.diff(path, axis=0), axis=2) / np.diff(times)[:, None]


def test_default_world_should_match_the_paper_setup(world: World) -> None:
    assert world.config.arena == Arena(8.0, 9.0)
    assert world.ids == ("1", "2", "3", "4", "5", "6", "7", "8")
    assert world.static_ids == ("1", "2")
    assert world.moving_ids == ("3", "4", "5", "6", "7", "8")


def test_speed_should_never_exceed_the_bound(world: World, fine_path: tuple[np.ndarray, np.ndarray]) -> None:
    times, path = fine_path
    speeds = _segment_speeds(times, path)
    assert speeds.max() <= world.config.max_speed * (1 + 1e-9)
    # the bound is not vacuous: moving robots do drive near it
    assert speeds.max() > 0.8 * world.config.max_speed


def test_moving_nodes_should_travel_and_static_nodes_should_stay(
    world: World, fine_path: tuple[np.ndarray, np.ndarray]
) -> None:
    _, path = fine_path
    travelled = np.linalg.norm(np.diff(path, axis=0), axis=2).sum(axis=0)
    static = [world.ids.index(n) for n in world.static_ids]
    moving = [world.ids.index(n) for n in world.moving_ids]
    assert np.all(path[:, static, :] == path[0, static, :])
    assert np.all(travelled[moving] > 0.25 * world.config.max_speed * DURATION_S)


def test_nodes_should_stay_inside_the_arena_with_margin(
    world: World, fine_path: tuple[np.ndarray, np.ndarray]
) -> None:
    _, path = fine_path
    assert np.all(world.config.arena.contains(path, world.config.margin - 1e-12))


def test_heading_should_change_no_faster_than_the_turn_rate(world: World) -> None:
    cfg = world.config
    grid_times = np.arange(0.0, DURATION_S, cfg.time_step)
    path = world.trajectory(grid_times)
    steps = np.diff(path, axis=0)
    length = np.linalg.norm(steps, axis=2)
    heading = np.arctan2(steps[..., 1], steps[..., 0])
    turn = np.abs((np.diff(heading, axis=0) + np.pi) % (2 * np.pi) - np.pi)
    both_moving = (length[1:] > 1e-9) & (length[:-1] > 1e-9)
    assert both_moving.sum() > 1000
    assert turn[both_moving].max() <= cfg.max_turn_rate * cfg.time_step + 1e-9


@pytest.mark.slow
def test_world_should_be_deterministic_by_seed_and_independent_of_query_order() -> None:
    a = World(WorldConfig(), seed=11)
    b = World(WorldConfig(), seed=11)
    late = a.position_array(95.0)
    early = a.position_array(3.2)
    assert np.array_equal(b.position_array(3.2), early)
    assert np.array_equal(b.position_array(95.0), late)
    assert np.array_equal(a.trajectory([0.0, 17.5, 42.01]), b.trajectory([0.0, 17.5, 42.01]))


def test_different_seeds_should_give_different_worlds() -> None:
    a = World(WorldConfig(), seed=1).position_array(10.0)
    b = World(WorldConfig(), seed=2).position_array(10.0)
    assert np.abs(a - b).max() > 0.1


@pytest.mark.parametrize("n_nodes", [16, 32])
def test_large_swarms_should_respect_bounds_and_separation(n_nodes: int) -> None:
    cfg = WorldConfig(n_nodes=n_nodes)
    world = World(cfg, seed=5)
    times = np.arange(0.0, 60.0, cfg.time_step)  # grid points, where separation is enforced
    path = world.trajectory(times)
    assert path.shape == (len(times), n_nodes, 2)
    assert np.all(cfg.arena.contains(path, cfg.margin - 1e-12))
    assert _segment_speeds(times, path).max() <= cfg.max_speed * (1 + 1e-9)
    diff = path[:, :, None, :] - path[:, None, :, :]
    dist = np.linalg.norm(diff, axis=3) + np.eye(n_nodes) * 1e9
    assert dist.min() >= cfg.min_separation - 1e-9


def test_32_nodes_at_10_hz_for_60_s_should_stay_in_the_arena() -> None:
    config = WorldConfig(n_nodes=32)
    world = World(config, seed=3)
    for t in np.arange(0.0, 60.0, 0.1):
        positions = world.position_array(float(t))
        assert positions.shape == (32, 2) and np.all(config.arena.contains(positions, config.margin - 1e-12))


def test_positions_should_agree_with_position_array_and_selected_ids(world: World) -> None:
    pos = world.positions(12.34)
    arr = world.position_array(12.34, ["5", "1"])
    assert set(pos) == set(world.ids)
    assert np.array_equal(arr[0], pos["5"])
    assert np.array_equal(arr[1], pos["1"])
    pos["5"][0] = -100.0  # returned arrays are copies
    assert world.positions(12.34)["5"][0] != -100.0


def test_times_before_zero_should_give_the_start_layout(world: World) -> None:
    assert np.array_equal(world.position_array(-5.0), world.position_array(0.0))


def test_truth_rows_should_list_every_node_at_every_time(world: World) -> None:
    rows = truth_rows(world, [0.0, 0.5], ["3", "1"])
    assert [(r.t, r.node) for r in rows] == [(0.0, "3"), (0.0, "1"), (0.5, "3"), (0.5, "1")]
    assert isinstance(rows[0], TruthRow)
    expected = world.position_array(0.5, ["3"])[0]
    assert (rows[2].x, rows[2].y) == (float(expected[0]), float(expected[1]))
    assert len(truth_rows(world, [1.0, 2.0, 3.0])) == 3 * len(world.ids)


def test_truth_rows_should_round_trip_through_truth_csv(world: World, tmp_path) -> None:
    times = [0.0, 0.5, 1.0]
    path = tmp_path / "truth.csv"
    write_truth(path, truth_rows(world, times))
    truth = read_truth(path)
    assert truth.ids == world.ids
    np.testing.assert_allclose(truth.positions_at(0.5, world.ids), world.position_array(0.5), atol=1e-6)


def test_bad_queries_should_raise_clear_errors(world: World) -> None:
    with pytest.raises(UnknownNodeError, match="'9'"):
        world.position_array(1.0, ["1", "9"])
    with pytest.raises(WorldError, match="horizon"):
        world.position_array(world.config.horizon + 1.0)
    with pytest.raises(WorldError, match="non-finite"):
        world.position_array(float("nan"))


@pytest.mark.parametrize(
    ("kwargs", "fragment"),
    [
        ({"n_nodes": 0}, "n_nodes"),
        ({"n_nodes": 3, "static_nodes": ("1", "7")}, "static_nodes"),
        ({"max_speed": -1.0}, "max_speed"),
        ({"margin": 5.0}, "margin"),
        ({"min_speed_fraction": 0.0}, "min_speed_fraction"),
        ({"dwell_s": -1.0}, "dwell_s"),
        ({"dwell_s": float("inf")}, "dwell_s"),
    ],
)
def test_invalid_configs_should_be_rejected(kwargs: dict, fragment: str) -> None:
    with pytest.raises(WorldConfigError, match=fragment):
        WorldConfig(**kwargs)


def test_overcrowded_arena_should_be_rejected() -> None:
    cfg = WorldConfig(n_nodes=40, arena=Arena(2.0, 2.0), margin=0.1, min_separation=0.5)
    with pytest.raises(WorldConfigError, match="could not place"):
        World(cfg, seed=0)


def test_robots_that_dwell_should_stand_longer_and_set_off_within_the_acceleration_bound() -> None:
    # 300 s of six moving robots with stops of up to 3 s at each waypoint stand still in about 7-10 % of the
    # time, against 4-5 % for robots that drive on (turning on the spot, avoiding each other); speeding up
    # stays within the acceleration bound, from standing too
    times = np.arange(0.0, 300.0, 0.05)
    standing = []
    for dwell in (3.0, 0.0):
        config = WorldConfig(n_nodes=6, static_nodes=(), dwell_s=dwell)
        path = World(config, seed=4).trajectory(times)
        speed = np.linalg.norm(np.diff(path, axis=0), axis=2) / 0.05  # (T-1, N)
        standing.append(float(np.mean(speed < 1e-9)))
        # (a robot that avoids a collision stops at once)
        assert np.all(np.diff(speed, axis=0) <= config.max_acceleration * 0.05 + 1e-6)
    dwelling, driving = standing
    assert dwelling > driving + 0.03
