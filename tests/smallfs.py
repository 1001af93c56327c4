"""Real full and read-only file systems for tests (the suite runs as root): a small tmpfs that a filler file fills
to ENOSPC, and a read-only bind mount. Both are unmounted when the `with` ends, whatever happened.

    with small_fs(tmp_path / "disk", "1m") as disk:
        ...; disk.fill(); ...; disk.free()
    with read_only(folder):
        ...
"""

from __future__ import annotations

import contextlib
import os
import subprocess
from pathlib import Path


def _mount(*args: str) -> None:
    r = subprocess.run(["mount", *args], capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"mount {' '.join(args)} failed (these tests need root): {r.stderr.strip()}")


def _umount(path: Path) -> None:
    subprocess.run(["umount", "-l", str(path)], capture_output=True)


class SmallDisk:
    def __init__(self, path: Path):
        self.path = path
        self.filler = path / "filler.bin"

    def fill(self) -> int:
        """Write the filler until the file system says ENOSPC; returns the bytes written."""
        n = 0
        fd = os.open(self.filler, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        try:
            for block in (65536, 4096, 512, 1):
                try:
                    while True:
                        n += os.write(fd, b"\0" * block)
                except OSError as exc:
                    if exc.errno != 28:
                        raise
        finally:
            os.close(fd)
        return n

    def free(self) -> None:
        self.filler.unlink(missing_ok=True)


@contextlib.contextmanager
def small_fs(path: Path, size: str = "1m"):
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    _mount("-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path))
    try:
        yield SmallDisk(path)
    finally:
        _umount(path)


@contextlib.contextmanager
def read_only(path: Path):
    """`path` (a folder) becomes read-only in place: a read-only bind mount of itself."""
    path = Path(path)
    _mount("--bind", str(path), str(path))
    try:
        _mount("-o", "remount,bind,ro", str(path))
        yield path
    finally:
        _umount(path)
