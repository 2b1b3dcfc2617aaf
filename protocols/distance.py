"""Distance: 1 to 5 m in 1 m steps at 20 cm/s, one minute each (paper III.C)."""

from __future__ import annotations

from dataclasses import dataclass

from protocols.api import CommonParams, Person, RigAPI, standard_trial

DESCRIPTION = "distances 1–5 m in 1 m steps at 20 cm/s, 1 min each (paper III.C)"


@dataclass
class DistanceParams(CommonParams):
    distances_m: tuple[float, ...] = (1.0, 2.0, 3.0, 4.0, 5.0)
    speed_m_s: float = 0.20


def run(rig: RigAPI, p: DistanceParams) -> None:
    who = rig.participants[0]
    for d in p.distances_m:
        standard_trial(rig, f"distance_{d:g}m", [Person(who, d)], p.speed_m_s, p.span_m, p.trial_s,
                       p.countdown_s, setup=f"seat {who} at {d:g} m facing the LiDAR, press Enter")
