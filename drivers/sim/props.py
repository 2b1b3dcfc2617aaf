"""Things in the room that a person-segmentation model may take for people: a coat on a chair, a tall plant.

Issue: the depth-to-RGB model fired on a bush, and a coat draped over a chair
back has a person's width and a seated person's height. The pipeline must
reject them (metric size, shape, no breathing); these props are placed beside
the participants, at their distance, so the grid's scenes test that.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drivers.sim import meshes
from drivers.sim.people import SEAT_HEIGHT_M, chair

_BODY_TO_WORLD_FACING = np.diag([-1.0, -1.0, 1.0])


@dataclass(frozen=True)
class Prop:
    kind: str
    """``coat`` (a coat over an empty chair's back) or ``plant`` (a potted plant about 1.3 m tall)."""
    lateral_m: float
    distance_m: float

    def __post_init__(self) -> None:
        if self.kind not in _BUILDERS:
            raise ValueError(f"prop {self.kind!r}: expected one of {', '.join(_BUILDERS)}")

    def mesh(self, floor_y: float) -> meshes.Mesh:
        """World-frame geometry (the same placement as a person's chair: facing the device)."""
        v, t = _BUILDERS[self.kind]()
        return v @ _BODY_TO_WORLD_FACING.T + np.array([self.lateral_m, floor_y, self.distance_m]), t


def _coat() -> meshes.Mesh:
    """An empty chair with a coat hung over its backrest: shoulders over the top, the body hanging in front
    and behind, a sleeve down each side (body frame: y up, z back)."""
    top = SEAT_HEIGHT_M + 0.50
    parts = [chair(),
             meshes.ellipsoid((0, top, 0.0), (0.24, 0.06, 0.07)),  # shoulders over the top of the backrest
             meshes.box((0, top - 0.28, -0.05), (0.46, 0.55, 0.05)),  # the coat's front, hanging
             meshes.box((0, top - 0.30, 0.05), (0.44, 0.58, 0.04))]  # its back
    for side in (-1, 1):
        parts.append(meshes.cylinder((side * 0.25, top - 0.02, 0.0), (side * 0.27, top - 0.55, -0.02), 0.05))
    return meshes.merge(parts)


def _plant() -> meshes.Mesh:
    """A ficus in a pot: a pot, a trunk and a crown of leaf clusters, about a seated person's size."""
    parts = [meshes.cylinder((0, 0.0, -0.2), (0, 0.35, -0.2), 0.18),  # pot
             meshes.cylinder((0, 0.35, -0.2), (0.02, 0.9, -0.2), 0.025)]  # trunk
    for dx, dy, dz, r in ((0.0, 1.05, 0.0, 0.2), (-0.17, 0.92, 0.05, 0.16), (0.18, 0.95, -0.04, 0.17),
                          (0.05, 1.25, 0.02, 0.15), (-0.1, 0.75, -0.05, 0.13), (0.14, 0.7, 0.06, 0.12)):
        parts.append(meshes.ellipsoid((dx, dy, -0.2 + dz), (r, r * 0.85, r)))
    return meshes.merge(parts)


_BUILDERS = {"coat": _coat, "plant": _plant}
