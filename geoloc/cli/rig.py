"""`geoloc rig RIG`: a rig's cameras with model, size, fields of view and mounting, then its GNSS lever arm."""

from __future__ import annotations

import numpy as np
import pandas as pd

from geoloc.cli.common import print_table


def cmd_rig(args) -> int:
    from geoloc.rig import load_rig

    rig = load_rig(args.rig)
    rows = []
    for name, cam in rig.cameras.items():
        d = cam.model.describe()
        rows.append({
            "camera": name, "model": d.get("model"), "width": cam.model.width, "height": cam.model.height,
            "hfov_deg": round(cam.model.hfov_deg, 2), "vfov_deg": round(cam.model.vfov_deg, 2),
            "x_m": round(float(cam.t_rig_m[0]), 3), "y_m": round(float(cam.t_rig_m[1]), 3),
            "z_m": round(float(cam.t_rig_m[2]), 3),
            "roll_deg": round(float(cam.rpy_deg[0]), 2), "pitch_deg": round(float(cam.rpy_deg[1]), 2),
            "yaw_deg": round(float(cam.rpy_deg[2]), 2),
        })
    print_table(pd.DataFrame(rows))
    lever = np.asarray(rig.gnss_lever_arm_rig_m, float)
    gnss = ", ".join(rig.gnss) if rig.gnss else "none (track = rig origin)"
    print(f"\nGNSS: {gnss}; lever arm (rig frame) = ({lever[0]:.3f}, {lever[1]:.3f}, {lever[2]:.3f}) m")
    return 0


def add_commands(subparsers) -> None:
    """Register `rig`."""
    q = subparsers.add_parser("rig", help="list a rig's cameras with model, size and fields of view")
    q.add_argument("rig")
    q.set_defaults(func=cmd_rig)
