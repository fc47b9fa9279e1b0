"""TRC marker files (Motion Analysis; also written by OpenSim, Mokka and BTK).

    PathFileType  4  (X/Y/Z)  take.trc
    DataRate  CameraRate  NumFrames  NumMarkers  Units  OrigDataRate  OrigDataStartFrame  OrigNumFrames
    30.00     30.00       100        41          mm     30.00         1                   100
    Frame#  Time  RFHD           LBHD ...
                  X1  Y1  Z1     X2  Y2  Z2 ...
    1       0.000 93.08 1542.35 -121.98  273.18 ...

Tab separated (whitespace works too). Header values are matched by the key
names on line 2, so their order does not matter. Blank cells and short rows are
gaps. The rate is DataRate (else the Time column, else the caller's default);
the first frame is the first Frame#. NumFrames / NumMarkers are only claims:
checked against the data (a warning when they differ), never used to size arrays.

Unlabelled columns: Motion Analysis exports can carry cells past the named
markers' columns (BTKData's Gait.trc: NumMarkers 66, 33 names, rows up to 105
markers wide). They are allowed only when NumMarkers is larger than the number
of named markers (the header's sign that such columns exist; NumMarkers is no
bound on them, since that export's rows run past it); otherwise a non-blank cell
past the last named marker is an error. By default they are left out, as BTK
does, with one warning; include_unlabeled=True reads them as markers named
Unlabeled1, Unlabeled2, ... in column order after the named markers (one per
X/Y/Z group, up to the widest row), gaps where a row lacks them.
"""

from __future__ import annotations

import math
import re

import numpy as np

from ...errors import TrackFormatError
from ..track import Track
from ._textrows import fill_blanks, fit_line, numeric_lines, place_frames, shown, split_lines, unit_code, whole_gaps
from .common import OptionError, Reader, decode_text, first_line, head_text, header_or_time_rate, is_number, read_bytes

_KEYS = (
    "DataRate",
    "CameraRate",
    "NumFrames",
    "NumMarkers",
    "Units",
    "OrigDataRate",
    "OrigDataStartFrame",
    "OrigNumFrames",
)
_COORD = re.compile(r"^([XYZ])(\d*)$", re.I)
_AXES = "XYZ"
# Cells always allowed for include_unlabeled's dense table, however small the file.
_DENSE_FREE = 1_000_000


def _cells(line: str) -> list:
    """A TRC line's cells: tab separated, or whitespace separated if it has no tab."""
    return line.split("\t") if "\t" in line else line.split()


class _Header:
    """Lines 1-5: the file keys, the marker names and the coordinate layout."""

    def __init__(self, lines, path, warnings):
        self.path = path
        self.warnings = warnings
        h = next((i for i, line in enumerate(lines) if line.strip()), None)
        if h is None:
            raise TrackFormatError("the file is empty", path=path)
        first = _cells(lines[h])
        if not first or first[0].strip().lower() != "pathfiletype":
            raise TrackFormatError(
                f"a TRC file starts with 'PathFileType', not {shown(lines[h])}", path=path, line=h + 1
            )
        self.dims_hint = 2 if "(x/y)" in lines[h].lower() else 3
        self._read_values(lines, h)
        self._read_layout(lines, h + 3)

    def _line(self, lines, i, what):
        if i < len(lines) and lines[i].strip():
            return lines[i]
        if not any(x.strip() for x in lines[i:]):
            raise TrackFormatError(f"the file ends here; line {i + 1} should hold {what}", path=self.path, line=i)
        raise TrackFormatError(f"a blank line where {what} belongs", path=self.path, line=i + 1)

    def _read_values(self, lines, h):
        key_line = self._line(lines, h + 1, "the header keys (DataRate CameraRate NumFrames NumMarkers Units ...)")
        keys = [c.strip() for c in _cells(key_line)]
        while keys and not keys[-1]:
            keys.pop()
        known = {k.lower(): k for k in _KEYS}
        self.key_col = {}  # canonical key -> index in the values line
        for i, k in enumerate(keys):
            canon = known.get(k.lower())
            if canon is None:
                continue
            if canon in self.key_col:
                raise TrackFormatError(
                    f"{canon} appears twice (also column {self.key_col[canon] + 1})",
                    path=self.path,
                    line=h + 2,
                    column=i + 1,
                )
            self.key_col[canon] = i
        if not self.key_col:
            raise TrackFormatError(
                f"line {h + 2} should name the header values (DataRate CameraRate NumFrames "
                f"NumMarkers Units ...), not {shown(key_line)}",
                path=self.path,
                line=h + 2,
            )
        value_line = self._line(lines, h + 2, f"the values of the header keys on line {h + 2} (DataRate ...)")
        values = [c.strip() for c in _cells(value_line)]
        if values and values[0].lower().startswith("frame"):
            raise TrackFormatError(
                f"line {h + 3} should hold the values of the keys on line {h + 2} "
                "(DataRate ...), but it is the marker-name line",
                path=self.path,
                line=h + 3,
            )
        if "\t" not in value_line and len(values) < len(keys):
            # Without tabs a blank value cannot be told from a missing one.
            raise TrackFormatError(
                f"{len(values)} values for the {len(keys)} keys on line {h + 2} (no value for {keys[len(values)]})",
                path=self.path,
                line=h + 3,
            )
        self.values_line = h + 3
        self.values = {k: (values[i] if i < len(values) else "") for k, i in self.key_col.items()}

        self.rate = self._positive("DataRate")
        self.claim_frames = self._count("NumFrames")
        self.claim_markers = self._count("NumMarkers")
        units = self.values.get("Units", "")
        self.units = unit_code(units) if units else None
        if self.units is None:
            self.units = "unknown"
            why = f"unknown Units {shown(units)}" if units else "no Units in the header"
            self.warnings.append(f"{why}; the units are 'unknown' (set them on import)")

    def _where(self, key):
        return {"path": self.path, "line": self.values_line, "column": f"{self.key_col[key] + 1} ({key})"}

    def _number(self, key):
        s = self.values.get(key, "")
        if not s:
            return None
        try:
            if "_" in s or not s.isascii():
                raise ValueError
            return float(s)
        except ValueError:
            raise TrackFormatError(f"{key} {shown(s)} is not a number", **self._where(key)) from None

    def _positive(self, key):
        v = self._number(key)
        if v is not None and not (math.isfinite(v) and v > 0):
            raise TrackFormatError(
                f"{key} must be a positive number of frames per second, not {v:g}", **self._where(key)
            )
        return v

    def _count(self, key):
        v = self._number(key)
        if v is not None and not (math.isfinite(v) and v >= 0 and v == round(v)):
            raise TrackFormatError(f"{key} must be a whole number of at least 0, not {v:g}", **self._where(key))
        return None if v is None else int(v)

    def _read_layout(self, lines, i):
        name_line = self._line(lines, i, "the marker names (Frame# Time NAME1 NAME2 ...)")
        cells = _cells(name_line)
        heads = [c.strip().lower() for c in cells[:2]]
        if len(heads) < 2 or not heads[0].startswith("frame") or not heads[1].startswith("time"):
            raise TrackFormatError(
                f"line {i + 1} should start with Frame# and Time and then name the markers, not {shown(name_line)}",
                path=self.path,
                line=i + 1,
            )
        tabs = "\t" in name_line
        named = [(j, c.strip()) for j, c in enumerate(cells[2:]) if c.strip()]
        coord_line = lines[i + 1] if i + 1 < len(lines) else ""
        labels = [(j, c.strip()) for j, c in enumerate(_cells(coord_line)) if c.strip()]
        self.data_start = i + 2
        if labels and all(_COORD.match(c) for _, c in labels):
            self._coordinates(labels, i + 2)
        elif labels and is_number(labels[0][1]):
            # No coordinate line: the frames follow the names directly.
            self.data_start = i + 1
            self.dims, self.n = self.dims_hint, len(named)
            self.warnings.append(f"no coordinate line (X1 Y1 Z1 ...) after the marker names; read as {self.dims}D")
        elif not coord_line.strip():
            if not any(x.strip() for x in lines[i + 1 :]):
                raise TrackFormatError(
                    f"the file ends after the marker names (line {i + 1}): no coordinate line and no frames",
                    path=self.path,
                    line=i + 1,
                )
            raise TrackFormatError(
                "a blank line where the coordinate line (X1 Y1 Z1 X2 ...) belongs", path=self.path, line=i + 2
            )
        else:
            j, bad = next((j, c) for j, c in labels if not _COORD.match(c))
            raise TrackFormatError(
                f"the coordinate line should hold X1 Y1 Z1 X2 ..., not {shown(bad)}",
                path=self.path,
                line=i + 2,
                column=j + 1,
            )
        if self.n == 0:
            raise TrackFormatError("the header names no markers", path=self.path, line=i + 1)
        if len(named) == self.n:
            self.names = [c for _, c in named]
        elif tabs and len(named) < self.n and all(j % self.dims == 0 and j < self.n * self.dims for j, _ in named):
            # Names sit above their X columns; a blank one is named by its position.
            self.names = [f"Marker{k + 1}" for k in range(self.n)]
            for j, c in named:
                self.names[j // self.dims] = c
            self.warnings.append(
                f"{self.n - len(named)} markers have no name on line {i + 1}; "
                "they are named Marker<N> by their position"
            )
        else:
            raise TrackFormatError(
                f"{len(named)} marker names, but line {i + 2} has coordinates for {self.n} markers",
                path=self.path,
                line=i + 1,
            )
        seen = {}
        for k, nm in enumerate(self.names):
            if nm in seen:
                raise TrackFormatError(
                    f"marker {nm!r} appears twice (markers {seen[nm] + 1} and {k + 1})", path=self.path, line=i + 1
                )
            seen[nm] = k
        self.markers_note = None  # index of the NumMarkers warning, reworded when unlabelled columns turn up
        if self.claim_markers is not None and self.claim_markers != self.n:
            self.markers_note = len(self.warnings)
            self.warnings.append(
                f"the header says NumMarkers {self.claim_markers} (line {self.values_line}) "
                f"but names {self.n} markers; the {self.n} named ones are read"
            )

    def _coordinates(self, labels, line):
        letters = "".join(c[0].upper() for _, c in labels)
        self.dims = 3 if "Z" in letters else 2
        pattern = _AXES[: self.dims]
        for k, (j, c) in enumerate(labels):
            want = pattern[k % self.dims]
            if c[0].upper() != want:
                raise TrackFormatError(
                    f"expected {want}{k // self.dims + 1} here, found {shown(c)}: each marker "
                    f"needs {', '.join(pattern)} columns in that order",
                    path=self.path,
                    line=line,
                    column=j + 1,
                )
        if len(labels) % self.dims:
            raise TrackFormatError(
                f"the last marker has only {len(labels) % self.dims} of its {self.dims} coordinates",
                path=self.path,
                line=line,
            )
        self.n = len(labels) // self.dims


def _check_flag(include_unlabeled):
    if not isinstance(include_unlabeled, bool):
        raise OptionError(f"include_unlabeled must be True or False, got {include_unlabeled!r}")


def _unlabeled_names(taken, count) -> list:
    """Unlabeled1..count, kept clear of the named markers."""
    out = []
    for k in range(1, count + 1):
        name, j = f"Unlabeled{k}", 2
        while name in taken:
            name, j = f"Unlabeled{k} #{j}", j + 1
        out.append(name)
    return out


def parse_text(text: str, path="", *, default_rate=None, include_unlabeled=False, warnings=None) -> Track:
    """A Track from TRC text (``path`` only names the file in messages)."""
    _check_flag(include_unlabeled)
    warnings = list(warnings or [])
    lines = split_lines(text)
    hd = _Header(lines, path, warnings)
    dims = hd.dims
    width = 2 + hd.n * dims
    rows, line_no, short, wide, widest, widest_line = _data_rows(lines, hd, path, width, include_unlabeled)
    if not rows:
        raise TrackFormatError("no frames after the header", path=path, line=hd.data_start)
    names, rows, width = _unlabelled_columns(
        hd, rows, (wide, widest, widest_line), include_unlabeled, len(text), path, warnings
    )
    rows = [fill_blanks(r, "\t") for r in rows]
    m = len(names)
    n_rows = len(rows)
    if short:
        warnings.append(f"{short} rows end early; their missing markers are gaps")
    if hd.claim_frames is not None and hd.claim_frames != n_rows:
        if hd.claim_frames > n_rows:
            warnings.append(
                f"the header says NumFrames {hd.claim_frames} (line {hd.values_line}) but the file "
                f"has {n_rows} frame rows: it may be cut short"
            )
        else:
            warnings.append(
                f"the header says NumFrames {hd.claim_frames} (line {hd.values_line}) but the file "
                f"has {n_rows} frame rows; all are read"
            )

    def label(c):
        if c < 2:
            return f"{c + 1} ({'Frame#' if c == 0 else 'Time'})"
        k, a = divmod(c - 2, dims)
        return f"{c + 1} ({names[k]} {_AXES[a]})"

    line_no = np.asarray(line_no, dtype=np.int64)
    vals = numeric_lines(rows, range(width), line_no, "\t", path=path, label=label)
    del rows
    first, n_frames, index = place_frames(vals[:, 0], line_no, path=path, column=label(0), warnings=warnings)

    samples = whole_gaps(vals[:, 2:].reshape(len(vals), m, dims), warnings)
    positions = np.full((n_frames, m, dims), np.nan)
    positions[index] = samples

    rate, from_file = header_or_time_rate(
        hd.rate,
        index,
        vals[:, 1],
        line_no,
        path=path,
        column=label(1),
        default_rate=default_rate,
        what="DataRate",
        warnings=warnings,
    )
    return Track(
        names=names,
        positions=positions,
        rate=float(rate),
        first_frame=first,
        units=hd.units,
        up_axis=None,
        source=str(path),
        rate_from_file=from_file,
        warnings=warnings,
        format="trc",
    )


def _data_rows(lines, hd, path, width: int, include_unlabeled: bool) -> tuple:
    """The frame rows after the header, fitted to ``width`` cells (or wider, for unlabelled columns).

    Returns (rows, their line numbers, rows cut short, rows with unlabelled cells, the widest
    row's cells, its line number).
    """
    n = hd.n
    # NumMarkers above the named markers announces unlabelled columns past them.
    extras_ok = hd.claim_markers is not None and hd.claim_markers > n

    rows, line_no = [], []
    short = 0
    widest_line = None
    wide = 0  # rows with non-blank cells past the named markers
    widest = width  # cells up to the last non-blank one, over all rows
    for i in range(hd.data_start, len(lines)):
        line = lines[i]
        if not line.strip():
            continue
        if "\t" not in line:
            line = "\t".join(line.split())
        fitted, padded, bad = fit_line(line, "\t", width)
        if fitted is None:
            if not extras_ok:
                cell = line.split("\t")[bad - 1]
                says = "no NumMarkers" if hd.claim_markers is None else f"NumMarkers {hd.claim_markers}"
                raise TrackFormatError(
                    f"{shown(cell)} is past the last marker's columns: the header names {n} "
                    f"markers ({says}, line {hd.values_line}), {width} columns with Frame# "
                    "and Time",
                    path=path,
                    line=i + 1,
                    column=bad,
                )
            full = line.rstrip("\t ")
            wide += 1
            if full.count("\t") + 1 > widest:
                widest, widest_line = full.count("\t") + 1, i + 1
            fitted = full if include_unlabeled else "\t".join(line.split("\t", width)[:width])
        short += padded
        rows.append(fitted)
        line_no.append(i + 1)
    return rows, line_no, short, wide, widest, widest_line


def _unlabelled_columns(hd, rows, extent: tuple, include_unlabeled: bool, text_len: int, path, warnings: list) -> tuple:
    """(marker names, rows, cells per row) with the unlabelled columns read or left out, and said so.

    extent: (rows with unlabelled cells, the widest row's cells, its line number).
    """
    wide, widest, widest_line = extent
    n, dims = hd.n, hd.dims
    width = 2 + n * dims
    names = list(hd.names)
    n_extra = -(-(widest - width) // dims)  # whole X/Y/Z groups up to the widest row
    if wide:
        some = (
            f"{wide} rows carry unlabelled columns past the {n} named markers (up to {widest - width} "
            f"columns, {n_extra} markers)"
        )
        if include_unlabeled:
            names += _unlabeled_names(set(names), n_extra)
            tail = f"read as markers {names[n]}..{names[-1]}, gaps where a row lacks them"
        else:
            tail = f"only the {n} named markers are read (include_unlabeled=True adds the others)"
        # One warning for both facts: the NumMarkers claim and the columns behind it.
        warnings[hd.markers_note] = (
            f"the header says NumMarkers {hd.claim_markers} (line {hd.values_line}) "
            f"but names {n} markers; {some}: {tail}"
        )
    if include_unlabeled and wide:
        width += n_extra * dims
        if len(rows) * width > 2 * text_len + _DENSE_FREE:
            # Every row gets the widest row's columns: one damaged row must not make that huge.
            raise TrackFormatError(
                f"line {widest_line} is {widest} columns wide: its unlabelled columns for all "
                f"{len(rows)} rows would be {len(rows) * width} cells from "
                f"{text_len} characters of text; read it without include_unlabeled",
                path=path,
                line=widest_line,
            )
        rows = [r + "\t" * (width - 1 - r.count("\t")) for r in rows]
    return names, rows, width


def load(path, *, default_rate=None, include_unlabeled=False) -> Track:
    """Read a TRC file (see the module docstring). Problems raise TrackFormatError."""
    _check_flag(include_unlabeled)
    text, warnings = decode_text(read_bytes(path), path, expected="TRC text")
    return parse_text(text, path, default_rate=default_rate, include_unlabeled=include_unlabeled, warnings=warnings)


def sniff(head: bytes, path: str = "") -> bool:
    text = head_text(head)
    return text is not None and first_line(text).lower().startswith("pathfiletype")


READER = Reader(
    name="trc",
    description="TRC marker file (PathFileType 4, Motion Analysis / OpenSim)",
    extensions=(".trc",),
    sniff=sniff,
    load=load,
    priority=10,
)
