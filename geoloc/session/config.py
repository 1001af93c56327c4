"""session.json: where the session's recording lives and its settings (mode, latency_ms); written atomically.

Also where the store lives in a session folder (`sqlite_path`), and which settings live in the store itself
(`STORE_SETTINGS`, `merged_settings`): those the stored estimates are computed with (mode, latency, the drive's
calibration) belong with the estimates, so every process of a team session (one PostgreSQL store, a folder
each) locates with the same ones; the folder's session.json keeps a copy of them, read only while the store
holds none (a store from before they moved there, until its first settings change).
"""

from __future__ import annotations

import json
from pathlib import Path

from geoloc.errors import InputError
from geoloc.io import atomic_write_text
from geoloc.session.errors import store_error
from geoloc.vocab import DEFAULT_MODE, MODES

SESSION_FORMAT = "geoloc-annotator-session"
DEFAULT_SETTINGS = {"mode": DEFAULT_MODE, "latency_ms": 0.0}
# the settings the stored estimates are computed with (`geoloc.workflow.estimates_key`): kept in the store
STORE_SETTINGS = ("mode", "latency_ms", "latency_source", "calibration", "latency_before_calibration")


def store_part(settings: dict) -> dict:
    """The `STORE_SETTINGS` of `settings` (absent or None ones left out): what the store keeps."""
    return {k: settings[k] for k in STORE_SETTINGS if settings.get(k) is not None}


def merged_settings(file_settings: dict, stored: dict | None) -> dict:
    """The session's settings: session.json's, with the store's `STORE_SETTINGS` in place of its own when the
    store holds them (`Session.stored_settings`)."""
    if not stored:
        return dict(file_settings)
    out = {k: v for k, v in file_settings.items() if k not in STORE_SETTINGS}
    out.update(DEFAULT_SETTINGS)
    out.update(stored)
    return out


def sqlite_path(session_dir) -> Path:
    return Path(session_dir) / "session.sqlite"


def read_config(session_dir) -> dict | None:
    """session.json as a dict (settings completed with defaults), or None when the folder has none."""
    p = Path(session_dir) / "session.json"
    if not p.is_file():
        return None
    try:
        cfg = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError, UnicodeDecodeError) as exc:
        raise InputError(f"not readable JSON ({exc})", str(p)) from None
    if not isinstance(cfg, dict) or cfg.get("format") != SESSION_FORMAT:
        raise InputError(f"not a session file (no \"format\": \"{SESSION_FORMAT}\")", str(p))
    settings = dict(DEFAULT_SETTINGS)
    settings.update(cfg.get("settings") or {})
    if settings["mode"] not in MODES:
        raise InputError(f"unknown mode {settings['mode']!r} (use {' or '.join(MODES)})", str(p), "settings.mode")
    try:
        settings["latency_ms"] = float(settings["latency_ms"])
    except (TypeError, ValueError):
        raise InputError("latency_ms is not a number", str(p), "settings.latency_ms") from None
    cfg["settings"] = settings
    return cfg


def write_config(session_dir, recording, settings: dict | None = None) -> dict:
    """Write session.json: the recording's path (relative to the session folder when inside it) and settings."""
    session_dir = Path(session_dir)
    rec = Path(recording)
    try:
        rec_s = str(rec.resolve().relative_to(session_dir.resolve()))
    except ValueError:
        rec_s = str(rec.resolve())
    s = dict(DEFAULT_SETTINGS)
    s.update(settings or {})
    cfg = {"format": SESSION_FORMAT, "version": 1, "recording": rec_s, "settings": s}
    try:
        session_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_text(session_dir / "session.json", json.dumps(cfg, indent=2) + "\n")
    except OSError as exc:
        raise store_error(exc) from None
    return cfg


def recording_path(session_dir, cfg: dict) -> Path:
    p = Path(cfg["recording"])
    return p if p.is_absolute() else Path(session_dir) / p
