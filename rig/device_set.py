"""Device sets: where the rig's three devices are looked for, in the lab or in simulation.

In the way ophyd-async connects the same device classes to real or mock
backends, every command that talks to devices (``rig run``, ``rig record``,
``rig devices``, ``rig check``) chooses a *device set* and nothing else. A
device set yields :class:`SearchPlaces` — a librealsense context, a list of
serial-port records, a bleak backend — and the one opening path in
:mod:`rig.connect` finds and handshakes the drivers there by what the rig
profile names. The lab set (:class:`LabDeviceSet`, this module) gives the
machine's own interfaces; the simulated set (:mod:`rig.sim_device_set`) builds
a scene from the trial's conditions, starts the three simulators and gives
their stand-ins. This module never imports a simulator.
"""

from __future__ import annotations

import abc
import contextlib
import glob
import os
from collections.abc import AsyncIterator, Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pyrealsense2 as rs
from serial.tools.list_ports_common import ListPortInfo

from rig.profile import RigProfile

if TYPE_CHECKING:
    from drivers.robot_base.driver import BleakBackendClasses
    from protocols.api import TrialConditions


@dataclass(frozen=True)
class SearchPlaces:
    """Where to look: the lab's system interfaces or the simulators' stand-ins for them."""

    realsense: rs.context
    serial_ports: Sequence[ListPortInfo]
    ble_backend: BleakBackendClasses | None
    """None = the platform's Bluetooth (BlueZ on Linux)."""
    simulated: bool = False
    """True when the places hold simulators: only then may the L515 be a software device."""
    usb_ids: Sequence[tuple[int, int]] = field(default_factory=tuple)
    """(VID, PID) of every USB device on the bus, to name a camera librealsense cannot see."""

    def describe(self, kind: str) -> str:
        """Where a device of ``kind`` (lidar, radar, robot-base) was looked for, for error lines."""
        if kind == "lidar":
            return "librealsense devices" + (" (simulated context)" if self.simulated else " on USB")
        if kind == "radar":
            ports = ", ".join(p.device for p in self.serial_ports) or "none"
            return f"serial ports ({ports})"
        backend = "the platform's Bluetooth" if self.ble_backend is None else f"bleak backend {backend_name(self.ble_backend.client)}"
        return f"a BLE scan through {backend}"


def backend_name(client_class: type) -> str:
    """``module.Class`` of a bleak client backend (classes made at run time are named by their base)."""
    named = next(c for c in client_class.__mro__ if c.__module__ != "abc")
    return f"{named.__module__}.{named.__qualname__}"


def usb_ids_from_sysfs(root: str = "/sys/bus/usb/devices") -> list[tuple[int, int]]:
    """(VID, PID) of every USB device Linux enumerated (empty where sysfs is absent)."""
    ids = []
    for folder in glob.glob(os.path.join(root, "*")):
        try:
            vid = int(Path(folder, "idVendor").read_text().strip(), 16)
            pid = int(Path(folder, "idProduct").read_text().strip(), 16)
        except (OSError, ValueError):
            continue
        ids.append((vid, pid))
    return ids


def lab_places() -> SearchPlaces:
    """The machine's own interfaces: the USB RealSense devices, all serial ports, the platform's BLE."""
    import serial.tools.list_ports

    return SearchPlaces(rs.context(), list(serial.tools.list_ports.comports()), None, simulated=False,
                        usb_ids=usb_ids_from_sysfs())


class DeviceSet(abc.ABC):
    """The places a session's drivers are opened in, for the duration of one trial."""

    simulated: bool = False

    def __init__(self, profile: RigProfile) -> None:
        self.profile = profile

    @abc.abstractmethod
    def open(self, conditions: TrialConditions | None = None, seed: int = 1) -> contextlib.AbstractAsyncContextManager[SearchPlaces]:
        """Enter for one trial (``conditions``: what the trial records; the lab ignores them).

        Entered and left on the event loop that runs the robot-base driver: a simulated
        base lives on that loop.
        """

    def metadata(self) -> dict[str, dict[str, Any]]:
        """Extra metadata records of the trial while open (the simulated set: the scene)."""
        return {}

    def stats(self) -> dict[str, Any]:
        """Counters of what stands behind the places (the simulators'), for /rig/stats."""
        return {}

    def check_present(self) -> None:
        """Every device the profile names is where this set looks (found, not opened), else one
        :class:`~rig.connect.MissingDevice` line naming each missing one and where it was looked for.

        Called before anything is created (a session, a file). The simulated set starts its
        simulators per trial, so it has nothing to check beforehand.
        """
        if self.simulated:
            return
        import asyncio

        from rig.connect import preflight

        async def look() -> None:
            async with self.open() as places:
                await preflight(places, self.profile)

        asyncio.run(look())

    @property
    def source(self) -> str:
        """``trial.source`` in the recording's metadata."""
        return "simulator" if self.simulated else "lab"


@contextlib.asynccontextmanager
async def _lab_places() -> AsyncIterator[SearchPlaces]:
    yield lab_places()


class LabDeviceSet(DeviceSet):
    """The lab: the machine's own librealsense context, serial ports and Bluetooth.

    ``places`` opens the places for one trial (default: :func:`lab_places`); a test passes
    places that hold simulators, to run this very code path end to end.
    """

    def __init__(self, profile: RigProfile,
                 places: Callable[[], contextlib.AbstractAsyncContextManager[SearchPlaces]] = _lab_places) -> None:
        super().__init__(profile)
        self._places = places

    @contextlib.asynccontextmanager
    async def open(self, conditions: TrialConditions | None = None, seed: int = 1) -> AsyncIterator[SearchPlaces]:
        async with self._places() as places:
            yield places


__all__ = ["SearchPlaces", "backend_name", "DeviceSet", "LabDeviceSet", "lab_places", "usb_ids_from_sysfs"]
