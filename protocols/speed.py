"""Speed: 0, 5, 10, 15 and 20 cm/s at 2 m, back and forth over 50 cm, one minute each (paper III.C)."""

from __future__ import annotations

from dataclasses import dataclass

from protocols.api import CommonParams, Person, RigAPI, standard_trial

DESCRIPTION = "speeds 0–20 cm/s at a fixed 2 m, back and forth over 50 cm, 1 min each (paper III.C)"


@dataclass
class SpeedParams(CommonParams):
    speeds_m_s: tuple[float, ...] = (0.0, 0.05, 0.10, 0.15, 0.20)
    distance_m: float = 2.0


def run(rig: RigAPI, p: SpeedParams) -> None:
    who = rig.participants[0]
    for m_s in p.speeds_m_s:  # trials are named by cm/s as in the paper: speed_0 … speed_20
        standard_trial(rig, f"speed_{round(m_s * 100, 1):g}", [Person(who, p.distance_m)], m_s, p.span_m, p.trial_s,
                       p.countdown_s, setup=f"seat {who} at {p.distance_m:g} m facing the LiDAR, press Enter")
