"""`rig simulate`: render a simulated trial straight into a recording.

This is the scene-to-file path without the device drivers (those come with
their own simulators on the real transports); it produces exactly the format
the recorder writes, with the simulator's ground truth on its own topics.
"""

from __future__ import annotations

import math

import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from drivers.sim.clock import DeviceClock
from drivers.sim.scene import Scene, scene_for_trial
from drivers.sim.sensors import SENSORS, SensorModel
from rig import recording
from rig.errors import RigError
from rig.progress import progress_bar
from rig.format import FORMAT_VERSION, topics
from rig.recording import DepthFrame
from rig.version import software_version


@dataclass(frozen=True)
class SimulatedTrial:
    speed_m_s: float = 0.2
    distance_m: float = 2.0
    duration_s: float = 60.0
    rate_hz: float = 15.0
    people: int = 1
    sensor: str = "l515"
    seed: int = 1
    span_m: float = 0.5
    rate_bpm: float | None = None

    def validate(self) -> None:
        flags = {"speed_m_s": "--speed", "distance_m": "--distance", "duration_s": "--duration", "rate_hz": "--rate",
                 "span_m": "--span", "rate_bpm": "--breathing-rate"}
        for name, flag in flags.items():
            value = getattr(self, name)
            if value is not None and not math.isfinite(value):
                raise RigError(f"{flag} {value}: not a finite number")
        if self.rate_bpm is not None and not 4.0 <= self.rate_bpm <= 40.0:
            raise RigError(f"--breathing-rate {self.rate_bpm} bpm: outside 4–40 (human resting breathing)")
        if self.seed < 0:
            raise RigError(f"--seed {self.seed}: must be ≥ 0")
        if not 0.0 <= self.span_m <= 1.0:
            raise RigError(f"--span {self.span_m} m: outside 0–1 (the base's travel)")
        if self.sensor not in SENSORS:
            raise RigError(f"--sensor {self.sensor!r}: expected one of {', '.join(sorted(SENSORS))}")
        if not 0 <= self.speed_m_s <= 0.3:
            raise RigError(f"--speed {self.speed_m_s} m/s outside 0–0.30 (the robot base's limit)")
        if not 0.3 <= self.distance_m <= 9:
            raise RigError(f"--distance {self.distance_m} m outside 0.3–9")
        if self.duration_s <= 0 or not 0 < self.rate_hz <= SENSORS[self.sensor].rate_hz:
            raise RigError(f"--duration must be > 0 and --rate in (0, {SENSORS[self.sensor].rate_hz}] Hz")
        if not 1 <= self.people <= 4:
            raise RigError(f"--people {self.people}: 1–4 supported")


def build_scene(trial: SimulatedTrial) -> Scene:
    return scene_for_trial(
        distance_m=trial.distance_m, speed_m_s=trial.speed_m_s, people=trial.people,
        rate_bpm=trial.rate_bpm, seed=trial.seed, span_m=trial.span_m,
    )


def scene_metadata(scene: Scene) -> dict[str, object]:
    return {
        "people": [
            {**asdict(p.config), "forward": p.forward.tolist()} for p in scene.people
        ],
        "radar_position": scene.radar_position.tolist(),
        "camera_height_m": scene.config.camera_height_m,
    }


def iter_simulated_frames(scene: Scene, sensor: SensorModel, rate_hz: float, duration_s: float,
                          start_ns: int = 0) -> Iterator[DepthFrame]:
    """Render a scene straight into pipeline frames (no file), with truth attached."""
    for k in range(int(np.floor(duration_s * rate_hz))):
        t = k / rate_hz
        frame = scene.render(sensor, t)
        raw = sensor.to_raw(frame.depth_m)
        yield DepthFrame(
            index=k, stamp_ns=start_ns + int(round(t * 1e9)), depth_m=raw.astype(np.float32) * np.float32(sensor.depth_unit_m),
            intrinsics=sensor.intrinsics, world_from_device=frame.world_from_device, truth=frame.truth,
            instances=frame.instances,
        )


def simulate_to_mcap(trial: SimulatedTrial, output: Path, start_ns: int | None = None, show_progress: bool = True,
                     force: bool = False) -> Path:
    """Render ``trial`` frame by frame into ``output`` (written under a temporary name, renamed when complete;
    an existing file is kept unless ``force``); returns the path."""
    from rig.outputs import atomic_output

    trial.validate()
    with atomic_output(output, force=force) as partial:
        _render_to(trial, partial, output.name, start_ns, show_progress)
    return output


def _render_to(trial: SimulatedTrial, output: Path, label: str, start_ns: int | None, show_progress: bool) -> None:
    sensor: SensorModel = SENSORS[trial.sensor]
    scene = build_scene(trial)
    start = time.time_ns() if start_ns is None else start_ns
    camera_clock = DeviceClock(offset_s=float(np.random.default_rng(trial.seed).uniform(100, 1000)), drift_ppm=40.0)
    n_frames = int(np.floor(trial.duration_s * trial.rate_hz))
    with recording.RecordingWriter(output) as writer:
        writer.add_metadata("trial", {
            "protocol": "simulate", "source": "simulator", "sensor": sensor.name, **asdict(trial),
            "truth_mean_rate_bpm": [p.breathing.mean_rate_bpm(0.0, n_frames / trial.rate_hz) for p in scene.people],
        })
        writer.add_metadata("scene", scene_metadata(scene))
        writer.add_metadata("software", {"lidar_rig": software_version(), "format_version": FORMAT_VERSION})
        with progress_bar(f"simulating {label}", n_frames, enabled=show_progress) as advance:
            for k in range(n_frames):
                t = k / trial.rate_hz
                frame = scene.render(sensor, t)
                stamp = start + int(round(t * 1e9))
                if k % max(int(trial.rate_hz), 1) == 0:
                    writer.write_calibration(sensor.intrinsics, sensor.width, sensor.height, stamp)
                writer.write_pose(frame.world_from_device, stamp)
                writer.write_json(topics.TRUTH, {
                    "t_s": t, "device_z_m": float(frame.world_from_device[2, 3]), "people": frame.truth,
                }, stamp)
                writer.write_labels(frame.instances, stamp)
                writer.write_depth(sensor.to_raw(frame.depth_m), sensor.depth_unit_m, stamp,
                                   device_time_ns=int(round(camera_clock.device_time(t) * 1e9)), sensor=sensor.name)
                advance()
