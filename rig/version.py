"""The software version recorded into every file."""

from importlib.metadata import PackageNotFoundError, version


def software_version() -> str:
    try:
        return version("lidar-rig")
    except PackageNotFoundError:
        return "0+unknown"
