"""Pipeline results as an MCAP file on the recording's own timeline.

Every ``log_time`` here is the input's: a LiDAR sample at pipeline time ``t_s`` is written at
``AnalysisResult.start_ns + t_s`` (the first depth frame's ``log_time`` plus the offset), and the
radar's respiration, already on the same axis in scoring, likewise. So a Foxglove layout opened on
the trial and this file together plots depth, telemetry and y(t) against one clock
(docs/recording-format.md, "Pipeline outputs").

The file is derived: written under a temporary name and renamed once complete
(:func:`rig.outputs.atomic_output`), beside the trial as ``<trial>.pipeline.mcap`` when the rig
writes it after scoring.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from pipeline.analyze import AnalysisResult
from pipeline.uwb import UwbRespiration
from rig import recording
from rig.errors import RigError
from rig.format import PIPELINE_OUTPUTS_SUFFIX, topics
from rig.outputs import atomic_output

def outputs_path(recording_path: Path) -> Path:
    """``<trial>.pipeline.mcap`` beside ``<trial>.mcap``."""
    return recording_path.with_name(recording_path.stem + PIPELINE_OUTPUTS_SUFFIX)


def _stamp(start_ns: int, t_s: float) -> int:
    return start_ns + int(round(float(t_s) * 1e9))


def _write_lidar(writer: recording.RecordingWriter, result: AnalysisResult, start_ns: int) -> None:
    """Per target: translations per frame, y(t) on its uniform grid, the sliding-window rate."""
    for target in result.targets:
        for t, icp, micp in zip(target.t_s, target.icp_translation, target.micp_translation):
            writer.write_json(topics.pipeline_output(target.id, "translation"), {
                "t_s": float(t), "icp_m": icp.tolist(), "micp_m": micp.tolist(),
                "icp_minus_micp_z_mm": float((icp[2] - micp[2]) * 1e3)}, _stamp(start_ns, t))
        for t, y in zip(target.micp.t_s, target.micp.signal_m):
            writer.write_json(topics.pipeline_output(target.id, "respiration"),
                              {"t_s": float(t), "signal_mm": float(y * 1e3)}, _stamp(start_ns, t))
        for t, bpm in target.micp.rate_series:
            writer.write_json(topics.pipeline_output(target.id, "rate"),
                              {"t_s": float(t), "rate_bpm": float(bpm)}, _stamp(start_ns, t))


def _write_radar(writer: recording.RecordingWriter, radar: Sequence[UwbRespiration], start_ns: int) -> None:
    """Per radar reflector: the band-passed displacement and the sliding-window rate (the reference)."""
    for k, person in enumerate(radar):
        for t, d in zip(person.times_s, person.displacement_m):
            writer.write_json(topics.uwb_output(k, "respiration"),
                              {"t_s": float(t), "displacement_mm": float(d * 1e3),
                               "range_m": float(person.selected_range_m)}, _stamp(start_ns, t))
        for t, bpm in zip(person.rate_series_times_s, person.rate_series_bpm):
            if np.isfinite(bpm):
                writer.write_json(topics.uwb_output(k, "rate"), {"t_s": float(t), "rate_bpm": float(bpm)},
                                  _stamp(start_ns, t))


def write_pipeline_outputs(result: AnalysisResult, output: Path, source: Path,
                           radar: Sequence[UwbRespiration] = (), force: bool = False) -> Path:
    """Write ``result`` (and the radar's respiration, if scored) to ``output`` on ``source``'s timeline."""
    if result.start_ns is None:
        raise RigError(f"{source}: no depth frame was analysed; no pipeline outputs to write")
    with atomic_output(output, inputs=[source], force=force) as tmp:
        with recording.RecordingWriter(tmp) as writer:
            writer.add_metadata("analysis", {"source": source.name, "targets": len(result.targets),
                                             "uwb_targets": len(radar), "frames": result.frames,
                                             "start_ns": result.start_ns})
            _write_lidar(writer, result, result.start_ns)
            _write_radar(writer, radar, result.start_ns)
    return output
