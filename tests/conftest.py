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
