"""``rig devices``: the CLI end to end (subprocess, with timeouts) and the probes' failure paths.

The simulated rig is probed through the very functions that probe the lab: the
L515 through a librealsense context, the X4M05 through a serial port, the robot
base through a bleak backend. The failure tests use real transports that stay
silent (a pty nobody answers, a software L515 that never sends a frame, a
D-Bus address with nothing behind it) rather than mocks of our own code.
"""

from __future__ import annotations

import asyncio
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pyrealsense2 as rs
import pytest

from rig.devices import (
    KIND_BASE,
    KIND_LIDAR,
    KIND_RADAR,
    ProbeSettings,
    ProbeStatus,
    probe_l515,
    probe_robot_bases,
    probe_x4m05,
    scan_robot_bases,
    x4m05_ports,
)
from rig.errors import RigError
from rig.sim_device_set import emulated_port_info

REPO = Path(__file__).resolve().parents[1]
NO_DBUS = "unix:path=/nonexistent/rig-test-no-system-bus"
"""A system-bus address with nothing behind it: BlueZ is unreachable, as on a machine without Bluetooth."""
no_hardware_here = pytest.mark.skipif(os.environ.get("RIG_HARDWARE") == "1",
                                      reason="asserts that nothing is attached; this machine has hardware")


def rig_cli(*args: str, timeout_s: float = 60.0, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rig.cli", *args], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout_s, env={**os.environ, **(env or {})})


def test_devices_sim_json_lists_one_answering_device_of_each_kind() -> None:
    proc = rig_cli("devices", "--sim", "--json")
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    report = json.loads(proc.stdout)
    assert report["simulated"] is True and report["all_ok"] is True and report["ready"] is True
    by_kind = {kind: [d for d in report["devices"] if d["kind"] == kind] for kind in (KIND_LIDAR, KIND_RADAR, KIND_BASE)}
    assert all(len(found) == 1 for found in by_kind.values()), report["devices"]
    (lidar,), (radar,), (base,) = by_kind.values()
    for device in (lidar, radar, base):
        assert device["status"] == "ok", device
        assert 0 < device["latency_ms"] < 5000, device
    assert lidar["address"] == "f0000001" and lidar["firmware"] == "01.05.08.01"
    assert lidar["details"]["depth_modes"] == ["320x240@30", "640x480@30", "1024x768@30"]
    assert lidar["details"]["first_frame_valid_fraction"] > 0.5
    assert radar["address"].startswith("/dev/") and "x4m05-esp32s3" in radar["firmware"]
    assert radar["details"]["usb_id"] == "303A:1001"
    assert base["device"] == "lidar-rig-base" and base["details"]["state"] == "IDLE"
    assert 0 < base["details"]["battery_pct"] <= 100


def test_write_profile_names_what_was_found_and_never_overwrites(tmp_path: Path) -> None:
    from rig.profile import load_profile

    target = tmp_path / "rig.toml"
    proc = rig_cli("devices", "--sim", "--json", "--write-profile", str(target))
    assert proc.returncode == 0, proc.stderr
    assert f"wrote rig profile {target}" in json.loads(proc.stdout)["notes"]
    profile = load_profile(target)
    assert profile.lidar.serial == "f0000001" and profile.radar.usb_serial == "SIM-X4M05-0001"
    assert profile.robot_base.address and len(profile.pairing_key_bytes or b"") == 32
    assert oct(target.stat().st_mode & 0o777) == "0o600"  # the pairing key is a secret
    before = target.read_bytes()
    again = rig_cli("devices", "--sim", "--write-profile", str(target))
    assert again.returncode == 2 and again.stderr.strip() == f"rig: error: {target}: exists; give another file or --force to replace it"
    assert target.read_bytes() == before


@no_hardware_here
def test_devices_without_hardware_says_nothing_is_attached_quickly() -> None:
    proc = rig_cli("devices", "--json", "--scan-timeout", "1", env={"DBUS_SYSTEM_BUS_ADDRESS": NO_DBUS})
    assert proc.returncode == 1, proc.stderr  # nothing to run a trial with: not a success
    assert "Traceback" not in proc.stderr
    report = json.loads(proc.stdout)
    assert report["devices"] == [] and report["all_ok"] is True and report["ready"] is False
    assert report["missing"] == [KIND_LIDAR, KIND_RADAR, KIND_BASE]
    assert report["elapsed_s"] < 3.0  # the probing itself; the rest is Python importing the CLI
    notes = " | ".join(report["notes"])
    assert "no L515" in notes and "303A:1001" in notes and "no Bluetooth adapter" in notes


@no_hardware_here
def test_devices_table_without_hardware(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    from rig.cli import main

    monkeypatch.setenv("DBUS_SYSTEM_BUS_ADDRESS", NO_DBUS)
    assert main(["devices", "--scan-timeout", "1"]) == 1
    out = capsys.readouterr().out
    assert "nothing attached" in out and "no Bluetooth adapter" in out and "not ready for a trial" in out


def test_bad_probe_timeout_is_one_line_error(capsys: pytest.CaptureFixture[str]) -> None:
    from rig.cli import main

    assert main(["devices", "--timeout", "0"]) == 2
    assert capsys.readouterr().err.strip().splitlines() == ["rig: error: rig devices: --timeout 0.0 must be in (0, 30] s"]


# -- probes against silent real transports -----------------------------------------------------
def test_x4m05_probe_on_a_silent_port_reports_no_answer_within_its_timeout() -> None:
    master, slave = os.openpty()  # a serial port whose far end never answers
    try:
        path = os.ttyname(slave)
        started = time.monotonic()
        probe = probe_x4m05(emulated_port_info(path), timeout_s=0.3)
        elapsed = time.monotonic() - started
    finally:
        os.close(master)
        os.close(slave)
    assert probe.status is ProbeStatus.NO_ANSWER
    assert "no reply to ping within 0.3 s" in probe.result and path in probe.result
    assert probe.latency_ms is None
    assert elapsed < 2.0


def test_x4m05_search_keeps_only_the_esp32s3_usb_id() -> None:
    ours = emulated_port_info("/dev/ttyACM7")
    other = emulated_port_info("/dev/ttyUSB0")
    other.vid, other.pid = 0x10C4, 0xEA60  # a CP210x bridge: not what the X4M05 firmware enumerates as
    assert x4m05_ports([other, ours]) == [ours]


def test_x4m05_probe_on_a_missing_port_is_an_error_naming_it() -> None:
    probe = probe_x4m05(emulated_port_info("/dev/rig-test-no-such-port"), timeout_s=0.3)
    assert probe.status is ProbeStatus.ERROR
    assert "/dev/rig-test-no-such-port" in probe.result


def test_l515_probe_on_a_camera_that_sends_no_frames_reports_no_answer() -> None:
    from drivers.l515.simulator import L515SimConfig, L515Simulator
    from drivers.sim.scene import Scene, SceneConfig

    # Registered in the context but never started: librealsense starts the stream, no frame ever comes.
    sim = L515Simulator(Scene(SceneConfig(people=[])), L515SimConfig(serial="f0000099"), context=rs.context())
    device = next(iter(sim.context.query_devices()))
    started = time.monotonic()
    probe = probe_l515(sim.context, device, timeout_s=0.5)
    assert time.monotonic() - started < 3.0
    assert probe.status is ProbeStatus.NO_ANSWER, probe
    assert probe.address == "f0000099" and probe.latency_ms is None
    assert probe.details["depth_modes"] == ["320x240@30", "640x480@30", "1024x768@30"]


def test_ble_scan_without_a_reachable_bluez_reports_no_adapter(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("DBUS_SYSTEM_BUS_ADDRESS", NO_DBUS)
    with pytest.raises(RigError, match="^no Bluetooth adapter"):
        asyncio.run(asyncio.wait_for(scan_robot_bases(None, timeout_s=1.0), 5.0))
    probes, notes = asyncio.run(asyncio.wait_for(probe_robot_bases(None, ProbeSettings(ble_scan_timeout_s=1.0)), 5.0))
    assert probes == [] and len(notes) == 1 and notes[0].startswith("no robot base: no Bluetooth adapter")


def test_ble_scan_of_an_empty_air_finds_no_base() -> None:
    from drivers.robot_base.bumble_backend import VirtualAir

    async def body() -> tuple[list, list[str]]:
        return await probe_robot_bases(VirtualAir().bleak_backend(), ProbeSettings(ble_scan_timeout_s=0.3))

    probes, notes = asyncio.run(asyncio.wait_for(body(), 5.0))
    assert probes == []
    assert notes == ["no robot base advertising 'lidar-rig-base' or the Nordic UART service in a 0.3 s BLE scan"]


def test_a_wedged_blocking_probe_is_abandoned_at_its_limit() -> None:
    from rig.devices import ProbeTimeout, call_bounded

    release = threading.Event()

    async def body() -> float:
        started = time.monotonic()
        with pytest.raises(ProbeTimeout, match="wedged: no result within 0.2 s"):
            await call_bounded(lambda: release.wait(10.0), 0.2, "wedged")
        return time.monotonic() - started

    assert asyncio.run(body()) < 1.0
    release.set()  # let the abandoned thread end; handing its result to the closed loop must not raise
