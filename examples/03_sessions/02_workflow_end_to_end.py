"""The workflow API end to end: `geoloc.workflow.open_workflow`, `add_click`, `estimates_frame`, `write_report`.

Simulates the `demo` drive at one frame a second, makes a session folder on it (`geoloc.session.write_config`:
session.json), opens it with `open_workflow` (as the CLI does; the app runs the same workflow), adds two clicks
of every sign from the simulator's own base pixels, reads the fused estimates (one row per object: position,
sigma, error against the CPOS truth, offset from its NVDB record) and writes the NVDB correction report.

    .venv/bin/python examples/03_sessions/02_workflow_end_to_end.py
"""

import sys
import tempfile
from pathlib import Path

import pandas as pd

from geoloc.session import write_config
from geoloc.simulate import simulate
from geoloc.workflow import open_workflow


def main():
    tmp = Path(tempfile.mkdtemp(prefix="geoloc-example-"))
    simulate("demo", tmp / "recording", seed=0, frame_step=30)  # one frame a second: a few seconds to render
    write_config(tmp / "session", tmp / "recording", {"mode": "precise", "latency_ms": 100.0})
    flow = open_workflow(tmp / "session", default_analyst="Ada")
    try:
        clicks = pd.read_csv(tmp / "recording" / "clicks_truth.csv")
        clicks = clicks[clicks["object_id"].str.startswith("S") & clicks["distance_m"].between(6, 15)]
        for _, rows in clicks.groupby("object_id"):
            object_id = None  # the first click makes the object, the second adds to it
            for r in rows.iloc[[0, -1]].itertuples():  # the nearest and the farthest click within 6-15 m
                res = flow.add_click("Ada", r.camera, int(r.frame), float(r.u), float(r.v), object_id,
                                     {"kind": "sign"})
                object_id = res.change.object_id
        est = flow.estimates_frame()
        cols = ["object_id", "lat", "lon", "sigma_m", "n_obs", "error_m", "nvdb_offset_m"]
        digits = {"lat": 7, "lon": 7, "sigma_m": 3, "error_m": 3, "nvdb_offset_m": 3}
        print(est[cols].round(digits).to_string(index=False))
        print(f"objects={len(est)} median_error_m={est['error_m'].median():.3f}")
        summary = flow.write_report(tmp / "report", analyst="Ada", include_unreviewed=True)
    finally:
        flow.close()
    print(f"{summary['corrections_written']} corrections for Datafangst in {tmp / 'report'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
