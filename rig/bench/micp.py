"""`rig bench micp`: ICP+MICP time, iterations and accuracy per frame on rendered seated-person clouds.

A device moving to and fro along the optical axis films :mod:`rig.bench.seated_person` breathing
at 15 breaths a minute; each frame is registered as the pipeline does (:func:`pipeline.micp.register_pair`,
constant-velocity warm start). One Open3D point-to-plane iteration is timed in the same run, so
that rows from different machines can be compared.
"""

from __future__ import annotations

import argparse
import math
import time
from dataclasses import asdict, dataclass

import numpy as np

from pipeline.micp import ICPConfig, ReferenceCloud, constant_velocity_init, register_pair, roi_weights
from rig import strict_json
from rig.bench.seated_person import SyntheticFrame, person_at, render_seated_person
from rig.errors import RigError


@dataclass
class _BenchRow:
    distance_m: float
    reference_points: int
    source_points: int  # after thinning
    ms_median: float  # wall time of one ICP+MICP pair
    ms_p90: float
    cpu_ms_median: float  # process CPU time of one pair (less sensitive to other load)
    iterations_icp: float  # mean per frame
    iterations_micp: float
    nn_queries: float  # mean points sent to the NN index per pair
    device_error_mm: float  # RMS of MICP translation_z - true device motion
    respiration_corr: float  # correlation of the ICP-MICP z difference with the true chest motion
    respiration_gain: float  # least-squares slope of that difference on the true chest motion
    # Machine calibration taken in the same run: one iteration of Open3D's own
    # point-to-plane ICP on the full (unthinned) source cloud.
    open3d_ms_per_iteration: float


def _open3d_ms_per_iteration(reference: ReferenceCloud, frames: list[np.ndarray], config: ICPConfig) -> float:
    """Median wall time of one Open3D point-to-plane iteration over a few frames (for comparison)."""
    import open3d as o3d

    registration = o3d.pipelines.registration
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.array(reference.points)))
    target.normals = o3d.utility.Vector3dVector(np.array(reference.normals))
    iterations, times = 5, []
    for points in frames[:5]:
        source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
        start = time.perf_counter()
        registration.registration_icp(
            source,
            target,
            config.max_correspondence_m,
            np.eye(4),
            registration.TransformationEstimationPointToPlane(),
            registration.ICPConvergenceCriteria(0.0, 0.0, iterations),
        )
        times.append((time.perf_counter() - start) / iterations)
    return float(np.median(times) * 1000)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``rig bench micp``."""
    parser.add_argument("--distances", type=float, nargs="+", default=[1.0, 2.0, 3.0, 4.0], help="person distances, m")
    parser.add_argument("--frames", type=int, default=60, help="frames per distance (30 Hz)")
    parser.add_argument("--speed", type=float, default=0.20, help="peak device speed along z, m/s")
    parser.add_argument("--breathing", type=float, default=0.005, help="chest displacement amplitude, m (default 0.005)")
    parser.add_argument("--noise", type=float, default=0.002, help="depth noise (1 sigma), m (default 0.002)")
    parser.add_argument("--max-source-points", type=int, default=ICPConfig.max_source_points,
                        help=f"points of each frame the solver uses (default {ICPConfig.max_source_points})")


def _bench_scene(distance_m: float, args: argparse.Namespace) -> tuple[SyntheticFrame, list[np.ndarray], np.ndarray, np.ndarray]:
    """Reference frame, moving-device frames, true device z motion and true chest motion toward the camera."""
    rng = np.random.default_rng(int(distance_m * 1000))
    times = np.arange(args.frames) / 30.0
    motion_hz, breath_hz = 0.5, 0.25  # device goes to and fro at args.speed peak; 15 breaths a minute
    device_z = args.speed / (2 * math.pi * motion_hz) * np.sin(2 * math.pi * motion_hz * times)
    chest_toward = args.breathing * 0.5 * (1 - np.cos(2 * math.pi * breath_hz * times))
    first = render_seated_person(person_at(distance_m), 0.0, args.noise, rng)
    frames = [
        render_seated_person(person_at(distance_m - dz), -chest, args.noise, rng).points
        for dz, chest in zip(device_z, chest_toward)
    ]
    return first, frames, device_z, chest_toward


def _bench_distance(distance_m: float, args: argparse.Namespace, config: ICPConfig) -> _BenchRow:
    """Track the moving device over ``args.frames`` frames at one distance, as the pipeline would."""
    first, frames, device_z, chest_toward = _bench_scene(distance_m, args)
    reference = ReferenceCloud(first.points, config=config)
    micp_weights = roi_weights(first.roi)
    history_icp, history_micp = [np.eye(4)] * 2, [np.eye(4)] * 2
    wall, cpu, pairs = [], [], []
    for points in frames:
        start_wall, start_cpu = time.perf_counter(), time.process_time()
        pair = register_pair(
            reference,
            None,
            micp_weights,
            points,
            constant_velocity_init(history_icp[-1], history_icp[-2]),
            constant_velocity_init(history_micp[-1], history_micp[-2]),
            config,
        )
        wall.append(time.perf_counter() - start_wall)
        cpu.append(time.process_time() - start_cpu)
        history_icp.append(pair.icp.transform)
        history_micp.append(pair.micp.transform)
        pairs.append(pair)
    difference = np.array([p.z_difference_m for p in pairs])
    truth = chest_toward - chest_toward.mean()
    centred = difference - difference.mean()
    micp_z = np.array([p.micp.translation_z for p in pairs])
    return _BenchRow(
        distance_m=distance_m,
        reference_points=len(reference),
        source_points=min(len(frames[-1]), config.max_source_points or len(frames[-1])),
        ms_median=float(np.median(wall) * 1000),
        ms_p90=float(np.percentile(wall, 90) * 1000),
        cpu_ms_median=float(np.median(cpu) * 1000),
        iterations_icp=float(np.mean([p.icp.iterations for p in pairs])),
        iterations_micp=float(np.mean([p.micp.iterations for p in pairs])),
        nn_queries=float(np.mean([p.nn_queries for p in pairs])),
        device_error_mm=float(np.sqrt(np.mean((micp_z - device_z) ** 2)) * 1000),
        respiration_corr=float(np.dot(centred, truth) / (np.linalg.norm(centred) * np.linalg.norm(truth))),
        respiration_gain=float(np.dot(centred, truth) / np.dot(truth, truth)),
        open3d_ms_per_iteration=_open3d_ms_per_iteration(reference, frames, config),
    )


def bench_micp(args: argparse.Namespace) -> int:
    """Time ICP+MICP per frame on a rendered seated person tracked by a moving device."""
    if args.frames < 3:
        raise RigError(f"--frames: need at least 3 frames, got {args.frames}")
    config = ICPConfig(max_source_points=args.max_source_points)
    rows = [_bench_distance(d, args, config) for d in args.distances]
    if args.json:
        strict_json.emit({"benchmark": "micp", "config": asdict(config), "rows": [asdict(r) for r in rows]})
        return 0
    from rig import terminal
    from rich.table import Table

    table = Table(
        title=f"ICP+MICP per frame: {args.frames} frames, device {args.speed} m/s, chest {args.breathing * 1e3:g} mm, "
        f"noise {args.noise * 1e3:g} mm"
    )
    columns = ("dist m", "ref pts", "src pts", "ms med", "ms p90", "cpu ms", "its ICP", "its MICP", "NN pts",
               "dev err mm", "resp corr", "resp gain", "o3d ms/it")
    for column in columns:
        table.add_column(column, justify="right")
    for r in rows:
        table.add_row(
            f"{r.distance_m:.1f}", str(r.reference_points), str(r.source_points), f"{r.ms_median:.2f}",
            f"{r.ms_p90:.2f}", f"{r.cpu_ms_median:.2f}", f"{r.iterations_icp:.1f}", f"{r.iterations_micp:.1f}",
            f"{r.nn_queries:.0f}", f"{r.device_error_mm:.3f}", f"{r.respiration_corr:.3f}", f"{r.respiration_gain:.3f}",
            f"{r.open3d_ms_per_iteration:.2f}",
        )
    terminal.console().print(table)
    return 0
