"""What the text formats with a fixed column layout share (TRC, Motive CSV): lines,
numbers from cells with the bad cell named, frame numbers placed in an array
whose size the data justifies (never a header's claim), units words."""

from __future__ import annotations

import numpy as np

from ...errors import TrackFormatError
from .common import UNIT_WORDS

_NAN_WORDS = {"nan", "+nan", "-nan"}
# Rows per loadtxt call: a bad cell costs a cell-by-cell rescan of its block only.
_BLOCK = 256
# Frame numbers may skip (dropped frames are gaps) but only by so much: the array
# is sized from the frame numbers, so one damaged number must not make it huge.
_MAX_EXTRA_FRAMES = 100


def unit_code(word: str) -> str:
    """'mm' / 'cm' / 'm' for a length-unit word (any case, singular or plural), else None."""
    return UNIT_WORDS.get(word.strip().lower())


def split_lines(text: str) -> list:
    """The lines of a text (CR, LF or CRLF ends), so index i is file line i + 1."""
    return text.replace("\r\n", "\n").replace("\r", "\n").split("\n")


def shown(cell: str) -> str:
    s = cell.strip()
    return repr(s if len(s) <= 40 else s[:37] + "...")


def fit_line(line: str, d: str, width: int) -> tuple:
    """(line cut or padded to ``width`` cells, whether it was padded, None), or
    (None, False, column) when a cell past the last column is not blank (column: 1-based)."""
    k = line.count(d) + 1
    if k == width:
        return line, False, None
    if k < width:
        return line + d * (width - k), True, None
    parts = line.split(d, width)
    if not parts[width].strip(d + " \t"):
        return d.join(parts[:width]), False, None  # trailing delimiters
    cells = line.split(d)
    return None, False, next(j for j in range(width, len(cells)) if cells[j].strip()) + 1


def fill_blanks(line: str, d: str) -> str:
    """Every empty cell written as 'nan' (so whole lines go to the fast parser)."""
    dd = d + d
    if dd in line or line[:1] == d or line[-1:] == d:
        # Wrapped in d so edge cells are delimited too; twice because a run of empty
        # cells shares its delimiters between neighbours.
        dnd = d + "nan" + d
        line = (d + line + d).replace(dd, dnd).replace(dd, dnd)[1:-1]
    return line


def numeric_lines(lines, cols, line_no, d, *, path, label) -> np.ndarray:
    """float64 (len(lines), len(cols)) from the cells ``cols`` of lines split by ``d``.

    lines: as fit_line and fill_blanks left them (enough cells, blanks as 'nan').
    Blank and NaN cells are NaN; label(c) names column c in messages; a cell that
    is not a finite number is a TrackFormatError at its line and column.
    """
    cols = list(cols)
    out = np.empty((len(lines), len(cols)), dtype=np.float64)
    for a in range(0, len(lines), _BLOCK):
        block = lines[a : a + _BLOCK]
        vals = None
        try:
            vals = np.loadtxt(block, delimiter=d, usecols=cols, comments=None, dtype=np.float64, ndmin=2)
        except ValueError:
            pass
        if vals is None or vals.shape != (len(block), len(cols)):
            vals = _exact(block, cols, line_no[a : a + len(block)], d, path, label)
        out[a : a + len(block)] = vals
    inf = np.isinf(out)
    if inf.any():
        i, j = (int(k) for k in np.argwhere(inf)[0])
        raise TrackFormatError(
            f"{shown(lines[i].split(d)[cols[j]])} is not a finite number",
            path=path,
            line=int(line_no[i]),
            column=label(cols[j]),
        )
    return out


def _exact(block, cols, line_no, d, path, label) -> np.ndarray:
    """Cell by cell: the first bad cell is an error naming it."""
    out = np.empty((len(block), len(cols)), dtype=np.float64)
    for i, line in enumerate(block):
        row = line.split(d)
        for j, c in enumerate(cols):
            s = row[c].strip()
            if not s or s.lower() in _NAN_WORDS:
                out[i, j] = np.nan
                continue
            try:
                if "_" in s or not s.isascii():  # float() takes '1_0' and non-Latin digits; a data file means neither
                    raise ValueError
                out[i, j] = float(s)
            except ValueError:
                raise TrackFormatError(
                    f"{shown(s)} is not a number", path=path, line=int(line_no[i]), column=label(c)
                ) from None
    return out


def place_frames(values, line_no, *, path, column, warnings) -> tuple:
    """(first frame, number of frames, row -> frame index) from a column of frame numbers.

    Whole numbers, each at most once, in any order; missing numbers become gap
    frames (with a warning) but only a few: the span must be justified by the rows.
    """
    v = np.asarray(values, dtype=np.float64)
    line_no = np.asarray(line_no)
    bad = ~np.isfinite(v) | (v != np.round(v)) | (np.abs(v) > 2.0**53)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        msg = "the frame number is blank" if np.isnan(v[i]) else f"{v[i]:.10g} is not a whole frame number"
        raise TrackFormatError(msg, path=path, line=int(line_no[i]), column=column)
    frames = v.astype(np.int64)
    order = np.argsort(frames, kind="stable")
    fs = frames[order]
    dup = np.flatnonzero(np.diff(fs) == 0)
    if dup.size:
        k = int(dup[np.argmin(order[dup + 1])])  # the repeat nearest the top of the file
        raise TrackFormatError(
            f"frame {int(fs[k])} appears twice (first on line {int(line_no[order[k]])})",
            path=path,
            line=int(line_no[order[k + 1]]),
            column=column,
        )
    first = int(fs[0])
    n = int(fs[-1] - fs[0]) + 1
    if n > 2 * len(fs) + _MAX_EXTRA_FRAMES:
        k = int(np.argmax(np.diff(fs)))
        raise TrackFormatError(
            f"frame numbers jump from {int(fs[k])} (line {int(line_no[order[k]])}) to "
            f"{int(fs[k + 1])}: {n} frames for {len(fs)} rows",
            path=path,
            line=int(line_no[order[k + 1]]),
            column=column,
        )
    if n > len(fs):
        warnings.append(
            f"{n - len(fs)} frame numbers are missing between {first} and {int(fs[-1])}; those frames are gaps"
        )
    return first, n, frames - first


def whole_gaps(samples: np.ndarray, warnings: list) -> np.ndarray:
    """A sample with any axis missing becomes a gap on all axes (counted in a warning)."""
    nan = np.isnan(samples)
    some = nan.any(axis=-1)
    partial = int((some & ~nan.all(axis=-1)).sum())
    if partial:
        warnings.append(f"{partial} samples had some but not all coordinates; they are gaps")
    samples[some] = np.nan
    return samples
