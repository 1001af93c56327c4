"""Showing already-encoded JPEG bytes on a viser image node: the ONE place that touches viser internals.

viser's public API (`scene.add_image(image=array)`, `handle.image = array`) takes a decoded array and encodes it
again (about 17 ms for a 1920x1208 frame). Recordings store JPEGs, so we hand viser the stored bytes as they are
(about 0.4 ms): an `ImageHandle` keeps them in its private props `_format` / `_data`, and assigning `_data` on the
handle queues the same `SceneNodeUpdateMessage` the public setter would. Verified against viser 1.1.1 in
tests/test_annotator_jpeg.py; `PASSTHROUGH` is False when the installed version lacks those props, and then every
function here falls back to decoding the bytes and using the public API.

Also here: the reduced-size JPEG sent while a slider is being dragged (libjpeg's DCT scaling decodes at 1/2 or
1/4 size directly, much cheaper than a full decode) and the placeholder for an unreadable frame.
"""

from __future__ import annotations

import dataclasses
import functools

import cv2
import numpy as np
import viser
from viser import _messages

PLACEHOLDER_SIZE = (960, 604)


def _has_private_props() -> bool:
    try:
        names = {f.name for f in dataclasses.fields(_messages.ImageProps)}
    except (AttributeError, TypeError):
        return False
    return {"_format", "_data"} <= names and hasattr(viser, "ImageHandle")


PASSTHROUGH = _has_private_props()


def decode_rgb(data: bytes, reduce: int = 1) -> np.ndarray | None:
    """JPEG bytes -> RGB uint8 array (at 1/reduce size, reduce in 1, 2, 4, 8), None if undecodable."""
    flag = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
            8: cv2.IMREAD_REDUCED_COLOR_8}[reduce]
    img = cv2.imdecode(np.frombuffer(data, np.uint8), flag)
    return None if img is None else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def decodable(data: bytes) -> bool:
    """Whether JPEG bytes decode (checked at 1/8 size: about 1 ms for 1920x1208)."""
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_REDUCED_GRAYSCALE_8) is not None


def reduced_jpeg(data: bytes, reduce: int = 2, quality: int = 70) -> bytes | None:
    """A smaller JPEG of the same frame for scrubbing (1920x1208 -> 960x604 in a few ms)."""
    flag = {2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4}[reduce]
    img = cv2.imdecode(np.frombuffer(data, np.uint8), flag)
    if img is None:
        return None
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    return buf.tobytes() if ok else None


@functools.lru_cache(maxsize=32)
def placeholder_jpeg(text: str, size: tuple[int, int] = PLACEHOLDER_SIZE) -> bytes:
    """A dark grey JPEG saying `text` (ASCII drawn by OpenCV), shown instead of an unreadable frame."""
    w, h = size
    img = np.full((h, w, 3), 48, np.uint8)
    cv2.rectangle(img, (8, 8), (w - 9, h - 9), (0, 0, 200), 4)
    cv2.line(img, (8, 8), (w - 9, h - 9), (0, 0, 140), 2)
    cv2.line(img, (w - 9, 8), (8, h - 9), (0, 0, 140), 2)
    ascii_text = text.encode("ascii", "replace").decode()
    for k, line in enumerate(ascii_text.split("\n")):
        cv2.putText(img, line, (40, h // 2 - 20 + 44 * k), cv2.FONT_HERSHEY_SIMPLEX, 1.1, (255, 255, 255), 2,
                    cv2.LINE_AA)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 80])
    return buf.tobytes()


def add_jpeg_image(scene, name: str, data: bytes, render_width: float, render_height: float,
                   **kwargs) -> viser.ImageHandle:
    """`scene.add_image` for JPEG bytes. The node is created with a 1x1 image (one tiny message) and the bytes
    are set right after; both messages leave together."""
    tiny = np.zeros((1, 1, 3), np.uint8)
    handle = scene.add_image(name, tiny, render_width, render_height, format="jpeg", jpeg_quality=50, **kwargs)
    set_jpeg(handle, data)
    return handle


def set_jpeg(handle: viser.ImageHandle, data: bytes) -> str:
    """Show JPEG `data` on `handle`. Returns "passthrough" (bytes sent as they are) or "decoded" (fallback)."""
    if PASSTHROUGH:
        try:
            if handle._format != "jpeg":
                handle._format = "jpeg"
            handle._data = data  # queues SceneNodeUpdateMessage(name, {"_data": data}); latest one wins
            return "passthrough"
        except (AttributeError, RuntimeError, TypeError):
            pass
    rgb = decode_rgb(data)
    if rgb is None:
        rgb = decode_rgb(placeholder_jpeg("undecodable frame"))
    handle.image = rgb
    return "decoded"
