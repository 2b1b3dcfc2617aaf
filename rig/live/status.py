"""What the operator is told about the live analysis: each person's live rates, and what is wrong.

One function turns the two analysers' state into a :class:`LiveStatus`; the console (:mod:`rig.console`)
only formats it. People are the trial's pseudonyms, matched to the LiDAR's targets left to right and to
the radar's reflectors as scoring matches them (:func:`rig.score.metrics.associate_targets`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np


@dataclass(frozen=True)
class PersonLive:
    name: str
    lidar_bpm: float | None
    uwb_bpm: float | None
    tracked: bool
    """Registered by the LiDAR within the profile's ``lost_after_s``."""
    roi_points_now: int | None


@dataclass(frozen=True)
class LiveStatus:
    people: list[PersonLive]
    warnings: list[str] = field(default_factory=list)
    frames: int = 0
    """Depth frames analysed live."""
    skipped: int = 0
    """Depth frames the live analysis skipped to stay on the newest (never a recorder drop)."""


def live_status(lidar: Any, uwb: Any, names: Sequence[str], margin_bpm: float, lost_after_s: float,
                now_ns: int, radar_position: np.ndarray | None = None) -> LiveStatus:
    """The console's view of ``lidar`` (:class:`~rig.live.analysis.LiveLidar`) and ``uwb``
    (:class:`~rig.live.uwb.LiveUwb`) at host time ``now_ns``."""
    from rig.score.metrics import associate_targets

    last_ns, targets = lidar.snapshot()
    # The first people registered are the trial's (a later target is a newcomer or a segmentation ghost),
    # named left to right in the image.
    targets = sorted(sorted(targets, key=lambda t: t.index)[:len(names)], key=lambda t: t.position_m[0])
    reflectors = uwb.snapshot() if uwb is not None else []
    located = [r for r in reflectors if np.isfinite(r.range_m)]
    pairs = dict(associate_targets([np.asarray(t.position_m) for t in targets], [r.range_m for r in located],
                                   radar_position)[0]) if targets and located else {}
    warnings: list[str] = []
    if lidar.error:
        warnings.append(lidar.error)
    lost_ns = lost_after_s * 1e9
    if last_ns is not None and now_ns - last_ns > lost_ns:
        warnings.append(f"live LiDAR: no frame analysed for {(now_ns - last_ns) / 1e9:.1f} s")
    people = []
    for k, name in enumerate(names):
        target = targets[k] if k < len(targets) else None
        reflector = located[pairs[k]] if k in pairs else None
        uwb_bpm = reflector.rate_bpm if reflector is not None else None
        if target is None:
            if lidar.frames and last_ns is not None:
                warnings.append(f"{name}: not seen by the LiDAR")
            people.append(PersonLive(name, None, uwb_bpm, False, None))
            continue
        tracked = last_ns is not None and last_ns - target.last_stamp_ns <= lost_ns
        if not tracked:
            warnings.append(f"{name}: lost (not registered for {(last_ns - target.last_stamp_ns) / 1e9:.1f} s)")
        elif target.roi_points_now == 0:
            warnings.append(f"{name}: RoI empty (no chest/abdomen point in view)")
        lidar_bpm = target.rate_bpm
        if tracked and lidar_bpm is not None and uwb_bpm is not None and abs(lidar_bpm - uwb_bpm) > margin_bpm:
            warnings.append(f"{name}: LiDAR {lidar_bpm:.1f} bpm and UWB {uwb_bpm:.1f} bpm differ by "
                            f"{abs(lidar_bpm - uwb_bpm):.1f} bpm (margin {margin_bpm:g})")
        people.append(PersonLive(name, lidar_bpm, uwb_bpm, tracked, target.roi_points_now))
    return LiveStatus(people, warnings, lidar.frames, lidar.mailbox.skipped)


__all__ = ["LiveStatus", "PersonLive", "live_status"]
