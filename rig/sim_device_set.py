"""The simulated device set: the three simulators on one scene, behind their real transports.

:class:`SimulatedWorld` is the scene of one trial (built from the trial's
conditions and the profile's geometry) with an L515 software device in a
librealsense context, an X4M05 emulator on a pty and a bumble robot base on a
virtual radio, all on one true clock (the L515 simulator's scene time). The
robot-base simulator writes the base's true position into the scene's
``CommandedBase``, the pose the L515 renders from: what the robot driver makes
the base do is what the cameras see.

:class:`SimulatedDeviceSet` is how sessions get it: it yields the world's
:class:`~rig.device_set.SearchPlaces`, so the drivers are found and opened
exactly as in the lab. The world itself (scene, simulator stats, true clocks)
is reachable only through :attr:`SimulatedDeviceSet.world`, for tests and
benchmarks.
"""

from __future__ import annotations

import contextlib
from collections.abc import AsyncIterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import pyrealsense2 as rs
from serial.tools.list_ports_common import ListPortInfo

from rig.device_set import DeviceSet, SearchPlaces
from rig.profile import RigProfile, builtin_profile

if TYPE_CHECKING:
    from rig.record.recorder import Recorder
    from rig.record.truth import SimTruthRecorder
    from drivers.l515.simulator import L515Simulator
    from drivers.robot_base.bumble_backend import VirtualAir
    from drivers.robot_base.simulator import RobotBaseSimulator
    from drivers.sim.motion import CommandedBase
    from drivers.sim.scene import Scene
    from drivers.x4m05.emulator import X4M05Emulator
    from protocols.api import TrialConditions

L515_CLOCK = {"offset_s": 37.25, "drift_ppm": 30.0}
X4M05_CLOCK = {"offset_s": 12.5, "drift_ppm": -25.0}
"""The simulated devices' own clocks: offset from the scene clock and drift (the rig must fit both)."""


ESP32S3_USB_ID = (0x303A, 0x1001)
"""Espressif's VID and the ESP32-S3 native USB-Serial/JTAG PID (drivers/x4m05/driver.py)."""


def emulated_port_info(path: str, usb_id: tuple[int, int] = ESP32S3_USB_ID,
                       serial_number: str | None = None) -> ListPortInfo:
    """The record ``list_ports`` would give for the emulator's pty if it were the ESP32-S3 on USB."""
    vid, pid = usb_id
    info = ListPortInfo(path, skip_link_detection=True)
    info.vid, info.pid = vid, pid
    info.serial_number = serial_number
    info.manufacturer, info.product = "Espressif (emulated)", "X4M05 emulator"
    info.description = "X4M05 emulator on a pty"
    info.hwid = f"USB VID:PID={vid:04X}:{pid:04X} SER={serial_number or ''} (pty)"
    return info


def default_conditions(distance_m: float = 2.0, pseudonym: str = "S01") -> TrialConditions:
    """One person facing the LiDAR at ``distance_m``, the base still (``rig devices --sim``)."""
    from protocols.api import Person, TrialConditions

    return TrialConditions(name="free-running", people=(Person(pseudonym, distance_m),), distance_m=distance_m)


@dataclass
class SimulatedWorld:
    """One trial's scene and the three simulators on it (see the module docstring)."""

    scene: Scene
    motion: CommandedBase
    l515: L515Simulator
    x4m05: X4M05Emulator
    air: VirtualAir
    robot_base: RobotBaseSimulator
    profile: RigProfile

    @classmethod
    @contextlib.asynccontextmanager
    async def running(cls, profile: RigProfile, conditions: TrialConditions, seed: int = 1,
                      render_process: bool = True) -> AsyncIterator["SimulatedWorld"]:
        """Start everything (L515 first: its start fixes scene time 0), yield, stop everything."""
        from drivers.l515.simulator import L515SimConfig, L515Simulator
        from drivers.robot_base.bumble_backend import VirtualAir
        from drivers.robot_base.simulator import SIM_PAIRING_KEY, RobotBaseSimConfig, RobotBaseSimulator
        from drivers.sim.clock import DeviceClock
        from drivers.sim.motion import CommandedBase
        from drivers.sim.people import PersonConfig
        from drivers.sim.scene import Scene, SceneConfig
        from drivers.x4m05.emulator import X4M05Emulator

        motion = CommandedBase()
        people = [PersonConfig(pseudonym=p.pseudonym, distance_m=p.distance_m, yaw_deg=p.yaw_deg, lateral_m=p.lateral_m)
                  for p in conditions.people]
        geometry = profile.geometry
        scene = Scene(SceneConfig(people=people, motion=motion, seed=seed, camera_height_m=geometry.lidar_height_m,
                                  radar_position=np.asarray(geometry.radar_position_m, float)))
        l515 = L515Simulator(scene, L515SimConfig(serial=profile.lidar.serial or "f0000001", color=conditions.color,
                                                  clock=DeviceClock(**L515_CLOCK), render_process=render_process),
                             context=rs.context()).start()
        with contextlib.ExitStack() as stack:
            stack.callback(l515.close)
            x4m05 = X4M05Emulator(scene, true_time=l515.true_time, clock=DeviceClock(**X4M05_CLOCK)).start()
            stack.callback(x4m05.close)
            air = VirtualAir()
            base_config = RobotBaseSimConfig(name=profile.robot_base.name or RobotBaseSimConfig.name)
            robot_base = RobotBaseSimulator(air, base_config, motion=motion, time_source=l515.true_time,
                                            pairing_key=profile.pairing_key_bytes or SIM_PAIRING_KEY)
            await robot_base.start()
            try:
                yield cls(scene, motion, l515, x4m05, air, robot_base, profile)
            finally:
                await robot_base.close()

    def places(self) -> SearchPlaces:
        port = emulated_port_info(self.x4m05.port, self.profile.radar_usb_id, self.profile.radar.usb_serial)
        return SearchPlaces(self.l515.context, [port], self.air.bleak_backend(), simulated=True)

    def stats(self) -> dict[str, Any]:
        s = self.l515.stats
        return {"l515_skipped_behind": s.skipped_behind, "l515_late": s.late}


class SimulatedDeviceSet(DeviceSet):
    """``--sim``: for each trial a :class:`SimulatedWorld` built from the trial's conditions."""

    simulated = True

    def __init__(self, profile: RigProfile | None = None) -> None:
        super().__init__(profile or builtin_profile("sim"))
        self.world: SimulatedWorld | None = None
        """The running world while a trial is open (tests and benchmarks only)."""

    @contextlib.asynccontextmanager
    async def open(self, conditions: TrialConditions | None = None, seed: int = 1) -> AsyncIterator[SearchPlaces]:
        async with SimulatedWorld.running(self.profile, conditions or default_conditions(), seed) as world:
            self.world = world
            try:
                yield world.places()
            finally:
                self.world = None

    def metadata(self) -> dict[str, dict[str, Any]]:
        from rig.simulate import scene_metadata

        return {"scene": scene_metadata(self.world.scene)} if self.world is not None else {}

    def stats(self) -> dict[str, Any]:
        return self.world.stats() if self.world is not None else {}

    def record_truth(self, recorder: Recorder) -> SimTruthRecorder:
        """Start writing the open world's truth channels into ``recorder`` (``/sim/capture``, ``/sim/truth``)."""
        from rig.record.truth import SimTruthRecorder

        if self.world is None:
            raise RuntimeError("record_truth: no trial is open")
        return SimTruthRecorder(recorder, self.world).start()


__all__ = ["SimulatedDeviceSet", "SimulatedWorld", "emulated_port_info", "default_conditions"]
