"""The room around the participants: floor, walls, ceiling and furniture.

Segmentation has to reject all of this, so it is deliberately cluttered: a
desk and a cabinet beside the people, a plant and a shelf behind them.
"""

from __future__ import annotations

from dataclasses import dataclass

from drivers.sim import meshes


@dataclass(frozen=True)
class RoomConfig:
    half_width_m: float = 2.6
    behind_people_m: float = 1.6
    """Back wall distance beyond the farthest person."""
    behind_device_m: float = 2.0
    """Wall behind the device's nominal position (the base backs towards it)."""
    ceiling_m: float = 2.7
    furniture: bool = True
    desk_from_people_m: float = -0.4
    """Where the desk (and its monitor) stands along the axis, relative to the farthest person: in front of
    them (−0.4, beside a single person) or behind the group (> 0.3), where it hides nobody seated across the room."""


def room_mesh(config: RoomConfig, floor_y: float, far_z: float) -> meshes.Mesh:
    """World-frame room geometry (y down: the floor is at ``floor_y``)."""
    w, back, front = config.half_width_m, far_z + config.behind_people_m, -config.behind_device_m
    ceil = floor_y - config.ceiling_m
    mid_z, depth = (back + front) / 2, back - front
    parts = [
        meshes.box((0, floor_y + 0.05, mid_z), (2 * w, 0.1, depth)),  # floor
        meshes.box((0, ceil - 0.05, mid_z), (2 * w, 0.1, depth)),  # ceiling
        meshes.box((0, (floor_y + ceil) / 2, back + 0.05), (2 * w, config.ceiling_m, 0.1)),  # back wall
        meshes.box((0, (floor_y + ceil) / 2, front - 0.05), (2 * w, config.ceiling_m, 0.1)),
        meshes.box((-w - 0.05, (floor_y + ceil) / 2, mid_z), (0.1, config.ceiling_m, depth)),
        meshes.box((w + 0.05, (floor_y + ceil) / 2, mid_z), (0.1, config.ceiling_m, depth)),
    ]
    if config.furniture:
        parts += [
            meshes.box((1.45, floor_y - 0.375, far_z + config.desk_from_people_m), (1.2, 0.75, 0.6)),  # desk
            meshes.box((1.55, floor_y - 0.95, far_z + config.desk_from_people_m + 0.2), (0.5, 0.35, 0.05)),  # monitor
            meshes.box((-1.75, floor_y - 0.9, far_z + 0.5), (0.6, 1.8, 0.45)),  # cabinet
            meshes.box((-0.9, floor_y - 0.2, back - 0.5), (0.4, 0.4, 0.4)),  # planter
            *[meshes.ellipsoid((-0.9 + dx, floor_y - 0.55 - dy, back - 0.5 + dz), (r, r * 0.8, r))  # a bush
              for dx, dy, dz, r in ((-0.25, 0.05, 0.0, 0.22), (0.2, 0.1, 0.05, 0.25), (0.0, 0.3, -0.05, 0.2),
                                    (-0.15, 0.45, 0.1, 0.15), (0.25, 0.4, 0.0, 0.17), (0.05, 0.15, 0.2, 0.2))],
            meshes.box((0.6, floor_y - 1.0, back - 0.18), (1.4, 2.0, 0.3)),  # shelf on the back wall
        ]
    return meshes.merge(parts)
