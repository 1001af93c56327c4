"""Per-client (per browser tab) state: who is annotating, which camera and frame they look at, what is selected.

Everything shared (the recording, the session store, fused estimates) lives in `annotator.workspace`; this is
only what differs between analysts working at the same time. A reload is a new viser client and starts a new
`ClientState` (the analyst name comes back from the browser's localStorage).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

OVERLAYS = {
    "observations": "Observations of the selected object",
    "estimates": "Fused estimates within 30 m",
    "truth": "CPOS truth within 30 m",
    "nvdb": "NVDB signs within 30 m",
    "ellipse": "Uncertainty ellipse (95 %)",
    "rings": "Ground distance rings 5 / 10 / 15 m",
}


@dataclass
class ClientState:
    client_id: int
    camera: str
    frame: int = 0
    analyst: str = ""
    selected: int | None = None  # object id; None = the next click starts a new object
    selected_obs: int | None = None  # observation id chosen for deletion
    playing: bool = False
    overlays: dict[str, bool] = field(default_factory=lambda: {k: k != "rings" for k in OVERLAYS})
    # what a new object gets (used while nothing is selected)
    new_kind: str = "sign"
    new_code: str = ""
    new_note: str = ""
    last_code: str = ""  # the sign code of the last new object: offered for the next one, never set by itself
    message: str = ""  # the last message shown to this analyst
    seen_version: int = -1  # workspace version last drawn
    frame_readable: bool = True
    overlays_hidden: bool = False  # H: every overlay off until H again (the layer switches are kept)
    worklist_nvdb: str | None = None  # the NVDB sign this tab's worklist is on (a click starts an object linked to it)
    label_scale: float = 2.5  # image pixels per screen pixel at the tab's zoom (sizes the overlay labels)
    lock: threading.RLock = field(default_factory=threading.RLock, repr=False)


class Clients:
    """Thread-safe registry client_id -> per-client context object (whatever the app keeps per client)."""

    def __init__(self):
        self._lock = threading.Lock()
        self._items: dict[int, object] = {}

    def add(self, client_id: int, ctx) -> None:
        with self._lock:
            self._items[client_id] = ctx

    def remove(self, client_id: int):
        with self._lock:
            return self._items.pop(client_id, None)

    def get(self, client_id: int):
        with self._lock:
            return self._items.get(client_id)

    def all(self) -> list:
        with self._lock:
            return list(self._items.values())

    def __len__(self) -> int:
        with self._lock:
            return len(self._items)
