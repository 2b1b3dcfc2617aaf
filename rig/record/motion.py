"""The base's motion during a recording: a back-and-forth profile run leg by leg beside the trial.

Every leg is one ``move_by`` of the robot driver (which enforces its own speed and
travel limits), awaited until the base reports it is at rest. Leg targets are
absolute (−span, then 0, from the start), so odometry rounding never accumulates
into the driver's travel limits.
"""

from __future__ import annotations

import threading

from protocols.api import BackAndForthProfile
from rig.errors import RigError
from rig.record.sources import RobotBaseSource


class ProfileTask:
    """A :class:`~protocols.api.BackAndForthProfile` on its own thread until :meth:`stop`."""

    def __init__(self, robot: RobotBaseSource, profile: BackAndForthProfile) -> None:
        self.robot = robot
        self.profile = profile
        self.stop_event = threading.Event()
        self.error: str | None = None
        self._thread = threading.Thread(target=self._run, name="rig-motion", daemon=True)

    def start(self) -> "ProfileTask":
        self.robot.recorder.event(f"base moving back and forth, {self.profile.speed_m_s} m/s over "
                                  f"{self.profile.span_m} m", name="robot_base")
        self._thread.start()
        return self

    def _run(self) -> None:
        robot = self.robot
        assert robot.base is not None
        p = self.profile
        targets = (-p.span_m, 0.0)
        leg = 0
        while not self.stop_event.is_set():
            here = robot.base.latest.position_from_start_m if robot.base.latest is not None else 0.0
            if not robot.command("move_by", distance_m=targets[leg % 2] - here, speed_m_s=p.speed_m_s,
                                 accel_m_s2=p.accel_m_s2):
                self.error = "the base refused a move (see /rig/events)"
                return
            try:
                robot.run(robot.base.wait_until_idle(p.leg_s() + 3.0), p.leg_s() + 4.0, "leg")
            except RigError as exc:
                if not self.stop_event.is_set():
                    self.error = str(exc)
                return
            leg += 1

    def stop(self) -> None:
        self.stop_event.set()
        self._thread.join(timeout=self.profile.leg_s() + 6.0)


__all__ = ["ProfileTask"]
