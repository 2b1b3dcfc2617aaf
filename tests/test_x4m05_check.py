"""``rig check x4m05``: the emulator passes every clause; each injected firmware bug fails the clause naming it.

Every run goes through real pyserial on the emulator's pty. Nothing here asserts
how fast anything was: the check's own reply deadline (100 ms, the spec's) is
met by the emulator with a wide margin, and waits are bounded by events.
"""

from __future__ import annotations

import re

import json
import os

import pytest

from drivers.x4m05.emulator import DEFECTS, X4M05Emulator
from rig.check.x4m05 import check_port, simulated_device
from rig.cli import main

pytestmark = pytest.mark.usefixtures("no_collector_pauses")

STREAM_S = 1.0

CLAUSES = [
    "§4.1 ping", "§4.7 boot status", "§4.1 ping errors", "§4.2 firmware version", "§4.2 version errors",
    "§4.8 unknown codes", "§2 escaped commands", "§2 damaged commands", "§2 payload limit", "§4.3 fps ack",
    "§4.3 fps rounding", "§4.3 fps errors", "§4.4 frame area ack", "§4.4 frame area errors", "§4.5 set mode",
    "§4.8 error precedence", "§5 frame layout", "§5 frame counter", "§4.3 stream rate", "§4.6 clock monotonic",
    "§4.6 time request", "§6 device clock rate", "§2 device framing", "§1 replies",
]

DEFECT_BREAKS = {
    "frame_crc": ("§2 device framing", "crc_errors"),
    "fps_off": ("§4.3 stream rate", re.compile(r"\(\+(299[5-9]\d|300[0-4]\d) ppm, limit ±1000\)")),  # +3 %, ±50 ppm
    "unknown_silent": ("§4.8 unknown codes", "code 0x00 [00]: no reply within 1 s, expected ERROR NOT_RECOGNIZED"),
    "clock_backwards": ("§4.6 clock monotonic", "before the previous reply's t2"),
    "slow_area": ("§1 replies", "late, worst SET AREA"),
    "area_error_code": ("§4.4 frame area errors", "ERROR COMMAND_FAILED, expected ERROR INVALID_PARAMETER"),
    "counter_skip": ("§5 frame counter", "skipped"),
    "rx_limit_256": ("§2 payload limit", "4096-byte command (escaped to 8194 bytes) → no reply"),
    "fps_round_half_even": ("§4.3 fps rounding", "fps 32 acked 32.5 Hz"),
    "bin_rounded": ("§4.4 frame area ack", "ACK 0x14 (0.3598, 5.0372, 91 bins), expected ACK 0x14 (0.3598332, 5.037665, 91 bins)"),
    "max_area_refused": ("§4.4 frame area ack", "0–9.664 m: ERROR INVALID_PARAMETER, expected ACK 0x14"),
    "frame_after_stop": ("§4.5 set mode", "after the STOP's ACK"),
}


def test_every_defect_has_a_test() -> None:
    assert set(DEFECT_BREAKS) == set(DEFECTS)


def test_the_emulator_passes_every_clause() -> None:
    with simulated_device() as port:
        report = check_port(port, stream_s=STREAM_S)
    assert [r.clause for r in report.results] == CLAUSES
    assert report.ok, [(r.clause, r.detail) for r in report.failures()]
    details = {r.clause: r.detail for r in report.results}
    assert "s NOT_READY" in details["§4.1 ping"]  # boot_s 0.3: the first PONGs said NOT_READY, then READY
    assert details["§4.7 boot status"].startswith("seen: 0x11")
    assert "F = 1040 Hz (32 fps → 33 ticks)" in details["§4.3 fps rounding"]
    assert report.exit_code() == 0


@pytest.mark.parametrize("defect", sorted(DEFECT_BREAKS))
def test_an_injected_defect_fails_exactly_the_clause_that_names_it(defect: str) -> None:
    clause, words = DEFECT_BREAKS[defect]
    with simulated_device([defect]) as port:
        report = check_port(port, stream_s=STREAM_S)
    failed = report.failures()
    assert [r.clause for r in failed] == [clause], [(r.clause, r.detail) for r in failed]
    if isinstance(words, re.Pattern):
        assert words.search(failed[0].detail), failed[0].detail
    else:
        assert words in failed[0].detail
    assert report.exit_code() == 1


def test_cli_prints_one_strict_json_object_and_exits_1_on_a_defect(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["check", "x4m05", "--sim", "--sim-defect", "counter_skip", "--json", "--stream-s", "1"]) == 1
    out = json.loads(capsys.readouterr().out)
    assert out["ok"] is False and out["failed"] == 1 and out["passed"] == len(CLAUSES) - 1
    assert "defects counter_skip" in out["target"]
    assert [r["clause"] for r in out["results"] if not r["ok"]] == ["§5 frame counter"]


def test_unreachable_device_and_bad_usage_exit_2_with_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["check", "x4m05", "--port", "/dev/rig-test-no-such-port"]) == 2
    assert capsys.readouterr().err.strip() == (
        "rig: error: X4M05: cannot open /dev/rig-test-no-such-port: "
        "[Errno 2] could not open port /dev/rig-test-no-such-port: "
        "[Errno 2] No such file or directory: '/dev/rig-test-no-such-port'")
    master, slave = os.openpty()  # a port nobody answers on
    try:
        assert main(["check", "x4m05", "--port", os.ttyname(slave)]) == 2
        err = capsys.readouterr().err
        assert err.startswith("rig: error: X4M05 at /dev/") and "no reply to PING within 1 s" in err
    finally:
        os.close(master)
        os.close(slave)
    assert main(["check", "x4m05", "--sim-defect", "fps_off"]) == 2
    assert capsys.readouterr().err.strip() == "rig: error: --sim-defect needs --sim"
    assert main(["check", "x4m05", "--sim", "--stream-s", "0.1"]) == 2
    assert "--stream-s 0.1: must be 1–600 s" in capsys.readouterr().err
    assert main(["check", "x4m05", "--sim", "--port", "/dev/ttyACM0"]) == 2  # argparse: mutually exclusive
    assert "not allowed with argument" in capsys.readouterr().err


def test_unknown_defect_names_are_refused() -> None:
    with pytest.raises(ValueError, match="unknown defect.*no_such_bug; known: frame_crc"):
        X4M05Emulator(defects=["no_such_bug"])
