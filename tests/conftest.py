"""Shared fixtures: leak guards for Zenoh sessions and asyncio tasks, and a unique key prefix per test.

The tests run numpy's BLAS with one thread, as the command line does (:func:`agent.cli.limit_blas_threads`):
the real-time swarm tests need the second core for Zenoh's threads. Property tests draw the same examples
on every run (Hypothesis ``derandomize``, no example database); ``HYPOTHESIS_PROFILE=explore`` draws new
ones, to look for failing cases (pin what it finds with ``@example``)."""

from __future__ import annotations

import asyncio
import inspect
import os
import threading
import uuid

import pytest
from hypothesis import settings

from agent.threads import limit_blas_threads

limit_blas_threads()
settings.register_profile("deterministic", derandomize=True, database=None)
settings.register_profile("explore")
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "deterministic"))

_opened: dict[int, object] = {}
_lock = threading.Lock()


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Every coroutine test also gets the task-leak guard (async, so that it runs on the test's loop)."""
    for item in items:
        function = getattr(item, "function", None)
        if function is not None and inspect.iscoroutinefunction(function):
            names = getattr(item, "fixturenames", None)
            if names is not None and "no_leaked_tasks" not in names:
                names.append("no_leaked_tasks")


@pytest.fixture(autouse=True)
def no_leaked_sessions(monkeypatch: pytest.MonkeyPatch):
    """Fail a test that leaves a Zenoh session open (and close it, or the interpreter hangs at exit)."""
    try:
        import zenoh
    except ImportError:  # pragma: no cover - zenoh is a dependency
        yield
        return
    real_open = zenoh.open

    def tracking_open(*args, **kwargs):
        session = real_open(*args, **kwargs)
        with _lock:
            _opened[id(session)] = session
        return session

    monkeypatch.setattr(zenoh, "open", tracking_open)
    yield
    with _lock:
        sessions = list(_opened.values())
        _opened.clear()
    leaked = [s for s in sessions if not s.is_closed()]
    for session in leaked:
        session.close()
    if leaked:
        pytest.fail(f"test left {len(leaked)} Zenoh session(s) open", pytrace=False)


@pytest.fixture
async def no_leaked_tasks():
    """Fail a coroutine test that leaves asyncio tasks running (they are cancelled first)."""
    yield
    await asyncio.sleep(0)
    current = asyncio.current_task()
    leaked = [t for t in asyncio.all_tasks() if t is not current and not t.done()]
    for task in leaked:
        task.cancel()
    if leaked:
        await asyncio.gather(*leaked, return_exceptions=True)
        names = ", ".join(sorted(t.get_name() for t in leaked))
        pytest.fail(f"test left {len(leaked)} asyncio task(s) running: {names}", pytrace=False)


@pytest.fixture
def key_prefix() -> str:
    """A key prefix no other test uses, so concurrent or leftover traffic is never seen."""
    return f"test/{uuid.uuid4().hex[:16]}/uwb"
