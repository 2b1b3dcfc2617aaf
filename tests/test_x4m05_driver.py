"""The X4M05 driver against the emulated firmware, through pyserial on a real pty."""

from __future__ import annotations

import os
import time
from collections.abc import Iterator

import numpy as np
import pytest

from drivers.sim.clock import DeviceClock, TransportDelay
from drivers.sim.scene import scene_for_trial
from drivers.x4m05 import messages as msg
from drivers.x4m05.driver import DriverState, X4M05, X4M05Config
from drivers.x4m05.emulator import X4M05Emulator
from rig.clock.samples import ProbeSample, probe_offset_s, probe_round_trip_s
from rig.errors import RigError

FPS = 34  # fastest X4 rate keeps the real-time tests short


@pytest.fixture(scope="module")
def scene():
    return scene_for_trial(distance_m=2.0, speed_m_s=0.0, rate_bpm=15.0, seed=3)


@pytest.fixture
def emulator(scene) -> Iterator[X4M05Emulator]:
    emu = X4M05Emulator(
        scene, clock=DeviceClock(offset_s=40.0, drift_ppm=50.0), delay=TransportDelay(0.002, 0.001, seed=1)
    ).start()
    yield emu
    emu.close()


@pytest.fixture
def radar(emulator) -> Iterator[X4M05]:
    events = []
    driver = X4M05(X4M05Config(port=emulator.port, command_timeout_s=1.0), on_event=events.append).open()
    driver.test_events = events  # type: ignore[attr-defined]
    yield driver
    driver.close()


def _stream(radar: X4M05, n: int) -> list:
    radar.set_fps(FPS)
    radar.start_streaming()
    return [radar.read_frame(1.0) for _ in range(n)]


def _wait_for(predicate, timeout_s: float = 2.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return False


def test_commands_ping_version_fps_area(radar: X4M05) -> None:
    assert radar.ping() is True
    assert "x4m05-esp32s3" in radar.firmware_version()
    assert radar.set_fps(17) == pytest.approx(17.049, abs=5e-4)
    assert radar.frame_rate_hz == pytest.approx(17.049, abs=5e-4)
    start, end, bins = radar.set_frame_area(0.5, 3.0)
    assert start <= 0.5 and end >= 3.0 and bins == pytest.approx((end - start) / msg.BIN_LENGTH_M)


def test_device_rejections_are_one_line_rig_errors(radar: X4M05) -> None:
    with pytest.raises(RigError, match="integer 1–34"):
        radar.set_fps(35)
    with pytest.raises(RigError, match="rejected by device: INVALID_PARAMETER"):
        radar.set_frame_area(0.2, 15.0)  # > 188 bins
    radar.set_fps(FPS)
    radar.start_streaming()
    with pytest.raises(RigError, match="NOT_STOPPED"):
        radar.set_fps(10)


def test_frames_carry_device_time_counter_range_and_baseband(radar: X4M05, emulator: X4M05Emulator) -> None:
    radar.set_frame_area(0.3, 4.0)
    frames = _stream(radar, 20)
    counters = [f.frame_counter for f in frames]
    assert counters == list(range(counters[0], counters[0] + 20))
    truth = {t.frame_counter: t for t in emulator.truth}
    for f in frames:
        t = truth[f.frame_counter]
        assert f.device_time_s == pytest.approx(t.device_t, abs=1e-6)
        assert f.host_rx_ns / 1e9 - emulator._t_origin > t.true_t  # delivered after it was sampled
        assert f.baseband.dtype == np.complex64 and f.baseband.shape == f.range_m.shape
    # Device frame period follows the actual (not the requested) rate on the drifting device clock.
    periods = np.diff([f.device_time_s for f in frames])
    np.testing.assert_allclose(periods, 1 / msg.actual_frame_rate(FPS), atol=2e-6)
    # The person is the strongest moving reflector: the bin of maximum variance is at their range.
    iq = np.stack([f.baseband for f in frames])
    chest_range = np.linalg.norm(emulator.scene.people[0].chest_point(0.0) - emulator.radar_position)
    peak = frames[0].range_m[np.argmax(np.abs(iq - iq.mean(0)).mean(0))]
    assert abs(peak - chest_range) < 0.15


def test_time_probe_estimates_the_device_clock_offset(radar: X4M05, emulator: X4M05Emulator) -> None:
    probes = [radar.time_probe() for _ in range(10)]
    assert all(isinstance(p, ProbeSample) for p in probes)
    best = min(probes, key=probe_round_trip_s)
    round_trip = probe_round_trip_s(best)
    assert 0 < round_trip < 0.05 and best.device_receive_s <= best.device_send_s
    host_mid = (best.host_send_s + best.host_receive_s) / 2
    expected = emulator.clock.device_time(host_mid - emulator._t_origin) - host_mid
    assert abs(probe_offset_s(best) - expected) < round_trip / 2 + 1e-3


def test_bit_flips_and_dropped_bytes_are_counted_and_streaming_continues(radar: X4M05, emulator: X4M05Emulator) -> None:
    _stream(radar, 3)
    emulator.flip_bits(frames=2)
    emulator.drop_bytes(frames=1)  # lands on the first flipped frame: 2 damaged frames in all
    assert _wait_for(lambda: radar.stats.parser.crc_errors >= 2)
    after = [radar.read_frame(1.0) for _ in range(5)]
    assert radar.stats.parser.crc_errors == 2
    assert radar.stats.frames_missing == 2
    assert after[-1].frame_counter - after[0].frame_counter == 4


def test_garbage_truncated_and_oversized_frames_resynchronise(radar: X4M05, emulator: X4M05Emulator) -> None:
    _stream(radar, 2)
    emulator.send_garbage(b"ESP-ROM:esp32s3-20210327\r\n")
    emulator.send_truncated_frame()
    emulator.send_oversized_frame(8192)
    assert _wait_for(lambda: radar.stats.parser.oversized_frames == 1)
    first = radar.read_frame(1.0).frame_counter
    assert radar.read_frame(1.0).frame_counter == first + 1
    s = radar.stats.parser
    assert s.garbage_bytes >= 26 and s.truncated_frames == 1 and s.oversized_frames == 1
    assert radar.ping()  # the command path recovered too


def test_stall_is_reported_as_state_and_event_then_resumes(radar: X4M05, emulator: X4M05Emulator) -> None:
    _stream(radar, 3)
    emulator.stall(0.6)
    assert _wait_for(lambda: radar.state == DriverState.STALLED, 1.0)
    assert [e.kind for e in radar.test_events] == ["stalled"]  # type: ignore[attr-defined]
    assert _wait_for(lambda: radar.state == DriverState.STREAMING, 2.0)
    assert [e.kind for e in radar.test_events] == ["stalled", "resumed"]  # type: ignore[attr-defined]
    assert radar.stats.stalls == 1 and radar.stats.frames_missing >= 0.5 * 0.6 * FPS


def test_disconnect_stops_the_driver_cleanly(radar: X4M05, emulator: X4M05Emulator) -> None:
    _stream(radar, 2)
    emulator.disconnect()
    assert _wait_for(lambda: radar.state == DriverState.DISCONNECTED)
    # the event is emitted right after the state changes, from the reader thread: wait for it too
    assert _wait_for(lambda: bool(radar.test_events) and radar.test_events[-1].kind == "disconnected")  # type: ignore[attr-defined]
    assert not radar._reader.is_alive()
    with pytest.raises(RigError, match="disconnected"):
        radar.ping()
    # Drain what was buffered, then the read fails with a clear error instead of hanging.
    with pytest.raises(RigError, match="disconnected"):
        for _ in range(10_000):
            radar.read_frame(0.5)


def test_silent_device_times_out_with_a_clear_error() -> None:
    master, slave = os.openpty()
    try:
        driver = X4M05(X4M05Config(port=os.ttyname(slave), command_timeout_s=0.2)).open()
        started = time.monotonic()
        with pytest.raises(RigError, match="no reply to ping within 0.2 s"):
            driver.ping()
        assert time.monotonic() - started < 1.0
        with pytest.raises(RigError, match="no frame within 0.1 s"):
            driver.read_frame(0.1)
        driver.close()
    finally:
        os.close(master)
        os.close(slave)


def test_missing_port_is_a_clear_error() -> None:
    with pytest.raises(RigError, match="cannot open /dev/does-not-exist"):
        X4M05(X4M05Config(port="/dev/does-not-exist")).open()
    with pytest.raises(RigError, match="303A:1001"):
        X4M05(X4M05Config(port=None)).open()


@pytest.mark.hardware
@pytest.mark.skipif(
    os.environ.get("RIG_HARDWARE") != "1" or not os.environ.get("RIG_X4_PORT"),
    reason="needs an X4M05 on an ESP32-S3: set RIG_HARDWARE=1 and RIG_X4_PORT",
)
def test_real_device_streams_frames() -> None:
    with X4M05(X4M05Config(port=os.environ["RIG_X4_PORT"])) as radar:
        assert radar.ping()
        rate = radar.set_fps(17)
        assert abs(rate - 17) < 0.5
        radar.set_frame_area(0.3, 3.0)
        radar.start_streaming()
        frames = [radar.read_frame(1.0) for _ in range(34)]
        assert np.all(np.diff([f.device_time_s for f in frames]) > 0)
        assert probe_round_trip_s(radar.time_probe()) < 0.05


def test_find_port_picks_the_board_by_usb_serial_number(monkeypatch: pytest.MonkeyPatch) -> None:
    from serial.tools.list_ports_common import ListPortInfo

    from drivers.x4m05 import driver

    def board(device: str, serial_number: str | None, vid: int = driver.ESP32S3_USB_VID) -> ListPortInfo:
        info = ListPortInfo(device, skip_link_detection=True)
        info.vid, info.pid, info.serial_number = vid, driver.ESP32S3_USB_PID, serial_number
        return info

    ports = [board("/dev/ttyUSB0", "AA", vid=0x10C4), board("/dev/ttyACM0", "F4:12:FA:01"),
             board("/dev/ttyACM1", "F4:12:FA:02")]
    monkeypatch.setattr(driver.serial.tools.list_ports, "comports", lambda: ports)
    assert driver.find_port() == "/dev/ttyACM0"
    assert driver.find_port(serial_number="F4:12:FA:02") == "/dev/ttyACM1"
    with pytest.raises(RigError, match=r"serial number 'AA'; found /dev/ttyACM0 \(serial F4:12:FA:01\)"):
        driver.find_port(serial_number="AA")  # the CP210x has it, but not the ESP32-S3 id
    with pytest.raises(RigError, match="serial number 'nope'"):
        X4M05(X4M05Config(usb_serial="nope")).open()


def test_wait_ready_pings_through_not_ready_while_the_x4_boots(scene) -> None:
    with X4M05Emulator(scene, boot_s=1.0) as emu, X4M05(X4M05Config(port=emu.port)) as radar:
        assert radar.ping() is False  # the port opens during boot: NOT_READY
        with pytest.raises(RigError, match="rejected by device: BUSY"):
            radar.set_fps(17)
        radar.wait_ready(timeout_s=5.0)
        assert radar.ping() is True and radar.set_fps(17) == pytest.approx(17.049, abs=5e-4)
    with X4M05Emulator(scene, boot_s=60.0) as emu, X4M05(X4M05Config(port=emu.port)) as radar:
        with pytest.raises(RigError, match=r"still not initialised \(PONG NOT_READY\) after 0.2 s"):
            radar.wait_ready(timeout_s=0.2)
