"""One recording session over a device set: the same code records the lab and the simulated rig.

:class:`RecordingSession` opens the three drivers through :mod:`rig.connect` from
the places its :class:`~rig.device_set.DeviceSet` yields, starts one reader per
device (:mod:`rig.record.sources`) in the streaming order, writes the trial's
metadata (the trial, the devices as their drivers describe themselves, the rig
profile, and whatever the device set adds — the scene, in simulation), and tears
everything down in the safe order: the base first (STOP), then the readers and
drivers, then the device set, then the file.

A device lost mid-trial (L515 unplugged, radar port gone, the base's link lost
beyond its reconnect budget or the base rebooted, the disk failing) is reported
by :meth:`RecordingSession.failure`; the caller aborts the trial.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from protocols.api import TrialConditions
from rig import connect
from rig.clock import ClockConfig
from rig.device_set import DeviceSet, SearchPlaces
from rig.errors import RigError
from rig.loop_thread import LoopThread
from rig.record.recorder import Recorder, RecorderConfig, RecordSummary
from rig.record.sources import L515Source, RobotBaseSource, X4M05Source

if TYPE_CHECKING:
    from rig.live.server import LiveServer

log = logging.getLogger(__name__)

OPEN_TIMEOUT_S = 30.0
"""Bound on entering the device set (starting simulators, enumerating the lab's interfaces)."""
UNTIL_STOPPED_BUDGET_S = 600.0
"""Disk budget for a recording without a planned duration."""


@dataclass(frozen=True)
class SessionConfig:
    """One recording: where it goes, what it records under, and how the base may move."""

    output: Path
    conditions: TrialConditions
    trial_metadata: dict[str, Any] = field(default_factory=dict)
    """Extra ``trial`` metadata (protocol, session id, …) beside the conditions."""
    planned_s: float | None = None
    """None: until stopped."""
    seed: int = 1
    """Scene seed (simulation only)."""
    travel_limits_m: tuple[float, float] | None = None
    """The trial's travel envelope; narrows the profile's limits, never widens them."""
    recorder: RecorderConfig = field(default_factory=RecorderConfig)
    live: bool = True
    """Run the live analysis (:mod:`rig.live`) on the frames the readers receive, into ``/live/…`` topics."""
    live_view: "LiveServer | None" = field(default=None, compare=False)
    """The live view serving this recording (it may outlive it: one server spans a ``rig run`` session)."""


class RecordingSession:
    """Open, record and close one trial's devices (see the module docstring)."""

    def __init__(self, device_set: DeviceSet, config: SessionConfig) -> None:
        self.device_set = device_set
        self.profile = device_set.profile
        self.config = config
        self.stop_reason = ""
        self._stop_requested = False
        budget = (config.planned_s + 30.0) if config.planned_s is not None else UNTIL_STOPPED_BUDGET_S
        self.recorder = Recorder(config.output, config.recorder, expected_duration_s=budget,
                                 on_failure=self.request_stop)
        if config.live_view is not None:
            self.recorder.add_tap(config.live_view)
            self.recorder.add_stats_source("live_view", config.live_view.stats)
        self.loop = LoopThread("rig-devices")
        self.places: SearchPlaces | None = None
        self.l515: L515Source | None = None
        self.x4m05: X4M05Source | None = None
        self.robot: RobotBaseSource | None = None
        self.live: Any = None
        """The :class:`rig.live.session.LiveAnalysis` while recording with ``live`` on."""
        self._device_set_exit = contextlib.AsyncExitStack()
        self._closers: list[tuple[str, Callable[[], None]]] = []
        self._devices: dict[str, dict[str, Any]] = {}

    def request_stop(self, reason: str) -> None:
        if not self._stop_requested:
            self.stop_reason = reason
            self._stop_requested = True

    @property
    def stop_requested(self) -> bool:
        return self._stop_requested

    # -- opening -------------------------------------------------------------------------------
    def start(self) -> None:
        """Recorder first (a bad destination fails before any device starts), then devices, then streams."""
        self.recorder.start()
        self.loop.start()
        self._closers.append(("device loop", self.loop.stop))
        self.places = self.loop.run(self._enter_device_set(), OPEN_TIMEOUT_S, "opening the device set")
        self._closers.append(("device set", self._exit_device_set))
        self._record_truth()
        self._open_l515()
        self._open_x4m05()
        self._open_robot_base()
        self._write_metadata()
        self._start_live()
        self._start_streaming()
        self.recorder.event(f"trial start: {self.config.conditions.name} ({self.device_set.source})", name="rig")

    async def _enter_device_set(self) -> SearchPlaces:
        return await self._device_set_exit.enter_async_context(
            self.device_set.open(self.config.conditions, self.config.seed))

    def _exit_device_set(self) -> None:
        self.loop.run(self._device_set_exit.aclose(), OPEN_TIMEOUT_S, "closing the device set")

    def _record_truth(self) -> None:
        """Simulation only: the device set writes each message's true capture time (rig.record.truth);
        it stops after the readers, so every recorded message has its truth."""
        record_truth = getattr(self.device_set, "record_truth", None)
        if self.device_set.simulated and record_truth is not None:
            self._closers.append(("sim truth", record_truth(self.recorder).stop))

    def _open_l515(self) -> None:
        assert self.places is not None
        driver = connect.open_l515(self.places, self.profile, color=self.config.conditions.color)
        self._closers.append(("l515", driver.stop))
        self._devices["l515"] = connect.l515_metadata(driver)
        self.l515 = L515Source(self.recorder, driver, ClockConfig(
            device="l515", source="stamps", fixed_latency_s=self.profile.lidar.arrival_latency_s))
        self._closers.append(("l515 reader", self.l515.stop))
        self.recorder.add_stats_source("l515", self.l515.stats)

    def _open_x4m05(self) -> None:
        assert self.places is not None
        radar = connect.open_x4m05(self.places, self.profile)
        self._closers.append(("x4m05", radar.driver.close))
        self._devices["x4m05"] = radar.metadata
        self.x4m05 = X4M05Source(self.recorder, radar.driver)
        self._closers.append(("x4m05 reader", self.x4m05.stop))
        self.recorder.add_stats_source("x4m05", self.x4m05.stats)

    def _open_robot_base(self) -> None:
        places = self.places
        assert places is not None
        self.robot = RobotBaseSource(
            self.recorder, self.loop,
            lambda: connect.open_robot_base(places, self.profile, self.config.travel_limits_m))
        self._closers.append(("robot base", self.robot.stop))
        self.robot.start()
        self._devices["robot_base"] = connect.robot_base_metadata(self.robot.base, places)
        self.recorder.add_stats_source("robot_base", self.robot.stats)
        if self.device_set.simulated:
            self.recorder.add_stats_source("simulators", self.device_set.stats)

    def _write_metadata(self) -> None:
        cfg = self.config
        self.recorder.add_metadata("trial", {
            **cfg.trial_metadata, "source": self.device_set.source, "sensor": "l515", **cfg.conditions.to_json(),
            "duration_s": cfg.planned_s, "seed": cfg.seed, "travel_limits_m": list(self.robot.base.config.travel_limits_m),
        })
        self.recorder.add_metadata("devices", self._devices)
        self.recorder.add_metadata("rig", self.profile.public_json())
        for name, record in self.device_set.metadata().items():
            self.recorder.add_metadata(name, record)

    def _start_live(self) -> None:
        """Tap the readers before they start: the live analysis sees the frames they write, nothing more."""
        if not self.config.live:
            return
        from rig.live.session import LiveAnalysis

        names = [p.pseudonym for p in self.config.conditions.people]
        self.live = LiveAnalysis.for_profile(self.recorder, self.profile, names)
        self.live.attach(self.l515, self.x4m05)
        self.live.start()
        self._closers.append(("live analysis", self.live.stop))
        self.recorder.add_stats_source("live", self.live.counts)

    def _start_streaming(self) -> None:
        """Streams start last, right before their readers, so nothing waits in a driver queue."""
        assert self.l515 is not None and self.x4m05 is not None
        self.l515.driver.start()
        self.l515.start()
        self.x4m05.sync_now()
        self.x4m05.driver.start_streaming()
        self.x4m05.start()

    # -- while recording -----------------------------------------------------------------------
    def failure(self) -> str | None:
        """Why this trial cannot go on (a stop requested, a device lost, a base fault), or None."""
        if self._stop_requested:
            return self.stop_reason
        for source in (self.l515, self.x4m05):
            if source is not None and source.lost_reported:
                return f"{source.name} lost: {source.loss_reason}"
        if self.robot is not None and (reason := self.robot.failure()) is not None:
            return f"robot base: {reason}"
        return None

    def stop_base(self, timeout_s: float = 3.0) -> bool:
        """STOP, then wait (bounded) until the base reports it is at rest; False if it did not confirm."""
        robot = self.robot
        if robot is None or robot.base is None:
            return True
        if not robot.command("stop", timeout_s=timeout_s):
            return False
        try:
            robot.run(robot.base.wait_until_idle(timeout_s), timeout_s + 1.0, "wait until at rest")
        except RigError as exc:
            self.recorder.event(f"base not confirmed at rest: {exc}", level="error", name="robot_base")
            return False
        return True

    # -- closing -------------------------------------------------------------------------------
    def close(self, outcome: dict[str, Any] | None = None) -> RecordSummary:
        """Base first (STOP), then readers and devices in reverse order, then the device set, then the file."""
        if self.robot is not None and self.robot.base is not None:
            self.robot.command("stop", timeout_s=3.0)
            self.recorder.event(f"trial stop: {self.stop_reason or 'interrupted'}", name="rig")
        for name, closer in reversed(self._closers):
            try:
                closer()
            except Exception as exc:  # noqa: BLE001 - one device failing to close must not keep the file open
                log.warning("closing %s: %s", name, exc)
        self._closers.clear()
        return self.recorder.close({"stop_reason": self.stop_reason or "interrupted", **(outcome or {})})


__all__ = ["RecordingSession", "SessionConfig"]
