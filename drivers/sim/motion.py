"""Where the device is: the robot base's trajectory plus gimbal wobble and vibration.

World frame = the camera's optical frame at its nominal position at t = 0
(x right, y down, z forward). The base moves along z; positive z is toward the
scene. ``pose(t)`` returns the 4×4 world-from-device transform.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Protocol

import numpy as np


class DeviceMotion(Protocol):
    def pose(self, t: float) -> np.ndarray:
        """4×4 world-from-device transform at true time ``t``."""
        ...


def _rotation_xy(pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """Rotation about the camera's x (pitch) then y (yaw) axis."""
    cp, sp, cy, sy = np.cos(pitch_rad), np.sin(pitch_rad), np.cos(yaw_rad), np.sin(yaw_rad)
    rx = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    return ry @ rx


@dataclass(frozen=True)
class Disturbance:
    """Gimbal wobble (slow rotation, degrees) and chassis vibration (fast translation, mm).

    A gimbal holds the camera steady to a fraction of a degree; what remains is
    a slow wobble. Wheels on a floor shake the chassis while it moves, so the
    vibration scales with speed.
    """

    wobble_deg: float = 0.2
    vibration_mm: float = 0.3
    seed: int = 0

    def _terms(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        rng = np.random.default_rng(self.seed + 7919)
        freqs = rng.uniform(0.15, 0.8, size=(2, 3))  # wobble: pitch and yaw, 3 sinusoids each
        phases = rng.uniform(0, 2 * np.pi, size=(2, 3))
        vib = rng.uniform(4.0, 15.0, size=(3, 3))  # vibration: x, y, z, 3 sinusoids each
        return freqs, phases, vib

    def apply(self, t: float, base: np.ndarray, speed_m_s: float) -> np.ndarray:
        freqs, phases, vib = self._terms()
        amp = np.deg2rad(self.wobble_deg) / 1.8
        pitch, yaw = (amp * np.sin(2 * np.pi * freqs[i] * t + phases[i]).sum() for i in range(2))
        shake = min(abs(speed_m_s) / 0.2, 1.5) * self.vibration_mm * 1e-3 / 1.8
        offset = shake * np.sin(2 * np.pi * vib * t + phases.sum()).sum(axis=1)
        out = base.copy()
        out[:3, :3] = base[:3, :3] @ _rotation_xy(pitch, yaw)
        out[:3, 3] = base[:3, 3] + offset
        return out


def _base_pose(z_m: float, yaw_rad: float = 0.0, x_m: float = 0.0) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = _rotation_xy(0.0, yaw_rad)
    pose[0, 3] = x_m
    pose[2, 3] = z_m
    return pose


def _triangle_wave(t: float, speed_m_s: float, span_m: float) -> float:
    """Position going 0 → span → 0 … at a constant speed (a slow drift that reverses at the ends)."""
    if speed_m_s <= 0 or span_m <= 0:
        return 0.0
    phase = (t * speed_m_s) % (2 * span_m)
    return phase if phase <= span_m else 2 * span_m - phase


@dataclass(frozen=True)
class Wander:
    """What an imperfectly aligned base (or a hand) adds to the motion along the axis: a slow sideways drift
    and a yaw oscillation. Sideways drift slides the people across the image, which the paper's set-up
    never does; yaw turns the optical axis away from the people's normal."""

    lateral_m_s: float = 0.0
    lateral_span_m: float = 0.3
    yaw_deg: float = 0.0
    """Amplitude of the base's yaw oscillation."""
    yaw_period_s: float = 20.0

    def offset(self, t: float) -> tuple[float, float]:
        """Sideways position (m, world x, from 0 at t = 0 out to the span and back) and yaw (rad) at ``t``."""
        x = _triangle_wave(max(t, 0.0), self.lateral_m_s, self.lateral_span_m)
        yaw = np.deg2rad(self.yaw_deg) * np.sin(2 * np.pi * t / self.yaw_period_s) if self.yaw_deg else 0.0
        return float(x), float(yaw)


@dataclass(frozen=True)
class BackAndForth:
    """The paper's motion: back and forth along the optical axis at a set speed.

    The base starts at its nominal position (z = 0), backs away by ``span_m``
    and returns, repeatedly, with a trapezoidal speed profile limited by
    ``accel_m_s2``. It never comes closer to the people than the nominal
    distance, which is also the trial's stated distance.
    """

    speed_m_s: float
    span_m: float = 0.5
    accel_m_s2: float = 0.5
    disturbance: Disturbance = Disturbance()
    wander: Wander = Wander()
    """Sideways drift and yaw on top of the axial motion (none by default: the paper's set-up)."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.speed_m_s <= 0.5:
            raise ValueError(f"speed {self.speed_m_s} m/s outside 0–0.5")
        if self.span_m <= 0 or self.accel_m_s2 <= 0:
            raise ValueError("span and acceleration must be positive")

    def _leg(self) -> tuple[float, float, float]:
        """Peak speed, ramp time and total time of one leg over the span."""
        v, a, L = self.speed_m_s, self.accel_m_s2, self.span_m
        if v * v / a > L:  # never reaches the set speed: triangular profile
            v = float(np.sqrt(L * a))
        ramp = v / a
        return v, ramp, L / v + ramp

    def position(self, t: float) -> tuple[float, float]:
        """Base z (m, ≤ 0) and signed velocity (m/s) at time ``t``."""
        if self.speed_m_s == 0.0 or t <= 0.0:
            return 0.0, 0.0
        v, ramp, leg = self._leg()
        n, tau = divmod(t, leg)
        if tau < ramp:
            s, u = 0.5 * self.accel_m_s2 * tau**2, self.accel_m_s2 * tau
        elif tau < leg - ramp:
            s, u = 0.5 * v * ramp + v * (tau - ramp), v
        else:
            rem = leg - tau
            s, u = self.span_m - 0.5 * self.accel_m_s2 * rem**2, self.accel_m_s2 * rem
        away = int(n) % 2 == 0
        return (-s, -u) if away else (-(self.span_m - s), u)

    def pose(self, t: float) -> np.ndarray:
        z, vel = self.position(t)
        x, yaw = self.wander.offset(t)
        return self.disturbance.apply(t, _base_pose(z, yaw, x), max(abs(vel), self.wander.lateral_m_s))


class CommandedBase:
    """A device trajectory written by the robot-base simulator as it drives.

    The simulator calls :meth:`set_position` from its physics tick; renderers
    read :meth:`pose` from other threads, so the history is guarded by a lock.
    Before the first sample the base is at its start; after the last it holds.
    """

    def __init__(self, disturbance: Disturbance = Disturbance(), max_samples: int = 1_000_000) -> None:
        self.disturbance = disturbance
        self._lock = threading.Lock()
        self._t: list[float] = []
        self._z: list[float] = []
        self._yaw: list[float] = []
        self._max = max_samples

    def set_position(self, t: float, z_m: float, yaw_rad: float = 0.0) -> None:
        with self._lock:
            if self._t and t < self._t[-1]:
                raise ValueError(f"time went backwards: {t} < {self._t[-1]}")
            self._t.append(float(t))
            self._z.append(float(z_m))
            self._yaw.append(float(yaw_rad))
            if len(self._t) > self._max:
                del self._t[: self._max // 2], self._z[: self._max // 2], self._yaw[: self._max // 2]

    def position(self, t: float) -> tuple[float, float]:
        """Base z (m) and velocity (m/s) at ``t`` from the recorded history."""
        with self._lock:
            if not self._t:
                return 0.0, 0.0
            ts, zs = np.asarray(self._t), np.asarray(self._z)
        z = float(np.interp(t, ts, zs))
        i = int(np.clip(np.searchsorted(ts, t), 1, max(len(ts) - 1, 1)))
        vel = 0.0 if len(ts) < 2 else float((zs[i] - zs[i - 1]) / max(ts[i] - ts[i - 1], 1e-9))
        return z, vel

    def yaw(self, t: float) -> float:
        with self._lock:
            if not self._t:
                return 0.0
            return float(np.interp(t, self._t, self._yaw))

    def pose(self, t: float) -> np.ndarray:
        z, vel = self.position(t)
        return self.disturbance.apply(t, _base_pose(z, self.yaw(t)), vel)


class Stationary:
    """A device that does not move (with an optional gimbal wobble)."""

    def __init__(self, disturbance: Disturbance = Disturbance(vibration_mm=0.0)) -> None:
        self.disturbance = disturbance

    def pose(self, t: float) -> np.ndarray:
        return self.disturbance.apply(t, np.eye(4), 0.0)
