"""Trial protocols for the paper's experiments, and their registry (``rig run PROTOCOL``).

Each protocol module declares its parameters as a dataclass (defaults from the paper),
a ``run(rig, params)`` script over :mod:`protocols.api`, a one-line ``DESCRIPTION`` and,
if not one, how many ``PARTICIPANTS`` it seats.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from protocols import distance, multi_person, overall, segmentation, speed
from rig.errors import RigError


@dataclass(frozen=True)
class ProtocolSpec:
    name: str
    description: str
    params_type: type
    run: Callable[[Any, Any], None]
    participants: int = 1


def _spec(name: str, module: Any, params_type: type) -> ProtocolSpec:
    return ProtocolSpec(name, module.DESCRIPTION, params_type, module.run, getattr(module, "PARTICIPANTS", 1))


PROTOCOLS: dict[str, ProtocolSpec] = {
    "speed": _spec("speed", speed, speed.SpeedParams),
    "distance": _spec("distance", distance, distance.DistanceParams),
    "multi_person": _spec("multi_person", multi_person, multi_person.MultiPersonParams),
    "overall": _spec("overall", overall, overall.OverallParams),
    "segmentation": _spec("segmentation", segmentation, segmentation.SegmentationParams),
}


def get_protocol(name: str) -> ProtocolSpec:
    try:
        return PROTOCOLS[name]
    except KeyError:
        raise RigError(f"protocol {name!r} is unknown (known: {', '.join(PROTOCOLS)})") from None


__all__ = ["PROTOCOLS", "ProtocolSpec", "get_protocol"]
