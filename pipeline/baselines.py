"""The paper's baselines, for the ablation against MICP.

* ICP translation alone (Fig. 6): ``oo'_ICP · z`` holds the respiration when the
  device stands still, and device motion on top of it when it moves.
* Direct RoI motion (Fig. 5): after ICP has aligned the frame to the first one,
  the mean depth of the points that land on the RoI. The paper shows it fails:
  rigid ICP absorbs part of the chest motion and the point sampling changes
  with distance.
"""

from __future__ import annotations

import numpy as np

from pipeline.micp import ReferenceCloud


def icp_only_signal(icp_z: np.ndarray) -> np.ndarray:
    """Fig. 6: the ICP translation along the optical axis, as is."""
    return np.asarray(icp_z, float)


def direct_roi_depth(reference: ReferenceCloud, roi: np.ndarray, aligned_source: np.ndarray,
                     max_distance_m: float = 0.03) -> float:
    """Fig. 5: minus the mean depth of aligned points whose nearest reference point is in the RoI.

    Negated so that the chest moving toward the camera (inhalation) reads positive,
    like the MICP signal. NaN when no point lands on the RoI.
    """
    nearest, dist2 = reference.nearest_within(aligned_source, max_distance_m)  # points beyond it unsearched
    on_roi = (nearest >= 0) & (dist2 <= max_distance_m**2)
    on_roi[on_roi] = roi[nearest[on_roi]]
    if not on_roi.any():
        return float("nan")
    return -float(aligned_source[on_roi, 2].mean())
