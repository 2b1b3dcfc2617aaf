"""Simulation only: the truth channels of a recorded session (``/sim/capture``, ``/sim/truth``).

Why: a recording's ``log_time`` is the rig's *estimate* of each capture time
(the device clock mapped through its clock model). In simulation the scene
knows the real one, so the simulated device set records it beside the data and
the estimate can be checked end to end (``rig bench sync --end-to-end``), with
the scene's breathing truth for the report.

Every message is hooked where the simulator produces it (the L515's delivered
frame, the X4M05's sent frame, the base's telemetry tick) and queued, never
blocking, on the recorder's ``sim`` stream:

* ``/sim/capture`` (schema ``lidar_rig.SimCapture``): one per device message;
  ``log_time`` = the true capture time on the recording's host timeline
  (scene time mapped through the L515 simulator's host origin, which every
  simulator's clock shares); ``publish_time`` = ``device_time_ns`` = the
  ``publish_time`` of the recorded message it belongs to, under ``topic``.
* ``/sim/truth`` (as ``rig simulate`` writes it: ``t_s``, ``device_z_m``,
  ``people``) per delivered depth frame, plus ``frame_number``; stamped at the
  true capture time, ``publish_time`` the depth frame's.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from rig.format import schemas, topics
from rig.record.recorder import Recorder

if TYPE_CHECKING:
    from drivers.l515.simulator import SimFrameRecord
    from drivers.robot_base.protocol import Telemetry
    from drivers.x4m05.emulator import FrameTruth
    from rig.sim_device_set import SimulatedWorld

TRUTH_QUEUE = 1024
"""Truth messages buffered (≈ 15 s of all three streams): truth must not be what a slow disk drops first."""


def l515_publish_ns(device_t_s: float) -> int:
    """The ``publish_time`` the recorder gives a frame the simulator stamped ``device_t_s``.

    The simulator hands librealsense the stamp in milliseconds; the driver reads it
    back and divides by 1000; the recorder rounds to ns. Same arithmetic, same integer.
    """
    return int(round((device_t_s * 1000.0) / 1000.0 * 1e9))


class SimTruthRecorder:
    """Hooks the world's three simulators and writes their truth into the recording (see the module docstring)."""

    def __init__(self, recorder: Recorder, world: SimulatedWorld) -> None:
        self.recorder = recorder
        self.world = world
        self.stream = recorder.stream("sim", TRUTH_QUEUE)
        self.counts: dict[str, int] = {t: 0 for t in topics.CAPTURE_TRUTH_TOPICS}

    def start(self) -> SimTruthRecorder:
        self.world.l515.on_record = self._on_l515
        self.world.x4m05.on_truth = self._on_x4m05
        self.world.robot_base.on_telemetry = self._on_telemetry
        return self

    def stop(self) -> None:
        self.world.l515.on_record = None
        self.world.x4m05.on_truth = None
        self.world.robot_base.on_telemetry = None

    def _true_ns(self, scene_s: float) -> int:
        """Scene time → the recording's host timeline (ns)."""
        return self.recorder.host_ns(self.world.l515.host_ns_of(scene_s))

    def _capture(self, topic: str, scene_s: float, device_ns: int, **key: int) -> int:
        true_ns = self._true_ns(scene_s)
        payload: dict[str, Any] = {"topic": topic, "device_time_ns": device_ns, "true_time_ns": true_ns,
                                   "scene_time_s": scene_s, **key}
        self.counts[topic] += 1
        self.stream.put(topics.SIM_CAPTURE, true_ns, lambda w: w.write_json(
            topics.SIM_CAPTURE, payload, true_ns, device_ns, schema=schemas.SIM_CAPTURE))
        return true_ns

    def _on_l515(self, record: SimFrameRecord) -> None:
        device_ns = l515_publish_ns(record.device_time_s)
        true_ns = self._capture(topics.DEPTH, record.true_time_s, device_ns, frame_number=record.frame_number)
        truth = {"t_s": record.true_time_s, "frame_number": record.frame_number,
                 "device_z_m": float(record.world_from_device[2, 3]), "people": record.truth}
        self.stream.put(topics.TRUTH, true_ns, lambda w: w.write_json(topics.TRUTH, truth, true_ns, device_ns))

    def _on_x4m05(self, record: FrameTruth) -> None:
        if not record.sent:  # a stalled or overflowing device never put it on the wire
            return
        device_us = int(round(record.device_t * 1e6))
        self._capture(topics.UWB_BASEBAND, record.true_t, device_us * 1000, frame_counter=record.frame_counter)

    def _on_telemetry(self, true_s: float, telemetry: Telemetry) -> None:
        us = int(telemetry.device_time_us)
        self._capture(topics.ROBOT_TELEMETRY, true_s, us * 1000, device_time_us=us)


__all__ = ["SimTruthRecorder", "l515_publish_ns"]
