"""The settings a result was produced with: their canonical JSON, its hash, overrides and sweeps.

A re-analysis result is only worth keeping if one can say what produced it. The *settings* are the
whole :class:`rig.score.ScoreConfig` (the full :class:`pipeline.analyze.PipelineConfig` tree and the
scoring's own windows, grid, lags and radar settings) as JSON, with the segmentation model named by
the sha256 of its ONNX file rather than by where it lies (the same model on another machine is the
same settings; another model under the same path is not). The **settings hash** is the sha256 of
that JSON in canonical form: keys sorted, no whitespace, tuples as lists, floats as Python's
shortest round-trip repr (``json.dumps(..., sort_keys=True, separators=(",", ":"))``). Changing
any default in the code therefore changes the hash of a run with "default" settings: a result is
never filed under settings it was not made with.

Overrides (``--sweep roi_weight=0,0.1``) name PipelineConfig fields, dotted for nested ones
(``icp.max_iterations``, ``rate.window_s``, ``segmentation.threshold``); the value is parsed by the
field's type, a bad key or value is one line naming it and what is allowed.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import itertools
import json
import math
import typing
from pathlib import Path
from typing import Any

from pipeline.analyze import PipelineConfig
from rig.errors import RigError
from rig.score.metrics import ScoreConfig

SETTINGS_FORMAT = 1
"""Bump when the settings JSON's shape changes (not its values): part of the hashed document."""
NOT_SWEPT = {"model"}
"""Fields an override cannot set (``--model`` chooses the model; its identity is its sha256)."""
NON_NEGATIVE = {"roi_weight"}
"""Numbers that make no sense below zero (a weight)."""


def _plain(value: Any) -> Any:
    """JSON-ready: dataclasses as objects, tuples as lists, paths as text."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    return value


@functools.lru_cache(maxsize=8)
def _file_sha256(path: str, size: int, mtime_ns: int) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as stream:
        for block in iter(lambda: stream.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def model_identity(config: PipelineConfig) -> dict[str, Any] | None:
    """The segmentation model as the settings name it: its file's sha256 (and a ModelSpec's other fields);
    None when the simulator's masks replace the model. RigError if the model file is not there."""
    if config.truth_masks:
        return None
    from pipeline.segmentation_model import ModelSpec

    spec = config.model if isinstance(config.model, ModelSpec) else None
    path = spec.path if spec is not None else (Path(config.model) if config.model else None)
    if path is None:
        from pipeline.models.registry import default_model_path

        path = default_model_path()
    path = Path(path)
    try:
        stat = path.stat()
    except OSError:
        raise RigError(f"{path}: no segmentation model there (rig models build makes the default one)") from None
    out: dict[str, Any] = {"sha256": _file_sha256(str(path.resolve()), stat.st_size, stat.st_mtime_ns)}
    if spec is not None:
        out["spec"] = {k: v for k, v in _plain(spec).items() if k != "path"}
    return out


def settings_json(config: ScoreConfig) -> dict[str, Any]:
    """The full settings of ``config`` as the catalog stores them (see the module docstring)."""
    data = _plain(config)
    pipeline = data.pop("pipeline")
    pipeline["model"] = model_identity(config.pipeline)
    return {"format": SETTINGS_FORMAT, "pipeline": pipeline, "scoring": data}


def canonical(settings: dict[str, Any]) -> str:
    return json.dumps(settings, sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=False)


def settings_hash(settings: dict[str, Any]) -> str:
    """sha256 (hex) of the settings' canonical JSON."""
    return hashlib.sha256(canonical(settings).encode("utf-8")).hexdigest()


# -- overrides --------------------------------------------------------------------------------------
def _fields(cls: type) -> dict[str, tuple[dataclasses.Field, Any]]:
    hints = typing.get_type_hints(cls)
    return {f.name: (f, hints[f.name]) for f in dataclasses.fields(cls)}


def known_keys(cls: type = PipelineConfig, prefix: str = "") -> list[str]:
    """Every key an override may name (dotted for nested dataclasses)."""
    out = []
    for name, (_f, kind) in _fields(cls).items():
        if name in NOT_SWEPT and not prefix:
            continue
        if dataclasses.is_dataclass(kind):
            out += known_keys(kind, f"{prefix}{name}.")
        else:
            out.append(prefix + name)
    return out


def _parse(key: str, text: str, kind: Any) -> Any:
    """``text`` as a value of ``kind`` (bool, int, float, str, a tuple of those written a:b, or X | None)."""
    args = typing.get_args(kind)
    if type(None) in args:
        if text.strip().lower() in ("none", "null"):
            return None
        kind = next(a for a in args if a is not type(None))
        args = typing.get_args(kind)
    text = text.strip()
    if typing.get_origin(kind) is tuple:
        items = [a for a in args if a is not Ellipsis]
        parts = text.split(":")
        if Ellipsis not in args and len(parts) != len(items):
            raise RigError(f"--sweep {key}={text}: expected {len(items)} values joined by ':' (e.g. 0.1:0.7)")
        kinds = items * len(parts) if Ellipsis in args else items
        return tuple(_parse(key, p, k) for p, k in zip(parts, kinds))
    if kind is bool:
        if text.lower() in ("true", "1", "yes"):
            return True
        if text.lower() in ("false", "0", "no"):
            return False
        raise RigError(f"--sweep {key}={text}: expected true or false")
    if kind is int:
        try:
            return int(text)
        except ValueError:
            raise RigError(f"--sweep {key}={text}: expected an integer") from None
    if kind is float:
        try:
            value = float(text)
        except ValueError:
            raise RigError(f"--sweep {key}={text}: expected a number") from None
        if not math.isfinite(value):
            raise RigError(f"--sweep {key}={text}: expected a finite number")
        if key.split(".")[-1] in NON_NEGATIVE and value < 0:
            raise RigError(f"--sweep {key}={text}: must be ≥ 0")
        return value
    if kind is str:
        if not text:
            raise RigError(f"--sweep {key}=: expected a value")
        return text
    if kind is Path:
        return Path(text)
    raise RigError(f"--sweep {key}: a {getattr(kind, '__name__', kind)} cannot be set from the command line")


def _suggest(key: str) -> str:
    import difflib

    known = known_keys()
    close = difflib.get_close_matches(key, known, n=3, cutoff=0.6)
    if close:
        return f"did you mean {' or '.join(close)}?"
    groups = sorted({k.split('.')[0] + ('.…' if '.' in k else '') for k in known})
    return f"PipelineConfig fields, dotted for nested ones: {', '.join(groups)}"


def _replace(obj: Any, parts: list[str], text: str, key: str) -> Any:
    fields = _fields(type(obj))
    name = parts[0]
    if name not in fields or (name in NOT_SWEPT and obj.__class__ is PipelineConfig):
        raise RigError(f"--sweep {key}: unknown setting ({_suggest(key)})")
    _f, kind = fields[name]
    if dataclasses.is_dataclass(kind):
        if len(parts) == 1:
            raise RigError(f"--sweep {key}: names a group of settings; name one of "
                           f"{', '.join(k for k in known_keys() if k.startswith(key + '.'))}")
        return dataclasses.replace(obj, **{name: _replace(getattr(obj, name), parts[1:], text, key)})
    if len(parts) > 1:
        raise RigError(f"--sweep {key}: {'.'.join(parts[:1])} has no settings below it")
    return dataclasses.replace(obj, **{name: _parse(key, text, kind)})


def override(config: ScoreConfig, key: str, text: str) -> ScoreConfig:
    """``config`` with the PipelineConfig field ``key`` (dotted for nested) set from ``text``."""
    if not key:
        raise RigError(f"--sweep ={text}: expected KEY=VALUE,VALUE,… (e.g. roi_weight=0,0.2)")
    try:
        return dataclasses.replace(config, pipeline=_replace(config.pipeline, key.split("."), text, key))
    except RigError as exc:  # a dataclass's own check (e.g. projection's choices): say which --sweep it was
        message = str(exc)
        raise RigError(message if message.startswith("--sweep") else f"--sweep {key}={text}: {message}") from None


def parse_sweeps(items: list[str] | None) -> list[tuple[str, list[str]]]:
    """``["roi_weight=0,0.2", "icp.max_iterations=8,16"]`` → ``[("roi_weight", ["0", "0.2"]), …]``."""
    out: list[tuple[str, list[str]]] = []
    for item in items or []:
        key, sep, values = item.partition("=")
        key = key.strip()
        parts = [v.strip() for v in values.split(",")]
        if not sep or not key or not values.strip() or any(not p for p in parts):
            raise RigError(f"--sweep {item!r}: expected KEY=VALUE,VALUE,… (e.g. roi_weight=0,0.05,0.2)")
        if key in (k for k, _ in out):
            raise RigError(f"--sweep {key}: given twice; list every value in one --sweep")
        out.append((key, parts))
    return out


@dataclasses.dataclass(frozen=True)
class Variant:
    """One combination of a sweep (or the one base configuration): what was overridden, the settings, the hash."""

    overrides: dict[str, Any]
    config: ScoreConfig
    settings: dict[str, Any]
    hash: str

    def label(self) -> str:
        return ", ".join(f"{k}={v}" for k, v in self.overrides.items()) or "base settings"


def variant(config: ScoreConfig, overrides: dict[str, Any] | None = None) -> Variant:
    settings = settings_json(config)
    return Variant(dict(overrides or {}), config, settings, settings_hash(settings))


def sweep_variants(base: ScoreConfig, sweeps: list[tuple[str, list[str]]]) -> list[Variant]:
    """The cross product of the sweeps over ``base`` (just ``base`` without sweeps); every value is checked
    before anything runs, and combinations that come out the same settings are kept once."""
    if not sweeps:
        return [variant(base)]
    for key, values in sweeps:  # every value checked before anything runs, not only those first combined
        for text in values:
            override(base, key, text)
    out: list[Variant] = []
    seen: set[str] = set()
    for combo in itertools.product(*[[(key, v) for v in values] for key, values in sweeps]):
        config = base
        for key, text in combo:
            config = override(config, key, text)
        made = variant(config, {key: _value_at(config.pipeline, key) for key, _ in combo})
        if made.hash not in seen:
            seen.add(made.hash)
            out.append(made)
    return out


def _value_at(obj: Any, key: str) -> Any:
    for part in key.split("."):
        obj = getattr(obj, part)
    return _plain(obj)


# -- back from the catalog ---------------------------------------------------------------------------
def flatten(settings: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"pipeline": {"icp": {"max_iterations": 8}}}`` → ``{"pipeline.icp.max_iterations": 8}`` (lists kept)."""
    out: dict[str, Any] = {}
    for key, value in settings.items():
        if isinstance(value, dict) and value:
            out.update(flatten(value, f"{prefix}{key}."))
        else:
            out[prefix + key] = value
    return out


def differences(all_settings: list[dict[str, Any]]) -> list[str]:
    """The dotted keys whose values differ between the given settings (what a sweep varied), pipeline keys
    without their ``pipeline.`` prefix (as ``--sweep`` names them)."""
    flat = [flatten(s) for s in all_settings]
    keys = sorted({k for f in flat for k in f})
    varied = [k for k in keys if len({json.dumps(f.get(k), sort_keys=True) for f in flat}) > 1]
    return [k.removeprefix("pipeline.") for k in varied]


def _build(cls: type, data: dict[str, Any], where: str) -> Any:
    values = {}
    for name, (_f, kind) in _fields(cls).items():
        if name not in data:
            continue
        values[name] = _typed(data[name], kind, f"{where}.{name}")
    try:
        return cls(**values)
    except TypeError as exc:
        raise RigError(f"stored settings {where}: {exc}") from None


def _typed(value: Any, kind: Any, where: str) -> Any:
    args = typing.get_args(kind)
    if value is None:
        return None
    if type(None) in args:
        kind = next(a for a in args if a is not type(None))
    if dataclasses.is_dataclass(kind):
        return _build(kind, value, where)
    if typing.get_origin(kind) is tuple:
        return tuple(value)
    if kind is Path:
        return Path(value)
    return value


def config_from_settings(settings: dict[str, Any]) -> ScoreConfig:
    """The ScoreConfig stored settings describe, to compute with them again (the report's series).

    The model must be the default one (``rig models build``) or the simulator's masks: another model is
    named only by its sha256, and a file with that digest cannot be found from it."""
    if settings.get("format") != SETTINGS_FORMAT:
        raise RigError(f"stored settings format {settings.get('format')!r}: this rig reads format {SETTINGS_FORMAT}")
    pipeline = dict(settings["pipeline"])
    model = pipeline.pop("model", None)
    config = _build(PipelineConfig, pipeline, "pipeline")
    if model is not None and not config.truth_masks:
        default = model_identity(dataclasses.replace(config, model=None))
        if model != default:
            raise RigError(f"stored settings use the segmentation model with sha256 {model.get('sha256', '?')[:12]}…, "
                           f"not this machine's default ({(default or {}).get('sha256', '?')[:12]}…): its series "
                           "cannot be recomputed here")
    scoring = {k: v for k, v in settings["scoring"].items() if k != "pipeline"}
    return dataclasses.replace(_build(ScoreConfig, scoring, "scoring"), pipeline=config)

__all__ = ["settings_json", "settings_hash", "canonical", "override", "parse_sweeps", "sweep_variants", "Variant",
           "variant", "known_keys", "flatten", "differences", "config_from_settings", "model_identity"]
