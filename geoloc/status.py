"""Per-element status codes shared by every vectorised function.

Vectorised functions return NaN where they cannot answer, plus a status array (uint8) saying why. `NAMES[status]`
gives the strings written to CSV files (column `status`).
"""

from __future__ import annotations

import numpy as np

OK = 0
OUTSIDE_IMAGE = 1  # pixel outside the image rectangle [-0.5, W-0.5] x [-0.5, H-0.5]
OUTSIDE_FIELD = 2  # pixel/ray outside the camera model's valid field (polynomial not invertible there, behind lens)
ABOVE_HORIZON = 3  # ray at or above the horizon: no ground intersection
NO_POSE = 4  # frame time outside the track or inside a gap longer than the allowed one
CAR_MASK = 5  # pixel on the car bonnet (the rig's car-mask)
BEHIND_CAMERA = 6  # a world point behind the camera (projection only)
NO_POSITION = 7  # the ground point has no valid coordinates: past a pole (|lat| > 90) or not finite in UTM33

NAMES = np.array(
    ["ok", "outside_image", "outside_field", "above_horizon", "no_pose", "car_mask", "behind_camera",
     "no_position"]
)


def names(status: np.ndarray) -> np.ndarray:
    """Status codes -> their CSV names."""
    return NAMES[np.asarray(status, dtype=np.intp)]
