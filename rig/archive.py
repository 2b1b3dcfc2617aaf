"""The session archive: ``<root>/<date>/<session>/<trial>.mcap`` and a SQLite catalog of them.

The catalog (``<root>/catalog.sqlite``) knows every session (participant pseudonym, protocol,
conditions, devices) and trial (file, sha256, duration, devices, completeness, quality, scores), so a
study can be queried, re-verified byte for byte, and exported without opening the recordings.
The root is ``$RIG_RECORDINGS`` or ``./recordings`` unless given.

Participants appear only by pseudonym: :func:`validate_pseudonym` rejects what looks like a name
or an e-mail address before anything is written.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as dt
import fcntl
import hashlib
import json
import logging
import os
import re
import shutil
import socket
import sqlite3
import sys
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rig import strict_json
from rig.errors import RigError
from rig.format import PIPELINE_OUTPUTS_SUFFIX

if TYPE_CHECKING:
    from rig.recording import RecordingInfo

log = logging.getLogger(__name__)

# rig.recording (mcap, protobuf, numpy) is imported where files are read, so that building
# the CLI parser (which declares `rig sessions` from here) stays fast.

SCHEMA_VERSION = 4
"""2: trials are catalogued as ``recording`` before their first byte, carry the reason a trial ended
early (``reason``) and, once recovered, the killed file they were rebuilt from (``original``).
3: a trial recorded whole but outside the rig profile's quality limits is ``degraded``; every trial
carries its measured quality numbers, verdict and reasons (``quality``, JSON, :mod:`rig.quality`).
4: ``analyses``: every re-analysis result (``rig reanalyze``) under the hash of the full settings that
produced it, with the pipeline version; a trial's own ``scores`` (from ``rig run`` / ``rig score``) stay."""
CATALOG_NAME = "catalog.sqlite"
MANIFEST_NAME = "manifest.json"
LOCK_NAME = ".rig-session.lock"
STATUSES = ("recording", "complete", "degraded", "aborted", "interrupted", "recovered")
"""``recording``: a writer is (or was, if it was killed) recording it; ``degraded``: recorded whole, but
outside the quality limits (the reasons are in its ``quality``); ``interrupted``: its writer died or its
file could not be closed; ``recovered``: rebuilt from an interrupted file by ``rig recover``."""
FINISHED = ("complete", "degraded")
"""Recorded as planned, to the end: a resumed session does not record these again."""
ENV_ROOT = "RIG_RECORDINGS"

_SCHEMA = """
CREATE TABLE IF NOT EXISTS schema_version (version INTEGER NOT NULL);
CREATE TABLE IF NOT EXISTS sessions (
    id TEXT PRIMARY KEY,
    date TEXT NOT NULL,
    participant TEXT NOT NULL,
    protocol TEXT NOT NULL,
    conditions TEXT NOT NULL DEFAULT '{}',
    devices TEXT NOT NULL DEFAULT '[]',
    notes TEXT NOT NULL DEFAULT '',
    created_at TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS trials (
    id TEXT PRIMARY KEY,
    session_id TEXT NOT NULL REFERENCES sessions(id),
    name TEXT NOT NULL,
    path TEXT NOT NULL UNIQUE,
    sha256 TEXT NOT NULL,
    size_bytes INTEGER NOT NULL,
    duration_s REAL,
    devices TEXT NOT NULL DEFAULT '[]',
    conditions TEXT NOT NULL DEFAULT '{}',
    status TEXT NOT NULL CHECK (status IN ('recording', 'complete', 'degraded', 'aborted', 'interrupted', 'recovered')),
    scores TEXT,
    added_at TEXT NOT NULL,
    reason TEXT NOT NULL DEFAULT '',
    original TEXT NOT NULL DEFAULT '',
    quality TEXT
);
CREATE INDEX IF NOT EXISTS trials_by_session ON trials(session_id);
"""

_ANALYSES_SCHEMA = """
CREATE TABLE IF NOT EXISTS analyses (
    trial_id TEXT NOT NULL,
    settings_hash TEXT NOT NULL,
    pipeline_version TEXT NOT NULL,
    settings TEXT NOT NULL,
    created_at TEXT NOT NULL,
    status TEXT NOT NULL CHECK (status IN ('ok', 'failed')),
    scores TEXT,
    error TEXT NOT NULL DEFAULT '',
    trial_sha256 TEXT NOT NULL DEFAULT '',
    elapsed_s REAL,
    PRIMARY KEY (trial_id, settings_hash)
);
CREATE INDEX IF NOT EXISTS analyses_by_settings ON analyses(settings_hash);
"""
"""One row per (trial, settings hash): created after the trials table and without a REFERENCES clause, so
that rebuilding ``trials`` in a migration (a rename) never rewrites this table's schema."""

_NAME_PART = r"[A-Z][a-z]+"
_LOOKS_LIKE_NAME = re.compile(rf"^{_NAME_PART}(?:[ ._-]+{_NAME_PART})+$")
_PSEUDONYM = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]{0,31}$")
_SAFE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


def natural_key(name: str) -> tuple[Any, ...]:
    """``speed_5`` before ``speed_10``: digit runs compare as numbers, the rest as case-folded text."""
    return tuple((0, int(part), "") if part.isdigit() else (1, 0, part.casefold())
                 for part in re.split(r"(\d+)", name) if part)


def validate_pseudonym(participant: str) -> str:
    """The pseudonym itself, or RigError if it could identify a person.

    A pseudonym is a code such as ``P07`` or ``S01-b``: letters, digits, ``-``, ``_``, at least one
    digit, at most 32 characters. Two capitalised words (``Jane Doe``, ``Jane_Doe``) and e-mail
    addresses get their own messages, since they are the usual slips.
    """
    if "@" in participant:
        raise RigError(f"participant {participant!r} looks like an e-mail address; use a pseudonym such as P07")
    if _LOOKS_LIKE_NAME.match(participant.strip()):
        raise RigError(f"participant {participant!r} looks like a person's name; use a pseudonym such as P07")
    if not _PSEUDONYM.match(participant) or not any(c.isdigit() for c in participant):
        raise RigError(f"participant {participant!r} is not a pseudonym: use letters, digits, '-' or '_' "
                       "with at least one digit (e.g. P07)")
    return participant


def _safe_name(value: str, what: str) -> str:
    """A path component: no separators, no leading dot (it becomes a folder or file name)."""
    if not _SAFE_NAME.match(value):
        raise RigError(f"{what} {value!r}: use letters, digits, '.', '-' or '_' (it becomes a file name)")
    return value


def _describe_holder(text: str) -> str:
    try:
        holder = json.loads(text)
        return f"pid {holder['pid']} on {holder['host']} since {holder['since']} (rig {holder['command']})"
    except (ValueError, KeyError, TypeError):
        return "another process"


def default_root(profile_root: Path | None = None) -> Path:
    """Where the archive is when no ``--root`` is given: $RIG_RECORDINGS, else the rig profile's
    ``[archive] root``, else ./recordings."""
    if os.environ.get(ENV_ROOT):
        return Path(os.environ[ENV_ROOT])
    return profile_root if profile_root is not None else Path("recordings")


def archive_root(root: str | Path | None, rig: str | Path | None = None) -> Path:
    """The archive a command works on: ``--root``, else :func:`default_root` with the profile that
    ``--rig`` (or the usual places, :func:`rig.profile.find_profile`) names. Every command resolves it so."""
    if root is not None:
        return Path(root)
    if os.environ.get(ENV_ROOT):
        return Path(os.environ[ENV_ROOT])
    from rig.profile import find_profile

    return default_root(find_profile(rig).archive_root())


def sha256_of(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as stream:
        for block in iter(lambda: stream.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def recording_duration_s(path: Path) -> float | None:
    """First to last message time from the MCAP summary statistics (None if it has none)."""
    from mcap.reader import make_reader

    from rig.recording import READ_ERRORS

    with open(path, "rb") as stream:
        try:
            summary = make_reader(stream).get_summary()
        except READ_ERRORS as exc:
            raise RigError(f"{path}: corrupt MCAP ({type(exc).__name__}: {exc})") from None
    stats = summary.statistics if summary is not None else None
    if stats is None or stats.message_count == 0:
        return None
    return (stats.message_end_time - stats.message_start_time) * 1e-9


def devices_of(info: RecordingInfo) -> list[str]:
    """Which devices a recording holds data from, by topic prefix (``/lidar/…`` → ``lidar``, sensor named)."""
    devices = set()
    sensor = info.metadata.get("trial", {}).get("sensor")
    for topic, count in info.topics.items():
        head = topic.strip("/").split("/")[0]
        if count and head not in ("tf", "sim", "pipeline", "clock", "rig", ""):
            devices.add(f"{head}:{sensor}" if head == "lidar" and sensor else head)
    return sorted(devices)


@dataclass(frozen=True)
class Session:
    id: str
    date: str
    participant: str
    protocol: str
    conditions: dict[str, Any]
    devices: list[str]
    notes: str
    created_at: str

    def to_json(self) -> dict[str, Any]:
        return dict(self.__dict__)


@dataclass(frozen=True)
class Trial:
    id: str
    session_id: str
    name: str
    path: str
    """Relative to the archive root."""
    sha256: str
    size_bytes: int
    duration_s: float | None
    devices: list[str]
    conditions: dict[str, Any]
    status: str
    scores: dict[str, Any] | None
    added_at: str
    reason: str = ""
    """Why the trial ended early (Ctrl-C, a lost device, …), or for a degraded one its quality reasons
    joined by ``; ``; empty for a complete one."""
    original: str = ""
    """For a recovered trial: the interrupted file it was rebuilt from (relative to the root)."""
    quality: dict[str, Any] | None = None
    """The quality gates' numbers, ``status`` (ok | degraded) and ``reasons`` (:mod:`rig.quality`); None if never gated."""

    @property
    def quality_reasons(self) -> list[str]:
        return list((self.quality or {}).get("reasons") or [])

    def to_json(self) -> dict[str, Any]:
        return dict(self.__dict__)


@dataclass(frozen=True)
class Analysis:
    """One re-analysis of a trial (``rig reanalyze``): the scores the settings ``settings_hash`` produced.

    Kept beside the trial's own ``scores`` (never overwritten); one row per trial and settings hash."""

    trial_id: str
    settings_hash: str
    """sha256 of the settings' canonical JSON (:func:`rig.reanalyze.settings.settings_hash`)."""
    pipeline_version: str
    settings: dict[str, Any]
    created_at: str
    status: str
    """``ok`` (scores stored) or ``failed`` (``error`` says why; a later run tries it again)."""
    scores: dict[str, Any] | None
    error: str = ""
    trial_sha256: str = ""
    """The recording's sha256 when it was analysed."""
    elapsed_s: float | None = None

    def to_json(self) -> dict[str, Any]:
        return dict(self.__dict__)


@dataclass(frozen=True)
class Problem:
    """One verification failure: the trial and what is wrong with its file."""

    trial_id: str
    path: Path
    kind: str
    """missing | modified | unreadable | interrupted | unscored | uncatalogued"""
    detail: str

    def line(self) -> str:
        return f"{self.kind}: {self.path} (trial {self.trial_id}): {self.detail}"

    def to_json(self) -> dict[str, str]:
        return {"trial": self.trial_id, "path": str(self.path), "kind": self.kind, "detail": self.detail}


def _now() -> str:
    return dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")


def _parse_condition_value(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def parse_conditions(pairs: list[str] | None) -> dict[str, Any]:
    """``["speed_m_s=0.2", "room=lab"]`` → ``{"speed_m_s": 0.2, "room": "lab"}`` (values JSON if they parse)."""
    out: dict[str, Any] = {}
    for pair in pairs or []:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise RigError(f"--condition {pair!r}: expected key=value")
        out[key] = _parse_condition_value(value)
    return out


def _matches(conditions: dict[str, Any], wanted: dict[str, Any]) -> bool:
    """Every wanted key present with an equal value (numbers compare as numbers, else as text)."""
    for key, value in wanted.items():
        if key not in conditions:
            return False
        have = conditions[key]
        if have != value and str(have) != str(value):
            return False
    return True


class Archive:
    """The catalog and the files under one root. Cheap to construct; one SQLite connection each."""

    def __init__(self, root: str | Path | None = None, create: bool = True) -> None:
        """Open the archive at ``root``; ``create=False`` (commands that only read) refuses a root without a
        catalog instead of silently making an empty archive where a typo pointed."""
        self.root = Path(root) if root is not None else default_root()
        self.catalog_path = self.root / CATALOG_NAME
        if self.root.exists() and not self.root.is_dir():
            raise RigError(f"{self.root}: is a file, not an archive folder (--root names the folder)")
        if not create and not self.catalog_path.is_file():
            nested = sorted(p.parent for p in self.root.glob(f"*/{CATALOG_NAME}")) if self.root.is_dir() else []
            hint = f"; archives inside it: {', '.join(f'--root {p}' for p in nested)}" if nested else ""
            raise RigError(f"{self.root}: no archive here (no {CATALOG_NAME}); check --root or $RIG_RECORDINGS{hint}")
        try:
            self.root.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise RigError(f"{self.root}: cannot make the archive folder ({exc.strerror or exc})") from None
        try:
            self.db = sqlite3.connect(self.catalog_path, timeout=10.0)
            self.db.row_factory = sqlite3.Row
            self._migrate()
        except sqlite3.DatabaseError as exc:
            raise RigError(f"{self.catalog_path}: not a usable catalog ({exc})") from exc

    def _migrate(self) -> None:
        with self.db:
            self.db.executescript(_SCHEMA)
            row = self.db.execute("SELECT max(version) AS v FROM schema_version").fetchone()
            if row["v"] is None:
                self.db.execute("INSERT INTO schema_version(version) VALUES (?)", (SCHEMA_VERSION,))
            elif row["v"] < 3:  # SQLite cannot alter a CHECK: rebuild the trials table, new columns too
                old = [r["name"] for r in self.db.execute("PRAGMA table_info(trials)")]
                self.db.execute("ALTER TABLE trials RENAME TO trials_old")
                self.db.execute("DROP INDEX IF EXISTS trials_by_session")
                self.db.executescript(_SCHEMA)
                new = [r["name"] for r in self.db.execute("PRAGMA table_info(trials)")]
                common = ", ".join(c for c in new if c in old)
                self.db.execute(f"INSERT INTO trials({common}) SELECT {common} FROM trials_old")
                self.db.execute("DROP TABLE trials_old")
                self.db.execute("INSERT INTO schema_version(version) VALUES (?)", (SCHEMA_VERSION,))
            elif row["v"] < SCHEMA_VERSION:  # 3 → 4: a new table only; the trials keep their rows as they are
                self.db.execute("INSERT INTO schema_version(version) VALUES (?)", (SCHEMA_VERSION,))
            elif row["v"] > SCHEMA_VERSION:
                raise RigError(f"{self.catalog_path}: catalog schema version {row['v']} is newer than this rig's "
                               f"({SCHEMA_VERSION}); update lidar-rig")
            self.db.executescript(_ANALYSES_SCHEMA)

    def close(self) -> None:
        self.db.close()

    def __enter__(self) -> "Archive":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @contextlib.contextmanager
    def _write_transaction(self) -> Iterator[None]:
        """BEGIN IMMEDIATE: take SQLite's write lock first, so reads and the write that depends on them are atomic."""
        self.db.execute("BEGIN IMMEDIATE")
        try:
            yield
        except BaseException:
            self.db.rollback()
            raise
        self.db.commit()

    @contextlib.contextmanager
    def lock_session(self, session_id: str) -> Iterator[None]:
        """One writer per session: held while a ``rig run`` records into it.

        An advisory ``flock`` on ``<session dir>/.rig-session.lock``, released by the kernel when the
        holder dies, so a stale lock of a killed process is taken over (with a warning naming it);
        a live holder is named in a one-line refusal.
        """
        folder = self.session_dir(self.session(session_id))
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / LOCK_NAME
        handle = open(path, "a+", encoding="utf-8")
        try:
            try:
                fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                handle.seek(0)
                holder = _describe_holder(handle.read())
                raise RigError(f"session {session_id} is being recorded by {holder}; one writer per session") from None
            handle.seek(0)
            previous = handle.read().strip()
            if previous:
                log.warning("session %s: taking over the lock of %s, which is no longer running", session_id,
                            _describe_holder(previous))
            handle.seek(0)
            handle.truncate()
            handle.write(json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "since": _now(),
                                     "command": " ".join(sys.argv[1:])[:300]}))
            handle.flush()
            try:
                yield
            finally:
                handle.seek(0)
                handle.truncate()
                handle.flush()
                fcntl.flock(handle, fcntl.LOCK_UN)
        finally:
            handle.close()

    def session_locked(self, session_id: str) -> bool:
        """Whether a live writer holds the session's lock (a trial catalogued ``recording`` is then really recording)."""
        path = self.session_dir(self.session(session_id)) / LOCK_NAME
        if not path.exists():
            return False
        with open(path, "a+", encoding="utf-8") as handle:
            try:
                fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                return True
            fcntl.flock(handle, fcntl.LOCK_UN)
        return False

    # -- sessions ------------------------------------------------------------------------------
    def create_session(self, participant: str, protocol: str, conditions: dict[str, Any] | None = None,
                       devices: list[str] | None = None, notes: str = "", date: str | None = None) -> Session:
        """A new session ``<date>_<participant>_<protocol>_<n>``; its folder is ``<root>/<date>/<id>/``."""
        validate_pseudonym(participant)
        _safe_name(protocol, "protocol")
        date = date or dt.date.today().isoformat()
        try:
            dt.date.fromisoformat(date)
        except ValueError as exc:
            raise RigError(f"session date {date!r}: expected YYYY-MM-DD") from exc
        prefix = f"{date}_{participant}_{protocol}_"
        with self._write_transaction():  # the number is taken and used under one write lock: no two writers collide
            taken = [r["id"] for r in self.db.execute("SELECT id FROM sessions WHERE id LIKE ?", (prefix + "%",))]
            numbers = [int(t[len(prefix):]) for t in taken if t[len(prefix):].isdigit()]
            session_id = f"{prefix}{max(numbers, default=0) + 1}"
            self.db.execute(
                "INSERT INTO sessions(id, date, participant, protocol, conditions, devices, notes, created_at) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                (session_id, date, participant, protocol, json.dumps(conditions or {}), json.dumps(devices or []),
                 notes, _now()))
        (self.root / date / session_id).mkdir(parents=True, exist_ok=True)
        return self.session(session_id)

    def session(self, session_id: str) -> Session:
        row = self.db.execute("SELECT * FROM sessions WHERE id = ?", (session_id,)).fetchone()
        if row is None:
            near = [r["id"] for r in self.db.execute("SELECT id FROM sessions ORDER BY id DESC LIMIT 3")]
            hint = (f"; the latest here: {', '.join(near)}" if near else "; this archive has no sessions") + \
                   f" (rig sessions list --root {self.root}; another archive: --root DIR)"
            raise RigError(f"session {session_id!r} is not in the catalog {self.catalog_path}{hint}")
        return Session(row["id"], row["date"], row["participant"], row["protocol"], json.loads(row["conditions"]),
                       json.loads(row["devices"]), row["notes"], row["created_at"])

    def sessions(self, participant: str | None = None, protocol: str | None = None,
                 conditions: dict[str, Any] | None = None) -> list[Session]:
        """Sessions matching every filter; a condition matches the session's or any of its trials'."""
        rows = self.db.execute(
            "SELECT id FROM sessions WHERE (? IS NULL OR participant = ?) AND (? IS NULL OR protocol = ?) ORDER BY id",
            (participant, participant, protocol, protocol)).fetchall()
        found = [self.session(r["id"]) for r in rows]
        if not conditions:
            return found
        return [s for s in found if _matches(s.conditions, conditions)
                or any(_matches({**s.conditions, **t.conditions}, conditions) for t in self.trials(s.id))]

    # -- trials --------------------------------------------------------------------------------
    def session_dir(self, session: Session) -> Path:
        return self.root / session.date / session.id

    def add_trial(self, session_id: str, path: str | Path, name: str | None = None, status: str = "complete",
                  move: bool = False, reason: str | None = None) -> Trial:
        """Register a recording under a session, copying (or moving) it to ``<session dir>/<name>.mcap``.

        Reads its metadata, devices and duration (a file that cannot be read is refused) and its sha256;
        ``reason`` (default: the file's ``outcome`` metadata) says why a trial ended early.
        """
        from rig import recording

        session = self.session(session_id)
        source = Path(path)
        if status not in STATUSES:
            raise RigError(f"trial status {status!r}: expected one of {', '.join(STATUSES)}")
        info = recording.read_info(source)
        name = _safe_name(name or source.stem, "trial name")
        target = self.session_dir(session) / f"{name}.mcap"
        if self.db.execute("SELECT 1 FROM trials WHERE id = ?", (f"{session.id}/{name}",)).fetchone():
            raise RigError(f"trial {name!r} already exists in session {session.id}")
        if source.resolve() != target.resolve():
            if target.exists():
                raise RigError(f"{target}: exists but is not in the catalog; remove it or choose another trial name")
            target.parent.mkdir(parents=True, exist_ok=True)
            (shutil.move if move else shutil.copy2)(source, target)
        trial_conditions = {k: v for k, v in info.metadata.get("trial", {}).items()
                            if k not in ("protocol", "source", "truth_mean_rate_bpm")}
        relative = target.relative_to(self.root).as_posix()
        with self.db:
            self.db.execute(
                "INSERT INTO trials(id, session_id, name, path, sha256, size_bytes, duration_s, devices, conditions, "
                "status, scores, added_at, reason) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, NULL, ?, ?)",
                (f"{session.id}/{name}", session.id, name, relative, sha256_of(target), target.stat().st_size,
                 recording_duration_s(target), json.dumps(devices_of(info)), json.dumps(trial_conditions), status,
                 _now(), reason if reason is not None else str(info.metadata.get("outcome", {}).get("reason", ""))))
        return self.trial(f"{session.id}/{name}")

    def begin_trial(self, session_id: str, name: str) -> Trial:
        """Catalogue a trial as ``recording`` before its first byte is written (``<session dir>/<name>.mcap``).

        If its writer is killed, the row stays ``recording`` with its lock gone: ``verify`` reports it
        as interrupted and ``rig run --resume`` recovers it.
        """
        session = self.session(session_id)
        name = _safe_name(name, "trial name")
        target = self.session_dir(session) / f"{name}.mcap"
        with self._write_transaction():
            if self.db.execute("SELECT 1 FROM trials WHERE id = ?", (f"{session.id}/{name}",)).fetchone():
                raise RigError(f"trial {name!r} already exists in session {session.id}")
            if target.exists():
                raise RigError(f"{target}: exists but is not in the catalog; remove it or choose another trial name")
            self.db.execute(
                "INSERT INTO trials(id, session_id, name, path, sha256, size_bytes, duration_s, devices, conditions, "
                "status, scores, added_at) VALUES (?, ?, ?, ?, '', 0, NULL, '[]', '{}', 'recording', NULL, ?)",
                (f"{session.id}/{name}", session.id, name, target.relative_to(self.root).as_posix(), _now()))
        return self.trial(f"{session.id}/{name}")

    def finish_trial(self, trial_id: str, status: str, reason: str = "") -> Trial:
        """A trial's file is closed: read its metadata, devices, duration and sha256 into its row.

        A file that cannot be read leaves the trial ``interrupted`` with the reason, and raises.
        """
        from rig import recording

        if status not in STATUSES or status == "recording":
            raise RigError(f"trial status {status!r}: expected complete, aborted, interrupted or recovered")
        trial = self.trial(trial_id)
        path = self.trial_path(trial)
        try:
            info = recording.read_info(path)
            duration = recording_duration_s(path)
        except (RigError, OSError) as exc:
            why = f"{reason + '; ' if reason else ''}file not readable: {exc}"
            self.mark_trial(trial_id, "interrupted", why)
            raise RigError(f"{trial_id}: {why}") from None
        conditions = {k: v for k, v in info.metadata.get("trial", {}).items()
                      if k not in ("protocol", "source", "truth_mean_rate_bpm")}
        with self._write_transaction():
            self.db.execute("UPDATE trials SET sha256 = ?, size_bytes = ?, duration_s = ?, devices = ?, conditions = ?, "
                            "status = ?, reason = ? WHERE id = ?",
                            (sha256_of(path), path.stat().st_size, duration, json.dumps(devices_of(info)),
                             json.dumps(conditions), status, reason, trial_id))
        return self.trial(trial_id)

    def forget_trial(self, trial_id: str) -> None:
        """Drop a trial that was catalogued ``recording`` but whose file was never created (nothing recorded)."""
        trial = self.trial(trial_id)
        if trial.status != "recording" or self.trial_path(trial).exists():
            raise RigError(f"{trial_id}: only a trial that never wrote a byte can be forgotten")
        with self._write_transaction():
            self.db.execute("DELETE FROM trials WHERE id = ?", (trial_id,))

    def mark_trial(self, trial_id: str, status: str, reason: str | None = None) -> Trial:
        """Change a trial's status (and, if given, its reason) only; its file is not read."""
        if status not in STATUSES:
            raise RigError(f"trial status {status!r}: expected one of {', '.join(STATUSES)}")
        self.trial(trial_id)
        with self._write_transaction():
            self.db.execute("UPDATE trials SET status = ?, reason = coalesce(?, reason) WHERE id = ?",
                            (status, reason, trial_id))
        return self.trial(trial_id)

    def recover_trial(self, trial_id: str) -> Trial:
        """An interrupted trial's file rebuilt by ``rig recover`` beside it; the row points at the rebuilt file
        (status ``recovered``) and keeps the interrupted one as ``original``: nothing is deleted."""
        from rig.record.recover import recover

        trial = self.trial(trial_id)
        source = self.trial_path(trial)
        if not source.is_file():
            raise RigError(f"{trial_id}: {source} is missing; nothing to recover")
        target = source.with_name(f"{source.stem}.recovered.mcap")
        result = recover(source, target)
        reason = (f"{trial.reason + '; ' if trial.reason else ''}interrupted (writer gone); "
                  f"recovered {sum(t.count for t in result.topics.values())} messages from {source.name}")
        with self._write_transaction():
            self.db.execute("UPDATE trials SET path = ?, original = ?, status = 'interrupted' WHERE id = ?",
                            (target.relative_to(self.root).as_posix(), trial.path, trial_id))
        return self.finish_trial(trial_id, "recovered", reason)

    def trial(self, trial_id: str) -> Trial:
        row = self.db.execute("SELECT * FROM trials WHERE id = ?", (trial_id,)).fetchone()
        if row is None:
            raise RigError(f"trial {trial_id!r} is not in the catalog {self.catalog_path}")
        return self._trial(row)

    @staticmethod
    def _trial(row: sqlite3.Row) -> Trial:
        return Trial(row["id"], row["session_id"], row["name"], row["path"], row["sha256"], row["size_bytes"],
                     row["duration_s"], json.loads(row["devices"]), json.loads(row["conditions"]), row["status"],
                     json.loads(row["scores"]) if row["scores"] else None, row["added_at"], row["reason"],
                     row["original"], json.loads(row["quality"]) if row["quality"] else None)

    def trials(self, session: str | None = None, status: str | None = None) -> list[Trial]:
        """Trials in natural order of their ids (``speed_5`` before ``speed_10``), as everything lists them."""
        rows = self.db.execute(
            "SELECT * FROM trials WHERE (? IS NULL OR session_id = ?) AND (? IS NULL OR status = ?)",
            (session, session, status, status)).fetchall()
        return sorted((self._trial(r) for r in rows), key=lambda t: natural_key(t.id))

    def trial_path(self, trial: Trial) -> Path:
        return self.root / trial.path

    def find_trial(self, path: str | Path) -> Trial | None:
        """The trial whose file is ``path``, if it lies in this archive."""
        try:
            relative = Path(path).resolve().relative_to(self.root.resolve()).as_posix()
        except ValueError:
            return None
        row = self.db.execute("SELECT * FROM trials WHERE path = ?", (relative,)).fetchone()
        return self._trial(row) if row else None

    def set_quality(self, trial_id: str, quality: dict[str, Any]) -> Trial:
        """Store a trial's gated quality (numbers, ``status``, ``reasons``); a trial recorded whole becomes
        ``degraded`` when the verdict is, and ``complete`` again when a later gate (a rescoring) clears it."""
        trial = self.trial(trial_id)
        status, reason = trial.status, trial.reason
        if status in FINISHED:  # a degraded trial's reason is its verdict's; a complete one has none
            degraded = quality.get("status") == "degraded"
            status, reason = ("degraded", "; ".join(quality.get("reasons") or [])) if degraded else ("complete", "")
        with self._write_transaction():
            self.db.execute("UPDATE trials SET quality = ?, status = ?, reason = ? WHERE id = ?",
                            (strict_json.dumps(quality), status, reason, trial_id))
        return self.trial(trial_id)

    def set_scores(self, trial_id: str, scores: dict[str, Any]) -> Trial:
        self.trial(trial_id)
        with self.db:
            self.db.execute("UPDATE trials SET scores = ? WHERE id = ?", (json.dumps(scores), trial_id))
        return self.trial(trial_id)

    # -- re-analyses (schema 4) ----------------------------------------------------------------
    def add_analysis(self, analysis: Analysis) -> None:
        """Store one re-analysis result, committed at once (a killed run keeps every one stored before it).
        A success replaces an earlier failure under the same settings; the trial's own scores are untouched."""
        self.trial(analysis.trial_id)
        with self._write_transaction():
            self.db.execute(
                "INSERT OR REPLACE INTO analyses(trial_id, settings_hash, pipeline_version, settings, created_at, "
                "status, scores, error, trial_sha256, elapsed_s) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (analysis.trial_id, analysis.settings_hash, analysis.pipeline_version,
                 strict_json.dumps(analysis.settings, sort_keys=True), analysis.created_at, analysis.status,
                 None if analysis.scores is None else strict_json.dumps(analysis.scores), analysis.error,
                 analysis.trial_sha256, analysis.elapsed_s))

    @staticmethod
    def _analysis(row: sqlite3.Row) -> Analysis:
        return Analysis(row["trial_id"], row["settings_hash"], row["pipeline_version"], json.loads(row["settings"]),
                        row["created_at"], row["status"], json.loads(row["scores"]) if row["scores"] else None,
                        row["error"], row["trial_sha256"], row["elapsed_s"])

    def analyses(self, trial_id: str | None = None, settings_hash: str | None = None,
                 session: str | None = None) -> list[Analysis]:
        """Stored re-analyses, filtered by trial, settings hash and session (oldest first)."""
        rows = self.db.execute(
            "SELECT a.* FROM analyses a JOIN trials t ON t.id = a.trial_id "
            "WHERE (? IS NULL OR a.trial_id = ?) AND (? IS NULL OR a.settings_hash = ?) "
            "AND (? IS NULL OR t.session_id = ?) ORDER BY a.created_at, a.trial_id",
            (trial_id, trial_id, settings_hash, settings_hash, session, session)).fetchall()
        return [self._analysis(r) for r in rows]

    def analysis(self, trial_id: str, settings_hash: str) -> Analysis | None:
        found = self.analyses(trial_id, settings_hash)
        return found[0] if found else None

    def analysed(self, settings_hash: str) -> set[str]:
        """Trials with a stored successful result under ``settings_hash`` (what a restarted run skips)."""
        rows = self.db.execute("SELECT trial_id FROM analyses WHERE settings_hash = ? AND status = 'ok'",
                               (settings_hash,)).fetchall()
        return {r["trial_id"] for r in rows}

    def settings_hashes(self, session: str | None = None) -> list[str]:
        """Every settings hash with a stored result (in the session, if given), in the order first stored."""
        rows = self.db.execute(
            "SELECT a.settings_hash, min(a.created_at) AS first FROM analyses a JOIN trials t ON t.id = a.trial_id "
            "WHERE ? IS NULL OR t.session_id = ? GROUP BY a.settings_hash ORDER BY first, a.settings_hash",
            (session, session)).fetchall()
        return [r["settings_hash"] for r in rows]

    def resolve_settings(self, prefix: str, session: str | None = None) -> str:
        """The full settings hash a (unique) prefix names; RigError naming the candidates otherwise."""
        text = prefix.strip().lower()
        if not text or any(c not in "0123456789abcdef" for c in text):
            raise RigError(f"--settings {prefix!r}: expected a settings hash (hex digits; a unique prefix will do)")
        known = self.settings_hashes(session)
        found = [h for h in known if h.startswith(text)]
        where = f"session {session}" if session else "this archive"
        if not found:
            listed = ", ".join(h[:12] for h in known) or "none (rig reanalyze stores them)"
            raise RigError(f"--settings {prefix}: no stored results in {where} under such settings (stored: {listed})")
        if len(found) > 1:
            raise RigError(f"--settings {prefix}: matches {len(found)} settings ({', '.join(h[:12] for h in found)}); "
                           "give more digits")
        return found[0]

    # -- integrity and export ------------------------------------------------------------------
    def verify(self, session: str | None = None) -> list[Problem]:
        """Everything that is not as the catalog says: a trial file missing, modified (sha256) or unreadable;
        a trial interrupted (its writer died) or complete but unscored; a recording in a session folder that
        the catalog does not know."""
        from rig import recording

        sessions = [self.session(session)] if session is not None else self.sessions()
        problems = []
        for s in sessions:
            locked = self.session_locked(s.id)
            known: set[str] = set()
            for trial in self.trials(s.id):
                path = self.trial_path(trial)
                known.update({trial.path, trial.original})
                if trial.status == "recording" and locked:
                    continue  # being recorded now
                if trial.status in ("recording", "interrupted"):
                    problems.append(Problem(trial.id, path, "interrupted",
                                            trial.reason or "its writer stopped before closing the file; "
                                            "rig run --resume recovers it"))
                    continue
                if not path.is_file():
                    problems.append(Problem(trial.id, path, "missing", "no such file"))
                    continue
                digest = sha256_of(path)
                if digest != trial.sha256:
                    problems.append(Problem(trial.id, path, "modified",
                                            f"sha256 {digest[:12]}… differs from the catalog's {trial.sha256[:12]}…"))
                    continue
                try:
                    recording.read_info(path)
                except RigError as exc:
                    problems.append(Problem(trial.id, path, "unreadable", str(exc)))
                    continue
                if trial.status in FINISHED and trial.scores is None:
                    problems.append(Problem(trial.id, path, "unscored", "complete but never scored; rig run --resume "
                                                                        "or rig score scores it"))
            folder = self.session_dir(s)
            for path in sorted(folder.glob("*.mcap")) if folder.is_dir() else []:
                if path.name.endswith(PIPELINE_OUTPUTS_SUFFIX):
                    continue  # derived from a trial, not a recording
                if path.relative_to(self.root).as_posix() not in known:
                    problems.append(Problem(f"{s.id}/{path.stem}", path, "uncatalogued",
                                            "a recording in the session folder that the catalog does not list"))
        return problems

    def manifest(self, session_id: str) -> dict[str, Any]:
        session = self.session(session_id)
        return {"schema_version": SCHEMA_VERSION, "exported_at": _now(), "session": session.to_json(),
                "trials": [t.to_json() | {"file": Path(t.path).name} for t in self.trials(session_id)],
                "analyses": [a.to_json() for a in self.analyses(session=session_id)]}

    def export(self, session_id: str, output: str | Path, force: bool = False) -> Path:
        """The session's files, their ``.score.json`` and a ``manifest.json`` into a folder or a ``.zip``.

        Refused while a file fails its checksum or cannot be read; written under a temporary name and
        renamed when complete; an existing output is kept unless ``force``.
        """
        from rig.outputs import atomic_output

        damaged = [p for p in self.verify(session_id) if p.kind in ("missing", "modified", "unreadable")]
        if damaged:
            raise RigError(f"session {session_id}: {len(damaged)} file(s) fail verification, first: {damaged[0].line()}")
        manifest = self.manifest(session_id)
        files = []
        for trial in self.trials(session_id):
            if trial.status == "recording":
                continue
            path = self.trial_path(trial)
            files.append(path)
            score = path.with_name(path.stem + ".score.json")
            if score.exists():
                files.append(score)
        output = Path(output)
        text = json.dumps(manifest, indent=1)
        if output.suffix == ".zip":
            with atomic_output(output, force=force) as partial:
                with zipfile.ZipFile(partial, "w", compression=zipfile.ZIP_STORED) as archive:  # MCAP is zstd already
                    archive.writestr(f"{session_id}/{MANIFEST_NAME}", text)
                    for path in files:
                        archive.write(path, f"{session_id}/{path.name}")
            return output
        try:
            output.mkdir(exist_ok=True)
        except OSError as exc:
            raise RigError(f"{output}: cannot make the export folder ({exc.strerror or exc})") from None
        folder = output / session_id
        with atomic_output(folder, force=force, directory=True) as partial:
            for path in files:
                shutil.copy2(path, partial / path.name)
            (partial / MANIFEST_NAME).write_text(text)
        return folder


# -- CLI: rig sessions … ---------------------------------------------------------------------------
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options and sub-commands of ``rig sessions``."""
    from rig.cli import command as shared_command  # the shared --root/--rig/--json, as on every command

    sub = parser.add_subparsers(dest="sessions_cmd", required=True)

    def command(name: str, **kwargs: Any) -> argparse.ArgumentParser:
        return shared_command(sub, name, **kwargs)

    ls = command("list", help="sessions, filtered")
    ls.add_argument("--participant", help="only this participant's sessions (a pseudonym)")
    ls.add_argument("--protocol", help="only sessions of this protocol (speed, distance, …)")
    ls.add_argument("--condition", action="append", metavar="KEY=VALUE",
                    help="session or trial condition, SI units (e.g. speed_m_s=0.1; repeatable; all must match)")
    show = command("show", help="one session with its trials (their original scores, or --settings HASH's)")
    show.add_argument("session", help="a session id (rig sessions list shows them)")
    show.add_argument("--settings", metavar="HASH", default=None,
                      help="show the results rig reanalyze stored under these settings (a unique prefix will do) "
                           "instead of the trials' original scores")
    verify = command("verify", help="re-read every file and its sha256; non-zero exit on any problem "
                                       "(degraded trials are listed with their reasons; their files are intact)")
    verify.add_argument("session", nargs="?", help="a session id (default: every session)")
    export = command("export", help="a session's files and a JSON manifest into a folder or .zip")
    export.add_argument("session", help="a session id")
    export.add_argument("-o", "--output", required=True, help="a folder, or FILE.zip")
    export.add_argument("--force", action="store_true", help="replace an existing export of this session")
    create = command("create", help="start a session")
    create.add_argument("--participant", required=True, help="pseudonym, e.g. P07")
    create.add_argument("--protocol", required=True, help="the protocol's name (speed, distance, …, or your own)")
    create.add_argument("--condition", action="append", metavar="KEY=VALUE",
                        help="a session condition, SI units (e.g. distance_m=2; repeatable)")
    create.add_argument("--device", action="append", default=[], help="device used (repeatable)")
    create.add_argument("--notes", default="", help="free text (no participant names)")
    add = command("add", help="add a recording to a session (copied into the archive)")
    add.add_argument("session", help="a session id")
    add.add_argument("file", help="an .mcap recording")
    add.add_argument("--name", help="trial name (default: the file's stem)")
    add.add_argument("--status", default="complete", choices=[s for s in STATUSES if s != "recording"],
                     help="the trial's status in the catalog (default complete)")
    add.add_argument("--move", action="store_true", help="move instead of copy")


def _scores_text(scores: dict[str, Any] | None) -> str:
    """A trial's scores in a few words: its first pair's MICP rate error against UWB."""
    if not scores:
        return "not scored"
    if scores.get("error"):
        return "scoring failed"
    pairs = scores.get("pairs") or []
    error = pairs[0].get("rate_error_bpm") if pairs else None
    return "scored" + (f" (rate error {error:.3f} bpm)" if isinstance(error, (int, float)) else "")


def _analysis_text(analysis: Analysis | None) -> str:
    if analysis is None:
        return "not re-analysed under these settings"
    if analysis.status != "ok":
        return f"re-analysis failed ({analysis.error})"
    return "re-analysed, " + _scores_text(analysis.scores)


def run_sessions(args: argparse.Namespace) -> int:
    with Archive(archive_root(args.root, args.rig), create=args.sessions_cmd in ("create", "add")) as archive:
        command = args.sessions_cmd
        if command == "list":
            found = archive.sessions(args.participant, args.protocol, parse_conditions(args.condition))
            if args.json:
                strict_json.emit([s.to_json() | {"trials": len(archive.trials(s.id))} for s in found])
            else:
                for s in found:
                    trials = archive.trials(s.id)
                    print(f"{s.id}  participant={s.participant} protocol={s.protocol} trials={len(trials)} "
                          f"conditions={json.dumps(s.conditions)}")
            return 0
        if command == "show":
            session, trials = archive.session(args.session), archive.trials(args.session)
            stored = archive.settings_hashes(session.id)
            chosen = archive.resolve_settings(args.settings, session.id) if args.settings else None
            results = {a.trial_id: a for a in archive.analyses(session=session.id, settings_hash=chosen)} \
                if chosen else {}
            if args.json:
                strict_json.emit(session.to_json() | {
                    "scores_shown": chosen or "original", "settings_stored": stored,
                    "settings": next(iter(results.values())).settings if results else None,
                    "trials": [t.to_json() | {
                        "analyses": [{k: v for k, v in a.to_json().items() if k not in ("settings", "scores")}
                                     for a in archive.analyses(t.id)],
                        **({"analysis": {k: v for k, v in results[t.id].to_json().items() if k != "settings"}
                            if t.id in results else None} if chosen else {})} for t in trials]})
                return 0
            print(f"{session.id}: participant {session.participant}, protocol {session.protocol}, {session.date}, "
                  f"devices {', '.join(session.devices) or '–'}, conditions {json.dumps(session.conditions)}")
            if chosen:
                first = next(iter(results.values()), None)
                print(f"scores shown: re-analysis under settings {chosen[:12]}"
                      + (f" (pipeline {first.pipeline_version})" if first else ""))
            else:
                print("scores shown: original (rig run / rig score)"
                      + (f"; re-analyses stored under {len(stored)} settings: {', '.join(h[:12] for h in stored)} "
                         "(--settings HASH shows one)" if stored else ""))
            for t in trials:
                duration = "–" if t.duration_s is None else f"{t.duration_s:.1f} s"
                scored = _scores_text(t.scores) if not chosen else _analysis_text(results.get(t.id))
                why = f" ({t.reason})" if t.reason and t.status != "degraded" else ""
                quality = "quality " + ((t.quality or {}).get("status") or "not gated")
                print(f"  {t.name}  {t.status}{why}  {duration}  {', '.join(t.devices)}  {scored}  {quality}  "
                      f"sha256 {t.sha256[:12]}…")
                for reason in t.quality_reasons:
                    print(f"      degraded: {reason}")
            return 0
        if command == "verify":
            problems = archive.verify(args.session)
            for problem in problems:
                print(problem.line())
            trials = archive.trials(args.session)
            checked = len(trials)
            degraded = [t for t in trials if t.status == "degraded"]
            for t in degraded:  # the files are intact; their data are outside the quality limits
                print(f"degraded: {archive.trial_path(t)} (trial {t.id}): {'; '.join(t.quality_reasons)}")
            print(f"{checked} trial(s) checked, {len(problems)} problem(s)"
                  + (f", {len(degraded)} degraded" if degraded else ""))
            if args.json:
                strict_json.emit({"checked": checked, "problems": [p.to_json() for p in problems],
                                  "degraded": [{"trial": t.id, "reasons": t.quality_reasons} for t in degraded]})
            return 1 if problems else 0
        if command == "export":
            written = archive.export(args.session, args.output, force=args.force)
            print(f"wrote {written}")
            if args.json:
                strict_json.emit({"session": args.session, "output": str(written)})
            return 0
        if command == "create":
            session = archive.create_session(args.participant, args.protocol, parse_conditions(args.condition),
                                             args.device, args.notes)
            print(session.id)
            if args.json:
                strict_json.emit(session.to_json())
            return 0
        if command == "add":
            trial = archive.add_trial(args.session, args.file, args.name, args.status, args.move)
            print(f"{trial.id} → {archive.trial_path(trial)}")
            if args.json:
                strict_json.emit(trial.to_json())
            return 0
    raise RigError(f"rig sessions {command}: unknown command")
