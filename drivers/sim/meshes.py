"""Triangle-mesh primitives as plain numpy arrays, for the ray caster.

Each function returns ``(vertices (N,3) float64, triangles (M,3) int32)`` in a
local frame; callers place them. Kept free of Open3D types so that the per-frame
deformation of breathing bodies is a cheap numpy operation.
"""

from __future__ import annotations

import numpy as np

Mesh = tuple[np.ndarray, np.ndarray]


def merge(meshes: list[Mesh]) -> Mesh:
    verts, tris, base = [], [], 0
    for v, t in meshes:
        verts.append(v)
        tris.append(t + base)
        base += len(v)
    return np.concatenate(verts), np.concatenate(tris).astype(np.int32)


def box(center: tuple[float, float, float], size: tuple[float, float, float]) -> Mesh:
    c, h = np.asarray(center, float), np.asarray(size, float) / 2
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    faces = np.array(
        [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
         [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]],
        np.int32,
    )
    return c + corners * h, faces


def _grid_triangles(rows: int, cols: int, wrap: bool) -> np.ndarray:
    """Triangles joining a rows×cols vertex grid (columns wrapping around if ``wrap``)."""
    tris = []
    ncol = cols if wrap else cols - 1
    for r in range(rows - 1):
        for c in range(ncol):
            a, b = r * cols + c, r * cols + (c + 1) % cols
            tris += [[a, b, a + cols], [b, b + cols, a + cols]]
    return np.asarray(tris, np.int32)


def tube(
    heights: np.ndarray,
    half_widths: np.ndarray,
    half_depths: np.ndarray,
    segments: int = 48,
    exponent: float = 2.5,
    center_z: float = 0.0,
) -> Mesh:
    """A closed vertical tube of superellipse cross-sections (a torso).

    Local frame: x across, y up, z front–back. ``exponent`` > 2 squares the
    section off as a human torso is.
    """
    theta = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    c, s = np.cos(theta), np.sin(theta)
    e = 2.0 / exponent
    ux, uz = np.sign(c) * np.abs(c) ** e, np.sign(s) * np.abs(s) ** e
    rings = [
        np.stack([hw * ux, np.full(segments, h), center_z + hd * uz], axis=1)
        for h, hw, hd in zip(heights, half_widths, half_depths)
    ]
    verts = np.concatenate(rings)
    tris = _grid_triangles(len(heights), segments, wrap=True)
    bottom, top = len(verts), len(verts) + 1
    verts = np.vstack([verts, [0, heights[0], center_z], [0, heights[-1], center_z]])
    last = (len(heights) - 1) * segments
    caps = [[bottom, (i + 1) % segments, i] for i in range(segments)]
    caps += [[top, last + i, last + (i + 1) % segments] for i in range(segments)]
    return verts, np.vstack([tris, np.asarray(caps, np.int32)])


def cylinder(p0: tuple[float, float, float], p1: tuple[float, float, float], radius: float, segments: int = 16) -> Mesh:
    """A closed cylinder from ``p0`` to ``p1`` (a limb)."""
    a, b = np.asarray(p0, float), np.asarray(p1, float)
    axis = b - a
    length = np.linalg.norm(axis)
    w = axis / length
    helper = np.array([1.0, 0, 0]) if abs(w[0]) < 0.9 else np.array([0, 1.0, 0])
    u = np.cross(w, helper)
    u /= np.linalg.norm(u)
    v = np.cross(w, u)
    theta = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    ring = radius * (np.outer(np.cos(theta), u) + np.outer(np.sin(theta), v))
    verts = np.vstack([a + ring, b + ring, a, b])
    tris = _grid_triangles(2, segments, wrap=True)
    ca, cb = 2 * segments, 2 * segments + 1
    caps = [[ca, (i + 1) % segments, i] for i in range(segments)]
    caps += [[cb, segments + i, segments + (i + 1) % segments] for i in range(segments)]
    return verts, np.vstack([tris, np.asarray(caps, np.int32)])


def ellipsoid(center: tuple[float, float, float], radii: tuple[float, float, float], rings: int = 14, segments: int = 20) -> Mesh:
    """A UV ellipsoid (a head)."""
    phi = np.linspace(0, np.pi, rings)
    theta = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    sp, cp = np.sin(phi)[:, None], np.cos(phi)[:, None]
    x = sp * np.cos(theta)[None, :]
    y = np.repeat(cp, segments, axis=1)
    z = sp * np.sin(theta)[None, :]
    verts = np.stack([x, y, z], axis=-1).reshape(-1, 3) * np.asarray(radii) + np.asarray(center)
    return verts, _grid_triangles(rings, segments, wrap=True)
