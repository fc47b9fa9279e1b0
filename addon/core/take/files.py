"""A capture day's takes: capture files given as files, folders or glob patterns, in a stable order, each
with a take name of its own (the batch command line, the farm job)."""

from __future__ import annotations

import glob
import os

from ..capture.media import IMAGE_EXTENSIONS
from ..capture.readers import readers
from ..errors import FaceLBSError


def track_extensions() -> tuple:
    """File extensions a folder's capture files may have: every reader's, still images left out (a folder of
    images is one image sequence, not a take per image)."""
    exts = {e.lower() for r in readers() for e in r.extensions}
    return tuple(sorted(exts - set(IMAGE_EXTENSIONS)))


def _folder_takes(folder) -> list:
    exts = track_extensions()
    names = sorted(n for n in os.listdir(folder) if not n.startswith("."))
    return [os.path.join(folder, n) for n in names
            if os.path.splitext(n)[1].lower() in exts and os.path.isfile(os.path.join(folder, n))]  # fmt: skip


def expand_tracks(specs) -> list:
    """The capture files of ``specs`` (files, folders, glob patterns), absolute, each once, in the order
    given (a folder's and a pattern's files sorted by name). FaceLBSError names a spec that gives none."""
    out, seen = [], set()
    for spec in specs:
        spec = os.path.expanduser(os.fspath(spec))
        if os.path.isfile(spec):
            found = [spec]
        elif os.path.isdir(spec):
            found = _folder_takes(spec)
            if not found:
                raise FaceLBSError(f"{spec}: no capture files in this folder ({', '.join(track_extensions())})")
        elif glob.has_magic(spec):
            found = sorted(p for p in glob.glob(spec) if os.path.isfile(p))
            if not found:
                raise FaceLBSError(f"{spec}: no file matches this pattern")
        else:
            raise FaceLBSError(f"{os.path.abspath(spec)}: no such file")
        for p in found:
            p = os.path.abspath(p)
            if os.path.normcase(p) not in seen:
                seen.add(os.path.normcase(p))
                out.append(p)
    return out


def take_names(paths) -> list:
    """One take name per file: its name without the extension; names two files share get the folder's
    name in front, then a number (a take name is its action's name, FaceLBS.<take>)."""
    stems = [os.path.splitext(os.path.basename(p))[0] or "take" for p in paths]
    names = list(stems)
    for i, (p, stem) in enumerate(zip(paths, stems)):
        if stems.count(stem) > 1:
            names[i] = f"{os.path.basename(os.path.dirname(p)) or 'take'}_{stem}"
    for i, name in enumerate(names):
        if names[:i].count(name):
            names[i] = f"{name}_{names[:i].count(name) + 1}"
    return names
