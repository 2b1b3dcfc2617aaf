"""The rig profile: one lab's rig described in one TOML file.

A profile names the devices (the L515 by serial number, the X4M05 board by port
or USB id and serial, the robot base by BLE name or address), the base's safety
limits, the geometry (where the radar stands relative to the LiDAR), the limits of
the data-quality gates (``[quality]``, :mod:`rig.quality`) and the archive root. It is read with the standard library's :mod:`tomllib`; every key
is checked at load and a bad one is a one-line :class:`RigError` naming the
file, the key and the allowed range. Unknown keys are errors, so a typo never
silently falls back to a default.

The safety limits have hard bounds here (:data:`SAFETY`) that no profile can
exceed, and protocol parameters (``--set``) may only tighten the profile's
limits, never loosen them (:mod:`protocols.api`).

Where it is found (:func:`find_profile`): ``--rig FILE``, else ``$RIG_PROFILE``,
else ``./rig.toml``, else ``<user config folder>/lidar-rig/rig.toml``. The
simulated rig is the built-in profile ``sim`` (``rig/profiles/sim.toml``),
read by the same loader.
"""

from __future__ import annotations

import dataclasses
import math
import os
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rig.errors import RigError

ENV_PROFILE = "RIG_PROFILE"
PROFILE_NAME = "rig.toml"
BUILTIN_DIR = Path(__file__).with_name("profiles")


@dataclass(frozen=True)
class Bound:
    """What a key may hold: a numeric range with its unit, or a set of choices."""

    lo: float | None = None
    hi: float | None = None
    unit: str = ""
    choices: tuple[str, ...] = ()

    def describe(self) -> str:
        if self.choices:
            return "one of " + ", ".join(self.choices)
        unit = f" {self.unit}" if self.unit else ""
        return f"{self.lo:g}–{self.hi:g}{unit}"


def key(default: Any, doc: str, bound: Bound | None = None) -> Any:
    """A profile key: its default, one line of documentation and its bound (kept in field metadata)."""
    if isinstance(default, (list, dict, set)):
        raise TypeError("profile defaults must be immutable")
    return field(default=default, metadata={"doc": doc, "bound": bound})


# The limits no profile can exceed. The base moves people's equipment: these are floors and ceilings
# of the *profile's* limits, which protocols can only tighten further.
SAFETY = {
    "max_speed_m_s": 0.30,  # the robot driver's ceiling (the firmware's own is 0.5 m/s)
    "max_accel_m_s2": 1.0,
    "firmware_travel_m": 1.0,  # |travel| the base firmware allows from power-on (PROTOCOL.md)
    "min_clearance_m": 0.5,  # no profile may let the base come closer than this to a seated person's back
}


@dataclass(frozen=True)
class LidarProfile:
    serial: str | None = key(None, "L515 serial number (rs.camera_info.serial_number); unset: the one L515 attached")
    width: int = key(320, "depth width, px (320×240, 640×480 or 1024×768)", Bound(320, 1024, "px"))
    height: int = key(240, "depth height, px", Bound(240, 768, "px"))
    fps: int = key(30, "depth frame rate, Hz (the L515 streams depth at 30 Hz)", Bound(30, 30, "Hz"))
    visual_preset: str | None = key(None, "L500 visual preset; unset: the camera's own",
                                    Bound(choices=("default", "no_ambient_light", "low_ambient_light", "max_range",
                                                   "short_range")))
    laser_power: float | None = key(None, "laser power (device units, checked against the camera's range)",
                                    Bound(0, 100, ""))
    receiver_gain: float | None = key(None, "receiver gain (device units, checked against the camera's range)",
                                      Bound(0, 100, ""))
    arrival_latency_s: float = key(0.0, "smallest delay from a frame's readout stamp to the driver receiving it, s: "
                                   "removed from the clock fit, which one-way stamps cannot tell from an offset "
                                   "(calibrate per laptop; 0: depth log_time late by that much)", Bound(0.0, 0.1, "s"))


@dataclass(frozen=True)
class RadarProfile:
    port: str | None = key(None, "serial device path (e.g. /dev/serial/by-id/…); unset: found by usb_id and usb_serial")
    usb_id: str = key("303A:1001", "USB VID:PID of the ESP32-S3's native USB (hex)")
    usb_serial: str | None = key(None, "the board's USB serial number, to tell several boards apart")
    frame_rate_hz: int = key(17, "requested baseband frame rate, Hz (the firmware acknowledges the actual one)",
                             Bound(1, 50, "Hz"))
    frame_area_m: tuple[float, float] = key((0.4, 5.0), "range window [start, end], m", Bound(0.0, 9.9, "m"))


@dataclass(frozen=True)
class RobotBaseProfile:
    name: str | None = key("lidar-rig-base", "advertised BLE local name")
    address: str | None = key(None, "BLE address; overrides name when set")
    max_speed_m_s: float = key(0.30, "speed limit, m/s", Bound(0.01, SAFETY["max_speed_m_s"], "m/s"))
    max_accel_m_s2: float = key(0.5, "acceleration limit, m/s²", Bound(0.05, SAFETY["max_accel_m_s2"], "m/s²"))
    stop_decel_m_s2: float = key(1.0, "deceleration the firmware uses for STOP, m/s² (measured by rig check base)",
                                 Bound(0.2, 5.0, "m/s²"))
    travel_limits_m: tuple[float, float] = key((-0.8, 0.5), "travel from the start position [back (−), forward (+)], m",
                                               Bound(-SAFETY["firmware_travel_m"], SAFETY["firmware_travel_m"], "m"))
    min_clearance_m: float = key(0.8, "closest the base may come to a seated person's back, m",
                                 Bound(SAFETY["min_clearance_m"], 3.0, "m"))
    pairing_key: str | None = key(None, "this rig's 32-byte pairing key, 64 hex digits (drivers/robot_base/PROTOCOL.md)")


@dataclass(frozen=True)
class GeometryProfile:
    radar_position_m: tuple[float, float, float] = key(
        (-0.8, 0.0, 1.0), "radar position relative to the LiDAR at the base's start pose, m, in the LiDAR's frame "
                          "(x right, y down, z along the optical axis)", Bound(-10.0, 10.0, "m"))
    radar_yaw_deg: float = key(0.0, "radar boresight about the vertical axis, degrees (0: along the LiDAR's axis)",
                               Bound(-180.0, 180.0, "°"))
    lidar_height_m: float = key(0.85, "LiDAR optical centre above the floor, m", Bound(0.1, 2.5, "m"))


@dataclass(frozen=True)
class QualityProfile:
    """Limits of the data-quality gates (:mod:`rig.quality`): a trial outside any of them is catalogued
    ``degraded`` with the reason, and left out of pooled statistics unless asked for."""

    min_delivered_share: float = key(0.90, "frames delivered per stream, share of its nominal rate (depth: the "
                                     "[lidar] fps, UWB: the radar's acknowledged rate, base telemetry: 20 Hz)",
                                     Bound(0.0, 1.0, "share"))
    max_drop_share: float = key(0.05, "frames dropped per stream (device, driver queue and recorder together), "
                                "share of the frames the stream should have delivered", Bound(0.0, 1.0, "share"))
    max_gap_s: float = key(1.0, "longest interval without a message on a stream (to the trial's end included), s",
                           Bound(0.05, 60.0, "s"))
    max_clock_scale_ms: float = key(5.0, "clock-fit residual scale per device clock, ms", Bound(0.01, 1000.0, "ms"))
    max_clock_rejected_share: float = key(0.20, "clock samples rejected as implausible, share of those offered",
                                          Bound(0.0, 1.0, "share"))
    max_clock_resets: int = key(0, "clock resets (fit segments after the first) per device clock", Bound(0, 1000, ""))
    min_tracking_share: float = key(0.90, "frames in which each scored person was registered without a re-seed, "
                                    "share of the trial's depth frames", Bound(0.0, 1.0, "share"))
    min_roi_points: int = key(100, "chest/abdomen RoI of each scored person, points", Bound(1, 1_000_000, "points"))


@dataclass(frozen=True)
class LiveProfile:
    """The live view (:mod:`rig.live.server`, a Foxglove WebSocket serving every recorded stream) and the live
    analysis (:mod:`rig.live`: when the console warns)."""

    host: str = key("127.0.0.1", "address the Foxglove WebSocket listens on (127.0.0.1: this laptop only)")
    port: int = key(8765, "its TCP port (8765: Foxglove's default; 0: any free port, printed at start)",
                    Bound(0, 65535, ""))
    rate_margin_bpm: float = key(3.0, "warn when a person's live LiDAR and UWB rates differ by more than this, bpm",
                                 Bound(0.1, 30.0, "bpm"))
    lost_after_s: float = key(2.0, "warn that a person is lost after this long without a registered LiDAR frame, s",
                              Bound(0.2, 60.0, "s"))


@dataclass(frozen=True)
class ArchiveProfile:
    root: str | None = key(None, "archive root (relative to this file's folder); unset: $RIG_RECORDINGS or ./recordings")


@dataclass(frozen=True)
class DaskProfile:
    """Where ``rig reanalyze`` runs its tasks (docs/reanalysis.md): the lab's Dask scheduler, else a local cluster."""

    scheduler: str | None = key(None, "address of a running Dask scheduler, tcp://HOST:PORT (e.g. one on the lab's "
                                "SLURM cluster); unset: a local cluster on this machine")
    workers: int | None = key(None, "local worker processes (one thread each); unset: one per core",
                              Bound(1, 1024, "processes"))
    worker_memory: str | None = key(None, "memory limit of each local worker, a size such as \"4GiB\"; unset: 90 % "
                                    "of the machine's memory shared among them")


SECTIONS: dict[str, type] = {"lidar": LidarProfile, "radar": RadarProfile, "robot_base": RobotBaseProfile,
                             "geometry": GeometryProfile, "quality": QualityProfile, "live": LiveProfile,
                             "archive": ArchiveProfile, "dask": DaskProfile}


@dataclass(frozen=True)
class RigProfile:
    """One rig: its devices, limits, geometry and archive (see the module docstring)."""

    name: str = "lab"
    source: str = "defaults"
    """The file it was read from, ``builtin:<name>``, or ``defaults``."""
    lidar: LidarProfile = field(default_factory=LidarProfile)
    radar: RadarProfile = field(default_factory=RadarProfile)
    robot_base: RobotBaseProfile = field(default_factory=RobotBaseProfile)
    geometry: GeometryProfile = field(default_factory=GeometryProfile)
    quality: QualityProfile = field(default_factory=QualityProfile)
    live: LiveProfile = field(default_factory=LiveProfile)
    archive: ArchiveProfile = field(default_factory=ArchiveProfile)
    dask: DaskProfile = field(default_factory=DaskProfile)

    @property
    def radar_usb_id(self) -> tuple[int, int]:
        vid, pid = self.radar.usb_id.split(":")
        return int(vid, 16), int(pid, 16)

    @property
    def pairing_key_bytes(self) -> bytes | None:
        key_hex = self.robot_base.pairing_key
        return bytes.fromhex(key_hex) if key_hex else None

    def archive_root(self) -> Path | None:
        """The profile's archive root, resolved against the profile's folder; None when unset."""
        root = self.archive.root
        if root is None:
            return None
        path = Path(root).expanduser()
        if not path.is_absolute() and not self.source.startswith(("builtin:", "defaults")):
            path = Path(self.source).parent / path
        return path

    def public_json(self) -> dict[str, Any]:
        """The profile as recorded in every trial's metadata: everything but the pairing key."""
        out: dict[str, Any] = {"name": self.name, "source": self.source}
        for section in SECTIONS:
            values = dataclasses.asdict(getattr(self, section))
            if section == "robot_base":
                values["pairing_key"] = "set" if values["pairing_key"] else None
            out[section] = {k: list(v) if isinstance(v, tuple) else v for k, v in values.items()}
        return out


# -- loading -----------------------------------------------------------------------------------
def _check_value(where: str, name: str, value: Any, kind: Any, bound: Bound | None) -> Any:
    """``value`` as the key's type, inside its bound; RigError naming file, key and range otherwise."""
    args = typing.get_args(kind)
    optional = type(None) in args
    if optional:
        kind = next(a for a in args if a is not type(None))
    label = f"{where} {name}"
    if typing.get_origin(kind) is tuple:
        items = typing.get_args(kind)
        if not isinstance(value, list) or len(value) != len(items):
            raise RigError(f"{label} = {value!r}: expected a list of {len(items)} numbers")
        return tuple(_check_value(where, f"{name}[{i}]", v, t, bound) for i, (v, t) in enumerate(zip(value, items)))
    if kind is str:
        if not isinstance(value, str) or not value.strip():
            raise RigError(f"{label} = {value!r}: expected a non-empty string")
        if bound is not None and bound.choices and value not in bound.choices:
            raise RigError(f"{label} = {value!r}: expected {bound.describe()}")
        return value
    if kind in (int, float):
        ok_type = isinstance(value, int) if kind is int else isinstance(value, (int, float))
        if isinstance(value, bool) or not ok_type:
            raise RigError(f"{label} = {value!r}: expected {'an integer' if kind is int else 'a number'}")
        if not math.isfinite(value):
            raise RigError(f"{label} = {value!r}: not finite")
        if bound is not None and bound.lo is not None and not bound.lo <= value <= bound.hi:
            raise RigError(f"{label} = {value!r}: outside {bound.describe()}")
        return kind(value)
    raise TypeError(f"unsupported profile key type {kind!r}")


def _section(where: str, section: str, table: Any) -> Any:
    cls = SECTIONS[section]
    if not isinstance(table, dict):
        raise RigError(f"{where} [{section}]: expected a table")
    hints = typing.get_type_hints(cls)
    known = {f.name: f for f in dataclasses.fields(cls)}
    values: dict[str, Any] = {}
    for name, value in table.items():
        if name not in known:
            raise RigError(f"{where} [{section}] {name}: unknown key (known: {', '.join(known)})")
        values[name] = _check_value(f"{where} [{section}]", name, value, hints[name], known[name].metadata["bound"])
    made = cls(**values)
    _check_section(f"{where} [{section}]", made)
    return made


def _check_section(where: str, made: Any) -> None:
    """Rules that relate two keys of a section."""
    if isinstance(made, RadarProfile):
        start, end = made.frame_area_m
        if not start < end:
            raise RigError(f"{where} frame_area_m = {list(made.frame_area_m)}: start must be below end")
        parts = made.usb_id.split(":")
        if len(parts) != 2 or not all(len(p) == 4 and all(c in "0123456789abcdefABCDEF" for c in p) for p in parts):
            raise RigError(f"{where} usb_id = {made.usb_id!r}: expected VID:PID as 4 hex digits each, e.g. 303A:1001")
    if isinstance(made, RobotBaseProfile):
        back, forward = made.travel_limits_m
        if not back <= 0.0 <= forward:
            raise RigError(f"{where} travel_limits_m = {list(made.travel_limits_m)}: must contain 0 (the start position)")
        if made.pairing_key is not None:
            try:
                raw = bytes.fromhex(made.pairing_key)
            except ValueError:
                raw = b""
            if len(raw) != 32:
                raise RigError(f"{where} pairing_key: expected 64 hex digits (32 bytes)")
    if isinstance(made, LiveProfile) and (made.host != made.host.strip() or any(c.isspace() for c in made.host)):
        raise RigError(f"{where} host = {made.host!r}: expected an address or host name without spaces")
    if isinstance(made, DaskProfile) and made.scheduler is not None:
        scheme, sep, rest = made.scheduler.partition("://")
        if not sep or scheme not in ("tcp", "tls", "ucx", "inproc", "ws", "wss") or not rest or " " in rest:
            raise RigError(f"{where} scheduler = {made.scheduler!r}: expected a Dask scheduler address such as "
                           "tcp://HOST:8786")
    if isinstance(made, DaskProfile) and made.worker_memory is not None:
        from rig.reanalyze.cli import memory_bytes

        memory_bytes(made.worker_memory, f"{where} worker_memory =")
    if isinstance(made, LidarProfile):
        if (made.width, made.height) not in ((320, 240), (640, 480), (1024, 768)):
            raise RigError(f"{where} width × height = {made.width}×{made.height}: expected 320×240, 640×480 or 1024×768")


def parse_profile(text: str, source: str, name: str | None = None) -> RigProfile:
    """A profile from TOML text; ``source`` names it in every error."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise RigError(f"{source}: not valid TOML ({exc})") from None
    top_keys = {"name"}
    sections: dict[str, Any] = {}
    for top, value in data.items():
        if top in SECTIONS:
            sections[top] = _section(source, top, value)
        elif top not in top_keys:
            raise RigError(f"{source} [{top}]: unknown section (known: {', '.join(SECTIONS)}, and the key name)")
    profile_name = data.get("name", name or Path(source).stem)
    if not isinstance(profile_name, str) or not profile_name:
        raise RigError(f"{source} name = {profile_name!r}: expected a non-empty string")
    return RigProfile(name=profile_name, source=source, **sections)


def load_profile(path: str | Path) -> RigProfile:
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise RigError(f"{path}: no such rig profile") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise RigError(f"{path}: cannot read the rig profile ({getattr(exc, 'strerror', None) or exc})") from None
    return parse_profile(text, str(path))


def builtin_profile(name: str) -> RigProfile:
    """A profile shipped with the rig (``sim``: the simulated rig)."""
    path = BUILTIN_DIR / f"{name}.toml"
    if not path.is_file():
        known = ", ".join(sorted(p.stem for p in BUILTIN_DIR.glob("*.toml")))
        raise RigError(f"no built-in rig profile {name!r} (built in: {known})")
    return parse_profile(path.read_text(encoding="utf-8"), f"builtin:{name}", name)


def user_config_dir() -> Path:
    base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(base) / "lidar-rig"


def profile_search_path() -> list[tuple[str, Path]]:
    """Where a profile is looked for when ``--rig`` is not given, in order."""
    out = []
    env = os.environ.get(ENV_PROFILE)
    if env:
        out.append((f"${ENV_PROFILE}", Path(env)))
    out.append(("working folder", Path.cwd() / PROFILE_NAME))
    out.append(("user config", user_config_dir() / PROFILE_NAME))
    return out


def find_profile(explicit: str | Path | None) -> RigProfile:
    """The lab's profile: ``--rig``, ``$RIG_PROFILE``, ``./rig.toml``, the user config; else the defaults.

    ``$RIG_PROFILE`` naming a missing file is an error (it was asked for); the defaults
    are a profile with every key at its default (any one L515, the radar by USB id,
    the base by name, no pairing key).
    """
    if explicit is not None:
        text = str(explicit)
        if text.startswith("builtin:"):
            return builtin_profile(text.removeprefix("builtin:"))
        return load_profile(explicit)
    for label, path in profile_search_path():
        if label.startswith("$") or path.is_file():
            return load_profile(path)
    return RigProfile()


def describe_search() -> str:
    return ", ".join(f"{p} ({label})" for label, p in profile_search_path())


# -- writing -----------------------------------------------------------------------------------
def _toml_value(value: Any) -> str:
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (tuple, list)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, float):
        return repr(value)
    return str(value)


def render_profile(profile: RigProfile, header: str = "") -> str:
    """The profile as commented TOML: every key with its documentation and allowed range.

    Keys that are unset are written commented out, so the file lists everything that can be set.
    """
    lines = [f"# {line}" if line else "#" for line in header.splitlines()]
    lines.append(f'name = {_toml_value(profile.name)}')
    for section, cls in SECTIONS.items():
        lines.append("")
        lines.append(f"[{section}]")
        values = getattr(profile, section)
        for f in dataclasses.fields(cls):
            bound: Bound | None = f.metadata["bound"]
            doc = f.metadata["doc"] + (f" ({bound.describe()})" if bound is not None else "")
            lines.append(f"# {doc}")
            value = getattr(values, f.name)
            if value is None:
                lines.append(f"# {f.name} = ")
            else:
                lines.append(f"{f.name} = {_toml_value(value)}")
    return "\n".join(lines) + "\n"


def with_found(profile: RigProfile, *, lidar_serial: str | None = None, radar_port: str | None = None,
               radar_usb_serial: str | None = None, base_address: str | None = None,
               base_name: str | None = None) -> RigProfile:
    """``profile`` with the devices that ``rig devices`` found filled in (what it did not find stays)."""
    lidar = dataclasses.replace(profile.lidar, serial=lidar_serial or profile.lidar.serial)
    radar = dataclasses.replace(profile.radar, usb_serial=radar_usb_serial or profile.radar.usb_serial,
                                port=profile.radar.port if radar_usb_serial else (radar_port or profile.radar.port))
    base = dataclasses.replace(profile.robot_base, address=base_address or profile.robot_base.address,
                               name=base_name or profile.robot_base.name)
    return dataclasses.replace(profile, lidar=lidar, radar=radar, robot_base=base)


__all__ = ["RigProfile", "LidarProfile", "RadarProfile", "RobotBaseProfile", "GeometryProfile", "QualityProfile",
           "LiveProfile", "ArchiveProfile", "DaskProfile",
           "SAFETY", "find_profile", "load_profile", "parse_profile", "builtin_profile", "render_profile",
           "with_found", "profile_search_path", "describe_search", "ENV_PROFILE"]
