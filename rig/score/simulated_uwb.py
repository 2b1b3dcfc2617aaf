"""Simulated UWB for simulated recordings: the X4M05 emulator's synthesis of the same scene, as the recorder writes it."""

from __future__ import annotations

from dataclasses import fields
from pathlib import Path
from typing import Any

import numpy as np
from mcap.reader import make_reader

from rig import recording
from rig.errors import RigError
from rig.format import topics
from rig.format.messages import UwbBasebandFrame
from rig.score.streams import depth_log_times_ns


def write_uwb_frames(writer: recording.RecordingWriter, scene: Any, start_ns: int, duration_s: float, fps: int = 17,
                     shift_s: float = 0.0, seed: int = 0, area_m: tuple[float, float] = (0.4, 5.0)) -> int:
    """Synthesise the scene's X4M05 frames (the emulator's own synthesis) as the recorder's ``UwbBasebandFrame``.

    Frame *k* is captured at true time k / rate + ``shift_s``; its ``log_time`` is that on the host
    timeline of ``start_ns`` (a perfect synchronisation), ``device_time_us`` the radar's drifting
    clock. Written like the recorder's frames, so one reader serves both. Returns the count.
    """
    from drivers.sim.clock import DeviceClock
    from drivers.x4m05 import messages as msg
    from drivers.x4m05.emulator import RadarSynthesisConfig, person_targets, synthesize_frames

    frame_rate = msg.actual_frame_rate(fps)
    true_t = np.arange(int(np.floor(duration_s * frame_rate))) / frame_rate + shift_s
    offset, _, bins = msg.quantise_frame_area(*area_m)
    range_m = offset + msg.BIN_LENGTH_M * np.arange(bins)
    synthesis = RadarSynthesisConfig(seed=seed)
    targets = [person_targets(scene.people, float(t), scene.radar_position, synthesis) for t in true_t]
    ranges = np.array([[tg.range_m for tg in frame] for frame in targets])
    amplitudes = np.array([[tg.amplitude for tg in frame] for frame in targets])
    baseband = synthesize_frames(range_m, ranges, amplitudes, synthesis, np.random.default_rng(seed))
    clock = DeviceClock(offset_s=12.5, drift_ppm=20.0)
    for k, t in enumerate(true_t):
        stamp = start_ns + int(round(t * 1e9))
        device_us = int(round(float(clock.device_time(float(t))) * 1e6))
        frame = UwbBasebandFrame(
            frame_counter=k, range_offset_m=float(offset), bin_length_m=float(msg.BIN_LENGTH_M),
            carrier_hz=float(synthesis.carrier_hz), sampling_hz=float(msg.BASEBAND_HZ),
            i=baseband[k].real.tolist(), q=baseband[k].imag.tolist(), device_time_us=device_us)
        frame.timestamp.seconds, frame.timestamp.nanos = divmod(stamp, 1_000_000_000)
        writer.write_proto(topics.UWB_BASEBAND, frame, stamp, device_us * 1000)
    return len(true_t)


def add_simulated_uwb(source: str | Path, output: str | Path, shift_s: float = 0.0, fps: int = 17, seed: int = 0) -> Path:
    """Copy a ``rig simulate`` recording to ``output`` with the same scene's UWB frames added.

    The scene is rebuilt from the file's ``trial`` metadata (the simulator is deterministic in its
    seed), so the radar sees exactly the people the LiDAR saw, on the same timeline: frame 0 of the
    depth is scene time 0. ``shift_s`` moves the radar frames in time (to test overlap handling).
    """
    from rig.simulate import SimulatedTrial, build_scene

    source, output = Path(source), Path(output)
    info = recording.read_info(source)
    trial = info.metadata.get("trial", {})
    if trial.get("source") != "simulator":
        raise RigError(f"{source}: metadata trial.source is {trial.get('source')!r}; only simulated recordings "
                       "can be given simulated UWB frames")
    if info.topics.get(topics.UWB_BASEBAND):
        raise RigError(f"{source}: already has {topics.UWB_BASEBAND} frames")
    scene = build_scene(SimulatedTrial(**{f.name: trial[f.name] for f in fields(SimulatedTrial) if f.name in trial}))
    start_ns = int(depth_log_times_ns(source)[0])
    with open(source, "rb") as stream, recording.RecordingWriter(output) as writer:
        reader = make_reader(stream)
        for record in reader.iter_metadata():
            writer.add_metadata(record.name, dict(record.metadata))
        raw = writer._writer  # the underlying mcap Writer: records are copied verbatim, ids remapped
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if channel.id not in channel_ids:
                if schema is not None and schema.id not in schema_ids:
                    schema_ids[schema.id] = raw.register_schema(schema.name, schema.encoding, schema.data)
                channel_ids[channel.id] = raw.register_channel(
                    channel.topic, channel.message_encoding, schema_ids.get(schema.id, 0) if schema else 0,
                    dict(channel.metadata))
            raw.add_message(channel_ids[channel.id], message.log_time, message.data, message.publish_time,
                            message.sequence)
        write_uwb_frames(writer, scene, start_ns, float(trial.get("duration_s", 0.0)), fps=fps, shift_s=shift_s,
                         seed=seed)
    return output
