"""One path from *where to look* + the rig profile to three open, handshaken drivers.

The lab and the simulated rig differ only in the :class:`~rig.device_set.SearchPlaces`
they pass here. Each device is found by what the profile names — the L515 by serial
number (never a software device unless the places hold simulators), the X4M05 board
by port or USB VID:PID and serial number, the robot base by BLE name or address —
and a device that is not there is one :class:`MissingDevice` line naming it and
where it was looked for. Device metadata for the recording come from the drivers
(transport from the backend in use, firmware and serials from the devices).
"""

from __future__ import annotations

import importlib.metadata
import os
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import pyrealsense2 as rs
from serial.tools.list_ports_common import ListPortInfo

from rig.device_set import SearchPlaces, backend_name
from rig.errors import RigError
from rig.profile import RigProfile

if TYPE_CHECKING:
    from drivers.l515.driver import L515
    from drivers.robot_base.driver import RobotBase, RobotBaseConfig
    from drivers.x4m05.driver import X4M05

L515_PRODUCT_LINE = "L500"
L515_USB_IDS = ((0x8086, 0x0B64), (0x8086, 0x0B3D))
"""Intel's VID with the L515's product ids (production and pre-production units)."""
PYREALSENSE_FOR_L515 = "2.54.2.5684"
"""The last pyrealsense2 with L500 support; 2.55 removed the L515 (docs/lab-setup.md)."""


class MissingDevice(RigError):
    """A device the profile names is not where the device set looked."""


# -- L515 ---------------------------------------------------------------------------------------
def _info(dev: rs.device, key: rs.camera_info) -> str:
    return dev.get_info(key) if dev.supports(key) else ""


def is_software_device(dev: rs.device) -> bool:
    """A USB camera has a physical port; librealsense software devices (simulators) have none."""
    return not dev.supports(rs.camera_info.physical_port)


def _sdk_hint(places: SearchPlaces) -> str:
    """Why an attached L515 may be invisible: a librealsense without L500 support."""
    if not any(usb in L515_USB_IDS for usb in places.usb_ids):
        return ""
    version = importlib.metadata.version("pyrealsense2")
    if version == PYREALSENSE_FOR_L515:
        return "; an L515 is on USB (8086:0B64) but librealsense does not open it (udev rules? docs/lab-setup.md)"
    return (f"; an L515 is on USB (8086:0B64) but pyrealsense2 {version} has no L500 support: "
            f"install pyrealsense2=={PYREALSENSE_FOR_L515}")


def find_l515(places: SearchPlaces, profile: RigProfile) -> rs.device:
    """The L515 the profile names (by serial; or the only one), as librealsense lists it in ``places``."""
    serial = profile.lidar.serial
    devices = list(places.realsense.query_devices())
    l515s = [d for d in devices if _info(d, rs.camera_info.product_line) == L515_PRODUCT_LINE]
    if not places.simulated:
        l515s = [d for d in l515s if not is_software_device(d)]
    found = ", ".join(f"{_info(d, rs.camera_info.name) or '?'} #{_info(d, rs.camera_info.serial_number) or '?'}"
                      for d in devices) or "none"
    where = places.describe("lidar")
    if serial is not None:
        match = [d for d in l515s if _info(d, rs.camera_info.serial_number) == serial]
        if not match:
            raise MissingDevice(f"L515 #{serial} not found among {where} (found: {found}){_sdk_hint(places)}")
        return match[0]
    if len(l515s) != 1:
        what = "no L515" if not l515s else f"{len(l515s)} L515s"
        raise MissingDevice(f"{what} among {where} (found: {found}); name one with [lidar] serial in the rig profile"
                            + _sdk_hint(places))
    return l515s[0]


def open_l515(places: SearchPlaces, profile: RigProfile, color: bool = False) -> L515:
    """The L515 driver, opened (stream checked, options applied), not yet streaming."""
    from drivers.l515 import L515, L515Config

    dev = find_l515(places, profile)
    p = profile.lidar
    config = L515Config(serial=_info(dev, rs.camera_info.serial_number), width=p.width, height=p.height, fps=p.fps,
                        visual_preset=p.visual_preset, laser_power=p.laser_power, receiver_gain=p.receiver_gain,
                        color=color, color_width=640, color_height=480)
    driver = L515(config, context=places.realsense)
    driver.open()
    return driver


def l515_metadata(driver: L515) -> dict[str, Any]:
    info = driver.info
    assert info is not None
    dev = driver._device  # noqa: SLF001 - the opened rs.device, for its USB descriptors
    return {"name": info.name, "serial": info.serial, "firmware": info.firmware, "product_line": info.product_line,
            "depth_unit_m": driver.depth_unit_m, "software_device": bool(dev is not None and is_software_device(dev)),
            "usb_type": _info(dev, rs.camera_info.usb_type_descriptor) if dev is not None else "",
            "librealsense": importlib.metadata.version("pyrealsense2"),
            "mode": f"{driver.config.width}x{driver.config.height}@{driver.config.fps}",
            "visual_preset": driver.config.visual_preset}


# -- X4M05 --------------------------------------------------------------------------------------
def _same_path(a: str, b: str) -> bool:
    return a == b or os.path.realpath(a) == os.path.realpath(b)


def find_x4m05_port(places: SearchPlaces, profile: RigProfile) -> ListPortInfo:
    """The radar's serial port: the profile's path, else the one port with its USB id (and serial number)."""
    r = profile.radar
    ports = list(places.serial_ports)
    where = places.describe("radar")
    if r.port is not None:
        for port in ports:
            if _same_path(port.device, r.port):
                return port
        if os.path.exists(r.port):  # a by-id link or a UART bridge that list_ports does not describe
            return ListPortInfo(r.port, skip_link_detection=True)
        raise MissingDevice(f"X4M05 port {r.port} not found among {where}")
    vid, pid = profile.radar_usb_id
    candidates = [p for p in ports if p.vid == vid and p.pid == pid]
    if r.usb_serial is not None:
        candidates = [p for p in candidates if p.serial_number == r.usb_serial]
    wanted = f"USB id {r.usb_id}" + (f" serial {r.usb_serial}" if r.usb_serial else "")
    if not candidates:
        raise MissingDevice(f"X4M05 ({wanted}) not found among {where}")
    if len(candidates) > 1:
        serials = ", ".join(f"{p.device} serial {p.serial_number}" for p in candidates)
        raise MissingDevice(f"{len(candidates)} boards match X4M05 ({wanted}): {serials}; "
                            "name one with [radar] usb_serial or port in the rig profile")
    return candidates[0]


@dataclass
class OpenedRadar:
    driver: X4M05
    port: ListPortInfo
    metadata: dict[str, Any] = field(default_factory=dict)


def open_x4m05(places: SearchPlaces, profile: RigProfile) -> OpenedRadar:
    """The radar driver, opened and configured (ping, firmware, frame rate, frame area), not streaming."""
    from drivers.x4m05 import X4M05, X4M05Config

    port = find_x4m05_port(places, profile)
    driver = X4M05(X4M05Config(port=port.device)).open()
    try:
        driver.wait_ready()  # PROTOCOL.md §4.7: opening the port loses the boot status; ping until READY
        firmware = driver.firmware_version()
        actual_hz = driver.set_fps(profile.radar.frame_rate_hz)
        start, end = profile.radar.frame_area_m
        area = driver.set_frame_area(start, end)
    except BaseException:
        driver.close()
        raise
    metadata = {"port": port.device, "usb_id": f"{port.vid:04X}:{port.pid:04X}" if port.vid is not None else None,
                "usb_serial": port.serial_number, "firmware": firmware, "frame_rate_requested_hz": profile.radar.frame_rate_hz,
                "frame_rate_hz": actual_hz, "frame_area_m": [area[0], area[1]], "bins": area[2]}
    return OpenedRadar(driver, port, metadata)


# -- robot base ---------------------------------------------------------------------------------
def robot_base_config(profile: RigProfile, travel_limits_m: tuple[float, float] | None = None) -> RobotBaseConfig:
    """The driver's limits from the profile; a trial's travel envelope may only narrow them."""
    from drivers.robot_base import RobotBaseConfig

    b = profile.robot_base
    lo, hi = b.travel_limits_m
    if travel_limits_m is not None:
        lo, hi = max(lo, travel_limits_m[0]), min(hi, travel_limits_m[1])
    return RobotBaseConfig(name=b.name, address=b.address, max_speed_m_s=b.max_speed_m_s,
                           max_accel_m_s2=b.max_accel_m_s2, travel_limits_m=(lo, hi),
                           base_stop_decel_m_s2=b.stop_decel_m_s2, pairing_key=profile.pairing_key_bytes)


def ble_transport(places: SearchPlaces) -> str:
    """The bleak backend the base is driven through, by module (platform or given)."""
    if places.ble_backend is not None:
        return f"ble ({backend_name(places.ble_backend.client)})"
    try:
        from bleak.backends.client import get_platform_client_backend_type

        return f"ble ({backend_name(get_platform_client_backend_type()[0])})"
    except Exception:  # noqa: BLE001 - no backend for this platform: say so instead of failing
        return "ble (no platform backend)"


async def open_robot_base(places: SearchPlaces, profile: RigProfile,
                          travel_limits_m: tuple[float, float] | None = None) -> RobotBase:
    """The base driver, connected (found by name or address, telemetry flowing, heartbeat running)."""
    from drivers.robot_base import RobotBase

    config = robot_base_config(profile, travel_limits_m)
    base = RobotBase(config, backend=places.ble_backend)
    try:
        await base.connect()
    except RigError as exc:
        raise MissingDevice(f"robot base ({_base_target(profile)}) not reached through {places.describe('robot-base')}: {exc}") from None
    return base


def _base_target(profile: RigProfile) -> str:
    b = profile.robot_base
    return f"address {b.address}" if b.address else f"name {b.name!r}"


def robot_base_metadata(base: RobotBase, places: SearchPlaces) -> dict[str, Any]:
    c = base.config
    return {"name": c.name, "address": base.address, "transport": ble_transport(places),
            "max_speed_m_s": c.max_speed_m_s, "max_accel_m_s2": c.max_accel_m_s2,
            "travel_limits_m": list(c.travel_limits_m)}


def why_no_bluetooth(exc: BaseException) -> str:
    """One line for the operator: bleak's BlueZ backend fails differently per missing layer."""
    if isinstance(exc, (FileNotFoundError, ConnectionRefusedError)):
        return "the D-Bus system bus is not reachable, so BlueZ cannot be asked"
    if isinstance(exc, PermissionError):
        return "not allowed to talk to BlueZ on the D-Bus system bus"
    text = str(exc).strip() or type(exc).__name__
    return f"{type(exc).__name__}: {text}".splitlines()[0]


# -- before a session is created ----------------------------------------------------------------
async def preflight(places: SearchPlaces, profile: RigProfile, ble_scan_timeout_s: float = 3.0) -> None:
    """Every device the profile names is there (found, not yet opened); else one line naming all missing."""
    from bleak import BleakScanner
    from bleak.exc import BleakError

    missing: list[str] = []
    for find in (find_l515, find_x4m05_port):
        try:
            find(places, profile)
        except MissingDevice as exc:
            missing.append(str(exc))
    b = profile.robot_base
    try:
        wanted = b.address.upper() if b.address else None
        device = await BleakScanner.find_device_by_filter(
            lambda d, adv: (d.address.upper() == wanted) if wanted else (b.name in (adv.local_name, d.name)),
            timeout=ble_scan_timeout_s, backend=places.ble_backend.scanner if places.ble_backend else None)
        if device is None:
            missing.append(f"robot base ({_base_target(profile)}) not found in {ble_scan_timeout_s:g} s of "
                           f"{places.describe('robot-base')}")
    except (BleakError, OSError) as exc:
        missing.append(f"robot base ({_base_target(profile)}): no Bluetooth adapter ({why_no_bluetooth(exc)})")
    if missing:
        raise MissingDevice("; ".join(missing))


__all__ = ["MissingDevice", "find_l515", "open_l515", "l515_metadata", "find_x4m05_port", "open_x4m05",
           "OpenedRadar", "robot_base_config", "open_robot_base", "robot_base_metadata", "preflight",
           "is_software_device", "ble_transport"]
