"""A tiny synthetic recording for tests and benchmarks (not used by the app itself).

`make_recording(out_dir)` writes a valid recording folder (see docs/recording-format.md): the NAPLab rig read
from ../shared/reference/rigs (copied into `out_dir`, never into the project), a straight 5 Hz track, one camera
of JPEG frames in which each ground-truth object's base is drawn as a dot exactly where `geoloc.project` puts it,
`truth.csv`, `clicks_truth.csv` and an NVDB `signs.csv` with one sign displaced. Deterministic.
"""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
RIG_8CAM = ROOT.parent / "shared" / "reference" / "rigs" / "naplab_ntnu_kia_niro_8cam_rig.json"
LAT0, LON0 = 63.4305, 10.3951
T0_US = 1_700_000_000_000_000


def make_recording(out_dir, n_frames: int = 40, fps: float = 10.0, camera: str = "C3_tricam120",
                   speed_mps: float = 8.0, heading_deg: float = 30.0, jpeg_quality: int = 80,
                   broken_frames: tuple[int, ...] = (), base_z_m: dict[str, float] | None = None) -> Path:
    """Write the recording; frames listed in `broken_frames` are written as garbage bytes (unreadable).
    `base_z_m`: object id -> its base's height above the road plane (e.g. {"S2": -1.0}: S2 stands in a 1 m ditch);
    its clicks_truth pixels are then the projection of that 3D base, and its truth `h` says so."""
    from geoloc import geodesy
    from geoloc.io import write_csv_atomic
    from geoloc.project import world_to_pixel
    from geoloc.rig import load_rig
    from geoloc.track import Track, write_track

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(RIG_8CAM, out / "rig.json")
    rig = load_rig(out / "rig.json")

    duration_s = n_frames / fps + 2.0
    t_s = np.arange(0.0, duration_s + 1e-9, 0.2)
    dist = speed_mps * t_s
    e = dist * np.sin(np.radians(heading_deg))
    n = dist * np.cos(np.radians(heading_deg))
    lat, lon = geodesy.latlon_from_enu(LAT0, LON0, e, n)
    t_us = T0_US + np.rint(t_s * 1e6).astype(np.int64)
    track = Track.from_arrays(t_us, lat, lon, heading_deg=np.full(len(t_s), heading_deg),
                              speed_mps=np.full(len(t_s), speed_mps), sigma_m=np.full(len(t_s), 0.02))
    write_track(track, out / "track.csv")

    # objects: (id, kind, metres ahead of the start, metres to the right)
    objs = [("S1", "sign", 18.0, 4.0), ("M1", "marker", 24.0, -3.5), ("S2", "sign", 34.0, 5.0),
            ("S3", "sign", 45.0, -4.5)]
    hr = np.radians(heading_deg)
    fwd = np.array([np.sin(hr), np.cos(hr)])
    right = np.array([np.cos(hr), -np.sin(hr)])
    # the GNSS antenna is what the track follows; place objects relative to it
    pts = np.array([a * fwd + r * right for _, _, a, r in objs])
    olat, olon = geodesy.latlon_from_enu(LAT0, LON0, pts[:, 0], pts[:, 1])
    oe, on = geodesy.utm33_from_latlon(olat, olon)
    oz = np.array([(base_z_m or {}).get(o[0], 0.0) for o in objs])
    truth = pd.DataFrame({"object_id": [o[0] for o in objs], "kind": [o[1] for o in objs], "e_utm33": oe,
                          "n_utm33": on, "h": 40.0 + oz})
    write_csv_atomic(truth, out / "truth.csv", float_format="%.4f")

    cam = rig.camera(camera)
    w, h = cam.model.width, cam.model.height
    folder = out / "cameras" / camera
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    base = np.zeros((h, w, 3), np.uint8)
    base[: h // 2] = (200, 170, 120)  # sky (BGR)
    base[h // 2:] = (90, 95, 100)  # road
    noise = rng.integers(0, 25, size=(h, w, 1), dtype=np.uint8)
    base = cv2.add(base, np.repeat(noise, 3, axis=2))
    ft = T0_US + 500_000 + np.rint(np.arange(n_frames) / fps * 1e6).astype(np.int64)
    rows, clicks = [], []
    for i, t in enumerate(ft):
        img = base.copy()
        uv, status, rng_m = world_to_pixel(rig, track, camera, int(t), olat, olon, oz)
        for k, (oid, kind, *_rest) in enumerate(objs):
            if status[k] != 0 or rng_m[k] > 60:
                continue
            u, v = uv[k]
            top = (int(round(u)), int(round(v - 8000 / max(rng_m[k], 1))))
            cv2.line(img, (int(round(u)), int(round(v))), top, (60, 60, 60), 3)
            cv2.circle(img, top, max(4, int(600 / max(rng_m[k], 1))), (0, 0, 255) if kind == "sign"
                       else (0, 140, 255), -1)
            cv2.circle(img, (int(round(u)), int(round(v))), 3, (255, 255, 255), -1)
            clicks.append((oid, camera, i, int(t), float(u), float(v), float(rng_m[k])))
        name = f"{i:06d}.jpg"
        if i in broken_frames:
            (folder / name).write_bytes(b"\xff\xd8\xff not a real jpeg \xff\xd9")
        else:
            ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
            (folder / name).write_bytes(buf.tobytes())
        rows.append((i, int(t), name))
    write_csv_atomic(pd.DataFrame(rows, columns=["frame", "t_us", "file"]), folder / "frames.csv")
    write_csv_atomic(pd.DataFrame(clicks, columns=["object_id", "camera", "frame", "t_us", "u", "v",
                                                   "distance_m"]), out / "clicks_truth.csv")
    _write_nvdb(out / "nvdb", truth, olat, olon, fwd)
    (out / "recording.json").write_text(json.dumps({"name": "annotator-test", "description":
                                                    "tiny synthetic drive for annotator tests"}) + "\n")
    return out


def _write_nvdb(folder: Path, truth: pd.DataFrame, lat, lon, fwd) -> None:
    from geoloc import geodesy
    from geoloc.nvdb import SIGN_COLUMNS

    folder.mkdir(parents=True, exist_ok=True)
    signs = truth["kind"].to_numpy() == "sign"
    la, lo = np.asarray(lat)[signs].copy(), np.asarray(lon)[signs].copy()
    # the first sign is displaced 3 m along the road in NVDB
    la[0], lo[0] = geodesy.latlon_from_enu(la[0], lo[0], 3 * fwd[0], 3 * fwd[1])
    e, n = geodesy.utm33_from_latlon(la, lo)
    k = len(la)
    # as NVDB holds them: a sign point (95) with the position, and its plate (96) with the sign number
    points = pd.DataFrame({
        "nvdb_id": 1000 + np.arange(k), "type_id": 95, "versjon": 1, "sist_modifisert": "2024-01-01T00:00:00",
        "egengeometri": "true", "e_utm33": e, "n_utm33": n, "h": 40.0, "lat": la, "lon": lo,
        "skiltnummer": "", "tekst": "", "ansiktsside": "", "parent_id": "",
        "child_ids": [str(2000 + i) for i in range(k)],
    })
    plates = points.assign(nvdb_id=2000 + np.arange(k), type_id=96, egengeometri="false", skiltnummer="302",
                           tekst=["<b>Innkjøring forbudt</b>"] + [""] * (k - 1), parent_id=points["nvdb_id"],
                           child_ids="")
    pd.concat([points, plates])[SIGN_COLUMNS].to_csv(folder / "signs.csv", index=False)


# ------------------------------------------------------------------------------------------- websocket client


_SAVED = re.compile(r"All changes saved\*\* \(last [^)]*\) · \d+ objects, (\d+) observations")


class WsClient:
    """A minimal viser client over a real websocket (no browser), for tests and the benchmark.

    It speaks viser's wire protocol (zstd-compressed msgpack from the server, msgpack to it), keeps every GUI
    element and scene node the server created for it, and can click the frame at a pixel, move GUI inputs and
    trigger commands exactly as the browser would.
    """

    def __init__(self, url: str, width: int = 1600, height: int = 900):
        import threading

        import viser
        from websockets.sync.client import connect

        self._viser = viser
        ws_url = url.replace("http://", "ws://").replace("https://", "wss://")
        from viser import _messages as m

        self.m = m
        self.ws = connect(ws_url, subprotocols=[f"viser-v{viser.__version__}"], max_size=None, compression=None,
                          open_timeout=10)
        self.cv = threading.Condition()
        self.log: list[tuple[float, dict]] = []
        self.gui: dict[str, dict] = {}  # uuid -> {"type", "label", "value", "markdown", "options"}
        self.scene: dict[str, dict] = {}  # node name -> last create message
        self.commands: dict[str, str] = {}  # label -> uuid
        self.modals: dict[str, str] = {}  # uuid -> title (open modals)
        self.closed = False
        self.local_storage: dict[str, str] = {}  # answers the server's localStorage requests, like a browser
        self._thread = threading.Thread(target=self._recv, daemon=True, name="ws-client")
        self._thread.start()
        self.send(m.ViewerCameraMessage(wxyz=(1.0, 0.0, 0.0, 0.0), position=(0.0, 0.0, -2.0), fov=0.6, near=0.01,
                                        far=100.0, image_height=height, image_width=width, look_at=(0.0, 0.0, 0.0),
                                        up_direction=(0.0, -1.0, 0.0)))

    # -- receiving -------------------------------------------------------------------------------------
    def _recv(self) -> None:
        import time

        import msgspec
        import zstandard

        dctx = zstandard.ZstdDecompressor()
        while True:
            try:
                raw = self.ws.recv()
            except Exception:
                with self.cv:
                    self.closed = True
                    self.cv.notify_all()
                return
            n_inner = int.from_bytes(raw[0:8], "little")
            n_comp = int.from_bytes(raw[8:16], "little")
            inner = dctx.decompress(raw[16:16 + n_comp], max_output_size=n_inner)
            batch = msgspec.msgpack.decode(inner)
            now = time.perf_counter()
            with self.cv:
                for msg in batch["messages"]:
                    self._apply(msg)
                    self.log.append((now, msg))
                self.cv.notify_all()

    def _apply(self, msg: dict) -> None:
        t = msg.get("type", "")
        if t.startswith("Gui") and "uuid" in msg and "props" in msg:
            p = msg["props"]
            self.gui[msg["uuid"]] = {"type": t, "label": p.get("label"), "value": msg.get("value", p.get("value")),
                                     "markdown": p.get("_markdown"), "options": p.get("options")}
        elif t == "GuiUpdateMessage" and msg["uuid"] in self.gui:
            g = self.gui[msg["uuid"]]
            for k, v in msg["updates"].items():
                g["markdown" if k == "_markdown" else k] = v
        elif t == "GuiRemoveMessage":
            self.gui.pop(msg.get("uuid"), None)
        elif t == "GuiModalMessage":
            self.modals[msg["uuid"]] = msg["title"]
        elif t == "GuiCloseModalMessage":
            self.modals.pop(msg["uuid"], None)
        elif t == "RegisterCommandMessage":
            self.commands[msg["props"]["label"]] = msg["uuid"]
        elif "name" in msg and "props" in msg and t.endswith("Message") and t not in ("SceneNodeUpdateMessage",):
            self.scene[msg["name"]] = msg
        elif t == "RemoveSceneNodeMessage":
            self.scene.pop(msg.get("name"), None)
        elif t == "LocalStorageSetItemMessage":
            self.local_storage[msg["key"]] = msg["value"]
        elif t == "LocalStorageGetItemRequestMessage":
            import threading

            from annotator.viser_page import FIRST_FRAME_KEY

            if msg["key"].endswith(FIRST_FRAME_KEY):  # answered by the page: this client "draws" what it receives
                value = "1" if "/frame" in self.scene else None
            else:
                value = self.local_storage.get(msg["key"])
            reply = self.m.LocalStorageGetItemResponseMessage(value=value, error=None,
                                                                request_uuid=msg["request_uuid"])
            threading.Thread(target=self.send, args=(reply,), daemon=True).start()

    def wait_for(self, pred, timeout: float = 10.0):
        """Wait until `pred()` (called under the lock) is truthy; return its value. Raises TimeoutError."""
        import time

        end = time.monotonic() + timeout
        with self.cv:
            while True:
                v = pred()
                if v:
                    return v
                left = end - time.monotonic()
                if left <= 0 or self.closed:
                    raise TimeoutError("condition not met in time")
                self.cv.wait(min(left, 0.1))

    # -- finding things ---------------------------------------------------------------------------------
    def uuid(self, label: str) -> str:
        with self.cv:
            for u, g in self.gui.items():
                if g["label"] == label and g["type"] not in ("GuiFolderMessage", "GuiTabGroupMessage"):
                    return u
        raise KeyError(label)

    def value(self, label: str):
        with self.cv:
            return self.gui[self.uuid(label)]["value"]

    def markdown(self, contains: str) -> str | None:
        with self.cv:
            for g in self.gui.values():
                if g["markdown"] and contains in g["markdown"]:
                    return g["markdown"]
        return None

    def saw_markdown(self, contains: str) -> bool:
        """True if any markdown ever sent (not only the current one) contained `contains`: for transient messages
        such as a refusal, which a later status line may replace before a test looks."""
        with self.cv:
            for _, msg in self.log:
                p = msg.get("props") or msg.get("updates") or {}
                text = p.get("_markdown") if isinstance(p, dict) else None
                if isinstance(text, str) and contains in text:
                    return True
        return False

    def saved_counts(self) -> list[int]:
        """Every observation count the tab's status line said was saved ("✔ All changes saved ... N observations",
        sent only after the commit), in the order they came: the clicks this client was told are saved."""
        with self.cv:
            texts = [(msg.get("props") or msg.get("updates") or {}) for _, msg in self.log]
        out = []
        for p in texts:
            m = _SAVED.search(p.get("_markdown") or "") if isinstance(p, dict) else None
            if m:
                out.append(int(m.group(1)))
        return out

    def saved_count(self) -> int:
        """The observation count of the status line as it is now when it says all is saved (-1 otherwise)."""
        m = _SAVED.search(self.markdown("All changes saved") or "")
        return int(m.group(1)) if m else -1

    def labels(self) -> list[str]:
        with self.cv:
            return [m["props"]["text"] for m in self.scene.values() if m.get("type") == "LabelMessage"]

    def ready(self, timeout: float = 20.0) -> None:
        """Wait for the frame node, the panel and the first frame's info line."""
        self.wait_for(lambda: "/frame" in self.scene and any(g["label"] == "Frame" for g in self.gui.values())
                      and any(g["markdown"] and g["markdown"].startswith("Frame **") for g in self.gui.values()),
                      timeout)

    # -- acting -------------------------------------------------------------------------------------------
    def send(self, message) -> None:
        import msgspec

        self.ws.send(msgspec.msgpack.encode(message.as_serializable_dict()))

    def set(self, label: str, value) -> None:
        self.send(self.m.GuiUpdateMessage(self.uuid(label), {"value": value}))

    def press(self, label: str) -> None:
        self.send(self.m.GuiUpdateMessage(self.uuid(label), {"value": True}))

    def command(self, label: str) -> None:
        self.send(self.m.CommandTriggerMessage(self.commands[label]))

    def ray_for_pixel(self, u: float, v: float, width: int = 1920, height: int = 1208):
        """World ray from the fitted camera through DriveWorks pixel (u, v) of the frame node at the origin."""
        from annotator.frame_view import VIEW_DISTANCE, FrameGeometry

        g = FrameGeometry(width, height)
        p = g.local([[u, v]])[0]
        p[2] = 0.0
        o = np.array([0.0, 0.0, -VIEW_DISTANCE])
        d = p - o
        return tuple(o), tuple(d / np.linalg.norm(d))

    def click(self, u: float, v: float, width: int = 1920, height: int = 1208) -> None:
        o, d = self.ray_for_pixel(u, v, width, height)
        with self.cv:
            owner = self.scene["/frame"].get("owner", "")
        self.send(self.m.SceneNodeClickMessage(name="/frame", instance_index=None, ray_origin=o, ray_direction=d,
                                               screen_pos=(0.5, 0.5), modifier=None, owner=owner))

    def close(self) -> None:
        try:
            self.ws.close()
        except Exception:
            pass
