"""JSON schemas of the rig's JSON channels, in one place (encoding ``jsonschema``; Foxglove plots them).

The ``title`` is the MCAP schema name. Channels written without a schema here
(simulator truth, pipeline outputs) get a plain ``object`` schema named after the topic.
"""

from __future__ import annotations

from typing import Any

CLOCK_SAMPLE: dict[str, Any] = {
    "title": "lidar_rig.ClockSample", "type": "object",
    "properties": {"kind": {"type": "string", "enum": ["probe", "stamp"]},
                   "host_send_s": {"type": "number"}, "device_receive_s": {"type": "number"},
                   "device_send_s": {"type": "number"}, "host_receive_s": {"type": "number"},
                   "device_s": {"type": "number"}},
}
ROBOT_TELEMETRY: dict[str, Any] = {
    "title": "lidar_rig.RobotTelemetry", "type": "object",
    "properties": {"device_time_us": {"type": "integer"}, "position_m": {"type": "number"},
                   "position_from_start_m": {"type": "number"}, "velocity_m_s": {"type": "number"},
                   "battery_pct": {"type": "integer"}, "faults": {"type": "integer"},
                   "state": {"type": "string"}, "host_receive_ns": {"type": "integer"}},
}
ROBOT_COMMAND: dict[str, Any] = {
    "title": "lidar_rig.RobotCommand", "type": "object",
    "properties": {"command": {"type": "string"}, "args": {"type": "object"},
                   "ok": {"type": "boolean"}, "error": {"type": "string"}},
}
RECORDER_STATS: dict[str, Any] = {
    "title": "lidar_rig.RecorderStats", "type": "object",
    "properties": {
        "elapsed_s": {"type": "number"},
        "messages": {"type": "object", "additionalProperties": {"type": "integer"}},
        "dropped": {"type": "object", "additionalProperties": {"type": "integer"}},
        "late": {"type": "object", "additionalProperties": {"type": "integer"}},
        "span_ns": {"type": "object", "description": "first and last log_time written per topic",
                    "additionalProperties": {"type": "array", "items": {"type": "integer"}}},
        "max_gap_s": {"type": "object", "description": "longest interval between two written messages per topic",
                      "additionalProperties": {"type": "number"}},
        "queue_depth": {"type": "object", "additionalProperties": {"type": "integer"}},
        "bytes_written": {"type": "integer"},
        "devices": {"type": "object"},
    },
}
SIM_CAPTURE: dict[str, Any] = {
    "title": "lidar_rig.SimCapture", "type": "object",
    "description": "Simulation only: the true capture time (log_time, host timeline) of one recorded device "
                   "message, found by topic and publish_time (= device_time_ns).",
    "properties": {"topic": {"type": "string"}, "device_time_ns": {"type": "integer"},
                   "true_time_ns": {"type": "integer"}, "scene_time_s": {"type": "number"},
                   "frame_number": {"type": "integer"}, "frame_counter": {"type": "integer"},
                   "device_time_us": {"type": "integer"}},
    "required": ["topic", "device_time_ns", "true_time_ns", "scene_time_s"],
}
STRAYSCANNER_IMU: dict[str, Any] = {
    "title": "strayscanner.Imu",
    "description": "Stray Scanner imu.csv sample in the iPhone's CoreMotion device frame "
                   "(x right, y toward the top edge, z out of the screen); acceleration includes gravity.",
    "type": "object",
    "properties": {
        "t_s": {"type": "number", "description": "device uptime, s"},
        **{k: {"type": "number", "description": "m/s²"} for k in ("a_x", "a_y", "a_z")},
        **{k: {"type": "number", "description": "rad/s"} for k in ("alpha_x", "alpha_y", "alpha_z")},
    },
}

# -- live analysis (rig.live): written while recording, on channels marked ``live=true`` ----------------
_LIVE = "written during the trial by the live analysis (rig.live); the offline analysis is the one scored"
LIVE_TRANSLATION: dict[str, Any] = {
    "title": "lidar_rig.LiveTranslation", "type": "object", "description": _LIVE,
    "properties": {"icp_m": {"type": "array", "items": {"type": "number"}, "description": "ICP translation onto the first frame, m"},
                   "micp_m": {"type": "array", "items": {"type": "number"}, "description": "MICP translation, m"},
                   "icp_z_mm": {"type": "number"}, "micp_z_mm": {"type": "number"},
                   "icp_minus_micp_z_mm": {"type": "number", "description": "eq. 4's signed y(t) before band-pass"}},
}
LIVE_RESPIRATION: dict[str, Any] = {
    "title": "lidar_rig.LiveRespiration", "type": "object", "description": _LIVE,
    "properties": {"signal_mm": {"type": "number", "description": "y(t) band-passed over the sliding window, mm"},
                   "window_s": {"type": "number"},
                   "latency_ms": {"type": "number", "description": "capture (log_time) to this sample, ms"}},
    "required": ["signal_mm"],
}
LIVE_RATE: dict[str, Any] = {
    "title": "lidar_rig.LiveRate", "type": "object", "description": _LIVE,
    "properties": {"rate_bpm": {"type": ["number", "null"]}, "window_s": {"type": "number"},
                   "range_m": {"type": "number", "description": "UWB only: the reflector's range"}},
    "required": ["rate_bpm"],
}
LIVE_ROI: dict[str, Any] = {
    "title": "lidar_rig.LiveRoi", "type": "object", "description": _LIVE,
    "properties": {"bbox_px": {"type": "array", "items": {"type": "integer"},
                               "description": "the RoI's box in this frame, [u0, v0, u1, v1] px"},
                   "roi_points": {"type": "integer", "description": "RoI points of the person's reference"},
                   "roi_points_now": {"type": "integer", "description": "points of this frame's cloud inside the RoI"}},
}
LIVE_UWB_RESPIRATION: dict[str, Any] = {
    "title": "lidar_rig.LiveUwbRespiration", "type": "object", "description": _LIVE,
    "properties": {"displacement_mm": {"type": "number", "description": "band-passed, toward the radar, mm"},
                   "range_m": {"type": "number"}},
    "required": ["displacement_mm"],
}
