"""geoloc.io.replace_dir_atomically: the one "build a folder aside, then swap it in" routine (simulate, import-drive
and the frame cache use it): the old folder or the complete new one, never half; nothing left behind."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from geoloc.errors import InputError
from geoloc.io import replace_dir_atomically


def names(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


def test_a_new_folder_appears_only_when_complete(tmp_path):
    out = tmp_path / "sub" / "rec"
    with replace_dir_atomically(out) as tmp:
        assert tmp.parent == out.parent and tmp.is_dir() and not out.exists()
        assert tmp.name.startswith(f".rec.tmp-{os.getpid()}-")
        (tmp / "track.csv").write_text("new")
        assert not out.exists()
    assert names(out.parent) == ["rec"] and (out / "track.csv").read_text() == "new"


def test_a_failed_build_keeps_the_old_folder_and_leaves_no_temporary_folder(tmp_path):
    out = tmp_path / "rec"
    out.mkdir()
    (out / "track.csv").write_text("old")
    with pytest.raises(RuntimeError, match="disk on fire"):
        with replace_dir_atomically(out) as tmp:
            (tmp / "track.csv").write_text("new")
            raise RuntimeError("disk on fire")
    assert names(tmp_path) == ["rec"] and (out / "track.csv").read_text() == "old"
    with replace_dir_atomically(out) as tmp:
        (tmp / "track.csv").write_text("new")
        (tmp / "more.csv").write_text("x")
    assert names(tmp_path) == ["rec"] and names(out) == ["more.csv", "track.csv"]
    assert (out / "track.csv").read_text() == "new"


def test_a_failed_first_build_leaves_nothing(tmp_path):
    with pytest.raises(KeyboardInterrupt):
        with replace_dir_atomically(tmp_path / "rec") as tmp:
            (tmp / "x").write_text("x")
            raise KeyboardInterrupt
    assert names(tmp_path) == []


@pytest.mark.parametrize("kind", ["file", "symlink", "through_a_file"])
def test_refuses_to_replace_anything_but_a_folder(tmp_path, kind):
    real = tmp_path / "real"
    real.mkdir()
    (real / "keep").write_text("keep")
    if kind == "file":
        out = tmp_path / "out"
        out.write_text("a file")
    elif kind == "symlink":
        out = tmp_path / "out"
        out.symlink_to(real)
    else:
        (tmp_path / "f.csv").write_text("a file")
        out = tmp_path / "f.csv" / "rec"
    before = names(tmp_path)
    with pytest.raises(InputError, match="refusing to replace anything but a folder|is a file, not a folder"):
        with replace_dir_atomically(out):
            raise AssertionError("the block must not run")
    assert names(tmp_path) == before and (real / "keep").read_text() == "keep"


def test_keep_existing_keeps_a_folder_another_process_finished_first(tmp_path):
    out = tmp_path / "cache"
    asked = []

    def theirs_is_good(dest: Path) -> bool:
        asked.append(dest)
        return (dest / "manifest.json").is_file()

    with replace_dir_atomically(out, keep_existing=theirs_is_good) as tmp:
        (tmp / "manifest.json").write_text("mine")
        out.mkdir()  # the other process renamed its complete folder into place meanwhile
        (out / "manifest.json").write_text("theirs")
    assert asked == [out] and names(tmp_path) == ["cache"]
    assert (out / "manifest.json").read_text() == "theirs"
    # a folder that is not as good (a stale cache) is replaced
    (out / "manifest.json").unlink()
    with replace_dir_atomically(out, keep_existing=theirs_is_good) as tmp:
        (tmp / "manifest.json").write_text("mine")
    assert names(tmp_path) == ["cache"] and (out / "manifest.json").read_text() == "mine"
