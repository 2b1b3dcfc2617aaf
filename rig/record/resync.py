"""`rig resync FILE`: re-map every device timestamp of a recording with clocks refitted afterwards.

The recorder maps device times onto the host timeline online, from the
samples seen so far. It also records every raw clock sample on
``/clock/<device>`` and each message's own device time as its
``publish_time``, so the whole file can be re-mapped later with a fit that
sees the entire trial (both sides of every sample): this module does that and
writes a new file in which only ``log_time`` changes.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from rig.clock import resync
from rig.errors import RigError
from rig.format import PROFILE, topics
from rig.format.topics import DEVICE_STAMPED, FOLLOWERS
from rig.outputs import atomic_output, check_output
from rig.record.recover import read_sync_records
from rig.recording import Damage, iter_checked_messages


@dataclass
class ResyncResult:
    output: Path
    moved: dict[str, int] = field(default_factory=dict)
    """Messages per topic whose log_time was re-mapped."""
    unmapped: dict[str, int] = field(default_factory=dict)
    """Messages the refitted clocks could not place (kept at their recorded time)."""
    shift_ms: dict[str, dict[str, float]] = field(default_factory=dict)
    """Per device: median and largest |new − old| log_time, ms."""


def _epoch_offsets(path: Path) -> dict[str, int]:
    """Per device, the recording's host-timeline offset: a clock sample's log_time minus its host time."""
    offsets: dict[str, int] = {}
    with open(path, "rb") as stream:
        for _s, channel, message in make_reader(stream).iter_messages(log_time_order=False):
            device = topics.clock_device(channel.topic)
            if device and device not in offsets:
                sample = json.loads(message.data)
                host_s = sample.get("host_receive_s")
                if host_s is not None:
                    offsets[device] = message.log_time - int(round(host_s * 1e9))
    return offsets


def resync_file(path: str | Path, output: str | Path | None = None, force: bool = False) -> ResyncResult:
    """Write ``output`` (default ``FILE.resynced.mcap``): ``path`` with device messages re-timed.

    Written under a temporary name and renamed when complete; an existing output is kept unless ``force``.
    """
    path = Path(path)
    out = Path(output) if output else path.with_name(path.stem + ".resynced.mcap")
    check_output(out, [path], force)
    try:
        records = read_sync_records(path)
        offsets = _epoch_offsets(path)
    except McapError as exc:
        raise RigError(f"{path}: corrupt MCAP ({exc}); run `rig recover` first") from None
    if not records:
        raise RigError(f"{path}: no clock-sync samples (/clock/<device> topics); nothing to resync from")
    models = {device: resync(record) for device, record in records.items()}
    result = ResyncResult(output=out)
    remapped: dict[str, dict[int, int]] = {d: {} for d in models}
    shifts: dict[str, list[float]] = {d: [] for d in models}
    with open(path, "rb") as src, atomic_output(out, [path], force) as partial, open(partial, "wb") as dst:
        reader = make_reader(src)
        summary = reader.get_summary()
        if summary is None:
            raise RigError(f"{path}: MCAP has no summary (killed writer?); run `rig recover {path}` first")
        writer = Writer(dst, chunk_size=1 << 20, compression=CompressionType.ZSTD)
        writer.start(profile=PROFILE, library="lidar-rig resync")
        schema_ids = {sid: writer.register_schema(s.name, s.encoding, s.data) for sid, s in summary.schemas.items()}
        channel_ids = {cid: writer.register_channel(c.topic, c.message_encoding, schema_ids.get(c.schema_id, 0),
                                                    c.metadata) for cid, c in summary.channels.items()}
        damage: list[Damage] = []
        for _schema, channel, message, _ in iter_checked_messages(path, damage=damage):
            topic, log_time = channel.topic, message.log_time
            device = DEVICE_STAMPED.get(topic)
            if device in models and device in offsets:
                near = (log_time - offsets[device]) * 1e-9
                mapped = float(models[device].to_host(message.publish_time * 1e-9, near))
                if np.isfinite(mapped):
                    new = int(round(mapped * 1e9)) + offsets[device]
                    remapped[device][log_time] = new
                    shifts[device].append(abs(new - log_time) * 1e-6)
                    result.moved[topic] = result.moved.get(topic, 0) + 1
                    log_time = new
                else:
                    result.unmapped[topic] = result.unmapped.get(topic, 0) + 1
            elif topic in FOLLOWERS and log_time in remapped.get(FOLLOWERS[topic], {}):
                log_time = remapped[FOLLOWERS[topic]][log_time]
                result.moved[topic] = result.moved.get(topic, 0) + 1
            writer.add_message(channel_ids[message.channel_id], log_time, message.data, message.publish_time,
                               message.sequence)
        if damage:  # never a re-timed copy that silently lacks data: nothing is written
            raise RigError(f"{damage[0].line()}" + (f" (and {len(damage) - 1} more chunk(s))" if len(damage) > 1 else "")
                           + f"; `rig recover {path}` makes a copy without them to resync")
        for meta in reader.iter_metadata():
            writer.add_metadata(meta.name, meta.metadata)
        for att in reader.iter_attachments():
            writer.add_attachment(att.create_time, att.log_time, att.name, att.media_type, att.data)
        writer.add_metadata("resync", {"source": str(path), "devices": json.dumps(sorted(models)),
                                       "moved": json.dumps(result.moved), "unmapped": json.dumps(result.unmapped)})
        writer.finish()
    result.shift_ms = {d: {"median": float(np.median(v)), "max": float(np.max(v))} for d, v in shifts.items() if v}
    return result


def cli_resync(args) -> int:
    result = resync_file(args.file, args.output, force=args.force)
    for device, s in sorted(result.shift_ms.items()):
        print(f"{device}: log_time moved by median {s['median']:.3f} ms, at most {s['max']:.3f} ms")
    if result.unmapped:
        print("kept at the recorded time (no clock segment explains them): "
              + ", ".join(f"{t} {n}" for t, n in sorted(result.unmapped.items())))
    print(f"wrote {result.output} ({sum(result.moved.values())} messages re-timed)")
    if args.json:
        from rig import strict_json

        strict_json.emit({"output": str(result.output), "moved": result.moved, "unmapped": result.unmapped,
                          "shift_ms": result.shift_ms})
    return 0
