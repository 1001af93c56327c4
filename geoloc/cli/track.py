"""`geoloc track`: observations proposed for every clicked object from its clicks (`geoloc.assist`).

    geoloc track --recording R --clicks CLICKS.csv --out PROPOSALS.csv [--max-range 20] [--latency-ms L]
                 [--mode precise|paper] [--all]

The output holds the clicks CSV's columns plus `source` (`click` or `tracked`), `score` and `status` (`clicked`
for the clicks, `proposed` for the proposals), then `frame, u_pred, v_pred, fb_err_px`. Without `--all` only the
clicks and the proposed rows are written, so the file is itself a clicks CSV for `geoloc locate --fuse`; `--all`
adds the rejected frames with their reason (`fb_error`, `leaves_image`, `car_mask`, `far_from_prediction`,
`out_of_range`, `lost`). `--latency-ms` defaults to the recording's `gnss_latency_ms` (recording.json), else 0.
`add_commands(subparsers)` registers it with the `geoloc` parser (`geoloc.cli`).
"""

from __future__ import annotations

import sys

import numpy as np
import pandas as pd

from geoloc.cli.common import LATENCY_MS, number
from geoloc.errors import InputError
from geoloc.io import round_floats

_EXTRA = ["frame", "u_pred", "v_pred", "fb_err_px"]


def _latency(args, rec) -> float:
    if args.latency_ms is not None:
        return float(args.latency_ms)
    v = rec.meta.get("gnss_latency_ms")
    return float(v) if isinstance(v, (int, float)) and np.isfinite(v) else 0.0


def _output(clicks: pd.DataFrame, props: pd.DataFrame, keep_all: bool) -> pd.DataFrame:
    """Clicks (source click) then proposals, in the clicks' columns + source, score, status + extras."""
    base = clicks.assign(source="click", score=1.0, status="clicked")
    if not keep_all:
        props = props[props["status"] == "proposed"]
    cols = [c for c in clicks.columns if c != "frame"]
    cols += [c for c in ("source", "score", "status") if c not in cols]
    cols += [c for c in _EXTRA if c not in cols]
    base = base.reindex(columns=cols)
    tracked = props.reindex(columns=cols)
    for c, d in (("u", 3), ("v", 3), ("u_pred", 3), ("v_pred", 3), ("fb_err_px", 4)):
        tracked[c] = round_floats(props[c].astype(float), d)
    out = pd.concat([base, tracked], ignore_index=True)
    out["score"] = round_floats(out["score"].astype(float), 3)
    out["t_us"] = out["t_us"].astype(np.int64)
    out["frame"] = out["frame"].astype(np.int64)
    return out.sort_values(["object_id", "camera", "t_us"], kind="stable").reset_index(drop=True)


def cmd_track(args) -> int:
    from geoloc.assist import propose_all
    from geoloc.io import check_output_file, read_csv_checked, write_csv_atomic
    from geoloc.recording import open_recording

    out_path = check_output_file(args.out, inputs=[args.clicks])
    clicks = read_csv_checked(args.clicks, required=["object_id", "camera", "t_us", "u", "v"],
                              numeric=["t_us", "u", "v"], integer=["t_us"], nonempty=["object_id", "camera"])
    clicks["t_us"] = clicks["t_us"].astype(np.int64)
    if "frame" in clicks.columns:
        clicks = clicks.drop(columns="frame")  # frames follow from t_us in the recording
    rec = open_recording(args.recording)
    try:
        unknown = sorted(set(clicks["camera"]) - set(rec.cameras))
        if unknown:
            raise InputError(f"camera {unknown[0]!r} has no frames in {args.recording} (cameras: "
                             f"{', '.join(rec.cameras)})", str(args.clicks))
        frames = np.zeros(len(clicks), dtype=np.int64)
        for cam, idx in clicks.groupby("camera").groups.items():
            frames[clicks.index.get_indexer(idx)] = rec.camera(cam).frame_at_time(clicks.loc[idx, "t_us"].to_numpy())
        props = propose_all(rec, clicks, latency_ms=_latency(args, rec), mode=args.mode,
                            max_range_m=args.max_range, other_cameras=not args.clicked_cameras_only)
    finally:
        rec.close()
    out = _output(clicks.assign(frame=frames), props, args.all)
    write_csv_atomic(out, out_path)
    n_prop = int((props["status"] == "proposed").sum())
    print(f"geoloc track: {len(clicks)} clicks of {clicks['object_id'].nunique()} objects -> {n_prop} proposed "
          f"({len(props) - n_prop} frames rejected) in {out_path}", file=sys.stderr)
    return 0


def add_commands(subparsers) -> None:
    """Register `track`."""
    from geoloc.vocab import DEFAULT_MODE, MODES

    q = subparsers.add_parser("track", help="propose observations of every clicked object in its other frames",
                              description="Predicts each clicked object in the other frames of its camera(s) and "
                              "refines it with Lucas-Kanade tracking from the click (geoloc.assist).")
    q.add_argument("--recording", required=True, help="recording folder (rig.json, track.csv, cameras/)")
    q.add_argument("--clicks", required=True, help="clicks CSV: object_id, camera, t_us, u, v")
    q.add_argument("--out", required=True, help="proposals CSV")
    q.add_argument("--max-range", type=number(0.5, 500.0), default=20.0, help="metres from the camera (20)")
    q.add_argument("--latency-ms", type=LATENCY_MS, default=None,
                   help="GNSS latency (default: the recording's gnss_latency_ms, else 0)")
    q.add_argument("--mode", choices=MODES, default=DEFAULT_MODE, help="how the clicks are located")
    q.add_argument("--all", action="store_true", help="also write the rejected frames with their reason")
    q.add_argument("--clicked-cameras-only", action="store_true",
                   help="propose only in the cameras that were clicked (default: also in the other cameras that see "
                        "the object)")
    q.set_defaults(func=cmd_track)
