"""``rig check base`` against the simulator: it passes, and each injected defect fails exactly its own clause.

The verdicts use the base's own clock (telemetry and heartbeat stamps), so a
busy machine changes latencies, not outcomes.
"""

from __future__ import annotations

import asyncio
import json

import pytest

from drivers.robot_base.bumble_backend import VirtualAir
from drivers.robot_base.simulator import SIM_PAIRING_KEY, RobotBaseSimConfig, RobotBaseSimulator, SimDefects
from rig.check import base as check
from rig.check.results import ConformanceReport
from rig.errors import RigError


pytestmark = pytest.mark.usefixtures("no_collector_pauses")


async def check_sim(config: RobotBaseSimConfig = RobotBaseSimConfig(), key: bytes = SIM_PAIRING_KEY) -> ConformanceReport:
    air = VirtualAir()  # one air per simulator: runs side by side do not hear each other
    async with RobotBaseSimulator(air, config) as sim:
        async with asyncio.timeout(90.0):
            return await check.check_robot_base(air.bleak_backend(), name=sim.config.name, key=key)


def run_check(config: RobotBaseSimConfig = RobotBaseSimConfig(), key: bytes = SIM_PAIRING_KEY) -> ConformanceReport:
    return asyncio.run(check_sim(config, key))


def failed(report: ConformanceReport) -> list[str]:
    return [r.what for r in report.failures()]


DEFECTS = [
    (SimDefects(watchdog_extra_s=0.15), {}, check.WATCHDOG),
    (SimDefects(unknown_type_as_bad_length=True), {}, check.BAD_FRAMES),
    (SimDefects(), {"telemetry_hz": 10.0}, check.TELEMETRY_RATE),
    (SimDefects(clock_step_back_us=80_000), {}, check.CLOCK_MONOTONIC),
    (SimDefects(ack_delay_s=0.2), {}, check.ACK_DEADLINE),
    (SimDefects(late_braking=True), {}, check.TRAVEL_LIMIT),
    (SimDefects(accept_unauthenticated=True), {}, check.PAIRING_UNPAIRED),
    (SimDefects(ignore_speed_limit=True), {}, check.LIMITS),
]


@pytest.fixture(scope="module")
def reports() -> dict[str, ConformanceReport]:
    """Each defective simulator, checked one after the other.

    Not side by side: the watchdog, ACK-deadline and travel clauses are real time, and nine bases and
    nine checks on one event loop made their timing depend on how busy the machine was (a conforming
    base then 'tripped' 80 ms late). The collector is frozen for the same reason (tests/conftest.py).
    """
    import gc

    configs = {clause: RobotBaseSimConfig(defects=d, **o) for d, o, clause in DEFECTS}
    gc.collect()
    gc.freeze()
    try:
        return {name: run_check(config) for name, config in configs.items()}
    finally:
        gc.unfreeze()


def test_the_simulator_passes_every_clause() -> None:
    report = run_check()
    assert [r.what for r in report.results] == list(check.CLAUSES)
    assert failed(report) == [], [(r.what, r.detail) for r in report.failures()]
    assert report.exit_code() == 0
    travel = next(r for r in report.results if r.what == check.TRAVEL_LIMIT)
    assert "0.20 m/s" in travel.detail


@pytest.mark.slow  # nine real-time runs of the whole contract, ~100 s: `make test-slow`
@pytest.mark.parametrize("clause", [c for _, _, c in DEFECTS])
def test_each_injected_defect_fails_exactly_the_clause_that_names_it(reports: dict[str, ConformanceReport], clause: str) -> None:
    report = reports[clause]
    assert failed(report) == [clause], [(r.what, r.detail) for r in report.failures()]
    assert report.exit_code() == 1


def test_a_wrong_key_is_exit_2_with_one_line() -> None:
    with pytest.raises(RigError, match=r"^robot base lidar-rig-base: pairing refused \(wrong key\?\)$"):
        run_check(key=b"\x00" * 32)


def test_cli_json_is_one_strict_object_and_usage_errors_are_exit_2(capsys: pytest.CaptureFixture[str], monkeypatch, tmp_path) -> None:
    from rig.cli import main

    monkeypatch.delenv(check.KEY_ENV, raising=False)
    assert main(["check", "base", "--name", "nowhere"]) == 2
    assert "no pairing key: give --key-file" in capsys.readouterr().err
    bad = tmp_path / "key"
    bad.write_text("abc")
    assert main(["check", "base", "--key-file", str(bad)]) == 2
    assert "neither 32 raw bytes nor 64 hex digits" in capsys.readouterr().err
    assert main(["check", "base", "--sim", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["ok"] is True and out["failed"] == 0 and len(out["results"]) == len(check.CLAUSES)


def test_read_key_accepts_raw_bytes_and_hex(tmp_path, monkeypatch) -> None:
    raw = tmp_path / "raw"
    raw.write_bytes(SIM_PAIRING_KEY)
    assert check.read_key(raw) == SIM_PAIRING_KEY
    monkeypatch.setenv(check.KEY_ENV, SIM_PAIRING_KEY.hex())
    assert check.read_key(None) == SIM_PAIRING_KEY
