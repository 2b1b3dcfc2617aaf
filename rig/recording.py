"""The writer and reader of the rig's recording format: MCAP with Foxglove schemas.

The format itself (topics, schemas, message types, metadata keys) is owned by
:mod:`rig.format`; this module only writes and reads it (docs/recording-format.md).

Depth frames are ``foxglove.RawImage`` (16UC1, depth unit in the channel
metadata), intrinsics ``foxglove.CameraCalibration``, the device pose a
``foxglove.FrameTransform``; simulator ground truth and pipeline outputs are JSON
channels that Foxglove plots. Trial parameters are MCAP metadata records.

Times: ``log_time`` is the sample's capture time on the synchronised host
timeline (``time.monotonic_ns`` of the recording host, offset to the UNIX epoch
at the start of the trial so that Foxglove shows wall-clock times);
``publish_time`` is the device's own clock reading for the sample, so a file
can be re-synchronised later. Foxglove orders and plots by ``log_time``.
"""

from __future__ import annotations

import json
import logging
import struct
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.decoder import DecoderFactory as McapDecoderFactory
from mcap.exceptions import McapError
from mcap.reader import SeekingReader, make_reader
from mcap.records import Chunk
from mcap.records import Message as McapMessage
from mcap.stream_reader import CRCValidationError, breakup_chunk
from mcap.data_stream import ReadDataStream
import zstandard
from mcap.writer import CompressionType, Writer
from mcap_protobuf.decoder import DecoderFactory
from mcap_protobuf.schema import register_schema
from scipy.spatial.transform import Rotation

from rig.errors import RigError
from rig.format import FRAME_LIDAR, FRAME_WORLD, META_DEPTH_UNIT, META_SENSOR, PROFILE, topics
from rig.format.messages import CameraCalibration, FrameTransform, RawImage

log = logging.getLogger(__name__)

# Chunks of ~1 MiB hold ~2 s of 320×240 depth after zstd: small enough that a killed
# writer loses little, large enough to compress well.
CHUNK_SIZE = 1 << 20


@dataclass
class DepthFrame:
    """One depth image on the host timeline, the pipeline's unit of input."""

    index: int
    stamp_ns: int
    """Capture time on the synchronised host timeline (ns): the message's ``log_time``, which ``rig resync``
    re-times (the image header keeps the stamp it was recorded with)."""
    depth_m: np.ndarray
    """float32 (H, W) metres; 0 = no return."""
    intrinsics: np.ndarray
    """3×3 pinhole matrix K."""
    world_from_device: np.ndarray | None = None
    truth: list[dict[str, Any]] | None = None
    instances: np.ndarray | None = None


def _timestamp(ns: int) -> Timestamp:
    return Timestamp(seconds=ns // 1_000_000_000, nanos=ns % 1_000_000_000)


def _quaternion_xyzw(rotation: np.ndarray) -> tuple[float, float, float, float]:
    """Rotation matrix → unit quaternion (x, y, z, w), w ≥ 0 (the sign Foxglove and older files use)."""
    x, y, z, w = Rotation.from_matrix(rotation).as_quat(canonical=True)
    return float(x), float(y), float(z), float(w)


def _matrix_from_quaternion(x: float, y: float, z: float, w: float) -> np.ndarray:
    """Unit quaternion (x, y, z, w) → rotation matrix; ValueError for a zero quaternion."""
    return Rotation.from_quat([x, y, z, w]).as_matrix()


class RecordingWriter:
    """Writes one trial to MCAP. Use as a context manager so the summary is always written.

    Channels are registered on first use. Anything not covered by a typed
    method goes through :meth:`write_json` (schema'd JSON that Foxglove plots)
    or :meth:`write_proto` (any protobuf message class).
    """

    def __init__(self, path: str | Path | BinaryIO, chunk_size: int = CHUNK_SIZE,
                 wrap: Callable[[Writer], Any] | None = None) -> None:
        """``wrap`` may wrap the mcap Writer (same methods): the recorder's tap sees every record as written."""
        self.path = Path(path) if isinstance(path, (str, Path)) else None
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            try:
                self._stream: BinaryIO = open(self.path, "wb")
            except OSError as exc:
                raise RigError(f"{self.path}: cannot write recording: {exc.strerror}") from exc
        else:
            self._stream = path  # type: ignore[assignment]
        self._writer = Writer(self._stream, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        if wrap is not None:
            self._writer = wrap(self._writer)
        self._writer.start(profile=PROFILE, library="lidar-rig")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._sequence: dict[str, int] = {}
        self.counts: dict[str, int] = {}
        self._closed = False
        self._depth_shape: tuple[int, int] | None = None

    # -- channels -----------------------------------------------------------------------------
    def _proto_channel(self, topic: str, message_class: Any, metadata: dict[str, str] | None = None) -> int:
        if topic not in self._channels:
            name = message_class.DESCRIPTOR.full_name
            if name not in self._schemas:
                self._schemas[name] = register_schema(self._writer, message_class)
            self._channels[topic] = self._writer.register_channel(
                topic=topic, message_encoding="protobuf", schema_id=self._schemas[name], metadata=metadata or {}
            )
        return self._channels[topic]

    def _json_channel(self, topic: str, schema: dict[str, Any], metadata: dict[str, str] | None = None) -> int:
        if topic not in self._channels:
            schema_id = self._writer.register_schema(
                name=schema.get("title", topic.strip("/").replace("/", ".")),
                encoding="jsonschema",
                data=json.dumps(schema).encode(),
            )
            self._channels[topic] = self._writer.register_channel(
                topic=topic, message_encoding="json", schema_id=schema_id, metadata=metadata or {}
            )
        return self._channels[topic]

    def _add(self, topic: str, channel: int, data: bytes, log_time_ns: int, publish_time_ns: int) -> None:
        seq = self._sequence.get(topic, 0)
        self._writer.add_message(
            channel_id=channel, log_time=int(log_time_ns), publish_time=int(publish_time_ns), data=data, sequence=seq
        )
        self._sequence[topic] = seq + 1
        self.counts[topic] = self.counts.get(topic, 0) + 1

    def write_proto(self, topic: str, message: Any, log_time_ns: int, publish_time_ns: int | None = None,
                    metadata: dict[str, str] | None = None) -> None:
        channel = self._proto_channel(topic, type(message), metadata)
        self._add(topic, channel, message.SerializeToString(), log_time_ns,
                  log_time_ns if publish_time_ns is None else publish_time_ns)

    def write_json(self, topic: str, payload: dict[str, Any], log_time_ns: int, publish_time_ns: int | None = None,
                   schema: dict[str, Any] | None = None, metadata: dict[str, str] | None = None) -> None:
        """A JSON message; ``schema`` and channel ``metadata`` take effect on the topic's first message."""
        channel = self._json_channel(topic, schema or {"type": "object", "title": topic.strip("/").replace("/", ".")},
                                     metadata)
        self._add(topic, channel, json.dumps(payload, separators=(",", ":")).encode(), log_time_ns,
                  log_time_ns if publish_time_ns is None else publish_time_ns)

    # -- typed streams --------------------------------------------------------------------------
    def write_depth(self, depth_raw: np.ndarray, depth_unit_m: float, stamp_ns: int, device_time_ns: int | None = None,
                    frame_id: str = FRAME_LIDAR, sensor: str = "", topic: str = topics.DEPTH) -> None:
        """One uint16 depth image; ``stamp_ns`` is the capture time on the host timeline,
        ``device_time_ns`` the camera's own timestamp of it (default: the same)."""
        if depth_raw.dtype != np.uint16 or depth_raw.ndim != 2:
            raise ValueError(f"depth must be a 2-D uint16 image, got {depth_raw.dtype} {depth_raw.shape}")
        h, w = depth_raw.shape
        msg = RawImage(
            timestamp=_timestamp(stamp_ns), frame_id=frame_id, width=w, height=h, encoding="16UC1",
            step=2 * w, data=np.ascontiguousarray(depth_raw).astype("<u2").tobytes(),
        )
        meta = {META_DEPTH_UNIT: repr(float(depth_unit_m)), META_SENSOR: sensor}
        self.write_proto(topic, msg, stamp_ns, stamp_ns if device_time_ns is None else device_time_ns, metadata=meta)

    def write_calibration(self, intrinsics: np.ndarray, width: int, height: int, stamp_ns: int,
                          frame_id: str = FRAME_LIDAR, topic: str = topics.CALIBRATION,
                          distortion_model: str = "plumb_bob", distortion: list[float] | None = None) -> None:
        k = np.asarray(intrinsics, float)
        p = np.hstack([k, np.zeros((3, 1))])
        msg = CameraCalibration(
            timestamp=_timestamp(stamp_ns), frame_id=frame_id, width=width, height=height,
            distortion_model=distortion_model, D=list(distortion or [0.0] * 5), K=k.ravel().tolist(),
            R=np.eye(3).ravel().tolist(), P=p.ravel().tolist(),
        )
        self.write_proto(topic, msg, stamp_ns, stamp_ns)

    def write_pose(self, world_from_device: np.ndarray, stamp_ns: int, parent: str = FRAME_WORLD,
                   child: str = FRAME_LIDAR, topic: str = topics.TF) -> None:
        x, y, z, w = _quaternion_xyzw(world_from_device[:3, :3])
        msg = FrameTransform(timestamp=_timestamp(stamp_ns), parent_frame_id=parent, child_frame_id=child)
        t = world_from_device[:3, 3]
        msg.translation.x, msg.translation.y, msg.translation.z = (float(v) for v in t)
        msg.rotation.x, msg.rotation.y, msg.rotation.z, msg.rotation.w = x, y, z, w
        self.write_proto(topic, msg, stamp_ns, stamp_ns)

    def write_labels(self, labels: np.ndarray, stamp_ns: int, topic: str = topics.INSTANCES) -> None:
        """A uint8 label image (0 background, i + 1 person i)."""
        h, w = labels.shape
        msg = RawImage(timestamp=_timestamp(stamp_ns), frame_id=FRAME_LIDAR, width=w, height=h, encoding="mono8",
                       step=w, data=np.ascontiguousarray(labels, np.uint8).tobytes())
        self.write_proto(topic, msg, stamp_ns, stamp_ns)

    def add_metadata(self, name: str, data: dict[str, Any]) -> None:
        """A metadata record; values are stored as strings (JSON for non-strings)."""
        self._writer.add_metadata(name, {k: v if isinstance(v, str) else json.dumps(v) for k, v in data.items()})

    def add_attachment(self, name: str, media_type: str, data: bytes) -> None:
        now = time.time_ns()
        self._writer.add_attachment(create_time=now, log_time=now, name=name, media_type=media_type, data=data)

    def flush(self) -> None:
        """Finish the open chunk and push it to the file, so a killed process loses nothing before this point."""
        self._writer.flush()
        if hasattr(self._stream, "flush"):
            self._stream.flush()

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._writer.finish()
            if self.path is not None:
                self._stream.close()

    def __enter__(self) -> "RecordingWriter":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# -- reading ----------------------------------------------------------------------------------
@dataclass
class RecordingInfo:
    path: Path
    metadata: dict[str, dict[str, Any]] = field(default_factory=dict)
    topics: dict[str, int] = field(default_factory=dict)
    depth_unit_m: float | None = None


def _parse_metadata(values: dict[str, str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in values.items():
        try:
            out[k] = json.loads(v)
        except (json.JSONDecodeError, TypeError):
            out[k] = v
    return out


def _open(path: Path) -> BinaryIO:
    if not path.exists():
        raise RigError(f"{path}: no such file")
    if path.is_dir():
        raise RigError(f"{path}: is a folder, not an MCAP recording")
    stream = open(path, "rb")
    if stream.read(8) != b"\x89MCAP0\r\n":
        stream.close()
        raise RigError(f"{path}: not an MCAP file (bad magic at byte 0)")
    stream.seek(0)
    return stream


READ_ERRORS = (McapError, EOFError, struct.error, ValueError, OSError, zstandard.ZstdError, UnicodeDecodeError)
"""What a damaged or truncated file raises inside the mcap library (a short file: OSError from a seek)."""


@dataclass(frozen=True)
class Damage:
    """One chunk of a recording that cannot be read (CRC mismatch, bad compression, cut short)."""

    path: Path
    start_ns: int
    end_ns: int
    offset: int | None
    """Byte offset of the chunk record, when the summary gives it."""
    reason: str

    def line(self) -> str:
        where = f" at byte {self.offset}" if self.offset is not None else ""
        return (f"{self.path}: chunk{where} damaged ({self.reason}): messages from {_iso(self.start_ns)} to "
                f"{_iso(self.end_ns)} ({(self.end_ns - self.start_ns) / 1e9:.2f} s) are skipped")


def _iso(ns: int) -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(ns / 1e9)) + f".{ns % 1_000_000_000 // 1_000_000:03d}Z"


def read_summary(path: Path, stream: BinaryIO) -> Any:
    """The MCAP summary of an open recording; a corrupt file or one without a summary (a killed writer)
    is a one-line RigError pointing at ``rig recover``."""
    try:
        summary = SeekingReader(stream).get_summary()
    except READ_ERRORS as exc:
        raise RigError(f"{path}: corrupt MCAP ({type(exc).__name__}: {exc}); run `rig recover {path}`") from None
    if summary is None:
        raise RigError(f"{path}: MCAP has no summary (killed writer?); run `rig recover {path}`")
    return summary


def iter_checked_messages(path: str | Path, wanted: list[str] | None = None, decode: bool = False,
                          damage: list[Damage] | None = None) -> Iterator[tuple[Any, Any, Any, Any]]:
    """(schema, channel, message, decoded or None) chunk by chunk in file order, every chunk's CRC checked.

    A damaged chunk is skipped, logged as one line naming its time range, and appended to ``damage``;
    the rest of the file is read. A file without a summary (a killed writer) is a one-line RigError
    pointing at ``rig recover``.
    """
    path = Path(path)
    with _open(path) as stream:
        summary = read_summary(path, stream)
        channels = {cid: ch for cid, ch in summary.channels.items() if wanted is None or ch.topic in wanted}
        factories = decoders() if decode else []
        cache: dict[int, Any] = {}

        def decoder(channel: Any) -> Any:
            if channel.id not in cache:
                schema = summary.schemas.get(channel.schema_id)
                cache[channel.id] = next((d for f in factories
                                          if (d := f.decoder_for(channel.message_encoding, schema)) is not None), None)
            return cache[channel.id]

        for index in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
            if not set(index.message_index_offsets) & set(channels):
                continue
            try:
                stream.seek(index.chunk_start_offset + 1 + 8)
                records = breakup_chunk(Chunk.read(ReadDataStream(stream)), validate_crc=True)
            except (CRCValidationError, *READ_ERRORS) as exc:
                hurt = Damage(path, index.message_start_time, index.message_end_time, index.chunk_start_offset,
                              f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}".rstrip(": "))
                log.warning("%s", hurt.line())
                if damage is not None:
                    damage.append(hurt)
                continue
            for record in records:
                if isinstance(record, McapMessage) and record.channel_id in channels:
                    channel = channels[record.channel_id]
                    fn = decoder(channel) if decode else None
                    yield summary.schemas.get(channel.schema_id), channel, record, (fn(record.data) if fn else None)


def read_info(path: str | Path) -> RecordingInfo:
    """Topics, message counts and metadata, from the summary (fast)."""
    path = Path(path)
    with _open(path) as stream:
        try:
            reader = make_reader(stream)
            summary = reader.get_summary()
            info = RecordingInfo(path=path)
            for m in reader.iter_metadata():
                info.metadata[m.name] = _parse_metadata(m.metadata)
        except READ_ERRORS as exc:
            raise RigError(f"{path}: corrupt MCAP ({type(exc).__name__}: {exc}); try `rig recover`") from None
        if summary is None:
            raise RigError(f"{path}: MCAP has no summary (killed writer?); run `rig recover {path}`")
        counts = summary.statistics.channel_message_counts if summary.statistics else {}
        for cid, ch in summary.channels.items():
            info.topics[ch.topic] = counts.get(cid, 0)
            if ch.topic == topics.DEPTH and META_DEPTH_UNIT in ch.metadata:
                info.depth_unit_m = float(ch.metadata[META_DEPTH_UNIT])
        return info


class JsonDecoderFactory(McapDecoderFactory):
    """Decodes the rig's JSON channels (truth, pipeline outputs) to dicts."""

    def decoder_for(self, message_encoding: str, schema: Any) -> Any:
        return (lambda data: json.loads(data)) if message_encoding == "json" else None


def decoders() -> list[McapDecoderFactory]:
    """Fresh decoder factories for one reader: mcap_protobuf caches classes by schema id, which is per file."""
    return [DecoderFactory(), JsonDecoderFactory()]


def _decode_depth(msg: RawImage, unit: float, where: str) -> np.ndarray:
    if msg.encoding != "16UC1":
        raise RigError(f"{where}: depth encoding {msg.encoding!r}, expected '16UC1'")
    if len(msg.data) < msg.step * msg.height or msg.step < 2 * msg.width:
        raise RigError(f"{where}: depth image data is {len(msg.data)} bytes, expected {msg.step * msg.height}")
    raw = np.frombuffer(msg.data, dtype="<u2", count=msg.step * msg.height // 2).reshape(msg.height, msg.step // 2)
    return raw[:, : msg.width].astype(np.float32) * np.float32(unit)


def iter_depth_frames(path: str | Path, with_truth: bool = True,
                      damage: list[Damage] | None = None) -> Iterator[DepthFrame]:
    """Depth frames in capture order, each with the latest intrinsics, pose and truth.

    A file without depth or without calibration raises a one-line RigError; a damaged chunk is
    skipped and named (:func:`iter_checked_messages`, appended to ``damage``).
    """
    path = Path(path)
    info = read_info(path)
    if not info.topics.get(topics.DEPTH):
        raise RigError(f"{path}: no depth frames (topic {topics.DEPTH} missing or empty)")
    unit = info.depth_unit_m or 0.001
    wanted = [topics.DEPTH, topics.CALIBRATION, topics.TF] + ([topics.TRUTH, topics.INSTANCES] if with_truth else [])
    intrinsics: np.ndarray | None = None
    pose: np.ndarray | None = None
    pending: dict[int, dict[str, Any]] = {}
    index = 0
    try:
        # File order: the writer puts each frame's calibration, pose and truth before its depth.
        for _schema, channel, message, decoded in iter_checked_messages(path, wanted, decode=True, damage=damage):
            topic = channel.topic
            if topic == topics.CALIBRATION:
                intrinsics = np.asarray(decoded.K, float).reshape(3, 3)
            elif topic == topics.TF:
                pose = np.eye(4)
                r = decoded.rotation
                try:
                    pose[:3, :3] = _matrix_from_quaternion(r.x, r.y, r.z, r.w)
                except ValueError as exc:
                    raise RigError(f"{path}: {topic} before depth frame {index}: {exc}") from exc
                pose[:3, 3] = [decoded.translation.x, decoded.translation.y, decoded.translation.z]
            elif topic == topics.TRUTH:
                pending.setdefault(message.log_time, {})["truth"] = decoded
            elif topic == topics.INSTANCES:
                pending.setdefault(message.log_time, {})["instances"] = np.frombuffer(
                    decoded.data, np.uint8).reshape(decoded.height, decoded.width)
            elif topic == topics.DEPTH:
                where = f"{path}: depth frame {index}"
                if intrinsics is None:
                    raise RigError(f"{where}: no camera calibration before it (topic {topics.CALIBRATION})")
                extra = pending.pop(message.log_time, {})
                yield DepthFrame(
                    index=index, stamp_ns=message.log_time, depth_m=_decode_depth(decoded, unit, where),
                    intrinsics=intrinsics, world_from_device=pose, truth=(extra.get("truth") or {}).get("people"),
                    instances=extra.get("instances"),
                )
                index += 1
    except READ_ERRORS as exc:
        raise RigError(f"{path}: corrupt MCAP after depth frame {index} ({type(exc).__name__}: {exc})") from None
