"""Closed loop through the real drivers: robot driver → base simulator → scene → L515 simulator → L515 driver.

One scene (a person at 2 m) whose device pose is the ``CommandedBase`` that the
robot-base simulator writes as its physics integrates the commands it got over
BLE (bleak's client on the bumble backend). The L515 simulator renders that
scene into a librealsense software device and the L515 driver streams it
through ``rs.pipeline``. If the camera's view of the person moves by what the
base's odometry says the base moved, the whole chain is wired for real.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import TypeVar

import numpy as np
import pytest

from drivers.l515.driver import L515, L515Config, L515DepthFrame
from drivers.robot_base.driver import RobotBase, RobotBaseConfig
from drivers.sim import sensors
from rig.profile import builtin_profile
from rig.sim_device_set import SimulatedWorld, default_conditions

T = TypeVar("T")

BACK_AWAY_M_S = -0.2  # negative = away from the scene (PROTOCOL.md)
DRIVE_S = 1.0
STILL_S = 0.8
ODOMETRY_AGREEMENT_M = 0.02
CENTRE_HALF_PX = 10
"""±10 px at 320x240 (fx ≈ 229 px) is ±8 cm of chest at 1.8 m: flat enough that its median moves with the camera."""
STILL_SPREAD_M = 0.010
"""While the base stands still the chest median may move by breathing only: the scene's person breathes
6 mm peak to peak (12 % CV, so < ~8.5 mm) plus < 1 mm of median noise; the drive moves it ~185 mm."""


def run(test: Callable[[], Awaitable[T]], timeout_s: float) -> T:
    async def bounded() -> T:
        async with asyncio.timeout(timeout_s):
            return await test()

    return asyncio.run(bounded())


@dataclass
class DriveLog:
    """Scene times (the simulators' shared clock) and odometry around one drive."""

    t_command: float
    t_idle: float
    odometry_before_m: float
    odometry_after_m: float


def drain(camera: L515) -> list[L515DepthFrame]:
    frames = []
    while (frame := camera.read(timeout_s=0.0)) is not None:
        frames.append(frame)
    return frames


def chest_median_depth(sim: SimulatedWorld, frame: L515DepthFrame) -> float:
    """Median measured depth in the central image region, checked to be the person by the scene's truth mask.

    Why the centre and not the whole person: backing away brings more of the lap and legs into the
    bottom of the view and changes which grazing surfaces drop out, so the whole-body median moves
    by ~0.1 m less than the camera does; the chest facing the camera at the optical centre moves as
    the camera does.
    """
    record = sim.l515.record_for(frame.frame_number)
    assert record is not None, f"simulator has no record of frame {frame.frame_number}"
    h, w = frame.depth.shape
    model = sensors.L515.at_resolution(w, h)
    v0, u0 = int(round(model.cy)), int(round(model.cx))
    window = (slice(v0 - CENTRE_HALF_PX, v0 + CENTRE_HALF_PX + 1), slice(u0 - CENTRE_HALF_PX, u0 + CENTRE_HALF_PX + 1))
    truth = sim.scene.render(model, record.true_time_s, ideal=True)
    person = truth.instances[window] == 1
    assert person.mean() > 0.95, f"frame {frame.frame_number}: the image centre is not the person ({person.mean():.0%})"
    depth = frame.depth_m[window]
    return float(np.median(depth[person & (depth > 0)]))


def capture_time(sim: SimulatedWorld, frame: L515DepthFrame) -> float:
    record = sim.l515.record_for(frame.frame_number)
    assert record is not None
    return record.true_time_s


def spaced(items: list, at_most: int) -> list:
    """Up to ``at_most`` items evenly spread over ``items`` (the truth renders cost ~0.1 s each)."""
    if len(items) <= at_most:
        return items
    return [items[i] for i in np.linspace(0, len(items) - 1, at_most).round().astype(int)]


async def drive_back_and_stop(sim: SimulatedWorld, base: RobotBase) -> DriveLog:
    assert base.latest is not None
    before = base.latest.position_from_start_m
    t_command = sim.robot_base.now()
    await base.set_velocity(BACK_AWAY_M_S)
    await asyncio.sleep(DRIVE_S)
    await base.stop()
    idle = await base.wait_until_idle(timeout_s=3.0)
    return DriveLog(t_command, sim.robot_base.now(), before, idle.position_from_start_m)


@dataclass
class Observation:
    drive: DriveLog
    still_before_m: np.ndarray
    """Chest median depth of frames in the STILL_S before the command."""
    still_after_m: np.ndarray
    """… and in the STILL_S after the base reported rest."""
    frames: int


async def observe_drive() -> Observation:
    async with SimulatedWorld.running(builtin_profile("sim"), default_conditions(2.0), seed=3) as sim:
        camera = L515(L515Config(serial=sim.l515.serial, queue_size=1024, frame_timeout_s=2.0), context=sim.l515.context)
        camera.start()
        try:
            async with RobotBase(RobotBaseConfig(pairing_key=sim.profile.pairing_key_bytes),
                                 backend=sim.air.bleak_backend()) as base:
                await asyncio.sleep(STILL_S)
                drive = await drive_back_and_stop(sim, base)
                await asyncio.sleep(STILL_S)
                assert base.fault_reason is None and not base.base_faults
        finally:
            camera.stop()
        frames = drain(camera)
        before = [f for f in frames if drive.t_command - STILL_S <= capture_time(sim, f) < drive.t_command]
        after = [f for f in frames if drive.t_idle < capture_time(sim, f) <= drive.t_idle + STILL_S]
        assert len(before) >= 2 and len(after) >= 2, (len(frames), len(before), len(after))
        return Observation(drive, np.array([chest_median_depth(sim, f) for f in spaced(before, 4)]),
                           np.array([chest_median_depth(sim, f) for f in spaced(after, 5)]), len(frames))


def test_l515_sees_the_base_move_that_the_robot_driver_commanded() -> None:
    t0 = time.monotonic()
    seen = run(observe_drive, timeout_s=30.0)
    before, after = seen.still_before_m, seen.still_after_m
    odometry_back_m = seen.drive.odometry_before_m - seen.drive.odometry_after_m
    depth_increase_m = float(np.median(after) - np.median(before))
    print(f"\nclosed loop: {seen.frames} frames in {time.monotonic() - t0:.1f} s; odometry moved back "
          f"{odometry_back_m * 1e3:.1f} mm, chest median depth +{depth_increase_m * 1e3:.1f} mm "
          f"(before {np.round(before, 4)}, after {np.round(after, 4)})")
    assert odometry_back_m > 0.1, "the base did not back away"
    assert depth_increase_m == pytest.approx(odometry_back_m, abs=ODOMETRY_AGREEMENT_M)
    assert np.ptp(before) < STILL_SPREAD_M, f"depth changed while the base stood still before: {before}"
    assert np.ptp(after) < STILL_SPREAD_M, f"depth changed while the base stood still after: {after}"
