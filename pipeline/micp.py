"""Weighted point-to-plane ICP: the solver behind both ICP and Masked ICP (MICP).

The paper (II.C-E, eq. 1-4) registers each frame's person cloud ``Q_t`` onto the
first frame's cloud ``P`` (the reference, with normals ``n_p``) by minimising

    E(T) = sum over pairs (p, q) of ((p - T q) . n_p * w_p)^2        (eq. 3)

with ``w_p = 1`` for plain ICP (eq. 1) and ``w_p = 0.2`` inside the chest/abdomen
RoI for MICP.  The weight sits *inside* the square, as in eq. 3, so a RoI
weight of 0.2 scales those residuals' influence by 0.04.  Open3D's ICP has no
per-point weights, so this module implements the Gauss-Newton step itself and
runs plain ICP through the very same code with all weights 1: the two results
then differ only in the weights, which is what makes their difference the
respiration signal.

Sign convention: :func:`register` returns ``T`` with ``T @ q ~= p``, i.e. the
transform that maps the *current* frame into the *reference* frame (Open3D's
``registration_icp(source=Q_t, target=P)`` convention).  If the device moves
toward the person by ``d`` along the optical axis, the person appears ``d``
closer, so ``translation_z == +d``; if the chest moves toward the camera, ICP's
``translation_z`` rises by a fraction of that while MICP's barely moves.

Correspondences are exact nearest neighbours within ``max_correspondence_m``,
found at each solver's *own* current transform (the same rule as Open3D, whose
point-to-plane result the tests reproduce to micrometres with all weights 1).
:func:`register_pair` runs ICP and MICP in lockstep; they share the reference's
nanoflann index and normals, the thinned source, and a cache of *certified*
nearest-neighbour candidates (see :class:`_NearestNeighbours`), which returns
exactly what a fresh tree search would, so the two remain two distinct
optimisations that differ only in the weights.

Speed (``rig bench micp``, :mod:`rig.bench.micp`): per frame the cost is one tree search of the
thinned source (``max_source_points``, 2000) plus a few thousand-point passes
per iteration; warm start from the previous frame's transform, or better from
:func:`constant_velocity_init`.  The passes are compiled with numba when it is
installed (a dependency in pyproject.toml); otherwise the same formulas run
in numpy, about 3x slower per iteration.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from pipeline import grid_knn
from rig.errors import RigError

try:  # optional accelerator of the per-iteration arithmetic; same results without it, about 3x slower
    import numba
except ImportError:  # pragma: no cover - exercised where numba is absent
    numba = None

# The 6x6 normal equations of a person cloud have a condition number of
# 1e2-1e5 (rotation columns carry the 1-4 m lever arm); a plane or a line
# leaves a direction unconstrained and drives it past this.
_MAX_CONDITION = 1e10
# Fewer points than this cannot be a person cloud (and 6 are needed for 6 DOF).
_MIN_CLOUD_POINTS = 10


# --------------------------------------------------------------------------
# Configuration and results
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class RobustKernel:
    """An M-estimator that down-weights large point-to-plane residuals.

    Residue that statistical outlier removal leaves (background pixels at the
    silhouette, flying pixels) produces residuals of centimetres; Tukey gives
    them zero weight, Huber a weight falling as ``scale/|r|``.  The kernel acts
    on the geometric residual ``(T q - p) . n_p``, not on the RoI-weighted one,
    because whether a pair is an outlier does not depend on where it lies.
    The weight formulas are Open3D's ``TukeyLoss``/``HuberLoss``.
    """

    kind: Literal["huber", "tukey"]
    scale_m: float

    def __post_init__(self) -> None:
        if self.kind not in ("huber", "tukey"):
            raise RigError(f"robust_kernel.kind: expected 'huber' or 'tukey', got {self.kind!r}")
        if not (math.isfinite(self.scale_m) and self.scale_m > 0):
            raise RigError(f"robust_kernel.scale_m: expected a positive length in metres, got {self.scale_m!r}")


@dataclass(frozen=True)
class ICPConfig:
    """Settings of one registration; the defaults suit 320x240 L515 person clouds at 1-4 m."""

    max_correspondence_m: float = 0.05  # pairs farther apart are not correspondences
    max_iterations: int = 30
    # Converged when the last update moved no source point farther than this
    # (translation plus rotation times the cloud's reach from the camera).
    tolerance_m: float = 1e-5
    normal_radius_m: float = 0.05  # reference normals: neighbours within this radius ...
    normal_k: int = 30  # ... at most this many
    robust_kernel: RobustKernel | None = None  # None: plain least squares, as the paper (Open3D default)
    # The source is thinned to at most this many points (evenly over its index
    # order, so depth-image order gives an even spread; the same points for ICP
    # and MICP).  2000 points keep ICP+MICP near 3 ms a frame and the
    # translation's noise near 0.05 mm at 2 mm depth noise.  None: use all.
    max_source_points: int | None = 2000
    min_correspondences: int = 30  # fewer inliers than this is a lost track, not a registration

    def __post_init__(self) -> None:
        positive = {
            "max_correspondence_m": self.max_correspondence_m,
            "normal_radius_m": self.normal_radius_m,
        }
        for name, value in positive.items():
            if not (math.isfinite(value) and value > 0):
                raise RigError(f"ICPConfig.{name}: expected a positive number, got {value!r}")
        if not (math.isfinite(self.tolerance_m) and self.tolerance_m >= 0):
            raise RigError(f"ICPConfig.tolerance_m: expected a non-negative number, got {self.tolerance_m!r}")
        if self.max_iterations < 1:
            raise RigError(f"ICPConfig.max_iterations: expected >= 1, got {self.max_iterations}")
        if self.normal_k < 3:
            raise RigError(f"ICPConfig.normal_k: expected >= 3 neighbours, got {self.normal_k}")
        if self.max_source_points is not None and self.max_source_points < _MIN_CLOUD_POINTS:
            raise RigError(
                f"ICPConfig.max_source_points: expected None or >= {_MIN_CLOUD_POINTS}, got {self.max_source_points}"
            )
        if self.min_correspondences < 6:
            raise RigError(f"ICPConfig.min_correspondences: expected >= 6 (six unknowns), got {self.min_correspondences}")


@dataclass
class RegistrationResult:
    """Outcome of one registration; ``transform @ q ~= p`` (current frame -> reference frame).

    ``fitness`` (inlier fraction of the source points used) and ``inlier_rmse``
    (RMS Euclidean distance of the inlier pairs) follow Open3D's definitions and
    are measured at the correspondences of the last iteration.
    """

    transform: np.ndarray  # (4, 4)
    fitness: float
    inlier_rmse: float
    iterations: int
    converged: bool

    @property
    def translation(self) -> np.ndarray:
        """oo' of eq. 2, metres, in the reference camera frame."""
        return self.transform[:3, 3].copy()

    @property
    def translation_z(self) -> float:
        """oo' along the optical axis; +d when the device moved d toward the scene."""
        return float(self.transform[2, 3])

    @property
    def rotation_deg(self) -> float:
        """Angle of the rotation part, degrees."""
        cos_angle = (np.trace(self.transform[:3, :3]) - 1.0) / 2.0
        return math.degrees(math.acos(min(1.0, max(-1.0, cos_angle))))


@dataclass
class PairResult:
    """ICP and MICP of one frame against the same reference."""

    icp: RegistrationResult
    micp: RegistrationResult
    nn_queries: int = 0  # source points sent to the nearest-neighbour index (both solvers), a cost measure

    @property
    def z_difference_m(self) -> float:
        """ICP minus MICP translation along z: the RoI (respiration) motion.

        Eq. 4 of the paper subtracts absolute values, ``|icp_z| - |micp_z|``;
        that equals this signed difference (up to the sign of the device's
        offset) whenever both share a sign, and unlike it stays linear when the
        device passes through its starting position, so the caller decides.
        """
        return self.icp.translation_z - self.micp.translation_z


# --------------------------------------------------------------------------
# Reference cloud
# --------------------------------------------------------------------------


def _as_points(points: np.ndarray, what: str) -> np.ndarray:
    """Validate an (N, 3) finite cloud and return it as C-contiguous float64."""
    array = np.asarray(points, dtype=np.float64)
    if array.ndim != 2 or array.shape[1] != 3:
        raise RigError(f"{what}: expected an (N, 3) array of points, got shape {array.shape}")
    if array.shape[0] < _MIN_CLOUD_POINTS:
        raise RigError(f"{what}: {array.shape[0]} points, need at least {_MIN_CLOUD_POINTS}")
    finite = np.isfinite(array).all(axis=1)
    if not finite.all():
        row = int(np.flatnonzero(~finite)[0])
        raise RigError(f"{what}: point {row} is not finite ({array[row].tolist()}); drop invalid depth pixels first")
    return np.ascontiguousarray(array)


def _as_weights(weights: np.ndarray | None, count: int) -> np.ndarray:
    """Validate per-reference-point weights (default: all 1, i.e. plain ICP)."""
    if weights is None:
        return np.ones(count)
    array = np.asarray(weights, dtype=np.float64)
    if array.shape != (count,):
        raise RigError(f"weights: expected shape ({count},) to match the reference points, got {array.shape}")
    bad = ~np.isfinite(array) | (array < 0)
    if bad.any():
        index = int(np.flatnonzero(bad)[0])
        raise RigError(f"weights: weight {index} is {float(array[index])}; weights must be finite and >= 0")
    if not (array > 0).any():
        raise RigError("weights: all weights are 0, so no point constrains the registration")
    return array


def _estimate_normals(points: np.ndarray, config: ICPConfig, sensor_origin: np.ndarray) -> np.ndarray:
    """Unit normals by local PCA (Open3D), oriented toward the sensor.

    Orientation does not change a squared point-to-plane residual; it is fixed
    only so that normals are reproducible and readable.
    """
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=config.normal_radius_m, max_nn=config.normal_k))
    cloud.orient_normals_towards_camera_location(sensor_origin)
    return np.asarray(cloud.normals).copy()


def _as_normals(normals: np.ndarray, count: int) -> np.ndarray:
    """Validate caller-supplied normals and normalise them to unit length."""
    array = np.asarray(normals, dtype=np.float64)
    if array.shape != (count, 3):
        raise RigError(f"normals: expected shape ({count}, 3) to match the reference points, got {array.shape}")
    lengths = np.linalg.norm(array, axis=1)
    bad = ~np.isfinite(lengths) | (lengths < 1e-12)
    if bad.any():
        index = int(np.flatnonzero(bad)[0])
        raise RigError(f"normals: normal {index} is zero or not finite ({array[index].tolist()})")
    return array / lengths[:, None]


class ReferenceCloud:
    """The first frame's person cloud, prepared once: points, normals, NN index, weights.

    ICP and MICP share one reference; :meth:`with_weights` gives the MICP view
    without rebuilding the index or the normals.
    """

    def __init__(
        self,
        points: np.ndarray,
        weights: np.ndarray | None = None,
        normals: np.ndarray | None = None,
        config: ICPConfig = ICPConfig(),
        sensor_origin: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ) -> None:
        import open3d.core as o3c

        self.config = config
        # A private copy: it is frozen below and must not freeze the caller's array.
        self.points = _as_points(points, "reference points").copy()
        self.weights = _as_weights(weights, len(self.points))
        if normals is None:
            self.normals = _estimate_normals(self.points, config, np.asarray(sensor_origin, dtype=np.float64))
        else:
            self.normals = _as_normals(normals, len(self.points))
        self._index = o3c.nns.NearestNeighborSearch(o3c.Tensor(self.points))
        if not self._index.knn_index():
            raise RigError("reference points: Open3D could not build the nearest-neighbour index")
        # With numba, the exact nearest neighbours of points near the cloud come from a voxel grid
        # (pipeline.grid_knn), points beyond the gate plus a shell from the tree. With the outlier
        # certificate (_FarTable) ICP + MICP on the bench trial's first 300 frames took 4.8 ms of CPU a
        # frame with the tree alone, 4.2 with certificate and tree, 3.8 with certificate and grid (the
        # grid alone, 5.5, loses: points far off need many shells).
        self._grid = grid_knn.VoxelGrid(self.points, _NearestNeighbours.CANDIDATES) if grid_knn.AVAILABLE else None
        self._grid_shells = 0 if self._grid is None else int(math.ceil(config.max_correspondence_m / self._grid.cell_m)) + 1
        self._far = _FarTable(self.points)
        for array in (self.points, self.normals, self.weights):
            array.setflags(write=False)

    def __len__(self) -> int:
        return len(self.points)

    def with_weights(self, weights: np.ndarray | None) -> ReferenceCloud:
        """The same reference (shared index and normals) with other per-point weights."""
        other = copy.copy(self)
        other.weights = _as_weights(weights, len(self.points))
        other.weights.setflags(write=False)
        return other

    def nearest_within(self, query: np.ndarray, max_distance_m: float) -> tuple[np.ndarray, np.ndarray]:
        """Index (M,) of and squared distance (M,) to the nearest reference point of each query, exact, except
        that queries certainly farther than ``max_distance_m`` from the cloud get -1 and inf unsearched."""
        query = np.ascontiguousarray(query, dtype=np.float64)
        indices = np.full(len(query), -1, dtype=np.int64)
        squared = np.full(len(query), np.inf)
        near = np.flatnonzero(~self._far.far(query, max_distance_m))
        if near.size:
            found, found_sq = self.k_nearest(query[near], 1)
            indices[near], squared[near] = found[:, 0], found_sq[:, 0]
        return indices, squared

    def k_nearest(self, query: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Indices (M, k) of and squared distances (M, k) to the k nearest reference points, nearest first."""
        import open3d.core as o3c

        query = np.ascontiguousarray(query, dtype=np.float64)
        if self._grid is not None and k <= _NearestNeighbours.CANDIDATES:
            # The grid answers points near the person; the few it leaves (far off, after a bad start) go to the tree.
            indices, squared, unresolved = self._grid.knn(query, k, self._grid_shells)
            if unresolved.any():
                rows = np.flatnonzero(unresolved)
                far_indices, far_squared = self._index.knn_search(o3c.Tensor(query[rows]), k)
                indices[rows], squared[rows] = far_indices.numpy(), far_squared.numpy()
            return indices, squared
        indices, squared = self._index.knn_search(o3c.Tensor(query), k)
        return indices.numpy(), squared.numpy()


class _FarTable:
    """Which points are certainly beyond the correspondence gate of the reference: the outlier certificate.

    A source point farther than ``max_correspondence_m`` from every reference point is no
    correspondence whichever reference point is nearest, so it needs no search. Person clouds carry
    such points every frame (floor, chair and arm pixels the first frame did not have), and each cost a
    tree search per iteration. The table marks, per 1 cm cell around the cloud, the cells within ``T``
    cells (Chebyshev) of an occupied one; a point in an unmarked cell is at least ``T`` cells from every
    reference point, so ``T = floor(gate / cell) + 1`` certifies it. Beyond the table the distance to
    the cloud's bounding box bounds it. One 3-D maximum filter per gate (about 8 ms, once per person).
    Measured with the tree: ICP + MICP 4.8 → 4.2 ms of CPU a frame (bench trial, first 300 frames).
    """

    CELL_M = 0.01
    PAD_M = 0.06
    MAX_CELLS = 1 << 22

    def __init__(self, points: np.ndarray) -> None:
        self.box_low, self.box_high = points.min(axis=0), points.max(axis=0)
        extent = self.box_high - self.box_low + 2 * self.PAD_M
        self.cell = max(self.CELL_M, float(np.prod(extent) / self.MAX_CELLS) ** (1 / 3))
        self.low = self.box_low - self.PAD_M
        dims = np.floor(extent / self.cell).astype(np.int64) + 1
        ijk = np.floor((points - self.low) / self.cell).astype(np.int64)
        self.occupied = np.zeros(tuple(dims), np.uint8)
        self.occupied[ijk[:, 0], ijk[:, 1], ijk[:, 2]] = 1
        self._near: dict[int, np.ndarray] = {}

    def far(self, points: np.ndarray, max_distance: float) -> np.ndarray:
        """Bool (M,): points certainly farther than ``max_distance`` from every reference point."""
        reach = int(math.floor(max_distance / self.cell)) + 1
        near = self._near.get(reach)
        if near is None:
            from scipy import ndimage

            near = ndimage.maximum_filter(self.occupied, size=2 * reach + 1, mode="constant")
            self._near[reach] = near
        return _far_from(points, self.low, self.cell, near, self.box_low, self.box_high, max_distance)


def _far_from_numpy(points, low, cell, near, box_low, box_high, max_distance):  # type: ignore[no-untyped-def]
    ijk = np.floor((points - low) / cell).astype(np.int64)
    inside = np.all((ijk >= 0) & (ijk < np.array(near.shape)), axis=1)
    far = np.max(np.maximum(box_low - points, points - box_high), axis=1) > max_distance
    i, j, k = ijk[inside].T
    far[inside] = near[i, j, k] == 0
    return far


def _far_from_loop(points, low, cell, near, box_low, box_high, max_distance):  # type: ignore[no-untyped-def]
    far = np.empty(points.shape[0], dtype=np.bool_)
    n0, n1, n2 = near.shape
    for p in range(points.shape[0]):
        i = int(math.floor((points[p, 0] - low[0]) / cell))
        j = int(math.floor((points[p, 1] - low[1]) / cell))
        k = int(math.floor((points[p, 2] - low[2]) / cell))
        if 0 <= i < n0 and 0 <= j < n1 and 0 <= k < n2:
            far[p] = near[i, j, k] == 0
        else:
            bound = 0.0
            for a in range(3):
                bound = max(bound, box_low[a] - points[p, a], points[p, a] - box_high[a])
            far[p] = bound > max_distance
    return far


class _NearestNeighbours:
    """Exact nearest reference point of each source point, asking the index only where it may have changed.

    Asking the index at x for the k nearest reference points (distances
    d1 <= ... <= dk) certifies, for any x' with |x' - x| < (dk - d1) / 2,
    that the nearest reference point of x' is one of those k: the best of
    them is within d1 + |x' - x|, every other point at least dk - |x' - x|
    away (triangle inequality).  So while a point stays inside its certified
    ball its exact nearest neighbour costs k distance computations instead of
    a tree search; ICP's later iterations move points by micrometres and
    need almost no searches.  The certificate is a fact about the reference
    alone, so ICP and MICP may use each other's searches and still each get
    the exact nearest neighbours at their own transform.
    """

    # k: larger k, larger balls and fewer searches, but dearer searches.  On the
    # benchmark's 2000-point sources k=4 needs 2.5k/2.1k searched points a frame
    # at 1/2 m (k=2: 7.6k/3.8k; k=8: 2.1k/2.1k at twice the cost per search).
    CANDIDATES = 4

    def __init__(self, reference: ReferenceCloud, count: int) -> None:
        self.reference = reference
        self.k = min(self.CANDIDATES, len(reference))
        self.anchors = np.zeros((count, 3))  # where each point was last searched from
        self.candidates = np.zeros((count, self.k), dtype=np.int64)  # its k nearest there
        self.margin_sq = np.full(count, -1.0)  # ((dk - d1) / 2)^2; -1: never searched
        self.index = np.zeros(count, dtype=np.int64)
        self.queried = 0  # points sent to the index, for the benchmark

    def update(self, points: np.ndarray, max_distance: float | None = None) -> np.ndarray:
        """Index (M,) of the exact nearest reference point of each point; valid until the next update.

        With ``max_distance``, points certainly farther than that from the reference get -1 instead
        (they cannot be correspondences) and are not searched.
        """
        stale = _nearest_candidate(points, self.anchors, self.margin_sq, self.candidates, self.reference.points, self.index)
        if max_distance is not None:
            far = self.reference._far.far(points, max_distance)
            stale &= ~far
            self.index[far] = -1
        rows = np.flatnonzero(stale)
        if rows.size:
            fresh = points[rows]
            indices, squared = self.reference.k_nearest(fresh, self.k)
            self.anchors[rows] = fresh
            self.candidates[rows] = indices
            self.index[rows] = indices[:, 0]
            self.margin_sq[rows] = ((np.sqrt(squared[:, -1]) - np.sqrt(squared[:, 0])) / 2) ** 2
            self.queried += rows.size
        return self.index


# --------------------------------------------------------------------------
# Per-iteration arithmetic (numba when installed, else numpy; tests hold them equal)
# --------------------------------------------------------------------------

_NO_KERNEL, _HUBER, _TUKEY = 0, 1, 2
_KERNEL_CODES = {None: _NO_KERNEL, "huber": _HUBER, "tukey": _TUKEY}


def _move_numpy(source: np.ndarray, transform: np.ndarray) -> np.ndarray:
    """T q for every source point."""
    return source @ transform[:3, :3].T + transform[:3, 3]


def _nearest_candidate_numpy(
    points: np.ndarray,
    anchors: np.ndarray,
    margin_sq: np.ndarray,
    candidates: np.ndarray,
    ref_points: np.ndarray,
    index_out: np.ndarray,
) -> np.ndarray:
    """Write the nearest of its candidates into ``index_out`` for each certified point; return the stale mask."""
    offsets = points - anchors
    stale = np.einsum("ij,ij->i", offsets, offsets) >= margin_sq
    fresh = ~stale
    if fresh.any():
        near = candidates[fresh]
        distances = np.sum((ref_points[near] - points[fresh][:, None, :]) ** 2, axis=2)
        index_out[fresh] = near[np.arange(len(near)), np.argmin(distances, axis=1)]
    return stale


def _normal_equations_numpy(
    moved: np.ndarray,
    matched: np.ndarray,
    ref_points: np.ndarray,
    ref_normals: np.ndarray,
    weights_sq: np.ndarray,
    max_sq: float,
    kernel_code: int,
    kernel_scale: float,
) -> tuple[np.ndarray, np.ndarray, int, float, float]:
    """H = sum c J^T J and g = sum c J^T r over the inlier pairs, with c = w_p^2 * kernel(r).

    With x = T q, a small left update (omega, v) of T changes the residual
    r = (x - p) . n by (x x n) . omega + n . v, so J = [x x n, n].  Also
    returns the inlier count, their summed squared distance and summed c.
    """
    offsets = moved - ref_points[matched]
    squared = np.einsum("ij,ij->i", offsets, offsets)
    inlier = (squared <= max_sq) & (matched >= 0)
    count = int(np.count_nonzero(inlier))
    if count < len(moved):
        moved, matched, offsets, squared = moved[inlier], matched[inlier], offsets[inlier], squared[inlier]
    normals = ref_normals[matched]
    residuals = np.einsum("ij,ij->i", offsets, normals)
    pair_weights = weights_sq[matched]
    if kernel_code == _TUKEY:
        pair_weights = pair_weights * np.where(np.abs(residuals) <= kernel_scale, (1 - (residuals / kernel_scale) ** 2) ** 2, 0.0)
    elif kernel_code == _HUBER:
        pair_weights = pair_weights * np.minimum(1.0, kernel_scale / np.maximum(np.abs(residuals), 1e-300))
    jacobian = np.empty((len(moved), 6))
    jacobian[:, 0] = moved[:, 1] * normals[:, 2] - moved[:, 2] * normals[:, 1]
    jacobian[:, 1] = moved[:, 2] * normals[:, 0] - moved[:, 0] * normals[:, 2]
    jacobian[:, 2] = moved[:, 0] * normals[:, 1] - moved[:, 1] * normals[:, 0]
    jacobian[:, 3:] = normals
    weighted = jacobian.T * pair_weights
    return weighted @ jacobian, weighted @ residuals, count, float(squared.sum()), float(pair_weights.sum())


def _move_loop(source: np.ndarray, transform: np.ndarray) -> np.ndarray:
    moved = np.empty_like(source)
    for i in range(source.shape[0]):
        for row in range(3):
            moved[i, row] = (
                transform[row, 0] * source[i, 0]
                + transform[row, 1] * source[i, 1]
                + transform[row, 2] * source[i, 2]
                + transform[row, 3]
            )
    return moved


def _nearest_candidate_loop(points, anchors, margin_sq, candidates, ref_points, index_out):  # type: ignore[no-untyped-def]
    stale = np.empty(points.shape[0], dtype=np.bool_)
    for i in range(points.shape[0]):
        x0, x1, x2 = points[i, 0], points[i, 1], points[i, 2]
        d0, d1, d2 = x0 - anchors[i, 0], x1 - anchors[i, 1], x2 - anchors[i, 2]
        stale[i] = d0 * d0 + d1 * d1 + d2 * d2 >= margin_sq[i]
        if stale[i]:
            continue
        best, best_sq = candidates[i, 0], np.inf
        for c in range(candidates.shape[1]):
            j = candidates[i, c]
            e0, e1, e2 = x0 - ref_points[j, 0], x1 - ref_points[j, 1], x2 - ref_points[j, 2]
            squared = e0 * e0 + e1 * e1 + e2 * e2
            if squared < best_sq:
                best, best_sq = j, squared
        index_out[i] = best
    return stale


def _normal_equations_loop(moved, matched, ref_points, ref_normals, weights_sq, max_sq, kernel_code, kernel_scale):  # type: ignore[no-untyped-def]
    """The same sums as :func:`_normal_equations_numpy`, one pass, no temporaries."""
    hessian = np.zeros((6, 6))
    gradient = np.zeros(6)
    jacobian = np.empty(6)
    count, squared_sum, weight_sum = 0, 0.0, 0.0
    for i in range(moved.shape[0]):
        j = matched[i]
        if j < 0:  # certainly beyond the gate (see _FarTable)
            continue
        x0, x1, x2 = moved[i, 0], moved[i, 1], moved[i, 2]
        d0, d1, d2 = x0 - ref_points[j, 0], x1 - ref_points[j, 1], x2 - ref_points[j, 2]
        squared = d0 * d0 + d1 * d1 + d2 * d2
        if not squared <= max_sq:
            continue
        count += 1
        squared_sum += squared
        n0, n1, n2 = ref_normals[j, 0], ref_normals[j, 1], ref_normals[j, 2]
        residual = d0 * n0 + d1 * n1 + d2 * n2
        weight = weights_sq[j]
        if kernel_code == 2:  # Tukey
            ratio = residual / kernel_scale
            weight *= (1.0 - ratio * ratio) ** 2 if abs(residual) <= kernel_scale else 0.0
        elif kernel_code == 1:  # Huber
            weight *= min(1.0, kernel_scale / max(abs(residual), 1e-300))
        weight_sum += weight
        jacobian[0] = x1 * n2 - x2 * n1
        jacobian[1] = x2 * n0 - x0 * n2
        jacobian[2] = x0 * n1 - x1 * n0
        jacobian[3], jacobian[4], jacobian[5] = n0, n1, n2
        for a in range(6):
            weighted = weight * jacobian[a]
            gradient[a] += weighted * residual
            for b in range(a, 6):
                hessian[a, b] += weighted * jacobian[b]
    for a in range(6):
        for b in range(a):
            hessian[a, b] = hessian[b, a]
    return hessian, gradient, count, squared_sum, weight_sum


if numba is not None:
    _move = numba.njit(cache=True, nogil=True)(_move_loop)
    _nearest_candidate = numba.njit(cache=True, nogil=True)(_nearest_candidate_loop)
    _normal_equations = numba.njit(cache=True, nogil=True)(_normal_equations_loop)
    _far_from = numba.njit(cache=True, nogil=True)(_far_from_loop)
else:  # pragma: no cover
    _move, _nearest_candidate, _normal_equations = _move_numpy, _nearest_candidate_numpy, _normal_equations_numpy
    _far_from = _far_from_numpy


# --------------------------------------------------------------------------
# Solver
# --------------------------------------------------------------------------


def _motion_transform(motion: np.ndarray) -> np.ndarray:
    """4x4 transform of a motion (omega, v): rotate by |omega| rad about omega (Rodrigues), then translate by v.

    Written out in floats because it runs every iteration and numpy's small-array
    overhead would triple its cost.
    """
    wx, wy, wz, tx, ty, tz = (float(value) for value in motion)
    angle = math.sqrt(wx * wx + wy * wy + wz * wz)
    if angle < 1e-15:
        return np.array([[1.0, 0.0, 0.0, tx], [0.0, 1.0, 0.0, ty], [0.0, 0.0, 1.0, tz], [0.0, 0.0, 0.0, 1.0]])
    x, y, z = wx / angle, wy / angle, wz / angle
    sin, cos = math.sin(angle), math.cos(angle)
    one_minus_cos = 1.0 - cos
    return np.array(
        [
            [cos + x * x * one_minus_cos, x * y * one_minus_cos - z * sin, x * z * one_minus_cos + y * sin, tx],
            [y * x * one_minus_cos + z * sin, cos + y * y * one_minus_cos, y * z * one_minus_cos - x * sin, ty],
            [z * x * one_minus_cos - y * sin, z * y * one_minus_cos + x * sin, cos + z * z * one_minus_cos, tz],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def _as_init(init: np.ndarray | None, what: str) -> np.ndarray:
    """Validate a 4x4 rigid initial guess (default identity)."""
    if init is None:
        return np.eye(4)
    array = np.asarray(init, dtype=np.float64)
    if array.shape != (4, 4) or not np.isfinite(array).all():
        raise RigError(f"{what}: expected a finite 4x4 transform, got shape {array.shape}")
    rotation = array[:3, :3]
    if not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-6) or not np.allclose(array[3], [0, 0, 0, 1]):
        raise RigError(f"{what}: not a rigid transform (rotation not orthonormal or last row not 0 0 0 1)")
    return array.copy()


def _thin_source(points: np.ndarray, max_points: int | None) -> np.ndarray:
    """Evenly spaced subset (by index) of at most ``max_points`` points."""
    if max_points is None or len(points) <= max_points:
        return points
    keep = np.linspace(0, len(points) - 1, max_points).round().astype(np.intp)
    return np.ascontiguousarray(points[keep])


@dataclass
class _Solver:
    """State of one weighted Gauss-Newton registration (ICP or MICP)."""

    name: str
    weights_sq: np.ndarray  # w_p^2 per reference point: eq. 3 has w_p inside the square
    transform: np.ndarray
    iterations: int = 0
    converged: bool = False
    fitness: float = 0.0
    inlier_rmse: float = 0.0
    _history: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)  # (pairs, transform) of the last two steps

    def move(self, source: np.ndarray) -> np.ndarray:
        """The source points under the current transform (the NN query points)."""
        return _move(source, self.transform)

    def step(
        self, reference: ReferenceCloud, moved: np.ndarray, matched: np.ndarray, source_reach: float, config: ICPConfig
    ) -> None:
        """One Gauss-Newton update from the nearest neighbours ``matched`` at the current transform.

        ``source_reach`` is the largest distance of a source point from its own
        origin; a moved point then lies within it plus |t| of the camera.
        """
        self.iterations += 1
        kernel = config.robust_kernel
        system = _normal_equations(
            moved,
            matched,
            reference.points,
            reference.normals,
            self.weights_sq,
            config.max_correspondence_m**2,
            _KERNEL_CODES[None if kernel is None else kernel.kind],
            1.0 if kernel is None else kernel.scale_m,
        )
        hessian, gradient, count, squared_sum, weight_sum = system
        self.fitness = count / len(moved)
        if count < config.min_correspondences:
            raise RigError(
                f"{self.name}: only {count} of {len(moved)} source points lie within max_correspondence_m="
                f"{config.max_correspondence_m} m of the reference (iteration {self.iterations}); "
                "the initial transform is too far off or the clouds do not overlap"
            )
        self.inlier_rmse = math.sqrt(squared_sum / count)
        if not weight_sum > 0:
            raise RigError(
                f"{self.name}: every matched reference point has weight 0 (iteration {self.iterations}); "
                "the zero-weight region (or the robust kernel's cut-off) covers the whole overlap"
            )
        update = _solve_normal_equations(hessian, gradient, self.name)
        reach = source_reach + float(np.linalg.norm(self.transform[:3, 3]))  # bound on |T q| before the update
        self.transform = _motion_transform(update) @ self.transform
        self.converged = _largest_motion(update[3:], update[:3], reach) <= config.tolerance_m or self._is_cycling(
            matched.copy(), reach, config
        )

    def _is_cycling(self, matched: np.ndarray, reach: float, config: ICPConfig) -> bool:
        """True when the pairs and the resulting transform repeat those of two iterations ago.

        Nearest-neighbour ICP on sampled surfaces can alternate between two
        correspondence sets forever (a 2-cycle of some micrometres): the update
        never shrinks, yet no further iteration would change anything.
        Open3D's relative-RMSE criterion stops there too. Points certified beyond the gate (index -1, see
        :class:`_FarTable`) are no pairs, so only correspondences are compared; this can stop a cycle one
        iteration earlier than comparing the far points' nearest neighbours did (``rig bench accuracy
        --quick``: one cell 2.389 → 2.392 %, one 0.607 → 0.606 %, the rest unchanged).
        """
        history = self._history
        cycling = False
        if len(history) == 2 and np.array_equal(history[0][0], matched):
            back = np.linalg.inv(history[0][1]) @ self.transform
            angle = math.acos(min(1.0, (np.trace(back[:3, :3]) - 1.0) / 2.0))
            cycling = np.linalg.norm(back[:3, 3]) + angle * reach <= config.tolerance_m
        self._history = [*history[-1:], (matched, self.transform)]
        return cycling

    def result(self) -> RegistrationResult:
        return RegistrationResult(
            transform=self.transform.copy(),
            fitness=self.fitness,
            inlier_rmse=self.inlier_rmse,
            iterations=self.iterations,
            converged=self.converged,
        )


def _largest_motion(translation: np.ndarray, rotation: np.ndarray, reach: float) -> float:
    """Upper bound on how far a small motion (v, omega) moves a point within ``reach`` of the origin."""
    return float(np.linalg.norm(translation) + np.linalg.norm(rotation) * reach)


def _solve_normal_equations(hessian: np.ndarray, gradient: np.ndarray, name: str) -> np.ndarray:
    """xi = -H^-1 g, refusing a system that leaves some motion unconstrained."""
    eigenvalues, eigenvectors = np.linalg.eigh(hessian)
    if not eigenvalues[0] > eigenvalues[-1] / _MAX_CONDITION:
        raise RigError(
            f"{name}: the geometry leaves a motion unconstrained (condition number "
            f"{eigenvalues[-1] / max(eigenvalues[0], 1e-300):.1e}); a plane or a line cannot be registered point-to-plane"
        )
    return -(eigenvectors @ ((eigenvectors.T @ gradient) / eigenvalues))


def _run_lockstep(reference: ReferenceCloud, source: np.ndarray, solvers: list[_Solver], config: ICPConfig) -> int:
    """Iterate all solvers until each converges or runs out of iterations.

    Each solver gets exact nearest neighbours at its own transform from one
    shared :class:`_NearestNeighbours`.  Returns the number of points sent
    to the nearest-neighbour index.
    """
    neighbours = _NearestNeighbours(reference, len(source))
    source_reach = float(np.sqrt(np.einsum("ij,ij->i", source, source).max()))
    active = list(solvers)
    while active:
        for solver in active:
            moved = solver.move(source)
            solver.step(reference, moved, neighbours.update(moved, config.max_correspondence_m), source_reach, config)
        active = [s for s in active if not s.converged and s.iterations < config.max_iterations]
    return neighbours.queried


def register(
    reference: ReferenceCloud,
    source_points: np.ndarray,
    init: np.ndarray | None = None,
    config: ICPConfig | None = None,
) -> RegistrationResult:
    """Weighted point-to-plane ICP of ``source_points`` onto ``reference`` (its weights).

    ``init`` is the starting ``T`` (pass the previous frame's result to warm
    start); ``config`` defaults to the one the reference was built with.
    """
    config = reference.config if config is None else config
    source = _thin_source(_as_points(source_points, "source points"), config.max_source_points)
    solver = _Solver("registration", reference.weights**2, _as_init(init, "init"))
    _run_lockstep(reference, source, [solver], config)
    return solver.result()


def register_pair(
    reference: ReferenceCloud,
    weights_icp: np.ndarray | None,
    weights_micp: np.ndarray,
    source_points: np.ndarray,
    init_icp: np.ndarray | None = None,
    init_micp: np.ndarray | None = None,
    config: ICPConfig | None = None,
) -> PairResult:
    """ICP and MICP of one frame: two independent optimisations run in lockstep.

    They share the reference's index and normals, the thinned source and the
    certified nearest-neighbour cache; each finds its exact correspondences
    at its own transform and starts from its own ``init`` (its previous
    frame's result, or :func:`constant_velocity_init` of its last two).
    ``weights_icp=None`` means all 1.
    """
    config = reference.config if config is None else config
    source = _thin_source(_as_points(source_points, "source points"), config.max_source_points)
    icp = _Solver("ICP", _as_weights(weights_icp, len(reference)) ** 2, _as_init(init_icp, "init_icp"))
    micp = _Solver("MICP", _as_weights(weights_micp, len(reference)) ** 2, _as_init(init_micp, "init_micp"))
    queried = _run_lockstep(reference, source, [icp, micp], config)
    return PairResult(icp=icp.result(), micp=micp.result(), nn_queries=queried)


def constant_velocity_init(previous: np.ndarray, before_previous: np.ndarray) -> np.ndarray:
    """Initial guess for the next frame: repeat the last frame-to-frame motion.

    A robot base moving at 20 cm/s shifts the view ~7 mm a frame at 30 Hz;
    starting from the previous result leaves all of that to the first
    iterations (and to fresh nearest-neighbour queries), starting from this
    prediction leaves only the change in velocity.  Transforms map each
    frame into the reference frame, so the motion between frames is
    ``inv(before_previous) @ previous`` applied on the right.
    """
    prediction = previous @ np.linalg.inv(before_previous) @ previous
    rotation = prediction[:3, :3]
    u, _, vt = np.linalg.svd(rotation)  # re-orthonormalise against drift
    prediction[:3, :3] = u @ vt
    return prediction


def roi_weights(roi_mask: np.ndarray, roi_weight: float = 0.2) -> np.ndarray:
    """MICP weights from a boolean RoI mask over the reference points (paper: 0.2 inside, 1 outside)."""
    mask = np.asarray(roi_mask)
    if mask.ndim != 1 or mask.dtype != bool:
        raise RigError(f"roi_mask: expected a 1-D boolean array, got {mask.dtype} of shape {mask.shape}")
    if not (math.isfinite(roi_weight) and roi_weight >= 0):
        raise RigError(f"roi_weight: expected a finite number >= 0, got {roi_weight!r}")
    return np.where(mask, roi_weight, 1.0)


def rigid_transform(rotation_deg: tuple[float, float, float], translation_m: tuple[float, float, float]) -> np.ndarray:
    """4x4 transform from xyz rotation-vector components (degrees) and a translation."""
    return _motion_transform(np.r_[np.radians(np.asarray(rotation_deg, dtype=np.float64)), translation_m])
