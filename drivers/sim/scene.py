"""One physical scene that every simulated device reads.

People breathing on chairs in a furnished room, and a device whose pose comes
from a motion source (scripted, or driven by the robot-base simulator).
``Scene.render`` ray-casts what a depth sensor would see at a time ``t`` and
returns it with the per-frame ground truth. Everything is deterministic from
the seed: the same scene and time always give the same frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import open3d as o3d

from drivers.sim.motion import BackAndForth, DeviceMotion, Stationary
from drivers.sim.people import CHEST_HEIGHT_M, Person, PersonConfig
from drivers.sim.props import Prop
from drivers.sim.room import RoomConfig, room_mesh
from drivers.sim.sensors import SensorModel

MAX_PEOPLE = 254  # instance labels are uint8, 0 is background


@dataclass
class SceneConfig:
    people: list[PersonConfig] = field(default_factory=lambda: [PersonConfig()])
    motion: DeviceMotion | None = None
    """None: a stationary device."""
    seed: int = 0
    camera_height_m: float = 0.85
    """Height of the optical centre above the floor (an L515 on a gimbal on a small base)."""
    room: RoomConfig = field(default_factory=RoomConfig)
    radar_position: np.ndarray | None = None
    """World position of the UWB radar; None: beside the first person, outside the LiDAR's view."""
    props: list[Prop] = field(default_factory=list)
    """Person-sized non-people near the participants (a coat on a chair, a plant)."""


@dataclass
class RenderedFrame:
    t: float
    depth_m: np.ndarray
    """float32 (H, W) metres, 0 where the sensor returns nothing."""
    instances: np.ndarray
    """uint8 (H, W): 0 background, i + 1 where person i is the first surface hit."""
    world_from_device: np.ndarray
    truth: list[dict[str, Any]]


def default_radar_position(people: list[Person], camera_height_m: float) -> np.ndarray:
    """Beside and in front of the first person, facing them (paper Fig. 9)."""
    chest = people[0].chest_point(0.0) if people else np.array([0, 0, 2.0])
    return chest + np.array([-0.8, 0.0, -1.0])


class Scene:
    def __init__(self, config: SceneConfig) -> None:
        if len(config.people) > MAX_PEOPLE:
            raise ValueError(f"at most {MAX_PEOPLE} people")
        self.config = config
        self.floor_y = config.camera_height_m
        self.people = [Person(p, self.floor_y, seed=config.seed * 1000 + i) for i, p in enumerate(config.people)]
        self.motion: DeviceMotion = config.motion if config.motion is not None else Stationary()
        self.radar_position = (
            np.asarray(config.radar_position, float)
            if config.radar_position is not None
            else default_radar_position(self.people, config.camera_height_m)
        )
        far = max((p.distance_m for p in config.people), default=2.0)
        static = ([room_mesh(config.room, self.floor_y, far)] + [p.chair_mesh() for p in self.people]
                  + [prop.mesh(self.floor_y) for prop in config.props])
        self._static = o3d.t.geometry.RaycastingScene()
        for v, tri in static:
            self._static.add_triangles(
                o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(tri.astype(np.uint32))
            )
        self._ray_cache: dict[tuple, np.ndarray] = {}

    # -- geometry ---------------------------------------------------------------------------
    def _camera_rays(self, sensor: SensorModel) -> tuple[np.ndarray, np.ndarray]:
        """Per-pixel ray directions in the camera frame, z = 1 (so hit distance = depth), and their
        lengths (which a rotation keeps: the incidence angle needs no per-frame norm)."""
        key = (sensor.width, sensor.height, sensor.fx, sensor.fy, sensor.cx, sensor.cy)
        if key not in self._ray_cache:
            u, v = np.meshgrid(np.arange(sensor.width), np.arange(sensor.height))
            d = np.stack([(u - sensor.cx) / sensor.fx, (v - sensor.cy) / sensor.fy, np.ones_like(u, float)], -1)
            d = d.reshape(-1, 3)
            self._ray_cache[key] = (d, np.linalg.norm(d, axis=1))
        return self._ray_cache[key]

    @staticmethod
    def _rotate(dirs: np.ndarray, rotation: np.ndarray) -> np.ndarray:
        """``dirs @ rotation.T`` without BLAS: a (N, 3) × (3, 3) product is memory-bound, and BLAS
        threads spinning for it cost more CPU than the ray casting on a busy machine; this also
        gives the same bits whatever the BLAS and its thread count (the render worker must match)."""
        out = dirs[:, 0:1] * rotation[:, 0]
        out += dirs[:, 1:2] * rotation[:, 1]
        out += dirs[:, 2:3] * rotation[:, 2]
        return out

    def _cast(self, scene: o3d.t.geometry.RaycastingScene, origin: np.ndarray, dirs: np.ndarray) -> dict:
        rays = np.empty((len(dirs), 6), np.float32)
        rays[:, :3] = origin
        rays[:, 3:] = dirs
        return scene.cast_rays(o3d.core.Tensor(rays), nthreads=0)

    @staticmethod
    def _footprint(vertices: list[np.ndarray], pose: np.ndarray, sensor: SensorModel) -> np.ndarray | None:
        """Pixels (flat indices) whose rays can hit the given world vertices: their projected bounding box."""
        pts = np.vstack(vertices) - pose[:3, 3]
        cam = pts @ pose[:3, :3]
        front = cam[:, 2] > 0.05
        if not front.any():
            return None
        cam = cam[front]
        u = cam[:, 0] / cam[:, 2] * sensor.fx + sensor.cx
        v = cam[:, 1] / cam[:, 2] * sensor.fy + sensor.cy
        u0, u1 = int(np.clip(np.floor(u.min()) - 2, 0, sensor.width)), int(np.clip(np.ceil(u.max()) + 3, 0, sensor.width))
        v0, v1 = int(np.clip(np.floor(v.min()) - 2, 0, sensor.height)), int(np.clip(np.ceil(v.max()) + 3, 0, sensor.height))
        if u1 <= u0 or v1 <= v0:
            return None
        uu, vv = np.meshgrid(np.arange(u0, u1), np.arange(v0, v1))
        return (vv * sensor.width + uu).ravel()

    def render(self, sensor: SensorModel, t: float, ideal: bool = False,
               pose: np.ndarray | None = None) -> RenderedFrame:
        """What ``sensor`` sees at true time ``t`` (ideal = no noise, dropouts or flying pixels).

        ``pose`` (world from device) overrides the motion's pose at ``t``: a render process
        gets the pose from the parent, whose motion the robot-base simulator drives live.
        """
        pose = self.motion.pose(t) if pose is None else np.asarray(pose, float)
        cam_dirs, lengths = self._camera_rays(sensor)
        dirs = self._rotate(cam_dirs, pose[:3, :3])
        origin = pose[:3, 3]
        hit_static = self._cast(self._static, origin, dirs)
        depth = hit_static["t_hit"].numpy()
        normals = hit_static["primitive_normals"].numpy()
        labels = np.zeros(len(dirs), np.uint8)
        bodies = [(i, mesh) for i, person in enumerate(self.people) if (mesh := person.body_mesh(t)) is not None]
        pixels = self._footprint([v for _, (v, _) in bodies], pose, sensor) if bodies else None
        if pixels is not None:
            # Only the rays that can reach a person are cast against the (rebuilt) body meshes.
            dynamic = o3d.t.geometry.RaycastingScene()
            lut = np.zeros(len(self.people) + 2, np.uint8)
            for i, (v, tri) in bodies:
                lut[dynamic.add_triangles(o3d.core.Tensor(v), o3d.core.Tensor(tri))] = i + 1
            hit = self._cast(dynamic, origin, dirs[pixels])
            t_dyn = hit["t_hit"].numpy()
            closer = t_dyn < depth[pixels]
            geom = np.clip(hit["geometry_ids"].numpy(), 0, len(lut) - 1)
            near = pixels[closer]
            labels[near] = lut[geom[closer]]
            depth[near] = t_dyn[closer]
            normals[near] = hit["primitive_normals"].numpy()[closer]
        depth = np.where(np.isfinite(depth), depth, 0.0).astype(np.float32)
        shape = (sensor.height, sensor.width)
        depth, labels = depth.reshape(shape), labels.reshape(shape)
        if not ideal:
            cos_inc = (np.abs(np.einsum("ij,ij->i", dirs, normals)) / lengths).reshape(shape)
            cos_inc = np.where(np.isfinite(cos_inc), cos_inc, 1.0)
            depth = sensor.corrupt(depth, cos_inc, self._frame_rng(sensor, t))
        return RenderedFrame(t=t, depth_m=depth, instances=labels, world_from_device=pose, truth=self.truth(t, labels))

    def _frame_rng(self, sensor: SensorModel, t: float) -> np.random.Generator:
        return np.random.default_rng([self.config.seed, int(round(t * 1e6)) & 0xFFFFFFFF, sensor.width])

    # -- truth ------------------------------------------------------------------------------
    def truth(self, t: float, labels: np.ndarray | None = None) -> list[dict[str, Any]]:
        out = []
        for i, person in enumerate(self.people):
            item: dict[str, Any] = {"id": i, "pseudonym": person.config.pseudonym, **person.truth(t)}
            if labels is not None:
                vs, us = np.nonzero(labels == i + 1)
                item["bbox_px"] = [int(us.min()), int(vs.min()), int(us.max()), int(vs.max())] if len(us) else None
                item["pixels"] = int(len(us))
            out.append(item)
        return out


def scene_for_trial(
    distance_m: float = 2.0,
    speed_m_s: float = 0.2,
    people: int = 1,
    rate_bpm: float | None = None,
    seed: int = 0,
    span_m: float = 0.5,
) -> Scene:
    """The paper's standard set-ups: one person facing the device, or two at the same distance
    (the second seated sideways, as in the multi-person trial)."""
    from drivers.sim.breathing import BreathingConfig
    from drivers.sim.motion import Disturbance

    rng = np.random.default_rng(seed)
    configs = []
    for i in range(people):
        rate = rate_bpm if rate_bpm is not None else float(rng.uniform(10, 22))
        depth_mm = float(rng.uniform(4, 10))
        lateral = 0.0 if people == 1 else (i - (people - 1) / 2) * 0.9
        configs.append(
            PersonConfig(
                pseudonym=f"S{i + 1:02d}",
                distance_m=distance_m,
                lateral_m=lateral,
                yaw_deg=0.0 if (people == 1 or i == 1) else 60.0,
                breathing=BreathingConfig(rate_bpm=rate, chest_pp_mm=depth_mm),
            )
        )
    motion = BackAndForth(speed_m_s, span_m=span_m, disturbance=Disturbance(seed=seed)) if speed_m_s > 0 else None
    return Scene(SceneConfig(people=configs, motion=motion, seed=seed))


__all__ = ["Scene", "SceneConfig", "RenderedFrame", "scene_for_trial", "CHEST_HEIGHT_M"]
