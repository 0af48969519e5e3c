"""The robot's agent apart from its test harness: what a robot process loads, and what `--help` loads."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from agent.cli import command_sets
from agent.sources import source_kinds


def _loaded_after(code: str) -> list[str]:
    """The modules a fresh interpreter has loaded after running ``code``."""
    probe = code + "\nimport json, sys\nprint(json.dumps(sorted(sys.modules)))\n"
    out = subprocess.run([sys.executable, "-c", probe], check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def test_the_robots_agent_should_load_no_module_of_the_harness() -> None:
    loaded = _loaded_after(
        "import agent.node, agent.agent_cli, agent.sources, agent.replay\n"
        "import argparse\n"
        "from agent.agent_cli import add_agent\n"
        "parser = argparse.ArgumentParser()\n"
        "add_agent(parser.add_subparsers())\n"
    )
    assert "agent.node" in loaded
    assert [m for m in loaded if m == "sim_harness" or m.startswith("sim_harness.")] == []


def test_the_robots_agent_should_load_neither_scipys_statistics_nor_its_optimisers() -> None:
    """Two of scipy's slowest imports (about a second of a robot agent's start): the estimator's quantiles
    come from ``scipy.special``, and ``scipy.optimize`` only with ``Solver.SCIPY``."""
    loaded = _loaded_after(
        "import agent.node, agent.agent_cli, agent.replay, agent.estimation, agent.tracker\n"
        "from agent.estimation.pipeline import node_threshold, rss_floor, rss_threshold\n"
        "node_threshold(8, 1e-3), rss_floor(20, 1e-2), rss_threshold(20, 1e-2)\n"
    )
    assert "agent.estimation.pipeline" in loaded and "scipy.special" in loaded
    assert [m for m in loaded if m.startswith(("scipy.stats", "scipy.optimize"))] == []


def test_help_should_load_no_numerical_library_zenoh_or_plotting() -> None:
    loaded = _loaded_after(
        "from agent.cli import main\ntry:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
    )
    heavy = [m for m in loaded if m.split(".")[0] in ("scipy", "zenoh", "matplotlib", "numpy")]
    assert heavy == []


def test_help_should_list_the_agents_and_the_harness_commands(capsys) -> None:
    from agent.cli import main

    with pytest.raises(SystemExit):
        main(["--help"])
    out = capsys.readouterr().out
    for name in ("replay", "agent", "query", "keygen", "simulate", "score", "report", "experiment", "bench"):
        assert f"    {name} " in out
    assert "    sim " in out and "    demo " in out


def test_the_harness_should_register_its_commands_and_the_sim_source() -> None:
    names = [c.name for s in command_sets() for c in s.commands]
    assert names[:4] == ["replay", "agent", "query", "keygen"]
    assert {"simulate", "score", "report", "experiment", "bench", "sim", "demo"} <= set(names)
    assert "sim" in source_kinds()


@pytest.mark.slow
def test_a_plotting_command_without_matplotlib_should_name_the_plot_extra(tmp_path) -> None:
    """A robot install has no matplotlib: figures then fail with one line that says what to install."""
    from sim_harness.scenarios import get_scenario
    from sim_harness.simulate import simulate, write_run

    run = write_run(simulate(get_scenario("nominal"), 0), tmp_path / "run").directory
    frames = tmp_path / "frames.jsonl"
    replay = ["replay", str(run / "ranges.csv"), "--out", str(frames), "--quiet"]
    assert subprocess.run([sys.executable, "-m", "agent.cli", *replay], capture_output=True).returncode == 0
    blocked = (
        "import sys; sys.modules['matplotlib'] = None\nfrom agent.cli import main\nraise SystemExit(main())"
    )
    done = subprocess.run(
        [sys.executable, "-c", blocked, "report", str(run), str(frames), "--out", str(tmp_path / "fig")],
        capture_output=True,
        text=True,
    )
    assert done.returncode == 2, done.stderr
    assert "uwb-swarm[plot]" in done.stderr and len(done.stderr.strip().splitlines()) == 1
