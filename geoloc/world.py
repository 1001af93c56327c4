"""Rig frame <-> local level frame <-> local ENU, at a vehicle pose.

Frames (see the README conventions table):
- rig: FLU, x forward, y left, z up, origin on the ground under the rear-axle midpoint (DriveWorks).
- level: the rig frame with the vehicle's pitch and roll removed (z is the local vertical); x still points along
  the vehicle's heading projected on the horizontal plane.
- ENU: local tangent plane, e east, n north, u up.

Vehicle attitude uses the same right-handed rotation sense as the DriveWorks rig: `level = Ry(pitch) Rx(roll) rig`,
so positive `pitch_deg` is nose DOWN and positive `roll_deg` lifts the left side (right side down).
Heading is degrees clockwise from true north of the rig's x axis.

All functions take and return component arrays (broadcasting), which is faster than (N,3,3) matrix stacks.
"""

from __future__ import annotations

import numpy as np


def rig_to_level(x, y, z, pitch_deg, roll_deg):
    """Rotate rig-frame vectors into the level frame: Ry(pitch) @ Rx(roll) @ v."""
    cr, sr = np.cos(np.radians(roll_deg)), np.sin(np.radians(roll_deg))
    cp, sp = np.cos(np.radians(pitch_deg)), np.sin(np.radians(pitch_deg))
    y1 = cr * y - sr * z
    z1 = sr * y + cr * z
    return cp * x + sp * z1, y1, -sp * x + cp * z1


def level_to_rig(x, y, z, pitch_deg, roll_deg):
    """Inverse of `rig_to_level`: Rx(-roll) @ Ry(-pitch) @ v."""
    cr, sr = np.cos(np.radians(roll_deg)), np.sin(np.radians(roll_deg))
    cp, sp = np.cos(np.radians(pitch_deg)), np.sin(np.radians(pitch_deg))
    x1 = cp * x - sp * z
    z1 = sp * x + cp * z
    return x1, cr * y + sr * z1, -sr * y + cr * z1


def level_to_enu(x, y, heading_deg):
    """Horizontal level-frame components (forward, left) -> (east, north) for a heading clockwise from north."""
    s, c = np.sin(np.radians(heading_deg)), np.cos(np.radians(heading_deg))
    return x * s - y * c, x * c + y * s


def enu_to_level(east, north, heading_deg):
    """Inverse of `level_to_enu`: (east, north) -> (forward, left)."""
    s, c = np.sin(np.radians(heading_deg)), np.cos(np.radians(heading_deg))
    return east * s + north * c, -east * c + north * s

