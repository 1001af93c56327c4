"""A second process on a PostgreSQL session store, driven line by line on stdin (for tests/test_session_pg.py).

    python tests/pg_writer.py URL ANALYST

Commands (one per line), each answered by one JSON line on stdout once the store returned (acknowledged = committed):
    click [OBJECT_ID]      a click (a new sign without OBJECT_ID)      -> {"ok": true, "obs": id, "object": id}
    clicks N               N clicks, one answer line each
    edit OBJECT_ID CODE    set the sign code                           -> {"ok": true, "action": id}
    show OBJECT_ID         the sign code in this process's mirror      -> {"ok": true, "sign_code": "..."}
    count                  live observations in the mirror             -> {"ok": true, "n": n}
    quit
A refused write answers {"ok": false, "error": "..."}.
"""

from __future__ import annotations

import json
import sys

from geoloc.session import Session, StoreError

EST = {"status": "ok", "lat": 63.43, "lon": 10.39, "distance_m": 10.0, "range_m": 10.5, "cov_ee": 0.005,
       "cov_en": 0.0, "cov_nn": 0.005}


def say(**kw) -> None:
    print(json.dumps(kw), flush=True)


def main() -> int:
    url, analyst = sys.argv[1], sys.argv[2]
    s = Session(url)
    say(ok=True, ready=True)
    n_click = 0
    try:
        for line in sys.stdin:
            cmd, *args = line.split()
            try:
                if cmd in ("click", "clicks"):
                    times = int(args[0]) if cmd == "clicks" else 1
                    oid = int(args[0]) if cmd == "click" and args else None
                    for _ in range(times):
                        n_click += 1
                        ch = s.add_observation(analyst, oid, "C3", n_click, 1000 + n_click, 10.0 + n_click, 20.0,
                                               EST, None if oid else {"kind": "sign", "sign_code": "302"})
                        say(ok=True, obs=ch.observation_id, object=ch.object_id, action=ch.action_id)
                elif cmd == "edit":
                    ch = s.update_object(analyst, int(args[0]), sign_code=args[1])
                    say(ok=True, action=ch.action_id)
                elif cmd == "show":
                    say(ok=True, sign_code=s.objects[int(args[0])].sign_code)
                elif cmd == "count":
                    say(ok=True, n=len(s.live_observations()))
                elif cmd == "quit":
                    break
            except (StoreError, ValueError, KeyError) as exc:
                say(ok=False, error=str(exc))
    finally:
        s.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
