"""The small rig API that protocol scripts are written against, and the planner that dry-runs them.

A protocol is plain Python (in the spirit of bluesky plans): it opens trials as context
managers, moves the base with motion profiles, waits, marks events and prompts the operator::

    with rig.trial("speed_10", speed_m_s=0.10, distance_m=2.0, setup="seat P07 at 2 m") as trial:
        rig.countdown(3)
        with trial.move(BackAndForthProfile(0.10, 0.5)):
            trial.wait(60)

The same script runs twice: first against :class:`PlanningRig`, which executes nothing and
records the plan (trials, durations, motions) so that every limit can be checked before
anything moves; then against the live rig (``rig/run.py``). A protocol therefore must not
branch on measured data. Trials that a resumed session already finished are replayed as
no-ops by the live rig, so scripts need no resume logic of their own.
"""

from __future__ import annotations

import contextlib
import dataclasses
import typing
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from rig.errors import RigError

SCORE_MIN_TRIAL_S = 22.0
"""Scoring needs ≥ 20 s of LiDAR/UWB overlap; the streams start ~1–2 s apart, so trials need this much."""


# -- what a trial is ----------------------------------------------------------------------------
@dataclass(frozen=True)
class Person:
    """One seated participant in the trial's scene (the simulator builds it; the operator seats them)."""

    pseudonym: str
    distance_m: float
    """Device's nominal position to the person's back (the paper's measure)."""
    yaw_deg: float = 0.0
    """0: facing the LiDAR; 90: seated sideways."""
    lateral_m: float = 0.0


@dataclass(frozen=True)
class BackAndForthProfile:
    """The paper's motion: away from the people by ``span_m`` and back, at ``speed_m_s``, repeatedly.

    It starts at the nominal position and first moves *away*, so the base is never closer to
    anyone than the trial's stated distance; every leg is one ``move_by`` of the robot driver,
    which enforces its own speed and travel limits as well.
    """

    speed_m_s: float
    span_m: float = 0.5
    accel_m_s2: float = 0.5

    def leg_s(self) -> float:
        """Duration of one leg with a trapezoidal (or triangular) speed profile."""
        v = min(self.speed_m_s, (self.span_m * self.accel_m_s2) ** 0.5)
        return self.span_m / v + v / self.accel_m_s2

    def travel_range_m(self) -> tuple[float, float]:
        """Positions along the optical axis relative to the start (+ = toward the people)."""
        return (-self.span_m, 0.0)

    def envelope_m(self, guard_latency_s: float, stop_decel_m_s2: float) -> tuple[float, float]:
        """The driver's travel limits for this motion: its range plus the distance the driver's
        travel guard needs to stop from full speed (latency, then braking), plus 2 cm.

        The guard stops the base when its predicted stopping point crosses a limit, so limits at
        exactly the range would cut every leg short; asymmetric limits keep the base from ever
        coming more than this margin closer to the people than the start.
        """
        v = self.speed_m_s
        margin = v * guard_latency_s + v * v / (2 * stop_decel_m_s2) + 0.02
        near, far = self.travel_range_m()
        return (round(near - margin, 3), round(far + margin, 3))


@dataclass(frozen=True)
class TrialConditions:
    """What a trial is recorded under: the catalog's and the recording's ``trial`` metadata."""

    name: str
    people: tuple[Person, ...]
    distance_m: float
    speed_m_s: float = 0.0
    span_m: float = 0.0
    color: bool = False
    extra: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {"trial": self.name, "distance_m": self.distance_m, "speed_m_s": self.speed_m_s,
                "span_m": self.span_m, "color": self.color, "participants": [p.pseudonym for p in self.people],
                "people": [dataclasses.asdict(p) for p in self.people], **self.extra}

    def describe(self) -> str:
        moving = f"{self.speed_m_s * 100:g} cm/s over {self.span_m * 100:g} cm" if self.speed_m_s > 0 else "still"
        who = ", ".join(f"{p.pseudonym}@{p.distance_m:g} m" + (f" yaw {p.yaw_deg:g}°" if p.yaw_deg else "")
                        for p in self.people)
        return f"{who}; {moving}" + ("; colour" if self.color else "")


Analysis = Callable[[Path, TrialConditions, dict[str, Any]], dict[str, Any]]
"""Run after a complete trial is scored: (recording, conditions, score report JSON) → extra catalog scores."""


# -- the API a protocol sees --------------------------------------------------------------------
class TrialAPI(Protocol):
    skipped: bool
    """True when a resumed session finished this trial already: every call below is then a no-op."""

    def mark(self, message: str) -> None: ...

    def move(self, profile: BackAndForthProfile) -> contextlib.AbstractContextManager[None]: ...

    def wait(self, seconds: float) -> None: ...


class RigAPI(Protocol):
    participants: tuple[str, ...]

    def trial(self, name: str, *, setup: str | None = None, analyses: Sequence[Analysis] = (),
              **conditions: Any) -> contextlib.AbstractContextManager[TrialAPI]: ...

    def prompt(self, message: str) -> None: ...

    def countdown(self, seconds: int) -> None: ...


def make_conditions(name: str, participants: Sequence[str], conditions: dict[str, Any]) -> TrialConditions:
    """``rig.trial``'s keyword conditions as a :class:`TrialConditions` (one-line error for unknown ones)."""
    known = {"distance_m", "speed_m_s", "span_m", "people", "color"}
    unknown = sorted(set(conditions) - known - {k for k in conditions if k.startswith("x_")})
    if unknown:
        raise RigError(f"trial {name!r}: unknown condition(s) {', '.join(unknown)} (known: {', '.join(sorted(known))}; "
                       "prefix free-form ones with x_)")
    if "distance_m" not in conditions:
        raise RigError(f"trial {name!r}: condition distance_m is required")
    distance = float(conditions["distance_m"])
    people = conditions.get("people") or [Person(participants[0], distance)]
    return TrialConditions(name=name, people=tuple(people), distance_m=distance,
                           speed_m_s=float(conditions.get("speed_m_s", 0.0)), span_m=float(conditions.get("span_m", 0.0)),
                           color=bool(conditions.get("color", False)),
                           extra={k: v for k, v in conditions.items() if k.startswith("x_")})


def standard_trial(rig: RigAPI, name: str, people: Sequence[Person], speed_m_s: float, span_m: float,
                   trial_s: float, countdown_s: int, setup: str, color: bool = False,
                   analyses: Sequence[Analysis] = ()) -> None:
    """The paper's trial shape: seat people, count down, move back and forth (or hold still), record."""
    distance = min(p.distance_m for p in people)
    with rig.trial(name, setup=setup, analyses=analyses, people=list(people), distance_m=distance,
                   speed_m_s=speed_m_s, span_m=span_m if speed_m_s > 0 else 0.0, color=color) as trial:
        rig.countdown(countdown_s)
        if speed_m_s > 0:
            trial.mark(f"base moving back and forth: {speed_m_s * 100:g} cm/s over {span_m * 100:g} cm")
            with trial.move(BackAndForthProfile(speed_m_s, span_m)):
                trial.wait(trial_s)
        else:
            trial.mark("base still")
            trial.wait(trial_s)


# -- parameters ---------------------------------------------------------------------------------
@dataclass
class CommonParams:
    """Parameters every protocol has (others add their own, with the paper's values as defaults)."""

    trial_s: float = 60.0
    """The paper records 1 minute per condition (5 minutes for the overall performance)."""
    countdown_s: int = 3
    span_m: float = 0.5
    """Back-and-forth travel (the paper's 50 cm)."""
    min_clearance_m: float = 0.8
    """The base never comes closer than this to anyone (measured like distance_m, to the person's back)."""
    seed: int = 1
    """Simulation only: scene seed of the first trial (each trial adds its index)."""


def _parse_value(key: str, text: str, kind: Any) -> Any:
    """``--set key=text`` as the parameter's type; RigError naming the key otherwise.

    Hand-written on purpose: parameters are only int, float, bool, str and tuples of those, and
    the rules are the rig's own: ``1.0`` is not an integer, nan and inf are not numbers, a bool
    is one of six words, a tuple is comma-separated. pydantic (in the venv only as dash's
    dependency) takes ``1.0`` as an integer, nan and inf as numbers, ``on``/``t``/``y`` as bools and
    splits no commas; ``ast.literal_eval`` knows no ``true``/``yes``. Either needs as much code
    around it as this to keep the rules and the one-line messages.
    """
    origin = typing.get_origin(kind)
    try:
        if origin is tuple:
            (item, *_rest) = typing.get_args(kind)
            values = tuple(_parse_value(key, part.strip(), item) for part in text.split(",") if part.strip())
            if not values:
                raise ValueError
            return values
        if kind is bool:
            lowered = text.lower()
            if lowered not in ("1", "0", "true", "false", "yes", "no"):
                raise ValueError
            return lowered in ("1", "true", "yes")
        if kind is int:
            return int(text)
        if kind is float:
            value = float(text)
            if value != value or value in (float("inf"), float("-inf")):
                raise ValueError
            return value
        return text
    except ValueError:
        expected = {int: "an integer", float: "a number", bool: "true or false"}.get(kind, "comma-separated numbers")
        raise RigError(f"--set {key}={text}: expected {expected}") from None


def parse_overrides(pairs: Sequence[str]) -> dict[str, str]:
    """``["trial_s=20", "speeds_m_s=0,0.2"]`` → ``{"trial_s": "20", …}``."""
    out: dict[str, str] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key.strip() or not value.strip():
            raise RigError(f"--set {pair!r}: expected key=value")
        out[key.strip()] = value.strip()
    return out


def apply_overrides(params: Any, overrides: dict[str, Any], protocol: str) -> Any:
    """A copy of ``params`` with overrides (text from ``--set`` or typed values) applied and checked."""
    types = typing.get_type_hints(type(params))
    changes: dict[str, Any] = {}
    for key, value in overrides.items():
        if key not in types:
            raise RigError(f"--set {key}: protocol {protocol} has no parameter {key!r} "
                           f"(parameters: {', '.join(types)})")
        changes[key] = _parse_value(key, value, types[key]) if isinstance(value, str) else value
    updated = dataclasses.replace(params, **changes)
    for key, value in dataclasses.asdict(updated).items():
        numbers = value if isinstance(value, (list, tuple)) else (value,)
        if key != "seed" and any(isinstance(n, (int, float)) and not isinstance(n, bool) and n < 0 for n in numbers):
            raise RigError(f"--set {key}: {value} must not be negative")
    return updated


def params_json(params: Any) -> dict[str, Any]:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(params).items()}


# -- the plan -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Limits:
    """The envelope the plan is checked against before anything moves: the rig profile's, tightened by the protocol."""

    max_speed_m_s: float
    """The rig profile's speed limit (itself at most the driver's ceiling)."""
    travel_limits_m: tuple[float, float]
    """The rig profile's travel from the start position: every trial's driver envelope must fit in it."""
    guard_latency_s: float
    stop_decel_m_s2: float
    min_clearance_m: float
    """The closest the base may come to anyone: the protocol's setting, never below the profile's."""
    profile_clearance_m: float
    """The rig profile's clearance, which the protocol's setting may only raise."""
    max_distance_m: float = 6.0
    min_trial_s: float = SCORE_MIN_TRIAL_S
    requested_clearance_m: float | None = None
    """What ``min_clearance_m`` the protocol asked for (checked against ``profile_clearance_m``)."""

    @classmethod
    def of_profile(cls, profile: Any, min_clearance_m: float) -> "Limits":
        """The limits of ``profile`` (a :class:`rig.profile.RigProfile`) with the protocol's clearance."""
        from rig.connect import robot_base_config

        base = robot_base_config(profile)
        floor = profile.robot_base.min_clearance_m
        return cls(base.max_speed_m_s, tuple(profile.robot_base.travel_limits_m), base.guard_latency_s,
                   base.base_stop_decel_m_s2, max(min_clearance_m, floor), floor,
                   requested_clearance_m=min_clearance_m)

    def envelope_m(self, profile: "BackAndForthProfile") -> tuple[float, float]:
        return profile.envelope_m(self.guard_latency_s, self.stop_decel_m_s2)


@dataclass(frozen=True)
class Check:
    what: str
    ok: bool
    detail: str


@dataclass
class PlannedTrial:
    """What the planner learned from one ``rig.trial`` block (it also satisfies :class:`TrialAPI`)."""

    conditions: TrialConditions
    setup: str | None
    duration_s: float = 0.0
    """Recorded time: the countdown (recorded too, the base still) and the trial itself."""
    countdown_s: float = 0.0
    motions: list[BackAndForthProfile] = field(default_factory=list)
    marks: list[str] = field(default_factory=list)
    skipped: bool = False

    def mark(self, message: str) -> None:
        self.marks.append(message)

    @contextlib.contextmanager
    def move(self, profile: BackAndForthProfile) -> Iterator[None]:
        self.motions.append(profile)
        yield

    def wait(self, seconds: float) -> None:
        self.duration_s += float(seconds)


@dataclass
class Plan:
    protocol: str
    participants: tuple[str, ...]
    params: dict[str, Any]
    trials: list[PlannedTrial]
    prompts: list[str]
    checks: list[Check]

    @property
    def total_s(self) -> float:
        return sum(t.duration_s for t in self.trials)

    @property
    def ok(self) -> bool:
        return all(c.ok for c in self.checks)

    def failures(self) -> list[Check]:
        return [c for c in self.checks if not c.ok]


class PlanningRig:
    """Runs a protocol without touching a device, collecting its trials for :func:`check_plan`."""

    def __init__(self, participants: Sequence[str]) -> None:
        self.participants = tuple(participants)
        self.trials: list[PlannedTrial] = []
        self.prompts: list[str] = []
        self._current: PlannedTrial | None = None

    @contextlib.contextmanager
    def trial(self, name: str, *, setup: str | None = None, analyses: Sequence[Analysis] = (),
              **conditions: Any) -> Iterator[PlannedTrial]:
        if any(t.conditions.name == name for t in self.trials):
            raise RigError(f"protocol opens trial {name!r} twice; trial names must be unique in a session")
        planned = PlannedTrial(make_conditions(name, self.participants, conditions), setup)
        self.trials.append(planned)
        self._current = planned
        try:
            yield planned
        finally:
            self._current = None

    def prompt(self, message: str) -> None:
        self.prompts.append(message)

    def countdown(self, seconds: int) -> None:
        if self._current is not None:
            self._current.duration_s += seconds
            self._current.countdown_s += seconds


def check_plan(trials: Sequence[PlannedTrial], limits: Limits) -> list[Check]:
    """Every limit the plan must respect, each with what was found (all are listed, passing or not)."""
    checks: list[Check] = []
    if limits.requested_clearance_m is not None:
        checks.append(Check("clearance setting within the rig profile",
                            limits.requested_clearance_m >= limits.profile_clearance_m - 1e-12,
                            f"min_clearance_m {limits.requested_clearance_m:.2f} m vs the rig profile's "
                            f"{limits.profile_clearance_m:.2f} m (protocol parameters may only tighten it)"))
    back, forward = limits.travel_limits_m
    for t in trials:
        c, name = t.conditions, t.conditions.name
        for profile in t.motions or [BackAndForthProfile(0.0, 0.0)]:
            checks.append(Check(f"{name}: speed ≤ base limit",
                                0 <= profile.speed_m_s <= limits.max_speed_m_s + 1e-12,
                                f"{profile.speed_m_s:.3f} m/s vs max {limits.max_speed_m_s:.2f} m/s"))
            near, far = profile.travel_range_m()
            lo, hi = limits.envelope_m(profile)
            checks.append(Check(f"{name}: travel within limits",
                                back - 1e-12 <= lo and hi <= forward + 1e-12 and profile.span_m >= 0,
                                f"travel {near:+.2f}…{far:+.2f} m, driver limits {lo:+.2f}…{hi:+.2f} m "
                                f"within the rig's {back:+.2f}…{forward:+.2f} m"))
            for person in c.people:
                closest = person.distance_m - max(hi, 0.0)
                checks.append(Check(f"{name}: clearance to {person.pseudonym}", closest >= limits.min_clearance_m,
                                    f"closest {closest:.2f} m vs minimum {limits.min_clearance_m:.2f} m"))
        if c.speed_m_s > 0 and not t.motions:
            checks.append(Check(f"{name}: motion declared", False, "speed_m_s > 0 but the trial never moves"))
        far_person = max(p.distance_m for p in c.people)
        checks.append(Check(f"{name}: distance within the sensor's range", far_person <= limits.max_distance_m,
                            f"{far_person:.2f} m vs {limits.max_distance_m:.1f} m"))
        checks.append(Check(f"{name}: long enough to score", t.duration_s >= limits.min_trial_s,
                            f"{t.duration_s:.1f} s vs ≥ {limits.min_trial_s:.0f} s (20 s LiDAR/UWB overlap)"))
    return checks


def make_plan(protocol: str, run: Callable[[RigAPI, Any], None], params: Any, participants: Sequence[str],
              limits: Limits) -> Plan:
    """Dry-run ``run`` against the planner and check the result."""
    planner = PlanningRig(participants)
    run(planner, params)
    if not planner.trials:
        raise RigError(f"protocol {protocol}: its parameters give no trials")
    return Plan(protocol, tuple(participants), params_json(params), planner.trials, planner.prompts,
                check_plan(planner.trials, limits))


__all__ = ["Person", "BackAndForthProfile", "TrialConditions", "TrialAPI", "RigAPI", "Analysis", "CommonParams",
           "Limits", "Check", "Plan", "PlanningRig", "PlannedTrial", "make_plan", "check_plan", "make_conditions",
           "standard_trial", "parse_overrides", "apply_overrides", "params_json", "SCORE_MIN_TRIAL_S"]
