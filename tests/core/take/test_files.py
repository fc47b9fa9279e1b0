"""A capture day's takes from files, folders and glob patterns, and their take names."""

from __future__ import annotations

import os

import pytest

from addon.core.errors import FaceLBSError
from addon.core.take.files import expand_tracks, take_names, track_extensions


@pytest.fixture
def day(tmp_path):
    for rel in ("a/take1.c3d", "a/take2.csv", "a/notes.md", "a/.hidden.csv", "a/frame.png", "b/take1.c3d", "b/x.trc"):
        p = tmp_path / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text("x")
    (tmp_path / "a" / "sub.csv").mkdir()  # a folder named like a take is no take
    return tmp_path


def test_folders_patterns_and_files_in_order_each_once(day):
    a, b = day / "a", day / "b"
    got = expand_tracks([a, str(b / "*.trc"), b / "take1.c3d", a / "take2.csv"])
    assert got == [str(a / "take1.c3d"), str(a / "take2.csv"), str(b / "x.trc"), str(b / "take1.c3d")]
    assert all(os.path.isabs(p) for p in got)
    assert ".c3d" in track_extensions() and ".mp4" in track_extensions() and ".png" not in track_extensions()


def test_a_spec_that_gives_no_take_is_named(day):
    with pytest.raises(FaceLBSError, match=r"missing\.c3d: no such file"):
        expand_tracks([day / "a", day / "missing.c3d"])
    with pytest.raises(FaceLBSError, match=r"\*\.bvh: no file matches"):
        expand_tracks([str(day / "*.bvh")])
    (day / "empty").mkdir()
    with pytest.raises(FaceLBSError, match="empty: no capture files in this folder"):
        expand_tracks([day / "empty"])


def test_take_names_are_unique(day):
    paths = [str(day / "a" / "take1.c3d"), str(day / "b" / "take1.c3d"), str(day / "a" / "take2.csv"), "/x/a/take2.trc"]
    assert take_names(paths) == ["a_take1", "b_take1", "a_take2", "a_take2_2"]
    assert take_names([str(day / "b" / "x.trc")]) == ["x"]
