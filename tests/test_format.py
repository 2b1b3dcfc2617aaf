"""The format owner (rig.format): generated protobuf code matches its .proto, topics are spelled once,
and the quaternion conversions (now scipy's Rotation) give what the replaced hand-written code gave."""

from __future__ import annotations

import ast
import importlib.util
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from google.protobuf import descriptor_pb2
from scipy.spatial.transform import Rotation

from rig import format as rig_format
from rig import recording
from rig.format import topics
from rig.format.proto.lidar_rig import uwb_pb2

ROOT = Path(__file__).resolve().parents[1]
PROTO_DIR = ROOT / "rig" / "format" / "proto"


@pytest.mark.skipif(importlib.util.find_spec("grpc_tools") is None, reason="grpcio-tools (protoc) not installed")
def test_committed_pb2_matches_its_proto(tmp_path):
    """Regenerate with protoc and compare the descriptors (not the text, which varies with protoc's version)."""
    for proto in sorted(PROTO_DIR.glob("lidar_rig/*.proto")):
        name = proto.relative_to(PROTO_DIR).as_posix()
        out = tmp_path / "set.pb"
        subprocess.run([sys.executable, "-m", "grpc_tools.protoc", f"-I{PROTO_DIR}", f"--descriptor_set_out={out}",
                        name], check=True, capture_output=True)
        (generated,) = descriptor_pb2.FileDescriptorSet.FromString(out.read_bytes()).file
        for message in generated.message_type:  # protoc's Python output leaves out the default JSON names
            for field in message.field:
                field.ClearField("json_name")
        module = importlib.import_module("rig.format.proto." + name.removesuffix(".proto").replace("/", ".") + "_pb2")
        committed = descriptor_pb2.FileDescriptorProto()
        module.DESCRIPTOR.CopyToProto(committed)
        assert committed == generated, f"{name}: rerun `make proto` and commit the _pb2 module"


def test_uwb_frame_is_the_proto_message():
    assert uwb_pb2.UwbBasebandFrame.DESCRIPTOR.file.name == "lidar_rig/uwb.proto"
    fields = {f.name: f.number for f in uwb_pb2.UwbBasebandFrame.DESCRIPTOR.fields}
    assert fields == {"timestamp": 1, "frame_counter": 2, "range_offset_m": 3, "bin_length_m": 4, "carrier_hz": 5,
                      "sampling_hz": 6, "i": 7, "q": 8, "device_time_us": 9}  # numbers of files already recorded


def _string_literals(path: Path) -> list[str]:
    return [node.value for node in ast.walk(ast.parse(path.read_text())) if isinstance(node, ast.Constant)
            and isinstance(node.value, str)]


def test_every_topic_is_spelled_once_in_the_source():
    names = [v for k, v in vars(topics).items() if isinstance(v, str) and k.isupper()]
    names += [topics._CLOCK_PREFIX, topics._PIPELINE_PREFIX]
    assert topics.clock("x4m05") == "/clock/x4m05" and topics.clock_device("/clock/x4m05") == "x4m05"
    assert topics.clock_device(topics.DEPTH) is None
    counts = {name: 0 for name in names}
    for folder in ("rig", "pipeline", "protocols", "drivers"):
        for path in (ROOT / folder).rglob("*.py"):
            for literal in _string_literals(path):
                if literal in counts:
                    counts[literal] += 1
    assert counts == {name: 1 for name in names}


def _hand_quaternion_xyzw(m: np.ndarray) -> np.ndarray:
    """The branchy conversion recording.py used before it used scipy (the reference for equality)."""
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        w, x, y, z = 0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        w, x, y, z = (m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        w, x, y, z = (m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        w, x, y, z = (m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s
    return np.array([x, y, z, w])


def _hand_matrix(x: float, y: float, z: float, w: float) -> np.ndarray:
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _rotations() -> np.ndarray:
    """Random rotations, the identity, exact and near-180° turns about random and principal axes."""
    rng = np.random.default_rng(7)
    axes = np.vstack([np.eye(3), rng.normal(size=(20, 3))])
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.pi - np.array([0.0, 1e-9, 1e-6, 1e-3])
    near_half_turns = Rotation.from_rotvec((axes[:, None, :] * angles[None, :, None]).reshape(-1, 3))
    return np.concatenate([Rotation.random(500, random_state=3).as_matrix(), np.eye(3)[None],
                           near_half_turns.as_matrix()])


def test_quaternions_match_the_hand_written_conversion():
    for m in _rotations():
        ours = np.array(recording._quaternion_xyzw(m))
        hand = _hand_quaternion_xyzw(m)
        if np.trace(m) > 0:  # the hand code's w > 0 branch: exactly the same quaternion, sign included
            np.testing.assert_allclose(ours, hand, atol=1e-12)
        else:  # q and −q are one rotation; ours is canonical (w ≥ 0)
            np.testing.assert_allclose(ours, hand * (1 if np.dot(ours, hand) > 0 else -1), atol=1e-12)
        assert ours[3] >= 0
        np.testing.assert_allclose(recording._matrix_from_quaternion(*ours), _hand_matrix(*ours), atol=1e-12)
        np.testing.assert_allclose(recording._matrix_from_quaternion(*ours), m, atol=1e-12)


def test_format_constants_are_the_recorded_ones():
    assert (rig_format.PROFILE, rig_format.FORMAT_VERSION) == ("lidar-rig", "1")
