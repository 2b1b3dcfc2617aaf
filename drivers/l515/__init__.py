"""Intel RealSense L515: driver (``driver``), software-device simulator (``simulator``), .bag import (``bag``).

Only the driver is imported here; the simulator pulls in the scene renderer
(open3d), which a lab machine streaming a real camera does not need.
"""

from drivers.l515.driver import (
    L515,
    DeviceInfo,
    Intrinsics,
    L515Config,
    L515DepthFrame,
    StreamState,
    StreamStats,
)

__all__ = ["L515", "L515Config", "L515DepthFrame", "Intrinsics", "DeviceInfo", "StreamState", "StreamStats"]
