"""``rig check …``: firmware conformance checks, one per device contract.

Each check runs the whole contract of a device's ``PROTOCOL.md`` against a
device (the real one, or its simulator) and prints a pass/fail table, or one
JSON object with ``--json``. Exit codes: 0 every check passed, 1 a check
failed, 2 the device could not be reached or the command line was wrong.

Like :mod:`rig.bench`, this table is the one place that lists them; each check
lives in its own module and declares its own options.
"""

from __future__ import annotations

from rig.lazy_commands import lazy_table

# name: (help, module, name of its add-arguments function, name of its runner)
_TABLE: dict[str, tuple[str, str, str, str]] = {
    "x4m05": ("X4M05 ESP32-S3 firmware against drivers/x4m05/PROTOCOL.md (--port, --usb-serial or --sim)",
              "rig.check.x4m05", "add_arguments", "check_x4m05"),
    "base": ("robot base over BLE: frames, NACKs, pairing, telemetry, clock, watchdog, limits (moves it ≤ 0.1 m, slowly)",
             "rig.check.base", "add_arguments", "check_base"),
}


CHECKS = lazy_table(_TABLE)
