"""Shared fixtures."""

from __future__ import annotations

import gc

import pytest


@pytest.fixture()
def no_collector_pauses():
    """The simulated base and the check share one event loop in this process, and the watchdog is real
    time (300 ms): late in a long test session a full garbage collection over everything earlier tests
    left can stall that loop long enough to look like a host that stopped heartbeating. Freezing what
    exists keeps the collector's pauses to what this test allocates."""
    gc.collect()
    gc.freeze()
    yield
    gc.unfreeze()


@pytest.fixture(autouse=True)
def live_view_on_any_free_port(monkeypatch: pytest.MonkeyPatch) -> None:
    """`rig record` and `rig run` serve the live view by default on the profile's port (8765): in tests on any
    free port instead ($RIG_LIVE_PORT, inherited by subprocesses), so two test runs on one machine, or a
    Foxglove bridge left open, never collide on it."""
    monkeypatch.setenv("RIG_LIVE_PORT", "0")
