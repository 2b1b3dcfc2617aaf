"""The lab path is the code the simulated rig runs: rig profiles, device sets, and modules kept apart.

The end-to-end comparison (the lab device set over places that hold the simulators, against
``--sim``) lives in ``tests/test_protocols.py`` beside the simulated session it compares with.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pyrealsense2 as rs
import pytest

from rig.connect import MissingDevice, find_l515, find_x4m05_port
from rig.device_set import SearchPlaces
from rig.errors import RigError
from rig.profile import SAFETY, builtin_profile, find_profile, load_profile, parse_profile, render_profile
from rig.sim_device_set import emulated_port_info

REPO = Path(__file__).resolve().parents[1]
NO_DBUS = "unix:path=/nonexistent/rig-test-no-system-bus"
SIMULATOR_MODULES = ("drivers.sim", "drivers.l515.simulator", "drivers.x4m05.emulator", "drivers.robot_base.simulator",
                     "drivers.robot_base.bumble_backend", "bumble", "rig.sim_device_set")


# -- the profile --------------------------------------------------------------------------------
@pytest.mark.parametrize("text, message", [
    ("[robot_base]\nmax_speed_m_s = 0.6", "rig.toml [robot_base] max_speed_m_s = 0.6: outside 0.01–0.3 m/s"),
    ("[robot_base]\nmin_clearance_m = 0.2", "rig.toml [robot_base] min_clearance_m = 0.2: outside 0.5–3 m"),
    ("[robot_base]\ntravel_limits_m = [-1.5, 0.5]", "rig.toml [robot_base] travel_limits_m[0] = -1.5: outside -1–1 m"),
    ("[robot_base]\nmax_sped_m_s = 0.1", "rig.toml [robot_base] max_sped_m_s: unknown key (known: name, address,"),
    ("[robto_base]\n", "rig.toml [robto_base]: unknown section"),
    ("[radar]\nusb_id = \"303A-1001\"", "rig.toml [radar] usb_id = '303A-1001': expected VID:PID"),
    ("[radar]\nframe_area_m = [5.0, 0.4]", "rig.toml [radar] frame_area_m = [5.0, 0.4]: start must be below end"),
    ("[lidar]\nwidth = 640", "rig.toml [lidar] width × height = 640×240"),
    ("[lidar]\nvisual_preset = \"bright\"", "rig.toml [lidar] visual_preset = 'bright': expected one of default,"),
    ("[robot_base]\npairing_key = \"abcd\"", "rig.toml [robot_base] pairing_key: expected 64 hex digits"),
    ("[geometry]\nradar_position_m = [0, 0]", "rig.toml [geometry] radar_position_m = [0, 0]: expected a list of 3"),
    ("[geometry]\nlidar_height_m = \"high\"", "rig.toml [geometry] lidar_height_m = 'high': expected a number"),
    ("[robot_base\n", "rig.toml: not valid TOML"),
])
def test_every_bad_key_is_one_line_naming_file_key_and_range(text: str, message: str) -> None:
    with pytest.raises(RigError) as err:
        parse_profile(text, "rig.toml")
    assert str(err.value).startswith(message), str(err.value)
    assert "\n" not in str(err.value)


def test_no_profile_key_can_exceed_the_safety_bounds() -> None:
    """The profile's own bounds are the hard limits: speed ≤ the driver's ceiling, clearance ≥ its floor."""
    with pytest.raises(RigError, match="max_speed_m_s"):
        parse_profile(f"[robot_base]\nmax_speed_m_s = {SAFETY['max_speed_m_s'] + 0.001}", "rig.toml")
    with pytest.raises(RigError, match="min_clearance_m"):
        parse_profile(f"[robot_base]\nmin_clearance_m = {SAFETY['min_clearance_m'] - 0.001}", "rig.toml")
    parse_profile(f"[robot_base]\nmax_speed_m_s = {SAFETY['max_speed_m_s']}\nmin_clearance_m = {SAFETY['min_clearance_m']}",
                  "rig.toml")


def test_written_profile_reads_back_identically_and_documents_every_key(tmp_path: Path) -> None:
    sim = builtin_profile("sim")
    text = render_profile(sim, "a header")
    path = tmp_path / "rig.toml"
    path.write_text(text)
    again = load_profile(path)
    assert again.lidar == sim.lidar and again.radar == sim.radar and again.robot_base == sim.robot_base
    assert again.geometry == sim.geometry
    assert text.count("# ") > 20 and "# visual_preset = " in text  # unset keys are listed, commented out


def test_the_shipped_example_profile_is_valid() -> None:
    example = load_profile(REPO / "docs" / "rig.example.toml")
    assert example.lidar.serial and example.radar.usb_serial and example.robot_base.name


def test_profile_search_order(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "config"))
    monkeypatch.delenv("RIG_PROFILE", raising=False)
    assert find_profile(None).source == "defaults"
    user = tmp_path / "config" / "lidar-rig" / "rig.toml"
    user.parent.mkdir(parents=True)
    user.write_text('name = "user"\n')
    assert find_profile(None).name == "user"
    (tmp_path / "rig.toml").write_text('name = "here"\n')
    assert find_profile(None).name == "here"
    (tmp_path / "env.toml").write_text('name = "env"\n')
    monkeypatch.setenv("RIG_PROFILE", str(tmp_path / "env.toml"))
    assert find_profile(None).name == "env"
    assert find_profile(tmp_path / "rig.toml").name == "here"
    assert find_profile("builtin:sim").name == "sim"
    monkeypatch.setenv("RIG_PROFILE", str(tmp_path / "missing.toml"))
    with pytest.raises(RigError, match="missing.toml: no such rig profile"):
        find_profile(None)


# -- finding devices by what the profile names ----------------------------------------------------
def test_radar_is_found_by_usb_id_and_serial_and_several_boards_are_refused() -> None:
    profile = parse_profile('[radar]\nusb_serial = "B2"', "rig.toml")
    ports = [emulated_port_info("/dev/ttyACM0", serial_number="B1"), emulated_port_info("/dev/ttyACM1", serial_number="B2")]
    places = SearchPlaces(rs.context(), ports, None)
    assert find_x4m05_port(places, profile).device == "/dev/ttyACM1"
    with pytest.raises(MissingDevice, match="2 boards match X4M05 .*usb_serial"):
        find_x4m05_port(places, parse_profile("", "rig.toml"))
    with pytest.raises(MissingDevice, match=r"X4M05 \(USB id 303A:1001 serial B3\) not found among serial ports "
                                            r"\(/dev/ttyACM0, /dev/ttyACM1\)"):
        find_x4m05_port(places, parse_profile('[radar]\nusb_serial = "B3"', "rig.toml"))


def test_the_lab_never_takes_a_software_l515_and_names_the_sdk_a_real_one_needs() -> None:
    from drivers.l515.simulator import L515SimConfig, L515Simulator

    profile = parse_profile('[lidar]\nserial = "f0000001"', "rig.toml")

    class Flat:
        people: list = []

        def render(self, *_a, **_k):  # never called: the simulator is not started
            raise AssertionError

    sim = L515Simulator(Flat(), L515SimConfig(serial="f0000001"), context=rs.context())
    lab = SearchPlaces(sim.context, [], None, simulated=False)
    with pytest.raises(MissingDevice, match="L515 #f0000001 not found"):
        find_l515(lab, profile)
    assert find_l515(SearchPlaces(sim.context, [], None, simulated=True), profile) is not None
    # A real L515 on USB that librealsense does not list: the line says which SDK the rig needs.
    on_usb = SearchPlaces(rs.context(), [], None, simulated=False, usb_ids=[(0x8086, 0x0B64)])
    with pytest.raises(MissingDevice, match="an L515 is on USB"):
        find_l515(on_usb, profile)


# -- the lab's modules do not import the simulators -----------------------------------------------
@pytest.mark.skipif(os.environ.get("RIG_HARDWARE") == "1", reason="asserts that nothing is attached")
def test_lab_commands_run_without_importing_any_simulator(tmp_path: Path) -> None:
    """``rig run``, ``rig record`` and ``rig devices`` without --sim, in one process: the lab path
    runs to its 'device missing' line and no simulator module (nor bumble) was ever imported."""
    profile = tmp_path / "rig.toml"
    profile.write_text('[lidar]\nserial = "f1230001"\n')
    code = f"""
import json, sys
from rig import cli
codes = [cli.main(["run", "speed", "--participant", "P07", "--yes", "--rig", {str(profile)!r},
                   "--root", {str(tmp_path / "archive")!r}]),
         cli.main(["record", "--duration", "1", "--rig", {str(profile)!r}, "-o", {str(tmp_path / "x.mcap")!r}]),
         cli.main(["devices", "--json", "--rig", {str(profile)!r}, "--scan-timeout", "0.5", "--timeout", "0.5"])]
loaded = sorted(m for m in sys.modules if m.startswith({SIMULATOR_MODULES!r}))
print(json.dumps({{"codes": codes, "loaded": loaded}}))
"""
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120,
                          env={**os.environ, "DBUS_SYSTEM_BUS_ADDRESS": NO_DBUS})
    assert "Traceback" not in proc.stderr, proc.stderr
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["loaded"] == [], result
    assert result["codes"][:2] == [2, 2], proc.stderr
    assert "L515 #f1230001 not found" in proc.stderr
    assert not (tmp_path / "archive").exists() and not (tmp_path / "x.mcap").exists()


# -- on the real rig ------------------------------------------------------------------------------
@pytest.mark.hardware
@pytest.mark.skipif(os.environ.get("RIG_HARDWARE") != "1" or not os.environ.get("RIG_PROFILE"),
                    reason="needs the lab rig: RIG_HARDWARE=1 and RIG_PROFILE=<its rig.toml>")
def test_real_rig_records_every_stream_through_the_lab_device_set(tmp_path: Path) -> None:
    """25 s of the real L515, X4M05 and base (standing still) through the lab path of rig record."""
    from rig import recording
    from rig.device_set import LabDeviceSet
    from rig.record.free_running import FreeRunning, record_free_running

    device_set = LabDeviceSet(find_profile(None))
    summary, interrupted = record_free_running(device_set, FreeRunning(output=tmp_path / "lab.mcap", duration_s=25.0))
    assert interrupted is None and summary.error is None
    info = recording.read_info(summary.path)
    assert info.metadata["trial"]["source"] == "lab"
    assert info.metadata["devices"]["l515"]["software_device"] is False
    assert info.topics["/lidar/depth"] > 25 * 25 and info.topics["/uwb/baseband"] > 25 * 15
    assert info.topics["/robot/telemetry"] > 25 * 15
