"""Generic CSV marker tables, in two layouts.

Wide: ``Frame[,Time],NAME_X,NAME_Y[,NAME_Z],...``, one row per frame (the AnimFace
layout). The axis suffix is _X/_Y/_Z in any case; ':X', '.X' and ' X' work too.
Long: ``frame,marker,x,y[,z][,time]``, one row per (frame, marker) in any order;
a pair that is not listed is a gap.

Blank and NaN cells are gaps; a sample with any axis blank is a gap on all axes.
Frame numbers are integers; a missing number is a gap row. The rate comes from a
Time column (seconds, or a unit in the name: 'Time (ms)'), else the caller's
default rate. The delimiter (comma, semicolon or tab) is sniffed from the header;
with semicolon or tab a comma inside a number is the decimal separator.
"""

from __future__ import annotations

import csv
import re

import numpy as np

from ...errors import TrackFormatError
from ..track import Track
from .common import (
    OptionError,
    Reader,
    decode_text,
    fallback_rate,
    first_line,
    head_text,
    is_number,
    rate_from_times,
    read_bytes,
    text_signature,
)

DELIMITERS = (",", ";", "\t")
_AXES = "XYZ"
_FRAME = re.compile(r"^frames?\s*(#|[ _]?(no\.?|nr\.?|num(ber)?|index|idx|id))?$", re.I)
_TIME = re.compile(
    r"^(time|times|timestamp|time[ _]stamp)\s*"
    r"(\(\s*(?P<u1>[^)]*?)\s*\)|\[\s*(?P<u2>[^\]]*?)\s*\]|[ _](?P<u3>\w+))?$",
    re.I,
)
_TIME_UNITS = {
    "": 1.0,
    "s": 1.0,
    "sec": 1.0,
    "secs": 1.0,
    "second": 1.0,
    "seconds": 1.0,
    "ms": 1e-3,
    "msec": 1e-3,
    "millisecond": 1e-3,
    "milliseconds": 1e-3,
    "us": 1e-6,
    "µs": 1e-6,
    "microsecond": 1e-6,
    "microseconds": 1e-6,
    "min": 60.0,
    "minute": 60.0,
    "minutes": 60.0,
}
_COORD = re.compile(r"^(?P<name>.*\S)\s*[_:. ](?P<axis>[xyz])$", re.I)
_LONG_MARKER = {"marker", "markers", "name", "label", "marker name", "marker_name", "markername"}
_NAN_WORDS = {"nan", "+nan", "-nan"}
# Frame numbers may skip (gap rows) but not so far that the array would dwarf the file:
# at 100,000 one damaged frame number in a small 41-marker file allocated ~100 MB.
_MAX_EXTRA_FRAMES = 100
# Rows per loadtxt call when a file needs the cell-by-cell fallback somewhere.
_BLOCK = 256


def _shown(cell: str) -> str:
    s = cell.strip()
    return repr(s if len(s) <= 40 else s[:37] + "...")


def _fill_blanks(lines: list, d: str) -> list:
    """Lines with every empty cell written as 'nan'; only lines that have one are touched."""
    dd, dnd = d + d, d + "nan" + d
    out = None
    for i, line in enumerate(lines):
        if dd in line or line[:1] == d or line[-1:] == d:
            if out is None:
                out = list(lines)
            # Wrapped in d so edge cells are delimited too; two passes because a run
            # of empty cells shares its delimiters between neighbours.
            out[i] = (d + line + d).replace(dd, dnd).replace(dd, dnd)[1:-1]
    return lines if out is None else out


class _Table:
    """The body of a CSV file: rows of exactly len(header) cells and their file line numbers."""

    def __init__(self, path, header, header_line, lines, line_no, d):
        self.path = path
        self.header = header
        self.header_line = header_line
        self.n = len(header)
        self.d = d
        self.line_no = np.asarray(line_no, dtype=np.int64)
        self.rows = None  # cells per row: only for quoted files
        self.lines = lines  # text rows splittable by d into n cells (None if quoting forbids it)
        if any('"' in line for line in lines):
            self.rows = [self._split_quoted(line, ln) for line, ln in zip(lines, line_no)]
            self.lines = None
        self._fit_rows()
        if self.rows is not None:
            joined = [d.join(r) for r in self.rows]
            # Quotes were cosmetic unless a cell holds the delimiter: then only per-cell parsing is exact.
            if all(j.count(d) == self.n - 1 for j in joined):
                self.lines = joined
        cells = self.lines if self.lines is not None else (c for r in self.rows for c in r)
        self.decimal_comma = d != "," and any("," in c for c in cells)

    def __len__(self):
        return len(self.line_no)

    def _split_quoted(self, line, ln):
        try:
            return next(csv.reader([line], delimiter=self.d), [])
        except csv.Error as e:
            raise TrackFormatError(f"cannot split the line into cells ({e})", path=self.path, line=ln) from None

    def _ragged(self, i, count):
        few = "too few" if count < self.n else "too many"
        raise TrackFormatError(
            f"{few} cells: {count}, expected {self.n} as in the header (line {self.header_line})",
            path=self.path,
            line=int(self.line_no[i]),
        )

    def _fit_rows(self):
        n, d = self.n, self.d
        if self.rows is None:
            lines = self.lines
            counts = np.fromiter((line.count(d) for line in lines), np.int64, len(lines)) + 1
            for i in np.flatnonzero(counts != n):
                parts = lines[i].split(d, n)
                if len(parts) > n and not parts[n].strip(d + " \t"):
                    lines[i] = d.join(parts[:n])  # trailing delimiter(s)
                    continue
                self._ragged(i, int(counts[i]))
        else:
            for i, row in enumerate(self.rows):
                if len(row) != n:
                    if len(row) > n and not any(c.strip() for c in row[n:]):
                        del row[n:]
                        continue
                    self._ragged(i, len(row))

    def label(self, c) -> str:
        return f"{c + 1} ({self.header[c]})"

    def error(self, i, c, message) -> TrackFormatError:
        return TrackFormatError(message, path=self.path, line=int(self.line_no[i]), column=self.label(c))

    def cell(self, i, c) -> str:
        if self.rows is not None:
            return self.rows[i][c]
        return self.lines[i].split(self.d)[c]

    def strings(self, c) -> list:
        if self.rows is not None:
            return [r[c].strip() for r in self.rows]
        d = self.d
        return [line.split(d, c + 1)[c].strip() for line in self.lines]

    def numeric(self, cols) -> np.ndarray:
        """float64 (rows, len(cols)); blank/NaN cells are NaN; text is an error at its cell."""
        cols = list(cols)
        if self.lines is None:
            vals = self._numeric_exact(cols, 0, len(self))
        else:
            src = self.lines
            if self.decimal_comma:
                src = [line.replace(",", ".") for line in src]
            src = _fill_blanks(src, self.d)
            vals = self._loadtxt(src, cols)
            if vals is None:
                # Something loadtxt refuses: redo in blocks so only the blocks holding it go cell by cell.
                vals = np.empty((len(self), len(cols)))
                for a in range(0, len(self), _BLOCK):
                    b = min(a + _BLOCK, len(self))
                    block = self._loadtxt(src[a:b], cols)
                    vals[a:b] = block if block is not None else self._numeric_exact(cols, a, b)
        inf = np.isinf(vals)
        if inf.any():
            i, j = (int(k) for k in np.argwhere(inf)[0])
            raise self.error(i, cols[j], f"{_shown(self.cell(i, cols[j]))} is not a finite number")
        return vals

    def _loadtxt(self, lines, cols):
        try:
            vals = np.loadtxt(lines, delimiter=self.d, usecols=cols, comments=None, dtype=np.float64, ndmin=2)
        except Exception:  # any refusal: the caller falls back to the exact scan
            return None
        return vals if vals.shape == (len(lines), len(cols)) else None

    def _numeric_exact(self, cols, a, b) -> np.ndarray:
        """Rows a..b cell by cell: the first bad cell is an error naming it."""
        out = np.empty((b - a, len(cols)), dtype=np.float64)
        dc = self.decimal_comma
        for i in range(a, b):
            row = self.rows[i] if self.rows is not None else self.lines[i].split(self.d)
            for j, c in enumerate(cols):
                s = row[c].strip()
                if not s or s.lower() in _NAN_WORDS:
                    out[i - a, j] = np.nan
                    continue
                try:
                    if "_" in s or not s.isascii():  # float() takes '1_0' and non-Latin digits; a CSV means neither
                        raise ValueError
                    out[i - a, j] = float(s.replace(",", ".") if dc else s)
                except ValueError:
                    raise self.error(i, c, f"{_shown(row[c])} is not a number") from None
        return out

    def frame_numbers(self, v, c) -> np.ndarray:
        """int64 frame numbers from the parsed column v, or an error at the first bad one."""
        bad = ~np.isfinite(v) | (v != np.round(v)) | (np.abs(v) > 2.0**53)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            text = self.cell(i, c)
            msg = "the frame number is blank" if not text.strip() else f"{_shown(text)} is not a whole frame number"
            raise self.error(i, c, msg)
        return v.astype(np.int64)

    def frame_span(self, sorted_frames, order, c) -> int:
        """Number of frames first..last, refusing jumps that would make a huge mostly-empty array."""
        n = int(sorted_frames[-1] - sorted_frames[0]) + 1
        if n > 2 * len(sorted_frames) + _MAX_EXTRA_FRAMES:
            k = int(np.argmax(np.diff(sorted_frames)))
            raise self.error(
                int(order[k + 1]),
                c,
                f"frame numbers jump from {int(sorted_frames[k])} to {int(sorted_frames[k + 1])} "
                f"(line {int(self.line_no[order[k]])}): {n} frames for {len(sorted_frames)} rows",
            )
        return n


def _sniff_delimiter(line: str) -> str:
    counts = [line.count(d) for d in DELIMITERS]
    return DELIMITERS[int(np.argmax(counts))] if max(counts) else ","


def _time_scale(name: str):
    """Seconds per unit of a time column, None if it is not one, False if the unit is unknown."""
    m = _TIME.match(name)
    if not m:
        return None
    unit = (m.group("u1") or m.group("u2") or m.group("u3") or "").strip().lower()
    return _TIME_UNITS.get(unit, False)


class _Header:
    """Which column is what."""

    def __init__(self, path, cells, line, d):
        self.path, self.cells, self.line = path, cells, line
        self.frame = self.time = None
        self.time_scale = 1.0
        self.time_ignored = False
        self.coords = {}  # marker name -> {axis: column}
        self.long = {}  # 'marker' / 'x' / 'y' / 'z' -> column (long layout)
        self.ignored = []  # columns nobody understood
        self.warnings = []
        if all(is_number(c) for c in cells if c):
            raise self._err(
                None,
                "the first line holds numbers, not column names; it must be a header "
                "like Frame,Time,NAME_X,NAME_Y,NAME_Z",
            )
        for c, name in enumerate(cells):
            if not name:
                raise self._err(c, "the column has no name")
            if _FRAME.match(name):
                self._single("frame", c)
                continue
            m = _COORD.match(name)
            if m:
                mk, axis = m.group("name").strip(), m.group("axis").upper()
                axes = self.coords.setdefault(mk, {})
                if axis in axes:
                    raise self._err(
                        c,
                        f"marker {mk!r} appears twice: this column repeats column "
                        f"{axes[axis] + 1} ({cells[axes[axis]]})",
                    )
                axes[axis] = c
                continue
            low = name.lower()
            if low in ("x", "y", "z"):
                self._long_col(low, c)
                continue
            if low in _LONG_MARKER:
                self._long_col("marker", c)
                continue
            scale = _time_scale(name)
            if scale is not None:
                if scale is False:
                    self.warnings.append(f"column {c + 1} ({name}): unknown time unit, column ignored")
                    self.time_ignored = True
                    continue
                self._single("time", c)
                self.time_scale = scale
                continue
            self.ignored.append(c)
        self.is_long = bool(self.long) and not self.coords
        if self.is_long:
            self._check_long()
        else:
            self.ignored += list(self.long.values())
            self._check_wide()
        if self.ignored:
            shown = ", ".join(f"{cells[c]!r} (column {c + 1})" for c in self.ignored[:5])
            more = f" and {len(self.ignored) - 5} more" if len(self.ignored) > 5 else ""
            self.warnings.append(f"ignored columns that are not Frame, Time or marker coordinates: {shown}{more}")

    def _err(self, c, message):
        column = None if c is None else f"{c + 1} ({self.cells[c]})"
        return TrackFormatError(message, path=self.path, line=self.line, column=column)

    def _single(self, what, c):
        prev = getattr(self, what)
        if prev is not None:
            raise self._err(c, f"a second {what} column (the first is column {prev + 1} ({self.cells[prev]}))")
        setattr(self, what, c)

    def _long_col(self, what, c):
        if what in self.long:
            prev = self.long[what]
            raise self._err(c, f"a second {what!r} column (the first is column {prev + 1} ({self.cells[prev]}))")
        self.long[what] = c

    def _check_long(self):
        have = dict(self.long, frame=self.frame)
        missing = [k for k in ("frame", "marker", "x", "y") if have.get(k) is None]
        if missing:
            raise self._err(
                None, f"a long-format table needs columns frame, marker, x, y[, z]; missing: {', '.join(missing)}"
            )
        self.dims = 3 if "z" in self.long else 2

    def _check_wide(self):
        if self.frame is None:
            raise self._err(
                None,
                "no Frame column; the header must be like Frame,Time,NAME_X,NAME_Y,NAME_Z "
                "(or frame,marker,x,y,z for one row per marker)",
            )
        if not self.coords:
            raise self._err(
                None,
                "no marker columns: expected columns named NAME_X, NAME_Y[, NAME_Z] "
                "(or frame,marker,x,y,z for one row per marker)",
            )
        self.dims = 3 if any("Z" in axes for axes in self.coords.values()) else 2
        for mk, axes in self.coords.items():
            lacking = [a for a in _AXES[: self.dims] if a not in axes]
            if lacking:
                first = min(axes.values())
                have = ", ".join(self.cells[axes[a]] for a in _AXES if a in axes)
                model = self.cells[first]  # name the missing column the way this file writes them
                need = ", ".join(model[:-1] + (a if model[-1].isupper() else a.lower()) for a in lacking)
                why = " (other markers are 3D)" if lacking == ["Z"] else ""
                raise self._err(first, f"marker {mk!r} has {have} but no {need} column{why}")


def _gaps(samples: np.ndarray, warnings: list) -> np.ndarray:
    """A sample with any axis missing becomes a gap on all axes (counted in a warning)."""
    some = np.isnan(samples).any(axis=-1)
    partial = int((some & ~np.isnan(samples).all(axis=-1)).sum())
    if partial:
        warnings.append(f"{partial} samples had some but not all coordinates; they are gaps")
    samples[some] = np.nan
    return samples


def _timing(times, frames, lines, table, header, default_rate, warnings):
    """(rate, rate_from_file) with the reasons in warnings."""
    rate = None
    if header.time is not None:
        rate, w = rate_from_times(
            frames, times * header.time_scale, lines, path=table.path, column=table.label(header.time)
        )
        warnings += w
        if rate is None:
            reason = "the Time column has fewer than two values"
    else:
        reason = "no usable Time column" if header.time_ignored else "no Time column"
    if rate is not None:
        return rate, True
    rate, w = fallback_rate(default_rate, reason)
    warnings.append(w)
    return rate, False


def _read_wide(table: _Table, h: _Header, default_rate, warnings) -> Track:
    names = list(h.coords)
    coord_cols = [h.coords[mk][a] for mk in names for a in _AXES[: h.dims]]
    cols = [h.frame] + ([h.time] if h.time is not None else []) + coord_cols
    vals = table.numeric(cols)
    frames = table.frame_numbers(vals[:, 0], h.frame)
    order = np.argsort(frames, kind="stable")
    fs = frames[order]
    dup = np.flatnonzero(np.diff(fs) == 0)
    if dup.size:
        k = int(dup[np.argmin(order[dup + 1])])  # report the repeat nearest the top of the file
        raise table.error(
            int(order[k + 1]),
            h.frame,
            f"frame {int(fs[k])} appears twice (first on line {int(table.line_no[order[k]])})",
        )
    n = table.frame_span(fs, order, h.frame)
    first = int(fs[0])
    if n > len(fs):
        warnings.append(
            f"{n - len(fs)} frame numbers are missing between {first} and {int(fs[-1])}; those frames are gaps"
        )
    samples = _gaps(vals[:, -len(coord_cols) :].reshape(len(table), len(names), h.dims), warnings)
    positions = np.full((n, len(names), h.dims), np.nan)
    positions[frames - first] = samples
    times = vals[order, 1] if h.time is not None else None
    rate, from_file = _timing(times, fs, table.line_no[order], table, h, default_rate, warnings)
    return Track(
        names=names, positions=positions, rate=rate, first_frame=first, rate_from_file=from_file, warnings=warnings
    )


def _read_long(table: _Table, h: _Header, default_rate, warnings) -> Track:
    axes = ["x", "y", "z"][: h.dims]
    cols = [h.frame] + ([h.time] if h.time is not None else []) + [h.long[a] for a in axes]
    vals = table.numeric(cols)
    frames = table.frame_numbers(vals[:, 0], h.frame)
    mc = h.long["marker"]
    names = table.strings(mc)
    index = {}
    mi = np.fromiter((index.setdefault(nm, len(index)) for nm in names), np.int64, len(names))
    if "" in index:
        raise table.error(names.index(""), mc, "the marker name is blank")
    marker_names = list(index)
    m = len(marker_names)

    order = np.argsort(frames, kind="stable")
    fs = frames[order]
    starts = np.flatnonzero(np.r_[True, np.diff(fs) != 0])  # first row of each frame in frame order
    uframes = fs[starts]
    n = table.frame_span(uframes, order[starts], h.frame)
    first = int(uframes[0])

    key = (frames - first) * m + mi
    korder = np.argsort(key, kind="stable")
    dup = np.flatnonzero(np.diff(key[korder]) == 0)
    if dup.size:
        k = int(dup[np.argmin(korder[dup + 1])])  # the repeat nearest the top of the file
        a, b = int(korder[k]), int(korder[k + 1])
        raise TrackFormatError(
            f"this frame and marker were already given on line {int(table.line_no[a])}",
            path=table.path,
            line=int(table.line_no[b]),
            frame=int(frames[b]),
            marker=names[b],
        )
    if n > len(uframes):
        warnings.append(
            f"{n - len(uframes)} frame numbers are missing between {first} and {int(uframes[-1])}; "
            "those frames are gaps"
        )
    listed = len(names)
    if listed < n * m:
        warnings.append(f"{n * m - listed} (frame, marker) pairs are not listed; they are gaps")

    positions = np.full((n, m, h.dims), np.nan)
    positions[frames - first, mi] = _gaps(vals[:, -h.dims :].copy(), warnings)

    times = None
    if h.time is not None:
        t = vals[order, 1]
        lo = np.fmin.reduceat(t, starts)  # fmin/fmax skip NaN: a blank time says nothing
        hi = np.fmax.reduceat(t, starts)
        clash = np.flatnonzero(hi - lo > 1e-9 * np.maximum(1.0, np.abs(hi)))
        if clash.size:
            g = int(clash[0])
            end = starts[g + 1] if g + 1 < len(starts) else len(t)
            grp = order[starts[g] : end]
            ref = grp[np.flatnonzero(np.isfinite(t[starts[g] : end]))[0]]
            other = next(r for r in grp if np.isfinite(vals[r, 1]) and vals[r, 1] != vals[ref, 1])
            raise table.error(
                int(other),
                h.time,
                f"frame {int(frames[other])} has time {vals[other, 1]:.10g} here but "
                f"{vals[ref, 1]:.10g} on line {int(table.line_no[ref])}",
            )
        times = lo
    rate, from_file = _timing(times, uframes, table.line_no[order[starts]], table, h, default_rate, warnings)
    return Track(
        names=marker_names,
        positions=positions,
        rate=rate,
        first_frame=first,
        rate_from_file=from_file,
        warnings=warnings,
    )


def parse_text(text: str, path="", *, default_rate=None, delimiter=None, warnings=None) -> Track:
    """A Track from CSV text (``path`` only names the file in messages)."""
    if delimiter is not None and (not isinstance(delimiter, str) or len(delimiter) != 1 or delimiter in '"\r\n'):
        raise OptionError(f"delimiter must be one character such as ',', ';' or '\\t', got {delimiter!r}")
    warnings = list(warnings or [])
    lines = text.replace("\r\n", "\n").replace("\r", "\n").split("\n")
    hi = next((i for i, line in enumerate(lines) if line.strip(" \t,;")), None)
    if hi is None:
        raise TrackFormatError("the file is empty", path=path)
    d = delimiter or _sniff_delimiter(lines[hi])
    try:
        cells = next(csv.reader([lines[hi]], delimiter=d), [])
    except csv.Error as e:
        raise TrackFormatError(f"cannot split the header into cells ({e})", path=path, line=hi + 1) from None
    cells = [c.strip() for c in cells]
    while len(cells) > 1 and not cells[-1]:
        cells.pop()  # trailing delimiter
    header = _Header(path, cells, hi + 1, d)
    warnings += header.warnings

    blank = d + " \t"
    body, line_no = [], []
    for i in range(hi + 1, len(lines)):
        if lines[i].strip(blank):  # lines of only delimiters are spreadsheet padding
            body.append(lines[i])
            line_no.append(i + 1)
    if not body:
        raise TrackFormatError("the header is not followed by any frames", path=path, line=hi + 1)
    table = _Table(path, cells, hi + 1, body, line_no, d)
    read = _read_long if header.is_long else _read_wide
    track = read(table, header, default_rate, warnings)
    track.format = "csv"
    track.source = str(path)
    return track


def load(path, *, default_rate=None, delimiter=None) -> Track:
    """Read a CSV marker table (see the module docstring). Problems raise TrackFormatError."""
    text, warnings = decode_text(read_bytes(path), path)
    return parse_text(text, path, default_rate=default_rate, delimiter=delimiter, warnings=warnings)


def sniff(head: bytes, path: str = "") -> bool:
    """Text whose first line looks like a table header (not a format with its own reader)."""
    text = head_text(head)
    if text is None or text_signature(text):
        return False
    line = first_line(text)
    return any(d in line for d in DELIMITERS) or line.lower().startswith("frame")


READER = Reader(
    name="csv",
    description="CSV marker table (Frame,Time,NAME_X,NAME_Y[,NAME_Z] or frame,marker,x,y[,z])",
    extensions=(".csv", ".tsv", ".txt"),
    sniff=sniff,
    load=load,
    priority=0,
)
