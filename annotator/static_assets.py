"""The vendored browser files under `static/` (Leaflet 1.9.4 and our live-map script), as a whitelist.

`load_assets(root)` reads every servable file once, at start-up, into memory and returns {url path below /static/ ->
Asset}. The side server answers `/static/<key>` only for an exact key of that dict: a request path is looked up,
never joined onto a folder, so `..`, encoded dots, backslashes and absolute paths cannot reach any other file.
A file is servable when its type is in `CONTENT_TYPES` (or it is a LICENSE file), it is not hidden, and its resolved
path (symlinks followed) lies inside `root`. See `static/README.md` for where each vendored file came from.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

CONTENT_TYPES = {
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".png": "image/png",
    ".svg": "image/svg+xml",
    ".txt": "text/plain; charset=utf-8",
}
LICENSE_NAMES = {"LICENSE", "LICENCE", "LICENSE.txt", "LICENSE.md"}


@dataclass(frozen=True)
class Asset:
    key: str  # path below /static/, with forward slashes
    data: bytes
    content_type: str
    etag: str


def static_dir() -> Path:
    """The repository's `static/` folder (next to the `annotator` package)."""
    return Path(__file__).resolve().parents[1] / "static"


def load_assets(root: str | Path | None = None) -> dict[str, Asset]:
    root = Path(root) if root is not None else static_dir()
    real_root = root.resolve()
    assets: dict[str, Asset] = {}
    if not real_root.is_dir():
        return assets
    for p in sorted(real_root.rglob("*")):
        rel = p.relative_to(real_root)
        if any(part.startswith(".") for part in rel.parts):
            continue
        try:
            real = p.resolve(strict=True)
        except (OSError, RuntimeError):
            continue
        if not real.is_file() or not real.is_relative_to(real_root):
            continue
        if p.name in LICENSE_NAMES:
            ctype = "text/plain; charset=utf-8"
        else:
            ctype = CONTENT_TYPES.get(p.suffix.lower())
            if ctype is None:
                continue
        key = rel.as_posix()
        data = real.read_bytes()
        assets[key] = Asset(key, data, ctype, '"' + hashlib.sha256(data).hexdigest()[:20] + '"')
    return assets


REQUIRED = ("leaflet/leaflet.js", "leaflet/leaflet.css", "geoloc/livemap.js", "geoloc/livemap.css")


def check_assets(assets: dict[str, Asset]) -> None:
    """Raise a clear error when a file the map page needs is missing."""
    missing = [k for k in REQUIRED if k not in assets]
    if missing:
        raise FileNotFoundError(f"static/ lacks {', '.join(missing)} (see static/README.md for how to vendor them)")
