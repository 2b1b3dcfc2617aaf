"""Four-wheeled robot base over Bluetooth LE (Nordic UART Service).

* :mod:`.protocol` – frame encode/decode (the wire format in PROTOCOL.md)
* :mod:`.driver` – :class:`RobotBase`, the async bleak driver with limits, heartbeat and reconnect
* :mod:`.simulator` – firmware + physics behind a bumble GATT server
* :mod:`.bumble_backend` – a bleak backend over an in-process bumble link
"""

from drivers.robot_base.driver import BleakBackendClasses, PairingRefused, RobotBase, RobotBaseConfig, TelemetrySample

__all__ = ["BleakBackendClasses", "PairingRefused", "RobotBase", "RobotBaseConfig", "TelemetrySample"]
