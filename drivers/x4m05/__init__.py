"""Novelda X4M05 UWB radar on an ESP32-S3 (USB serial, XeThru MCP framing).

``driver.X4M05`` is the host side, ``emulator.X4M05Emulator`` the firmware on a
pty, ``PROTOCOL.md`` the wire format both follow.
"""

from drivers.x4m05.driver import DriverEvent, DriverState, X4Frame, X4M05, X4M05Config

__all__ = ["DriverEvent", "DriverState", "X4Frame", "X4M05", "X4M05Config"]
