"""A report from a session: `geoloc.workflow.SessionWorkflow` add_click, review_object and write_report.

Clicks go into an annotator session, a reviewer confirms, NVDB corrections come out.

Simulates the `demo` drive at one frame a second (a few seconds), opens a new session on it through
`geoloc.workflow` (the same workflow the app runs), stores two clicks of every sign from the simulator's own base
pixels, confirms the signs (each review says what it did as a code and values, which the app puts in words) and
writes the NVDB correction report: what the app's report download holds.
"""

import sys
import tempfile
from pathlib import Path

import pandas as pd

from geoloc.recording import open_recording
from geoloc.session import Session, sqlite_path, write_config
from geoloc.simulate import simulate
from geoloc.workflow import SessionWorkflow


def main():
    tmp = Path(tempfile.mkdtemp(prefix="geoloc-example-"))
    simulate("demo", tmp / "recording", seed=0, frame_step=30)  # one frame a second: a few seconds to render
    rec = open_recording(tmp / "recording", cache="off")
    write_config(tmp / "session", rec.path, {"mode": "precise", "latency_ms": 100.0})
    flow = SessionWorkflow(tmp / "session", rec, Session(sqlite_path(tmp / "session")), {"mode": "precise",
                                                                                     "latency_ms": 100.0})
    clicks = pd.read_csv(tmp / "recording" / "clicks_truth.csv")
    clicks = clicks[clicks["object_id"].str.startswith("S") & clicks["distance_m"].between(6, 15)]
    for _, rows in clicks.groupby("object_id"):
        object_id = None  # the first click makes the object, the second adds to it
        for r in rows.iloc[[0, -1]].itertuples():  # the nearest and the farthest click within 6-15 m
            res = flow.add_click("Ada", r.camera, int(r.frame), float(r.u), float(r.v), object_id, {"kind": "sign"})
            object_id = res.change.object_id
        out = flow.review_object("Rita", object_id, "confirm")
        print(out.code, dict(out.values))  # a code and its values (`geoloc.workflow.OUTCOMES`): the app words them
    summary = flow.write_report(tmp / "report", analyst="Rita", progress=print)
    flow.close()
    print(f"{summary['corrections_written']} corrections for Datafangst in {tmp / 'report'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
