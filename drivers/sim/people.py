"""Seated people: a body of meshes whose chest and abdomen move with breathing.

Local body frame: origin on the floor below the centre of the chair's backrest,
x to the person's right, y up, z backward (right-handed). The body sits in
front of the backrest (z < 0). Breathing pushes the front of the chest and
abdomen forward; a slow involuntary sway moves the whole body by a millimetre
or two, as a relaxed seated person does.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from scipy.spatial.transform import Rotation

from drivers.sim import meshes
from drivers.sim.body_motion import BodyMotion
from drivers.sim.breathing import BreathingConfig, BreathingPattern

# Heights (m above the floor) of the breathing zones on the torso.
CHEST_HEIGHT_M = 0.86
ABDOMEN_HEIGHT_M = 0.62
ZONE_HALF_HEIGHT_M = 0.10
SEAT_HEIGHT_M = 0.46


@dataclass(frozen=True)
class PersonConfig:
    pseudonym: str = "S01"
    distance_m: float = 2.0
    """Distance from the device's nominal position to the person's back (the paper's measure)."""
    lateral_m: float = 0.0
    """Sideways offset of the chair (world x, m)."""
    yaw_deg: float = 0.0
    """0 = facing the device; 90 = seated sideways (the paper's multi-person Participant 1)."""
    breathing: BreathingConfig = field(default_factory=BreathingConfig)
    sway_mm: float = 1.0
    """Amplitude of involuntary body sway."""
    scale: float = 1.0
    """Body size relative to an average adult."""
    motion: BodyMotion = field(default_factory=BodyMotion)
    """Sway of a few cm, posture shifts, arm movements, leaving the chair (none by default)."""


def _yaw_matrix(yaw_deg: float) -> np.ndarray:
    a = np.deg2rad(yaw_deg)
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


# Body frame (x right, y up, z back) → world for a person facing the device.
_BODY_TO_WORLD_FACING = np.diag([-1.0, -1.0, 1.0])


def _body_parts(scale: float) -> tuple[meshes.Mesh, list[meshes.Mesh], dict[int, tuple[meshes.Mesh, np.ndarray]]]:
    """The torso (deformable), the rigid parts, and per side (+1 right, −1 left) the forearm with its elbow,
    in the body frame."""
    s = scale
    heights = np.linspace(SEAT_HEIGHT_M + 0.02, 1.00 * s, 36)
    rel = (heights - heights[0]) / (heights[-1] - heights[0])
    half_w = s * (0.155 + 0.025 * np.sin(np.pi * np.clip(rel * 1.1, 0, 1)))
    half_d = s * (0.115 - 0.015 * rel + 0.01 * np.exp(-((rel - 0.25) / 0.2) ** 2))
    torso = meshes.tube(heights, half_w, half_d, segments=56, exponent=2.6, center_z=-0.03 - 0.12 * s)
    zc = -0.03 - 0.12 * s
    rigid = [
        meshes.cylinder((0, 1.0 * s, zc), (0, 1.08 * s, zc), 0.05 * s),  # neck
        meshes.ellipsoid((0, 1.17 * s, zc - 0.01), (0.08 * s, 0.11 * s, 0.095 * s)),  # head
    ]
    forearms = {}
    for side in (-1, 1):
        sx = side * 0.205 * s
        elbow = (sx * 1.04, 0.70 * s, zc - 0.02)
        forearms[side] = (meshes.cylinder(elbow, (side * 0.17 * s, 0.66 * s, -0.43 * s), 0.038 * s), np.array(elbow))
        rigid += [
            meshes.cylinder((sx, 0.97 * s, zc), elbow, 0.045 * s),  # upper arm
            meshes.cylinder((side * 0.095 * s, 0.54, -0.08), (side * 0.105 * s, 0.55, -0.50 * s), 0.075 * s),  # thigh
            meshes.cylinder((side * 0.105 * s, 0.53, -0.52 * s), (side * 0.105 * s, 0.06, -0.54 * s), 0.055 * s),
            meshes.box((side * 0.105 * s, 0.03, -0.59 * s), (0.09 * s, 0.06, 0.22 * s)),  # foot
        ]
    return torso, rigid, forearms


def chair() -> meshes.Mesh:
    """An office chair in the body frame (seat, backrest, legs)."""
    parts = [
        meshes.box((0, SEAT_HEIGHT_M - 0.025, -0.225), (0.46, 0.05, 0.46)),  # seat
        meshes.box((0, 0.72, 0.0), (0.44, 0.50, 0.03)),  # backrest (chest and abdomen height)
    ]
    for x in (-0.2, 0.2):
        for z in (-0.43, 0.0):
            parts.append(meshes.box((x, (SEAT_HEIGHT_M - 0.05) / 2, z), (0.03, SEAT_HEIGHT_M - 0.05, 0.03)))
    return meshes.merge(parts)


def _zone_weight(height: np.ndarray, center: float) -> np.ndarray:
    return np.clip(1 - ((height - center) / ZONE_HALF_HEIGHT_M) ** 2, 0, 1) ** 1.5


class Person:
    """One seated person: geometry at any time, plus the truth the sensors are scored on."""

    def __init__(self, config: PersonConfig, floor_y: float, seed: int) -> None:
        self.config = config
        self.breathing = BreathingPattern(config.breathing, seed=seed)
        self._rotation = _yaw_matrix(config.yaw_deg) @ _BODY_TO_WORLD_FACING
        self._origin = np.array([config.lateral_m, floor_y, config.distance_m])
        torso, rigid, forearms = _body_parts(config.scale)
        self._torso_v, torso_t = torso
        self._rigid_v, rigid_t = meshes.merge(rigid + [forearms[side][0] for side in (1, -1)])
        self._triangles = np.vstack([torso_t, rigid_t + len(self._torso_v)]).astype(np.uint32)
        # Forearm vertex ranges in the rigid block, and their elbows (the last two meshes merged).
        n_right, n_left = len(forearms[1][0][0]), len(forearms[-1][0][0])
        end = len(self._rigid_v)
        self._forearms = {1: (slice(end - n_left - n_right, end - n_left), forearms[1][1]),
                          -1: (slice(end - n_left, end), forearms[-1][1])}
        self._chair = chair()
        front = np.clip(-(self._torso_v[:, 2] - (-0.03 - 0.12 * config.scale)) / 0.11, 0, 1) ** 2
        self._chest_w = front * _zone_weight(self._torso_v[:, 1], CHEST_HEIGHT_M * config.scale)
        self._abdomen_w = front * _zone_weight(self._torso_v[:, 1], ABDOMEN_HEIGHT_M * config.scale)
        self._front_z = float(self._torso_v[:, 2].min())
        rng = np.random.default_rng(seed + 104729)
        self._sway_f = rng.uniform(0.03, 0.15, size=(3, 3))
        self._sway_p = rng.uniform(0, 2 * np.pi, size=(3, 3))
        self._sway_a = config.sway_mm * 1e-3 * np.array([0.4, 0.2, 1.0]) / 1.7  # mostly front-back

    @property
    def forward(self) -> np.ndarray:
        """Unit vector (world) the person faces."""
        return self._rotation @ np.array([0.0, 0.0, -1.0])

    def _to_world(self, v: np.ndarray) -> np.ndarray:
        return v @ self._rotation.T + self._origin

    def sway(self, t: float) -> np.ndarray:
        """Involuntary body displacement in the body frame (m)."""
        return self._sway_a * np.sin(2 * np.pi * self._sway_f * t + self._sway_p).sum(axis=1)

    def present(self, t: float) -> bool:
        """Whether the person is in their chair at ``t`` (a person who stood up is not rendered)."""
        return self.config.motion.present(t)

    def _moved(self, v: np.ndarray, t: float) -> np.ndarray:
        """Body-frame points moved by the person's motion (sway, posture) and involuntary sway at ``t``."""
        return self.config.motion.apply(v, t) + self.sway(t)

    def body_mesh(self, t: float) -> tuple[np.ndarray, np.ndarray] | None:
        """World-frame vertices (float32) and triangles (uint32) of the body at time ``t``; None when absent."""
        if not self.present(t):
            return None
        chest, abdomen = float(self.breathing.chest(t)), float(self.breathing.abdomen(t))
        torso = self._torso_v.copy()
        torso[:, 2] -= self._chest_w * chest + self._abdomen_w * abdomen
        rigid = self._rigid_v
        for side, (rows, elbow) in self._forearms.items():
            angle = self.config.motion.forearm_rotation(t, side)
            if angle:
                rigid = rigid.copy() if rigid is self._rigid_v else rigid
                lift = Rotation.from_euler("x", angle).as_matrix()
                rigid[rows] = (rigid[rows] - elbow) @ lift.T + elbow
        v = self._moved(np.vstack([torso, rigid]), t)
        return self._to_world(v).astype(np.float32), self._triangles

    def chair_mesh(self) -> meshes.Mesh:
        v, t = self._chair
        return self._to_world(v), t

    def chest_point(self, t: float) -> np.ndarray:
        """World position of the chest wall's centre, with breathing and sway."""
        local = np.array([0.0, CHEST_HEIGHT_M * self.config.scale, self._front_z])
        local[2] -= float(self.breathing.chest(t))
        return self._to_world(self._moved(local[None, :], t)[0])

    def truth(self, t: float) -> dict[str, float]:
        return {
            "chest_mm": float(self.breathing.chest(t)) * 1e3,
            "abdomen_mm": float(self.breathing.abdomen(t)) * 1e3,
            "rate_bpm": float(self.breathing.rate_bpm(t)),
            "breaths": float(self.breathing.breaths(t)),
        }
