"""Write requirements-bench.lock: pyproject.toml's `bench` extra, each exact pin with its wheel's sha256.

    python -m benchmarks.lock_bench [requirements-bench.lock]     (run by `make lock`)

No dependencies are resolved, on purpose: the extra's one package, cameratransform 1.2.1, declares its docs and
optional extras as hard requirements (Sphinx, nbsphinx, opencv-python, pillow < 12, pandas < 3), and resolving
them into the project's lock downgrades pandas and pillow for the whole project and installs a second OpenCV over
opencv-python-headless's `cv2`. What it imports is in requirements.lock; the Makefile checks it imports.
"""

from __future__ import annotations

import hashlib
import os
import re
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
HEADER = """\
# The benchmark-only `bench` extra (pyproject.toml): the closest peer, cameratransform, for benchmarks/peer.py.
# `make` installs it with --no-deps --require-hashes on top of requirements.lock; geoloc never imports it.
# Why without its dependencies: its wheel's metadata lists its docs and optional extras as hard requirements
# (Sphinx, nbsphinx, sphinx-rtd-theme, opencv-python, pillow<12, pandas<3, ...). Resolved with them
# (pip-compile --extra bench, without --upgrade), the project lock would go from pandas 3.1.2 to 2.3.3 and
# pillow 13.0.0 to 11.3.0 and gain 40 packages (Sphinx with its theme and contrib packages, nbsphinx with
# Jupyter's nbconvert, nbclient, pyzmq and tornado, and opencv-python 4.14 beside opencv-python-headless 5.1:
# two builds of the same `cv2` package, one overwriting the other's files). What it
# imports (numpy, scipy, pandas, tqdm) is in requirements.lock; `make` checks that it imports and that
# `pip check` finds nothing broken but its metadata. Written by `python -m benchmarks.lock_bench` (`make lock`).
"""


def bench_pins(pyproject: Path = ROOT / "pyproject.toml") -> list[tuple[str, str]]:
    extra = tomllib.loads(pyproject.read_text(encoding="utf-8"))["project"]["optional-dependencies"]["bench"]
    pins = []
    for req in extra:
        m = re.fullmatch(r"\s*([A-Za-z0-9][A-Za-z0-9._-]*)\s*==\s*([A-Za-z0-9.!+_-]+)\s*", req)
        if not m:
            raise SystemExit(f"pyproject.toml: bench extra {req!r} is not an exact pin (name==version)")
        pins.append((m[1], m[2]))
    return pins


def main(argv=None) -> int:
    out = Path((argv or sys.argv[1:] or ["requirements-bench.lock"])[0])
    lines = [HEADER.rstrip("\n")]
    with tempfile.TemporaryDirectory() as d:
        for name, version in bench_pins():
            subprocess.run([sys.executable, "-m", "pip", "download", "-q", "--no-deps", "--only-binary", ":all:",
                            "-d", d, f"{name}=={version}"], check=True)
            norm = re.sub(r"[-_.]+", "_", name).lower()
            wheels = sorted(p for p in Path(d).glob("*.whl") if p.name.lower().startswith(f"{norm}-{version}-"))
            if not wheels:
                raise SystemExit(f"no wheel of {name}=={version} was downloaded")
            hashes = [hashlib.sha256(w.read_bytes()).hexdigest() for w in wheels]
            lines.append(f"{name}=={version} \\")
            lines += [f"    --hash=sha256:{h}" + (" \\" if i < len(hashes) - 1 else "") for i, h in enumerate(hashes)]
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text("\n".join(lines) + "\n", encoding="utf-8")
    os.replace(tmp, out)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
