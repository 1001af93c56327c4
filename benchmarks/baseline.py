"""Another checkout's `geoloc` in this process, beside this one, for before/after figures in the same run.

    g = load_geoloc("/work/old-checkout")   # e.g. a `git worktree add --detach DIR <commit>`
    g.locate.locate_arrays(g.rig.load_rig(path), ...)

Its modules are imported under their own names (`geoloc.*`) with that checkout first on `sys.path`, kept in the
returned namespace, and then taken out of `sys.modules` again, so this checkout's `geoloc` is untouched and both
run side by side (each function keeps its own module's globals). Objects must be built by the version that uses
them (a rig from `g.rig.load_rig` for `g.locate`).
"""

from __future__ import annotations

import importlib
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

MODULES = ("cameras", "geodesy", "ground", "locate", "rig", "track")


def _ours() -> dict:
    return {k: m for k, m in sys.modules.items() if k == "geoloc" or k.startswith("geoloc.")}


def load_geoloc(root, modules=MODULES) -> SimpleNamespace:
    """The `geoloc.<name>` modules of the checkout at `root`, plus `label` (its short commit, or its folder)."""
    root = Path(root).resolve()
    if not (root / "geoloc" / "__init__.py").is_file():
        raise SystemExit(f"{root}: no geoloc package there (give a checkout, e.g. a git worktree of a commit)")
    saved = _ours()
    for k in saved:
        del sys.modules[k]
    sys.path.insert(0, str(root))
    try:
        mods = {name: importlib.import_module(f"geoloc.{name}") for name in modules}
    finally:
        sys.path.remove(str(root))
        for k in list(_ours()):
            del sys.modules[k]
        sys.modules.update(saved)
    where = Path(mods[modules[0]].__file__).resolve()
    if root not in where.parents:
        raise SystemExit(f"{root}: imported {where} instead (is that checkout's geoloc shadowed?)")
    try:
        label = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True,
                               text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        label = root.name
    return SimpleNamespace(label=label, root=root, **mods)


def this_geoloc(modules=MODULES) -> SimpleNamespace:
    """The same namespace for this checkout's `geoloc`."""
    mods = {name: importlib.import_module(f"geoloc.{name}") for name in modules}
    return SimpleNamespace(label="this checkout", root=Path(mods[modules[0]].__file__).resolve().parents[1], **mods)
