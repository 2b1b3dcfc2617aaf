"""Multiple targets: two participants at 2.5 m, the first seated sideways, base at 20 cm/s over 50 cm (III.D)."""

from __future__ import annotations

from dataclasses import dataclass

from protocols.api import CommonParams, Person, RigAPI, standard_trial

DESCRIPTION = "two participants at 2.5 m (the first sideways), 20 cm/s over 50 cm, 1 min (paper III.D)"
PARTICIPANTS = 2


@dataclass
class MultiPersonParams(CommonParams):
    distance_m: float = 2.5
    speed_m_s: float = 0.20
    spacing_m: float = 0.9
    """Between the two chairs, side to side."""
    sideways_yaw_deg: float = 90.0
    """Participant 1 is seated sideways (0 would face the LiDAR)."""


def run(rig: RigAPI, p: MultiPersonParams) -> None:
    first, second = rig.participants[:2]
    people = [Person(first, p.distance_m, yaw_deg=p.sideways_yaw_deg, lateral_m=-p.spacing_m / 2),
              Person(second, p.distance_m, lateral_m=p.spacing_m / 2)]
    setup = (f"seat {first} sideways on the left and {second} facing the LiDAR on the right, "
             f"both at {p.distance_m:g} m, {p.spacing_m:g} m apart; press Enter")
    standard_trial(rig, "multi_person", people, p.speed_m_s, p.span_m, p.trial_s, p.countdown_s, setup)
