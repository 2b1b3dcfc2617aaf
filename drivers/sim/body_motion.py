"""What a seated person does besides breathing: sway, posture shifts, arm movements, leaving the chair.

The paper's participants sit still; real ones do not. A relaxed seated person
sways by a few centimetres (sideways and fore-aft, at a few hundredths to a
few tenths of a hertz), shifts their posture now and then (slides back on the
seat, leans), moves an arm (scratches, rests a hand on a thigh) and may stand
up and come back. Each is a rigid motion of the body, or of one forearm, in
the body frame (x right, y up, z back; see :mod:`drivers.sim.people`), so the
breathing of the chest wall stays what it is and the truth stays exact.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation


@dataclass(frozen=True)
class Sway:
    """Whole-body sway: sinusoids sideways (x) and fore-aft (z), metres and hertz."""

    lateral_m: float = 0.0
    fore_aft_m: float = 0.0
    frequency_hz: float = 0.05
    phase_rad: float = 0.0

    def offset(self, t: float) -> np.ndarray:
        w = 2 * np.pi * self.frequency_hz * t + self.phase_rad
        # Fore-aft at a slightly different frequency: the two are not one rigid ellipse.
        return np.array([self.lateral_m * np.sin(w), 0.0, self.fore_aft_m * np.sin(1.31 * w + 0.7)])


@dataclass(frozen=True)
class PostureShift:
    """From ``at_s`` on, over ``ramp_s``, the body moves by (dx, dz) metres and leans back by ``lean_deg``."""

    at_s: float
    dx_m: float = 0.0
    dz_m: float = 0.0
    lean_deg: float = 0.0
    ramp_s: float = 1.5

    def share(self, t: float) -> float:
        """How far the shift has gone at ``t`` (0–1, smooth)."""
        x = np.clip((t - self.at_s) / self.ramp_s, 0.0, 1.0)
        return float(x * x * (3 - 2 * x))


@dataclass(frozen=True)
class ArmMovement:
    """One forearm lifts about its elbow by ``angle_deg`` and back, over ``duration_s`` from ``at_s``."""

    at_s: float
    duration_s: float = 3.0
    side: int = 1
    """+1 the person's right arm, −1 the left."""
    angle_deg: float = 45.0

    def angle_rad(self, t: float) -> float:
        x = (t - self.at_s) / self.duration_s
        return float(np.deg2rad(self.angle_deg) * np.sin(np.pi * x) ** 2) if 0.0 < x < 1.0 else 0.0


@dataclass(frozen=True)
class Absence:
    """The person is out of the chair (out of view) from ``leave_s`` to ``back_s``."""

    leave_s: float
    back_s: float

    def absent(self, t: float) -> bool:
        return self.leave_s <= t < self.back_s


HIP_HEIGHT_M = 0.50
"""Leaning pivots about the hips (body frame y), just above the seat."""


@dataclass(frozen=True)
class BodyMotion:
    """Everything one person does over a trial besides breathing."""

    sway: Sway = Sway()
    posture: tuple[PostureShift, ...] = ()
    arms: tuple[ArmMovement, ...] = ()
    absences: tuple[Absence, ...] = ()

    def present(self, t: float) -> bool:
        return not any(a.absent(t) for a in self.absences)

    def body_transform(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Rotation (3×3) and translation of the whole body at ``t``, body frame: v ↦ R (v − hip) + hip + d."""
        offset = self.sway.offset(t)
        lean = 0.0
        for shift in self.posture:
            s = shift.share(t)
            offset = offset + s * np.array([shift.dx_m, 0.0, shift.dz_m])
            lean += s * shift.lean_deg
        # Leaning back tips the head towards +z (backward): a rotation about the body's x axis.
        rotation = Rotation.from_euler("x", lean, degrees=True).as_matrix()
        return rotation, offset

    def apply(self, v: np.ndarray, t: float) -> np.ndarray:
        """Body-frame vertices moved rigidly by sway and posture at ``t``."""
        rotation, offset = self.body_transform(t)
        hip = np.array([0.0, HIP_HEIGHT_M, 0.0])
        return (v - hip) @ rotation.T + hip + offset

    def forearm_rotation(self, t: float, side: int) -> float:
        """Lift angle (rad) of one forearm at ``t``."""
        return sum(a.angle_rad(t) for a in self.arms if a.side == side)


def random_body_motion(rng: np.random.Generator, duration_s: float, sway_m: tuple[float, float] = (0.01, 0.04),
                       posture_shifts: int = 1, arm_movements: int = 1) -> BodyMotion:
    """A plausible seated person: sway of a few cm at 0.02–0.12 Hz, posture shifts and arm movements at
    random times, all drawn from ``rng`` (so one seed is one trial)."""
    sway = Sway(lateral_m=float(rng.uniform(*sway_m)), fore_aft_m=float(rng.uniform(*sway_m)),
                frequency_hz=float(rng.uniform(0.02, 0.12)), phase_rad=float(rng.uniform(0, 2 * np.pi)))
    posture = tuple(PostureShift(at_s=float(rng.uniform(0.2, 0.8) * duration_s), dx_m=float(rng.uniform(-0.04, 0.04)),
                                 dz_m=float(rng.uniform(-0.03, 0.05)), lean_deg=float(rng.uniform(-4, 6)))
                    for _ in range(posture_shifts))
    arms = tuple(ArmMovement(at_s=float(rng.uniform(0.1, 0.85) * duration_s), duration_s=float(rng.uniform(2, 5)),
                             side=int(rng.choice([-1, 1])), angle_deg=float(rng.uniform(25, 60)))
                 for _ in range(arm_movements))
    return BodyMotion(sway=sway, posture=posture, arms=arms)
