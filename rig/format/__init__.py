"""The owner of the recording format: every topic, schema, message type and metadata key.

Modelled on mcap/rosbag2, where one package defines the format and writers and
readers only use it: a topic name, a JSON schema or a channel-metadata key is
spelled here and nowhere else, so a writer and its reader cannot drift apart.
:mod:`rig.recording` is the writer and reader built on it; docs/recording-format.md
describes the format for people.

* :mod:`rig.format.topics` – topic names, ``/clock/<device>`` and pipeline-output topics
  as functions, and which device's clock stamps each topic.
* :mod:`rig.format.schemas` – the JSON schemas of the JSON channels.
* :mod:`rig.format.messages` – the protobuf message classes (Foxglove's and the rig's own,
  generated from ``rig/format/proto/lidar_rig/*.proto``).
"""

from __future__ import annotations

FORMAT_VERSION = "1"
PROFILE = "lidar-rig"
"""MCAP profile of every file the rig writes."""

PIPELINE_OUTPUTS_SUFFIX = ".pipeline.mcap"
"""A trial's pipeline outputs (``<trial>.pipeline.mcap`` beside ``<trial>.mcap``): derived, not a recording."""

FRAME_WORLD = "world"
FRAME_LIDAR = "lidar"

# Channel metadata keys.
META_DEPTH_UNIT = "depth_unit_m"
"""On the depth channel: metres per depth unit (repr of a float)."""
META_SENSOR = "sensor"
"""On the depth channel: which sensor recorded it."""
META_CLOCK_CONFIG = "config"
"""On each ``/clock/<device>`` channel: the device's ``ClockConfig`` as JSON, so ``resync`` can refit."""
META_CONFIDENCE_LEVELS = "levels"
"""On the Stray Scanner confidence channel: what its values 0/1/2 mean."""
META_LIVE = "live"
"""On every ``/live/…`` channel: ``"true"``; the channel holds the live analysis made while recording."""
