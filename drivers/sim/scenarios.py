"""The harder simulated trials: what real participants and an imperfect base do that the paper's set-up does not.

One function turns a grid cell (people, base speed, distance) and a seed into
a :class:`~drivers.sim.scene.Scene` with, all drawn from the seed:

- the base's sideways drift (1–3 cm/s over 0.3 m) and yaw oscillation (up to 3°)
  on top of the back-and-forth motion along the axis;
- each person's sway (1–4 cm sideways and fore-aft, 0.02–0.12 Hz), a posture
  shift and an arm movement at random times;
- a coat on an empty chair and a potted plant beside the group, at its distance;
- two or three people side by side (0.9 m apart), the first turned 60° away
  (the paper's multi-person set-up);
- in every other trial (by seed, people and distance), one person leaves the chair for 4 s and comes back.

The truth is the scene's as ever: each person's breaths, their pixels.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from drivers.sim.body_motion import Absence, BodyMotion, random_body_motion
from drivers.sim.breathing import BreathingConfig
from drivers.sim.motion import BackAndForth, Disturbance, Wander
from drivers.sim.people import PersonConfig
from drivers.sim.props import Prop
from drivers.sim.room import RoomConfig
from drivers.sim.scene import Scene, SceneConfig

SPACING_M = 0.9
"""Chair-to-chair distance of people side by side (the paper's multi-person trial)."""
TURNED_DEG = 60.0


@dataclass(frozen=True)
class HardTrial:
    """One trial of the harder grid; everything else is drawn from ``seed``."""

    people: int = 1
    speed_m_s: float = 0.1
    distance_m: float = 2.0
    seed: int = 0
    duration_s: float = 30.0
    sideways: bool = True
    body_motion: bool = True
    props: bool = True
    reentry: bool | None = None
    """One person leaves for 4 s mid-trial; None: when seed + people + distance (m, rounded) is odd."""
    rates_bpm: tuple[float, ...] | None = None
    """Each person's mean breathing rate; None: drawn (8–24 bpm)."""


def _rng(trial: HardTrial) -> np.random.Generator:
    return np.random.default_rng([trial.seed, trial.people, int(round(trial.speed_m_s * 100)),
                                  int(round(trial.distance_m * 10))])


def _people(trial: HardTrial, rng: np.random.Generator) -> list[PersonConfig]:
    out = []
    reentry = (trial.reentry if trial.reentry is not None
               else (trial.seed + trial.people + int(round(trial.distance_m))) % 2 == 1)
    leaver = int(rng.integers(trial.people))
    for i in range(trial.people):
        rate = trial.rates_bpm[i] if trial.rates_bpm is not None else float(rng.uniform(8, 24))
        motion = random_body_motion(rng, trial.duration_s) if trial.body_motion else BodyMotion()
        if reentry and i == leaver:
            leave = float(rng.uniform(0.35, 0.55) * trial.duration_s)
            motion = replace(motion, absences=(Absence(leave, leave + 4.0),))
        out.append(PersonConfig(
            pseudonym=f"S{i + 1:02d}", distance_m=trial.distance_m,
            lateral_m=(i - (trial.people - 1) / 2) * SPACING_M,
            yaw_deg=TURNED_DEG if (trial.people > 1 and i == 0) else 0.0,
            breathing=BreathingConfig(rate_bpm=rate, chest_pp_mm=float(rng.uniform(4, 10))),
            motion=motion,
        ))
    return out


def _props(trial: HardTrial) -> list[Prop]:
    """A plant on the group's left, a coat on an empty chair on its right, in the row of chairs."""
    edge = (trial.people - 1) / 2 * SPACING_M + 1.0
    return [Prop("plant", -edge, trial.distance_m), Prop("coat", edge, trial.distance_m)]


def hard_scene(trial: HardTrial) -> Scene:
    """The scene of one harder trial (deterministic from the trial)."""
    rng = _rng(trial)
    people = _people(trial, rng)
    wander = (Wander(lateral_m_s=float(rng.uniform(0.01, 0.03)), lateral_span_m=0.3,
                     yaw_deg=float(rng.uniform(0.5, 3.0)), yaw_period_s=float(rng.uniform(12, 30)))
              if trial.sideways else Wander())
    motion = BackAndForth(trial.speed_m_s, span_m=0.5, disturbance=Disturbance(seed=trial.seed), wander=wander)
    # The desk stands behind the row of chairs: in front of it, it would hide the legs and lap of whoever
    # sits at its side of the room, a case of its own (see the closing note of issue 12).
    return Scene(SceneConfig(people=people, motion=motion, seed=trial.seed, room=RoomConfig(desk_from_people_m=0.7),
                             props=_props(trial) if trial.props else []))
