"""``rig devices``: list and probe the rig's devices, in the lab or in simulation.

Every probing function takes a *where to look* object (:class:`~rig.device_set.SearchPlaces`)
instead of reaching for the system itself: a librealsense context for L515s, a list of
serial-port records for X4M05 boards, a bleak backend for robot bases. The command
chooses a device set and nothing else: the lab's gives the system's interfaces,
``--sim`` the simulators' (the software device's context, the emulator's pty, the
bumble backend). So the code that probes the simulated rig is, line for line, the
code that probes the lab's. ``--write-profile FILE`` writes a commented rig profile
naming what was found.

Each probe goes through the device's real driver and is bounded by a timeout;
a device that does not answer is reported as such, never waited on forever.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import enum
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np
import pyrealsense2 as rs
from serial.tools.list_ports_common import ListPortInfo

from rig import strict_json
from rig.connect import why_no_bluetooth
from rig.device_set import DeviceSet, SearchPlaces
from rig.errors import RigError

if TYPE_CHECKING:  # the BLE stack is imported only when a scan runs
    from bleak.backends.device import BLEDevice
    from bleak.backends.scanner import AdvertisementData

    from drivers.robot_base.driver import BleakBackendClasses, RobotBase

T = TypeVar("T")

KIND_LIDAR = "lidar"
KIND_RADAR = "radar"
KIND_BASE = "robot-base"
L515_PRODUCT_LINE = "L500"
ROBOT_BASE_NAME = "lidar-rig-base"
"""The local name the base firmware advertises (drivers/robot_base/PROTOCOL.md)."""
GUARD_GRACE_S = 2.0
"""Extra time the outer watchdog allows beyond a probe's own timeout before giving up on it."""


class ProbeStatus(str, enum.Enum):
    OK = "ok"
    NO_ANSWER = "no answer"
    """Found, opened, but silent within the timeout (wedged firmware, busy device)."""
    ERROR = "error"
    """Found but could not be opened or answered wrongly."""


@dataclass
class DeviceProbe:
    """One found device and what probing it showed."""

    device: str
    kind: str
    address: str
    """Serial number (L515), port path (X4M05) or BLE address (robot base)."""
    firmware: str
    status: ProbeStatus
    result: str
    """One line: what the probe measured, or why it failed."""
    latency_ms: float | None
    """L515: start to first frame; X4M05: ping round trip; robot base: heartbeat round trip."""
    details: dict[str, Any] = field(default_factory=dict)

    def as_json(self) -> dict[str, Any]:
        out = asdict(self)
        out["status"] = self.status.value
        return out


@dataclass(frozen=True)
class ProbeSettings:
    probe_timeout_s: float = 5.0
    """Each probe's own limit (first frame, command reply, BLE connect)."""
    ble_scan_timeout_s: float = 3.0
    pairing_key: bytes | None = field(default=None, repr=False)
    """The rig profile's key: a paired base answers only the rig it is paired with."""

    def __post_init__(self) -> None:
        if not 0 < self.probe_timeout_s <= 30:
            raise RigError(f"rig devices: --timeout {self.probe_timeout_s} must be in (0, 30] s")
        if not 0 < self.ble_scan_timeout_s <= 30:
            raise RigError(f"rig devices: --scan-timeout {self.ble_scan_timeout_s} must be in (0, 30] s")


@dataclass
class DevicesReport:
    simulated: bool
    devices: list[DeviceProbe]
    notes: list[str]
    """What was not found and why (e.g. no Bluetooth adapter), and what was ignored."""
    elapsed_s: float

    @property
    def all_ok(self) -> bool:
        return all(d.status is ProbeStatus.OK for d in self.devices)

    @property
    def missing(self) -> list[str]:
        """The kinds a trial needs (LiDAR, radar, base) of which no device answered."""
        answering = {d.kind for d in self.devices if d.status is ProbeStatus.OK}
        return [kind for kind in (KIND_LIDAR, KIND_RADAR, KIND_BASE) if kind not in answering]

    @property
    def ready(self) -> bool:
        """A trial can run: one answering device of each kind and none failing."""
        return self.all_ok and not self.missing

    def as_json(self) -> dict[str, Any]:
        return {"simulated": self.simulated, "all_ok": self.all_ok, "ready": self.ready, "missing": self.missing,
                "elapsed_s": round(self.elapsed_s, 3), "devices": [d.as_json() for d in self.devices],
                "notes": self.notes}


# -- bounded calls -----------------------------------------------------------------------------
class ProbeTimeout(RigError):
    """A probe overran its own timeout plus grace: something below it is wedged."""


async def call_bounded(fn: Callable[[], T], limit_s: float, what: str) -> T:
    """Run blocking ``fn`` on a daemon thread and await it for at most ``limit_s``.

    Why a daemon thread and not ``asyncio.to_thread``: a call wedged inside a
    C library cannot be cancelled, and the default executor's threads are joined
    at exit, so one stuck USB call would hang ``rig devices`` for ever.
    """
    loop = asyncio.get_running_loop()
    done: asyncio.Future[T] = loop.create_future()

    def settle(result: T | None, error: BaseException | None) -> None:
        if done.done():
            return
        if error is not None:
            done.set_exception(error)
        else:
            done.set_result(result)  # type: ignore[arg-type]

    def hand_over(result: T | None, error: BaseException | None) -> None:
        try:
            loop.call_soon_threadsafe(settle, result, error)
        except RuntimeError:  # the loop is gone: the caller gave up on this probe long ago
            pass

    def worker() -> None:
        try:
            result = fn()
        except BaseException as exc:  # noqa: BLE001 - handed to the awaiting task
            hand_over(None, exc)
        else:
            hand_over(result, None)

    threading.Thread(target=worker, name=f"probe {what}", daemon=True).start()
    try:
        async with asyncio.timeout(limit_s):
            return await done
    except TimeoutError:
        raise ProbeTimeout(f"{what}: no result within {limit_s:g} s") from None


def _ms_since(t0: float) -> float:
    return round((time.perf_counter() - t0) * 1e3, 2)


# -- L515 via librealsense ---------------------------------------------------------------------
def _camera_info(dev: rs.device, key: rs.camera_info) -> str:
    return dev.get_info(key) if dev.supports(key) else ""


def depth_modes(dev: rs.device) -> list[str]:
    """The z16 depth modes the device offers, as ``WxH@fps``, smallest first."""
    modes = {(p.as_video_stream_profile().width(), p.as_video_stream_profile().height(), p.fps())
             for s in dev.query_sensors() for p in s.get_stream_profiles()
             if p.stream_type() == rs.stream.depth and p.format() == rs.format.z16}
    return [f"{w}x{h}@{f}" for w, h, f in sorted(modes)]


def find_l515s(context: rs.context) -> tuple[list[rs.device], list[str]]:
    """The L515s in ``context``, and a note for each other RealSense device (not ours to probe)."""
    l515s, notes = [], []
    for dev in context.query_devices():
        if _camera_info(dev, rs.camera_info.product_line) == L515_PRODUCT_LINE:
            l515s.append(dev)
        else:
            notes.append(f"ignored {_camera_info(dev, rs.camera_info.name) or 'RealSense device'} "
                         f"#{_camera_info(dev, rs.camera_info.serial_number) or '?'} (not an L515)")
    return l515s, notes


def probe_l515(context: rs.context, dev: rs.device, timeout_s: float) -> DeviceProbe:
    """Describe the camera, then stream through the L515 driver until the first frame arrives."""
    from drivers.l515.driver import L515, L515Config

    serial = _camera_info(dev, rs.camera_info.serial_number)
    details: dict[str, Any] = {
        "usb_type": _camera_info(dev, rs.camera_info.usb_type_descriptor) or "n/a",
        "product_id": _camera_info(dev, rs.camera_info.product_id),
        "depth_modes": depth_modes(dev),
    }
    probe = DeviceProbe(_camera_info(dev, rs.camera_info.name) or "RealSense L515", KIND_LIDAR, serial,
                        _camera_info(dev, rs.camera_info.firmware_version), ProbeStatus.ERROR, "", None, details)
    camera = L515(L515Config(serial=serial or None, first_frame_timeout_s=timeout_s), context=context)
    t0 = time.perf_counter()
    try:
        camera.start()
    except RigError as exc:
        probe.result = str(exc)
        return probe
    try:
        frame = camera.read(timeout_s=timeout_s)
    finally:
        camera.stop()
    if frame is None:
        probe.status, probe.result = ProbeStatus.NO_ANSWER, f"streaming started but no frame within {timeout_s:g} s"
        return probe
    probe.latency_ms = _ms_since(t0)
    probe.status = ProbeStatus.OK
    probe.result = _describe_depth_frame(frame.depth_m, details)
    return probe


def _describe_depth_frame(depth_m: np.ndarray, details: dict[str, Any]) -> str:
    valid = depth_m > 0
    h, w = depth_m.shape
    details["first_frame_valid_fraction"] = round(float(valid.mean()), 4)
    median = float(np.median(depth_m[valid])) if valid.any() else 0.0
    details["first_frame_median_depth_m"] = round(median, 4)
    modes = ", ".join(details["depth_modes"])
    return f"first frame {w}x{h}: {valid.mean():.0%} valid, median {median:.2f} m; USB {details['usb_type']}; modes {modes}"


async def probe_l515s(context: rs.context, settings: ProbeSettings) -> tuple[list[DeviceProbe], list[str]]:
    limit = settings.probe_timeout_s + GUARD_GRACE_S
    devices, notes = await call_bounded(lambda: find_l515s(context), limit, "RealSense enumeration")
    probes = []
    for dev in devices:
        serial = _camera_info(dev, rs.camera_info.serial_number)
        try:
            probes.append(await call_bounded(lambda dev=dev: probe_l515(context, dev, settings.probe_timeout_s),
                                             2 * settings.probe_timeout_s + GUARD_GRACE_S, f"L515 #{serial}"))
        except (ProbeTimeout, RuntimeError) as exc:  # RuntimeError: librealsense lost the device mid-probe
            status = ProbeStatus.NO_ANSWER if isinstance(exc, ProbeTimeout) else ProbeStatus.ERROR
            probes.append(DeviceProbe("Intel RealSense L515", KIND_LIDAR, serial, "", status, str(exc), None))
    if not devices:
        notes.append("no L515 found by librealsense")
    return probes, notes


# -- X4M05 via serial ports --------------------------------------------------------------------
def x4m05_ports(ports: Sequence[ListPortInfo]) -> list[ListPortInfo]:
    """The ports whose USB id is the ESP32-S3's native USB (the id drivers/x4m05 documents)."""
    from drivers.x4m05.driver import ESP32S3_USB_PID, ESP32S3_USB_VID

    return [p for p in ports if p.vid == ESP32S3_USB_VID and p.pid == ESP32S3_USB_PID]


def probe_x4m05(port: ListPortInfo, timeout_s: float) -> DeviceProbe:
    """Open the port with the X4M05 driver, ping the firmware and ask its version."""
    from drivers.x4m05.driver import X4M05, X4M05Config

    probe = DeviceProbe("X4M05 on ESP32-S3", KIND_RADAR, port.device, "", ProbeStatus.ERROR, "", None,
                        {"usb_id": f"{port.vid:04X}:{port.pid:04X}", "usb_serial": port.serial_number,
                         "description": port.description})
    radar = X4M05(X4M05Config(port=port.device, command_timeout_s=timeout_s))
    try:
        radar.open()
    except RigError as exc:
        probe.result = str(exc)
        return probe
    try:
        t0 = time.perf_counter()
        ready = radar.ping()
        probe.latency_ms = _ms_since(t0)
        probe.firmware = radar.firmware_version()
    except RigError as exc:
        probe.status, probe.result = ProbeStatus.NO_ANSWER, str(exc)
        return probe
    finally:
        radar.close()
    if not ready:
        probe.result = "pong, but the firmware says the X4 is not ready"
        return probe
    probe.status, probe.result = ProbeStatus.OK, "pong (ready)"
    return probe


async def probe_x4m05s(ports: Sequence[ListPortInfo], settings: ProbeSettings) -> tuple[list[DeviceProbe], list[str]]:
    from drivers.x4m05.driver import ESP32S3_USB_PID, ESP32S3_USB_VID

    found = x4m05_ports(ports)
    probes = []
    for port in found:
        try:
            probes.append(await call_bounded(lambda port=port: probe_x4m05(port, settings.probe_timeout_s),
                                             3 * settings.probe_timeout_s + GUARD_GRACE_S, f"X4M05 {port.device}"))
        except ProbeTimeout as exc:
            probes.append(DeviceProbe("X4M05 on ESP32-S3", KIND_RADAR, port.device, "", ProbeStatus.NO_ANSWER,
                                      str(exc), None))
    notes = [] if found else [f"no X4M05: no serial port with USB id {ESP32S3_USB_VID:04X}:{ESP32S3_USB_PID:04X} "
                              f"among {len(ports)} port(s)"]
    return probes, notes


# -- robot base over BLE -----------------------------------------------------------------------
class NoBluetooth(RigError):
    """The host has no usable Bluetooth stack (no adapter, no BlueZ, no D-Bus)."""


def _is_robot_base(adv: AdvertisementData) -> bool:
    from drivers.robot_base.protocol import NUS_SERVICE_UUID

    return adv.local_name == ROBOT_BASE_NAME or NUS_SERVICE_UUID.lower() in [u.lower() for u in adv.service_uuids]


async def scan_robot_bases(backend: BleakBackendClasses | None,
                           timeout_s: float) -> list[tuple[BLEDevice, AdvertisementData]]:
    """(BLEDevice, AdvertisementData) of every advertiser with the base's name or the Nordic UART service."""
    from bleak import BleakScanner
    from bleak.exc import BleakError

    try:
        seen = await BleakScanner.discover(timeout=timeout_s, return_adv=True,
                                           backend=backend.scanner if backend is not None else None)
    except (BleakError, OSError) as exc:
        raise NoBluetooth(f"no Bluetooth adapter ({why_no_bluetooth(exc)})") from None
    return [(device, adv) for device, adv in seen.values() if _is_robot_base(adv)]


async def probe_robot_base(backend: BleakBackendClasses | None, address: str, name: str | None,
                           timeout_s: float, pairing_key: bytes | None = None) -> DeviceProbe:
    """Connect with the robot-base driver, wait for telemetry and a heartbeat reply, disconnect.

    Connecting never moves the base: the driver only heartbeats, and sends STOP on close.
    """
    from drivers.robot_base.driver import RobotBase, RobotBaseConfig

    probe = DeviceProbe(name or "robot base", KIND_BASE, address, "n/a",
                        ProbeStatus.ERROR, "", None)
    config = RobotBaseConfig(name=None, address=address, scan_timeout_s=timeout_s, pairing_key=pairing_key,
                             connect_timeout_s=timeout_s, connect_attempts=1)
    base = RobotBase(config, backend=backend)
    t0 = time.perf_counter()
    try:
        async with asyncio.timeout(4 * timeout_s):
            await base.connect()
            probe.details["connect_ms"] = _ms_since(t0)
            while not base.clock_samples:
                await asyncio.sleep(0.01)
    except (RigError, TimeoutError) as exc:
        probe.status = ProbeStatus.NO_ANSWER
        probe.result = str(exc) or f"no telemetry and heartbeat reply within {4 * timeout_s:g} s"
        await _close_quietly(base)
        return probe
    rtt_ms = (base.round_trip_us or 0.0) / 1e3
    telemetry = base.latest.telemetry if base.latest is not None else None
    await _close_quietly(base)
    probe.latency_ms = round(rtt_ms, 2)
    if telemetry is None:
        probe.result = "connected but no telemetry"
        return probe
    probe.details["firmware"] = "protocol v1 has no version query"
    probe.details.update(battery_pct=telemetry.battery_pct, state=telemetry.state.name,
                         faults=telemetry.faults.name or str(int(telemetry.faults)))
    probe.status = ProbeStatus.OK if not telemetry.faults else ProbeStatus.ERROR
    probe.result = (f"telemetry: {telemetry.state.name}, battery {telemetry.battery_pct} %, "
                    f"faults {int(telemetry.faults):#04x}; connected in {probe.details['connect_ms']:.0f} ms")
    return probe


async def _close_quietly(base: RobotBase) -> None:
    with contextlib.suppress(RigError, TimeoutError):
        async with asyncio.timeout(3.0):
            await base.close()


async def probe_robot_bases(backend: BleakBackendClasses | None, settings: ProbeSettings) -> tuple[list[DeviceProbe], list[str]]:
    try:
        async with asyncio.timeout(settings.ble_scan_timeout_s + GUARD_GRACE_S):
            found = await scan_robot_bases(backend, settings.ble_scan_timeout_s)
    except NoBluetooth as exc:
        return [], [f"no robot base: {exc}"]
    except TimeoutError:
        return [], [f"no robot base: the BLE scan did not finish within {settings.ble_scan_timeout_s + GUARD_GRACE_S:g} s"]
    probes = [await probe_robot_base(backend, device.address, adv.local_name or device.name, settings.probe_timeout_s,
                                     settings.pairing_key)
              for device, adv in found]
    notes = [] if found else [f"no robot base advertising {ROBOT_BASE_NAME!r} or the Nordic UART service "
                              f"in a {settings.ble_scan_timeout_s:g} s BLE scan"]
    return probes, notes


# -- all of it ---------------------------------------------------------------------------------
async def probe_all(places: SearchPlaces, settings: ProbeSettings) -> DevicesReport:
    """Probe the three kinds concurrently (each bounded), in the order lidar, radar, base."""
    t0 = time.perf_counter()
    families = await asyncio.gather(
        probe_l515s(places.realsense, settings),
        probe_x4m05s(places.serial_ports, settings),
        probe_robot_bases(places.ble_backend, settings),
        return_exceptions=True,
    )
    devices: list[DeviceProbe] = []
    notes: list[str] = []
    for kind, outcome in zip((KIND_LIDAR, KIND_RADAR, KIND_BASE), families):
        if isinstance(outcome, BaseException):
            if not isinstance(outcome, (RigError, RuntimeError, OSError)):
                raise outcome
            notes.append(f"{kind}: search failed: {outcome}")
            continue
        devices.extend(outcome[0])
        notes.extend(outcome[1])
    return DevicesReport(places.simulated, devices, notes, time.perf_counter() - t0)


async def probe_device_set(device_set: DeviceSet, settings: ProbeSettings) -> DevicesReport:
    """Open the device set (the simulated one starts its simulators) and probe what its places hold."""
    async with device_set.open() as places:
        return await probe_all(places, settings)


# -- output and CLI ----------------------------------------------------------------------------
def print_table(report: DevicesReport) -> None:
    from rig import terminal
    from rich.table import Table

    console = terminal.console()
    title = "simulated rig" if report.simulated else "attached devices"
    table = Table(title=f"{title} (probed in {report.elapsed_s:.1f} s)")
    for column in ("device", "kind", "id / serial / port / address", "firmware", "status", "probe result", "latency"):
        table.add_column(column, overflow="fold")
    colour = {ProbeStatus.OK: "green", ProbeStatus.NO_ANSWER: "yellow", ProbeStatus.ERROR: "red"}
    for d in report.devices:
        latency = f"{d.latency_ms:.1f} ms" if d.latency_ms is not None else "—"
        table.add_row(d.device, d.kind, d.address, d.firmware or "—",
                      f"[{colour[d.status]}]{d.status.value}[/]", d.result, latency)
    if report.devices:
        console.print(table)
    else:
        console.print("nothing attached")
    for note in report.notes:
        console.print(f"  {note}", highlight=False)
    if report.missing:
        console.print(f"[red]not ready for a trial:[/red] no answering {', '.join(report.missing)}; attach it and "
                      "run rig devices again (docs/lab-setup.md)", highlight=False)


def profile_from_report(report: DevicesReport, base: Any) -> Any:
    """``base`` (a :class:`~rig.profile.RigProfile`) with the first answering device of each kind filled in,
    and a fresh pairing key when it has none (to be provisioned into the base firmware)."""
    import dataclasses
    import secrets

    from rig.profile import with_found

    def first(kind: str) -> DeviceProbe | None:
        return next((d for d in report.devices if d.kind == kind and d.status is ProbeStatus.OK), None)

    lidar, radar, robot = first(KIND_LIDAR), first(KIND_RADAR), first(KIND_BASE)
    profile = with_found(base, lidar_serial=lidar.address if lidar else None,
                         radar_port=radar.address if radar else None,
                         radar_usb_serial=(radar.details.get("usb_serial") if radar else None),
                         base_address=robot.address if robot else None)
    if profile.robot_base.pairing_key is None:
        profile = dataclasses.replace(profile, robot_base=dataclasses.replace(
            profile.robot_base, pairing_key=secrets.token_hex(32)))
    return dataclasses.replace(profile, name=base.name if base.source != "defaults" else "lab")


def write_profile(path: Path, report: DevicesReport, base: Any, force: bool) -> Path:
    """Write the commented profile to ``path`` (temporary name, then rename); never over a file unless ``force``."""
    import os

    from rig.profile import render_profile

    if path.exists() and not force:
        raise RigError(f"{path}: exists; give another file or --force to replace it")
    found = ", ".join(f"{d.kind} {d.address}" for d in report.devices if d.status is ProbeStatus.OK) or "nothing"
    header = (f"lidar-rig rig profile, written by `rig devices --write-profile` ({time.strftime('%Y-%m-%d %H:%M')}).\n"
              f"Found: {found}.\nEvery key is checked when the profile is loaded; unknown keys are errors.\n"
              "robot_base.pairing_key is this rig's secret: flash the same key into the base firmware\n"
              "(drivers/robot_base/PROTOCOL.md) and keep this file out of shared folders.")
    text = render_profile(profile_from_report(report, base), header)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        tmp.write_text(text, encoding="utf-8")
        os.chmod(tmp, 0o600)
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise RigError(f"{path}: cannot write the profile ({exc.strerror or exc})") from None
    return path


def cli_devices(args: argparse.Namespace) -> int:
    """Exit 0 when a trial could run (an answering L515, X4M05 and base, none failing), else 1."""
    from rig.run import choose_device_set

    scan = args.scan_timeout if args.scan_timeout is not None else (1.0 if args.sim else 3.0)
    device_set = choose_device_set(args.sim, args.rig)
    settings = ProbeSettings(probe_timeout_s=args.timeout, ble_scan_timeout_s=scan,
                             pairing_key=device_set.profile.pairing_key_bytes)
    report = asyncio.run(probe_device_set(device_set, settings))
    if args.write_profile:
        written = write_profile(Path(args.write_profile), report, device_set.profile, args.force)
        report.notes.append(f"wrote rig profile {written}")
    if args.json:
        strict_json.emit(report.as_json())
    else:
        print_table(report)
    return 0 if report.ready else 1


__all__ = ["DeviceProbe", "DevicesReport", "ProbeSettings", "ProbeStatus", "probe_all", "probe_device_set",
           "probe_l515", "probe_x4m05", "probe_robot_base", "scan_robot_bases", "cli_devices", "write_profile"]
