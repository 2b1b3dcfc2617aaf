"""The project's own protobuf messages, built at run time (no protoc on the rig machines).

Foxglove has no schema for radar baseband or for a respiration estimate, so
the rig defines two messages in the package ``lidar_rig``; everything else uses
the Foxglove schemas. The file descriptor is assembled with
``google.protobuf.descriptor_pb2`` and turned into classes with
``message_factory``; it imports ``google/protobuf/timestamp.proto`` exactly as
a ``.proto`` would, so ``mcap_protobuf.schema.register_schema`` writes a
complete ``FileDescriptorSet`` (ours plus the timestamp file) that Foxglove and
``mcap_protobuf``'s decoder can read without this module.

The ``.proto`` equivalent, for readers::

    syntax = "proto3";
    package lidar_rig;
    import "google/protobuf/timestamp.proto";

    message UwbBasebandFrame {           // one X4M05 baseband frame
      google.protobuf.Timestamp timestamp = 1;  // capture time, host timeline
      uint32 frame_counter = 2;
      float range_offset_m = 3;          // range of bin 0
      float bin_length_m = 4;
      double carrier_hz = 5;
      double sampling_hz = 6;
      repeated float i = 7;              // in-phase per bin
      repeated float q = 8;              // quadrature per bin
      uint64 device_time_us = 9;         // ESP32 esp_timer µs at data-ready
    }

    message UwbRespiration {             // the reference rate over a sliding window
      google.protobuf.Timestamp timestamp = 1;  // end of the window, host timeline
      float rate_bpm = 2;                // spectral peak
      float breath_count_bpm = 3;        // peaks counted
      float window_s = 4;
      float frame_rate_hz = 5;
      uint32 selected_bin = 6;
      float selected_range_m = 7;
      repeated float displacement_mm = 8;  // band-passed chest displacement, uniform grid
      uint32 person = 9;                 // 0 = strongest reflector
    }
"""

from __future__ import annotations

from typing import Any

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf import timestamp_pb2  # noqa: F401  (registers timestamp.proto in the default pool)

PACKAGE = "lidar_rig"
PROTO_FILE = "lidar_rig/messages.proto"

_F = descriptor_pb2.FieldDescriptorProto
_SCALAR = {
    "uint32": _F.TYPE_UINT32,
    "uint64": _F.TYPE_UINT64,
    "float": _F.TYPE_FLOAT,
    "double": _F.TYPE_DOUBLE,
    "string": _F.TYPE_STRING,
}

# name -> [(field, type, repeated)], field numbers in order from 1
_MESSAGES: dict[str, list[tuple[str, str, bool]]] = {
    "UwbBasebandFrame": [
        ("timestamp", ".google.protobuf.Timestamp", False),
        ("frame_counter", "uint32", False),
        ("range_offset_m", "float", False),
        ("bin_length_m", "float", False),
        ("carrier_hz", "double", False),
        ("sampling_hz", "double", False),
        ("i", "float", True),
        ("q", "float", True),
        ("device_time_us", "uint64", False),
    ],
    "UwbRespiration": [
        ("timestamp", ".google.protobuf.Timestamp", False),
        ("rate_bpm", "float", False),
        ("breath_count_bpm", "float", False),
        ("window_s", "float", False),
        ("frame_rate_hz", "float", False),
        ("selected_bin", "uint32", False),
        ("selected_range_m", "float", False),
        ("displacement_mm", "float", True),
        ("person", "uint32", False),
    ],
}


def file_descriptor_proto() -> descriptor_pb2.FileDescriptorProto:
    """The ``lidar_rig/messages.proto`` file as a descriptor (proto3, packed repeated floats)."""
    fdp = descriptor_pb2.FileDescriptorProto(name=PROTO_FILE, package=PACKAGE, syntax="proto3",
                                             dependency=["google/protobuf/timestamp.proto"])
    for name, fields in _MESSAGES.items():
        message = fdp.message_type.add(name=name)
        for number, (field_name, type_name, repeated) in enumerate(fields, start=1):
            field = message.field.add(name=field_name, number=number, json_name=_json_name(field_name),
                                      label=_F.LABEL_REPEATED if repeated else _F.LABEL_OPTIONAL)
            if type_name.startswith("."):
                field.type, field.type_name = _F.TYPE_MESSAGE, type_name
            else:
                field.type = _SCALAR[type_name]
    return fdp


def _json_name(name: str) -> str:
    head, *rest = name.split("_")
    return head + "".join(part.title() for part in rest)


def _build_classes() -> dict[str, Any]:
    """Add the file to the default pool once (re-imports reuse it) and make its classes."""
    pool = descriptor_pool.Default()
    try:
        file_descriptor = pool.FindFileByName(PROTO_FILE)
    except KeyError:
        file_descriptor = pool.Add(file_descriptor_proto())  # returns the FileDescriptor on protobuf ≥ 4
        if file_descriptor is None:  # older runtimes return None
            file_descriptor = pool.FindFileByName(PROTO_FILE)
    return {name: message_factory.GetMessageClass(file_descriptor.message_types_by_name[name])
            for name in _MESSAGES}


_CLASSES = _build_classes()
UwbBasebandFrame: Any = _CLASSES["UwbBasebandFrame"]
UwbRespiration: Any = _CLASSES["UwbRespiration"]

__all__ = ["UwbBasebandFrame", "UwbRespiration", "file_descriptor_proto", "PACKAGE"]
