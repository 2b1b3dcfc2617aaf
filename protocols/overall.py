"""Overall performance: five minutes per participant at 20 cm/s, 2 m (paper III.B)."""

from __future__ import annotations

from dataclasses import dataclass

from protocols.api import CommonParams, Person, RigAPI, standard_trial

DESCRIPTION = "five minutes at 20 cm/s and 2 m (paper III.B; one session per participant)"


@dataclass
class OverallParams(CommonParams):
    trial_s: float = 300.0
    distance_m: float = 2.0
    speed_m_s: float = 0.20


def run(rig: RigAPI, p: OverallParams) -> None:
    who = rig.participants[0]
    standard_trial(rig, "overall", [Person(who, p.distance_m)], p.speed_m_s, p.span_m, p.trial_s,
                   p.countdown_s, setup=f"seat {who} at {p.distance_m:g} m facing the LiDAR, press Enter")
