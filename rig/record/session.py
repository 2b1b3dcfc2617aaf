"""``rig record --sim``: a free-running trial from all three simulators on one scene.

The scene's device motion is a :class:`~drivers.sim.motion.CommandedBase`, so
the robot-base simulator's physics moves the pose the L515 simulator renders
and the radar emulator sees the same breathing people. Every device is reached
through its real driver and transport: librealsense's pipeline on a software
device, pyserial on a pty, bleak over bumble. All simulators share one true
clock (the L515 simulator's), each device keeps its own drifting clock.

Stopping (``--duration`` elapsed, Ctrl-C, SIGTERM, or the disk failing): the
base is stopped first, then the readers, then the file is closed properly.
"""

from __future__ import annotations

import logging
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rig.errors import RigError
from rig.record.recorder import Recorder, RecorderConfig, RecordSummary
from rig.record.sources import L515Source, RobotBaseSource, X4M05Source

log = logging.getLogger(__name__)

L515_SERIAL = "f0000001"


@dataclass(frozen=True)
class SimSessionConfig:
    """A free-running simulated session (no protocol)."""

    output: Path
    duration_s: float | None = None
    """None: until Ctrl-C."""
    distance_m: float = 2.0
    seed: int = 1
    color: bool = False
    """Also record the L515's RGB camera (640×480 rgb8) on /lidar/color."""
    speed_m_s: float = 0.0
    """> 0: drive the base back and forth over ``span_m`` at this speed (else it holds still)."""
    span_m: float = 0.3
    participant: str = "S01"
    recorder: RecorderConfig = field(default_factory=RecorderConfig)

    def validate(self) -> None:
        if self.duration_s is not None and not self.duration_s > 0:
            raise RigError(f"--duration {self.duration_s}: must be > 0 s")
        if not 0.3 <= self.distance_m <= 6.0:
            raise RigError(f"--distance {self.distance_m} m: outside 0.3–6")
        if not 0.0 <= self.speed_m_s <= 0.3:
            raise RigError(f"--speed {self.speed_m_s} m/s: outside 0–0.30 (the base driver's limit)")
        if self.speed_m_s > 0 and not 0.05 <= self.span_m <= 0.5:
            raise RigError(f"--span {self.span_m} m: outside 0.05–0.5 (the base's travel limits)")


class SimSession:
    """Builds the simulated rig, records it, and tears it down in the safe order."""

    def __init__(self, config: SimSessionConfig) -> None:
        config.validate()
        self.config = config
        self.stop_event = threading.Event()
        self.stop_reason = ""
        self.recorder = Recorder(config.output, config.recorder, expected_duration_s=config.duration_s or 600.0,
                                 on_failure=lambda reason: self.request_stop(reason))
        self._closers: list[tuple[str, Callable[[], None]]] = []
        self.l515: L515Source | None = None
        self.x4m05: X4M05Source | None = None
        self.robot: RobotBaseSource | None = None
        self._mover: threading.Thread | None = None

    def request_stop(self, reason: str) -> None:
        if not self.stop_event.is_set():
            self.stop_reason = reason
            self.stop_event.set()

    # -- building ------------------------------------------------------------------------------
    def start(self) -> None:
        """Scene, simulators, drivers, readers; the recorder first so a bad destination fails before anything."""
        from drivers.sim.motion import CommandedBase
        from drivers.sim.people import PersonConfig
        from drivers.sim.scene import Scene, SceneConfig

        cfg = self.config
        self.recorder.start()
        self._closers.append(("recorder", lambda: None))
        self.scene = Scene(SceneConfig(people=[PersonConfig(pseudonym=cfg.participant, distance_m=cfg.distance_m)],
                                       motion=CommandedBase(), seed=cfg.seed))
        self._start_l515()
        self._start_x4m05()
        self._start_robot()
        self._write_trial_metadata()
        self._start_streaming()
        self.recorder.event("trial start (free-running, simulators)", name="rig")
        if cfg.speed_m_s > 0:
            self._mover = threading.Thread(target=self._move_back_and_forth, name="record-mover", daemon=True)
            self._mover.start()

    def _start_streaming(self) -> None:
        """Streams start last, right before their readers, so nothing waits in a driver queue."""
        assert self.l515 is not None and self.x4m05 is not None
        self.l515.driver.start()
        self.l515.start()
        self.x4m05.sync_now()
        self.x4m05.driver.start_streaming()
        self.x4m05.start()

    def _start_l515(self) -> None:
        import pyrealsense2 as rs

        from drivers.l515 import L515, L515Config
        from drivers.l515.simulator import L515SimConfig, L515Simulator
        from drivers.sim.clock import DeviceClock

        self.l515_sim = L515Simulator(self.scene, L515SimConfig(serial=L515_SERIAL, color=self.config.color,
                                                                clock=DeviceClock(offset_s=37.25, drift_ppm=30.0)),
                                      context=rs.context())
        self.l515_sim.start()
        self._closers.append(("l515 simulator", self.l515_sim.close))
        driver = L515(L515Config(serial=L515_SERIAL, color=self.config.color, color_width=640, color_height=480),
                      context=self.l515_sim.context)
        driver.open()
        self._closers.append(("l515", driver.stop))
        self.l515 = L515Source(self.recorder, driver)
        self._closers.append(("l515 reader", self.l515.stop))
        self.recorder.add_stats_source("l515", lambda: {**self.l515.stats(), "sim_skipped": self.l515_sim.stats.skipped_behind,
                                                        "sim_late": self.l515_sim.stats.late})

    def _start_x4m05(self) -> None:
        from drivers.sim.clock import DeviceClock
        from drivers.x4m05 import X4M05, X4M05Config
        from drivers.x4m05.emulator import X4M05Emulator

        self.x4_emulator = X4M05Emulator(self.scene, true_time=self.l515_sim.true_time,
                                         clock=DeviceClock(offset_s=12.5, drift_ppm=-25.0)).start()
        self._closers.append(("x4m05 emulator", self.x4_emulator.close))
        driver = X4M05(X4M05Config(port=self.x4_emulator.port)).open()
        self._closers.append(("x4m05", driver.close))
        if not driver.ping():
            raise RigError(f"X4M05 {driver.port}: firmware not ready")
        self.x4_firmware = driver.firmware_version()
        driver.set_fps(17)
        driver.set_frame_area(0.4, 5.0)
        self.x4m05 = X4M05Source(self.recorder, driver)
        self._closers.append(("x4m05 reader", self.x4m05.stop))
        self.recorder.add_stats_source("x4m05", self.x4m05.stats)

    def robot_config(self) -> Any:
        """The robot driver's configuration (limits); a protocol trial narrows the travel limits."""
        from drivers.robot_base import RobotBaseConfig

        return RobotBaseConfig()

    def _start_robot(self) -> None:
        from drivers.robot_base import RobotBase
        from drivers.robot_base.bumble_backend import VirtualAir
        from drivers.robot_base.simulator import RobotBaseSimulator

        holder: dict[str, Any] = {}

        async def make_base() -> Any:
            air = VirtualAir()
            sim = RobotBaseSimulator(air, motion=self.scene.motion, time_source=self.l515_sim.true_time)
            await sim.start()
            holder["sim"] = sim
            base = RobotBase(self.robot_config(), backend=air.bleak_backend())
            await base.connect()
            return base

        async def close_base(base: Any) -> None:
            try:
                await base.close()
            finally:
                if "sim" in holder:
                    await holder["sim"].close()

        self.robot = RobotBaseSource(self.recorder, make_base, close_base)
        self._closers.append(("robot base", self.robot.stop))
        self.robot.start()
        self.robot_sim = holder.get("sim")
        self.recorder.add_stats_source("robot_base", self.robot.stats)

    def _write_trial_metadata(self) -> None:
        cfg = self.config
        assert self.l515 is not None and self.x4m05 is not None and self.robot is not None
        info = self.l515.driver.info
        self.recorder.add_metadata("trial", {
            "protocol": "free-running", "source": "simulator", "sensor": "l515",
            "participants": [cfg.participant], "distance_m": cfg.distance_m, "speed_m_s": cfg.speed_m_s,
            "span_m": cfg.span_m, "duration_s": cfg.duration_s, "seed": cfg.seed, "color": cfg.color,
        })
        self.recorder.add_metadata("devices", {
            "l515": {"name": info.name, "serial": info.serial, "firmware": info.firmware,
                     "product_line": info.product_line, "depth_unit_m": self.l515.driver.depth_unit_m},
            "x4m05": {"port": self.x4m05.driver.port, "firmware": self.x4_firmware,
                      "frame_rate_hz": self.x4m05.driver.frame_rate_hz},
            "robot_base": {"name": self.robot.base.config.name, "transport": "ble (bumble virtual air)"},
        })
        from rig.simulate import scene_metadata

        self.recorder.add_metadata("scene", scene_metadata(self.scene))

    # -- running -------------------------------------------------------------------------------
    def _move_back_and_forth(self) -> None:
        """Away from the people by ``span_m`` and back, until the trial stops."""
        assert self.robot is not None
        cfg = self.config
        direction = -1.0
        self.recorder.event(f"base moving back and forth, {cfg.speed_m_s} m/s over {cfg.span_m} m", name="robot_base")
        while not self.stop_event.is_set():
            if not self.robot.command("move_by", distance_m=direction * cfg.span_m, speed_m_s=cfg.speed_m_s):
                return
            leg_s = cfg.span_m / cfg.speed_m_s + cfg.speed_m_s / self.robot.base.config.max_accel_m_s2 + 0.5
            if self.stop_event.wait(leg_s):
                return
            direction = -direction

    def wait(self) -> None:
        """Until the duration elapses, a stop is requested, or Ctrl-C."""
        deadline = None if self.config.duration_s is None else time.monotonic() + self.config.duration_s
        while not self.stop_event.is_set():
            remaining = None if deadline is None else deadline - time.monotonic()
            if remaining is not None and remaining <= 0:
                self.request_stop("duration reached")
                break
            self.stop_event.wait(0.25 if remaining is None else min(remaining, 0.25))

    def close(self) -> RecordSummary:
        """Base first (STOP), then readers and devices in reverse order, then the file."""
        if self.robot is not None and self.robot.base is not None:
            self.robot.command("stop", timeout_s=3.0)
            self.recorder.event(f"trial stop: {self.stop_reason or 'interrupted'}", name="rig")
        if self._mover is not None:
            self._mover.join(timeout=3.0)
        for name, closer in reversed(self._closers):
            try:
                closer()
            except Exception as exc:  # noqa: BLE001 - one device failing to close must not keep the file open
                log.warning("closing %s: %s", name, exc)
        final = {"stop_reason": self.stop_reason or "interrupted"}
        return self.recorder.close(final)


def run_sim_session(config: SimSessionConfig, on_started: Callable[[SimSession], None] | None = None) -> RecordSummary:
    """Record until the duration, Ctrl-C or SIGTERM; the file is always closed properly."""
    session = SimSession(config)
    previous = signal.getsignal(signal.SIGTERM) if threading.current_thread() is threading.main_thread() else None
    if previous is not None:
        signal.signal(signal.SIGTERM, lambda *_: session.request_stop("SIGTERM"))
    try:
        try:
            session.start()
            if on_started is not None:
                on_started(session)
            session.wait()
        except KeyboardInterrupt:
            session.request_stop("Ctrl-C")
        finally:
            summary = session.close()
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    if summary.error:
        raise RigError(summary.error)
    return summary


def cli_record(args: Any) -> int:
    """The ``rig record`` handler: only ``--sim`` sessions exist until the lab rig is wired."""
    from rich.console import Console

    if not args.sim:
        raise RigError("rig record: only --sim is available on this machine (no lab devices configured)")
    output = Path(args.output or time.strftime("recordings/sim-%Y%m%d-%H%M%S.mcap"))
    config = SimSessionConfig(output=output, duration_s=args.duration, distance_m=args.distance, seed=args.seed,
                              color=args.color, speed_m_s=args.speed, span_m=args.span, participant=args.participant)
    console = Console(stderr=True)
    until = f"for {args.duration:g} s" if args.duration else "until Ctrl-C"
    summary = run_sim_session(config, on_started=lambda _s: console.print(
        f"recording to {output} {until}: all devices streaming", soft_wrap=True))
    total = sum(summary.messages.values())
    dropped = sum(summary.dropped.values())
    print(f"wrote {summary.path}: {total} messages over {summary.seconds:.1f} s, {dropped} dropped, "
          f"{summary.bytes_written / 1e6:.1f} MB")
    return 0


__all__ = ["SimSession", "SimSessionConfig", "run_sim_session", "cli_record"]
