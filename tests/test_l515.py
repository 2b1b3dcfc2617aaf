"""L515 driver tests through the real librealsense: a software-device L515 fed by the scene
renderer, streamed by the driver through ``rs.pipeline``; .bag recording, playback and import."""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

import numpy as np
import pyrealsense2 as rs
import pytest

from drivers.l515 import L515, Intrinsics, L515Config, StreamState
from drivers.l515.bag import import_bag, iter_bag_frames
from drivers.l515.simulator import L515SimConfig, L515Simulator, make_video_stream
from drivers.sim import sensors
from drivers.sim.clock import DeviceClock
from drivers.sim.motion import Disturbance, Stationary
from drivers.sim.room import RoomConfig
from drivers.sim.scene import Scene, SceneConfig
from rig.errors import RigError

SERIAL = "f0000001"
WALL_M = 2.0


def flat_wall_scene() -> Scene:
    """An empty room whose back wall faces the camera squarely at 2.000 m, camera dead still."""
    room = RoomConfig(behind_people_m=0.0, furniture=False)
    return Scene(SceneConfig(people=[], room=room, motion=Stationary(Disturbance(wobble_deg=0.0, vibration_mm=0.0))))


@pytest.fixture(scope="module")
def wall() -> Scene:
    return flat_wall_scene()


def make_sim(scene: Scene, **kwargs) -> L515Simulator:
    return L515Simulator(scene, L515SimConfig(serial=SERIAL, ideal=True, **kwargs), context=rs.context())


def stream(sim: L515Simulator, n: int, **cfg) -> tuple[L515, list]:
    cam = L515(L515Config(serial=SERIAL, **cfg), context=sim.context)
    with sim:
        cam.start()
        try:
            frames = list(cam.frames(limit=n))
        finally:
            cam.stop()
    return cam, frames


# -- discovery, configuration, options ---------------------------------------------------------
def test_missing_serial_error_lists_found_devices(wall: Scene) -> None:
    sim = make_sim(wall)
    with pytest.raises(RigError, match=r"no RealSense device with serial 'nope'.*Intel RealSense L515 #f0000001"):
        L515(L515Config(serial="nope"), context=sim.context).open()


def test_device_looks_like_an_l515(wall: Scene) -> None:
    sim = make_sim(wall)
    info = L515(L515Config(serial=SERIAL), context=sim.context).open()
    assert (info.name, info.serial, info.product_line) == ("Intel RealSense L515", SERIAL, "L500")
    assert info.firmware.count(".") == 3


@pytest.mark.parametrize("field,value,match", [
    ("width", 848, "resolution 848x240 not supported"),
    ("fps", 15, "fps 15 not supported"),
    ("visual_preset", "party", "visual_preset 'party' unknown"),
])
def test_bad_config_is_one_line_error(field: str, value: object, match: str) -> None:
    with pytest.raises(RigError, match=match):
        L515(L515Config(serial=SERIAL, **{field: value}), context=rs.context())


def test_options_validated_against_device_ranges(wall: Scene) -> None:
    sim = make_sim(wall)
    with pytest.raises(RigError, match=r"laser_power=150 is outside the device's range 0\.\.100"):
        L515(L515Config(serial=SERIAL, laser_power=150), context=sim.context).open()
    with pytest.raises(RigError, match=r"receiver_gain=4 is outside the device's range 8\.\.18"):
        L515(L515Config(serial=SERIAL, receiver_gain=4), context=sim.context).open()
    L515(L515Config(serial=SERIAL, laser_power=60, receiver_gain=9, visual_preset="short_range"),
         context=sim.context).open()
    sensor = sim.context.query_devices()[0].first_depth_sensor()
    assert sensor.get_option(rs.option.laser_power) == 60
    assert sensor.get_option(rs.option.receiver_gain) == 9
    assert sensor.get_option(rs.option.visual_preset) == int(rs.l500_visual_preset.short_range)


def test_option_missing_on_device_is_clear_error() -> None:
    """A RealSense without L500 options (a bare software device) is refused by name."""
    ctx = rs.context()
    dev = rs.software_device()
    dev.register_info(rs.camera_info.serial_number, "other1")
    sensor = dev.add_sensor("Stereo Module")
    model = sensors.L515
    sensor.add_video_stream(make_video_stream(model, 1), True)
    sensor.add_read_only_option(rs.option.depth_units, 0.001)
    dev.add_to(ctx)
    with pytest.raises(RigError, match="option receiver_gain is not supported by Stereo Module"):
        L515(L515Config(serial="other1", receiver_gain=10), context=ctx).open()


def test_resolution_not_offered_names_what_is(wall: Scene) -> None:
    ctx = rs.context()
    dev = rs.software_device()
    dev.register_info(rs.camera_info.serial_number, "small1")
    dev.add_sensor("Depth").add_video_stream(make_video_stream(sensors.L515, 1), True)
    dev.add_to(ctx)
    with pytest.raises(RigError, match=r"depth 640x480@30 z16 not offered by the device \(offers 320x240@30\)"):
        L515(L515Config(serial="small1", width=640, height=480), context=ctx).open()


def test_colour_requested_from_depth_only_device_is_refused(wall: Scene) -> None:
    sim = make_sim(wall)
    with pytest.raises(RigError, match="colour asked for but device #f0000001 has no colour stream"):
        L515(L515Config(serial=SERIAL, color=True), context=sim.context).open()


# -- frames ------------------------------------------------------------------------------------
def test_flat_wall_reads_two_metres_within_one_unit(wall: Scene) -> None:
    sim = make_sim(wall)
    cam, frames = stream(sim, 3)
    assert len(frames) == 3
    f = frames[-1]
    assert f.depth.dtype == np.uint16 and f.depth.shape == (240, 320)
    assert f.depth_unit_m == pytest.approx(0.00025, abs=1e-9)
    centre = f.depth[100:140, 140:180].astype(int)  # all back wall
    assert np.all(np.abs(centre - round(WALL_M / 0.00025)) <= 1)
    assert f.depth_m[120, 160] == pytest.approx(WALL_M, abs=0.00025)
    assert f.timestamp_domain == "hardware_clock"
    assert f.metadata["frame_counter"] == f.frame_number
    assert f.metadata["frame_laser_power"] == 100 and f.metadata["actual_fps"] == 30000


def test_intrinsics_round_trip_at_640x480(wall: Scene) -> None:
    sim = make_sim(wall)
    cam, frames = stream(sim, 1, width=640, height=480)
    model = sensors.L515.at_resolution(640, 480)
    intr = frames[0].intrinsics
    assert frames[0].depth.shape == (480, 640)
    assert (intr.width, intr.height, intr.model) == (640, 480, "none")
    np.testing.assert_allclose([intr.fx, intr.fy, intr.ppx, intr.ppy], [model.fx, model.fy, model.cx, model.cy],
                               rtol=1e-6)
    np.testing.assert_allclose(intr.matrix, model.intrinsics, rtol=1e-6)
    assert Intrinsics.from_rs(intr.to_rs()) == intr


def test_timestamps_come_from_the_device_clock(wall: Scene) -> None:
    clock = DeviceClock(offset_s=1234.5, drift_ppm=500.0)
    sim = make_sim(wall, clock=clock)
    cam, frames = stream(sim, 6)
    stamps = np.array([f.device_timestamp_s for f in frames])
    assert np.all(np.diff(stamps) > 0)
    records = [sim.record_for(f.frame_number) for f in frames]
    true_t = np.array([r.true_time_s for r in records])
    # The stamp is the device clock at the *capture* time (µs-resolution), offset and drift included.
    np.testing.assert_allclose(stamps, clock.device_time(true_t), atol=2e-6)
    assert stamps[0] - true_t[0] == pytest.approx(1234.5, abs=0.01)
    slope = np.polyfit(true_t, stamps, 1)[0]
    assert slope == pytest.approx(1 + 500e-6, abs=2e-6)
    # Frames reach the host after they were captured, never before.
    arrival = np.array([sim.true_time(f.host_receive_ns) for f in frames])
    assert np.all(arrival > true_t)


def test_frame_number_gaps_are_counted(wall: Scene) -> None:
    sim = make_sim(wall)
    cam = L515(L515Config(serial=SERIAL), context=sim.context)
    with sim:
        cam.start()
        first = cam.read(timeout_s=3.0)
        assert first is not None
        sim.drop_frames(4)
        got = [f for f in cam.frames(limit=4)]
        cam.stop()
    numbers = [first.frame_number] + [f.frame_number for f in got]
    assert any(f.dropped_before >= 4 for f in got)
    # Every number the driver never saw is counted, whatever dropped it (injection or a slow feeder).
    assert cam.stats.dropped == numbers[-1] - numbers[0] + 1 - len(numbers)
    assert cam.stats.dropped == sum(f.dropped_before for f in got)
    assert cam.stats.dropped >= 4


def test_unplug_is_detected_within_a_second_and_stops_cleanly(wall: Scene) -> None:
    sim = make_sim(wall)
    losses: list[tuple[int, str]] = []  # (when the reader thread declared the loss, why)
    cam = L515(L515Config(serial=SERIAL, frame_timeout_s=0.5), context=sim.context,
               on_loss=lambda reason: losses.append((time.monotonic_ns(), reason)))
    with sim:
        cam.start()
        assert cam.read(timeout_s=3.0) is not None
        unplugged_ns = time.monotonic_ns()
        sim.unplug()
        assert cam.lost.wait(30.0)  # an upper bound only; the detection time is taken where it happens
        remaining = list(cam.frames())  # drains what was in flight, then ends instead of hanging
        cam.stop()
    ((lost_ns, reason),) = losses
    assert (lost_ns - unplugged_ns) / 1e9 < 1.0
    assert cam.state is StreamState.LOST and "unplugged" in cam.loss_reason
    assert reason == cam.loss_reason
    assert len(remaining) <= 3
    assert not any(t.name == "l515-reader" for t in threading.enumerate())


def test_short_stall_survives_and_counts_lost_frames(wall: Scene) -> None:
    sim = make_sim(wall)
    cam = L515(L515Config(serial=SERIAL, frame_timeout_s=0.8), context=sim.context)
    with sim:
        cam.start()
        assert cam.read(timeout_s=3.0) is not None
        sim.stall(0.3)
        after = list(cam.frames(limit=2))
        cam.stop()
    assert cam.state is StreamState.STOPPED
    assert sim.stats.stalled >= 5
    assert cam.stats.dropped >= sim.stats.stalled


# -- .bag ----------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def recorded(wall: Scene, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list]:
    """A .bag recorded by the driver (as realsense-viewer would) from the simulated L515, and the live frames."""
    bag = tmp_path_factory.mktemp("bag") / "wall.bag"
    sim = make_sim(wall, clock=DeviceClock(offset_s=50.0))
    _cam, live = stream(sim, 4, record_to=bag)
    return bag, live


def test_bag_record_playback_and_import(recorded: tuple[Path, list], tmp_path: Path) -> None:
    from rig.recording import iter_depth_frames

    bag, live = recorded
    assert bag.stat().st_size > 0
    played = list(iter_bag_frames(bag))
    # The recorder may catch a frame in flight when the pipeline stops; all live frames are there.
    by_number = {f.frame_number: f for f in played}
    for f in live:
        p = by_number[f.frame_number]
        np.testing.assert_array_equal(p.depth, f.depth)
        assert p.device_timestamp_s == pytest.approx(f.device_timestamp_s, abs=1e-6)
        assert p.metadata["frame_timestamp"] == f.metadata["frame_timestamp"]
        assert p.intrinsics == f.intrinsics
    out = tmp_path / "wall.mcap"
    summary = import_bag(bag, out)
    assert summary.frames == len(played) and (summary.width, summary.height) == (320, 240)
    mcap_frames = list(iter_depth_frames(out))
    assert len(mcap_frames) == len(played)
    np.testing.assert_allclose(mcap_frames[0].depth_m, played[0].depth_m, atol=1e-7)
    np.testing.assert_allclose(mcap_frames[0].intrinsics, played[0].intrinsics.matrix, rtol=1e-6)
    assert mcap_frames[0].stamp_ns == round(played[0].device_timestamp_s * 1e9)


def test_bad_bag_is_one_line_error_naming_the_file(tmp_path: Path) -> None:
    bad = tmp_path / "broken.bag"
    bad.write_bytes(b"#ROSBAG V2.0\n" + bytes(range(256)) * 4)
    with pytest.raises(RigError, match=r"broken\.bag: not a readable RealSense \.bag") as err:
        list(iter_bag_frames(bad))
    assert "\n" not in str(err.value)
    with pytest.raises(RigError, match=r"absent\.bag: no such RealSense \.bag file"):
        list(iter_bag_frames(tmp_path / "absent.bag"))


def test_cli_import_realsense_converts_a_bag(recorded: tuple[Path, list], tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    from rig.cli import main
    from rig.recording import iter_depth_frames

    bag, live = recorded
    out = tmp_path / "out.mcap"
    assert main(["import", "realsense", str(bag), "-o", str(out)]) == 0
    assert "depth frames 320x240" in capsys.readouterr().out
    frames = list(iter_depth_frames(out))
    assert len(frames) >= len(live)
    assert frames[0].depth_m.shape == (240, 320)


def test_cli_import_realsense_reports_bad_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from rig.cli import main

    bad = tmp_path / "junk.bag"
    bad.write_text("not a bag")
    assert main(["import", "realsense", str(bad), "-o", str(tmp_path / "x.mcap")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("rig: error:") and "junk.bag" in err and "\n" not in err


# -- a real camera -------------------------------------------------------------------------------
@pytest.mark.hardware
@pytest.mark.skipif(os.environ.get("RIG_HARDWARE") != "1" or not os.environ.get("RIG_L515_SERIAL"),
                    reason="needs a real L515 (RIG_HARDWARE=1, RIG_L515_SERIAL)")
def test_real_l515_streams_depth() -> None:
    cam = L515(L515Config(serial=os.environ["RIG_L515_SERIAL"], visual_preset="short_range"))
    info = cam.open()
    assert info.product_line == "L500"
    with cam:
        frames = list(cam.frames(limit=30))
    assert len(frames) == 30
    assert all(f.depth.shape == (240, 320) for f in frames)
    assert frames[0].depth_unit_m == pytest.approx(0.00025, abs=1e-7)
    assert np.all(np.diff([f.device_timestamp_s for f in frames]) > 0)
    assert cam.stats.dropped <= 3


def _agreement_with_depth(frame) -> float:
    """Share of depth pixels whose aligned colour encodes (5 cm levels) the same depth."""
    from drivers.l515.simulator import COLOR_METRES_PER_LEVEL

    depth = frame.depth_m
    valid = (depth > 0) & (frame.color[..., 0] > 0)
    assert valid.mean() > 0.8
    err = np.abs(frame.color[..., 0][valid] * COLOR_METRES_PER_LEVEL - depth[valid])
    return float(np.mean(err <= COLOR_METRES_PER_LEVEL))


def test_colour_is_aligned_to_depth_live_and_from_bag(tmp_path: Path) -> None:
    """The simulated RGB camera encodes its own depth in red: aligned to depth it must match depth.

    Live software-device frames carry no depth units on 2.54.2, so the driver reprojects
    itself; played back from a .bag, librealsense's rs.align does it. Both must agree.
    """
    from drivers.sim.people import PersonConfig

    still = Stationary(Disturbance(wobble_deg=0.0, vibration_mm=0.0))
    scene = Scene(SceneConfig(people=[PersonConfig(distance_m=2.0)], motion=still))
    # No catch-up skipping: steady frame numbers and stamps, as a real camera sends them.
    sim = L515Simulator(scene, L515SimConfig(serial=SERIAL, ideal=True, color=True, max_lag_s=60.0),
                        context=rs.context())
    bag = tmp_path / "colour.bag"
    # Two renders per frame (depth and 640x480 colour) run well below 30 Hz on a busy CPU.
    cam, frames = stream(sim, 2, color=True, color_width=640, color_height=480, record_to=bag, frame_timeout_s=3.0)
    live = frames[-1]
    assert live.color_frame_number == live.frame_number
    assert live.color is not None and live.color.shape == (240, 320, 3) and live.color.dtype == np.uint8
    assert _agreement_with_depth(live) > 0.97
    person = live.color[..., 1] == 255
    assert person[100:140, 140:180].mean() > 0.9  # the person sits in the middle of the view
    assert np.mean(np.abs(live.depth_m[person & (live.depth > 0)] - 2.0) < 0.6) > 0.98

    played = {f.frame_number: f for f in iter_bag_frames(bag, color=True)}
    from_bag = played[live.frame_number]
    assert _agreement_with_depth(from_bag) > 0.97
    np.testing.assert_array_equal(from_bag.depth, live.depth)
    # Same surface (within one 5 cm colour level) from rs.align and from the driver's reprojection.
    level_diff = np.abs(from_bag.color[..., 0].astype(int) - live.color[..., 0].astype(int))
    assert np.mean(level_diff <= 1) > 0.98


def test_driver_alignment_matches_librealsense_projection_with_rotated_extrinsics() -> None:
    """The in-driver reprojection against librealsense's own deproject/transform/project
    (rs2_* functions), with a rotated, shifted colour camera: column-major rotation handled."""
    from drivers.l515.driver import align_color_to_depth
    from drivers.l515.simulator import color_model

    depth_intr = Intrinsics.from_rs(make_video_stream(sensors.L515, 1).intrinsics)
    color_intr = Intrinsics.from_rs(make_video_stream(color_model(640, 480), 2).intrinsics)
    angle = np.deg2rad(3.0)
    rot = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    extr = rs.extrinsics()
    extr.rotation = rot.T.ravel().tolist()  # librealsense: column-major
    extr.translation = [0.015, -0.004, 0.002]
    rng = np.random.default_rng(3)
    depth_raw = rng.integers(4000, 16000, size=(240, 320)).astype(np.uint16)
    index_image = np.arange(640 * 480, dtype=np.int64).reshape(480, 640)  # colour = its own pixel index
    out = align_color_to_depth(depth_raw, 0.00025, depth_intr, index_image, color_intr,
                               np.asarray(extr.rotation).reshape(3, 3).T, np.asarray(extr.translation))
    checked = 0
    for v, u in rng.integers(0, [240, 320], size=(200, 2)):
        z = float(depth_raw[v, u]) * 0.00025
        point = rs.rs2_deproject_pixel_to_point(depth_intr.to_rs(), [float(u), float(v)], z)
        cu, cv = rs.rs2_project_point_to_pixel(color_intr.to_rs(), rs.rs2_transform_point_to_point(extr, point))
        cu, cv = int(round(cu)), int(round(cv))
        if 0 <= cu < 640 and 0 <= cv < 480:
            assert abs(out[v, u] % 640 - cu) <= 1 and abs(out[v, u] // 640 - cv) <= 1
            checked += 1
        else:
            assert out[v, u] == 0
    assert checked > 150


# -- the render worker -----------------------------------------------------------------------------
def _segment_exists(name: str) -> bool:
    from multiprocessing.shared_memory import SharedMemory

    try:
        segment = SharedMemory(name=name)
    except FileNotFoundError:
        return False
    segment.close()
    return True


def _gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z"  # exited, not yet reaped


def _until(predicate, deadline_s: float = 60.0) -> bool:
    """Poll for an event (a process gone, a segment unlinked) up to a generous deadline."""
    end = time.monotonic() + deadline_s
    while not predicate():
        if time.monotonic() > end:
            return False
        time.sleep(0.05)
    return True


def test_worker_renders_bit_for_bit_what_the_scene_renders_in_process() -> None:
    """Same (t, pose) in the feeder thread and in the worker: identical depth, colour and truth. The pose is
    one the worker's own copy of the scene could not know (the base shifted 7 cm), as a driven base's is."""
    from drivers.l515.render_worker import RenderJob, RenderWorker, render_capture
    from drivers.l515.simulator import color_model
    from drivers.sim.scene import scene_for_trial

    scene = scene_for_trial(distance_m=1.8, speed_m_s=0.2, people=2, seed=5)
    worker = RenderWorker(scene.config)
    try:
        for t in (0.0, 1.2345, 7.5):
            pose = scene.motion.pose(t)
            pose[2, 3] -= 0.07
            job = RenderJob(t, pose, sensors.L515.at_resolution(640, 480), False, color_model(640, 480))
            here = render_capture(scene, job)
            worker.submit(job)
            there = worker.result(60.0)
            assert there is not None
            assert np.count_nonzero(here.raw) > 0.5 * here.raw.size
            np.testing.assert_array_equal(there.raw, here.raw)
            assert there.rgb is not None and here.rgb is not None
            np.testing.assert_array_equal(there.rgb, here.rgb)
            assert there.truth == here.truth
            there.release()
    finally:
        worker.close()


def test_simulator_renders_in_a_worker_that_close_stops_and_cleans_up(wall: Scene) -> None:
    sim = make_sim(wall)
    _cam, frames = stream(sim, 2)  # the ``with sim`` inside closes it
    assert len(frames) == 2
    assert sim.records[-1].truth == [] and sim.render_pid is None
    with sim:
        pid, names = sim.render_pid, list(sim._renderer.segment_names)  # type: ignore[union-attr]
        assert pid is not None and pid != os.getpid()
        assert all(_segment_exists(n) for n in names)
    assert _gone(pid)
    assert not any(_segment_exists(n) for n in names)


def test_in_process_fallback_renders_in_the_feeder_thread(wall: Scene) -> None:
    sim = make_sim(wall, render_process=False)
    cam, frames = stream(sim, 2)
    assert len(frames) == 2 and sim.render_pid is None
    assert np.all(np.abs(frames[-1].depth[100:140, 140:180].astype(int) - round(WALL_M / 0.00025)) <= 1)


def test_worker_exits_and_its_memory_is_unlinked_when_the_parent_is_killed(tmp_path: Path) -> None:
    import signal
    import subprocess
    import sys

    script = (
        "import os, sys, time\n"
        "from drivers.l515.render_worker import RenderWorker\n"
        "from drivers.sim.scene import Scene, SceneConfig\n"
        "w = RenderWorker(Scene(SceneConfig(people=[])).config)\n"
        "print(w.pid, *w.segment_names, flush=True)\n"
        "time.sleep(600)\n"
    )
    parent = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True,
                              cwd=Path(__file__).resolve().parents[1])
    try:
        pid_text, *names = parent.stdout.readline().split()  # type: ignore[union-attr]
        pid = int(pid_text)
        assert not _gone(pid) and all(_segment_exists(n) for n in names)
        parent.send_signal(signal.SIGKILL)
        parent.wait(timeout=60)
        assert _until(lambda: _gone(pid)), "render worker outlived its parent"
        assert _until(lambda: not any(_segment_exists(n) for n in names)), "shared memory left behind"
    finally:
        parent.kill()
        parent.wait(timeout=60)
