"""OptiTrack Motive CSV exports (format 1.1x-1.2x: Motive 1.x to 3.x).

    Format Version,1.21,Take Name,...,Capture Frame Rate,120,Export Frame Rate,120,...,Length Units,Meters,...
    (blank line)
    ,,Rigid Body,...,Rigid Body Marker,...,Marker,...              <- Type   (',Type,...' from 1.23 on)
    ,,Rigid Body 1,...,Rigid Body 1_1,...,Rigid Body 1:Marker1,...   <- Name
    ,,"CF5107FC...",...                                             <- ID     (then 'Parent' in some exports)
    ,,Rotation,...,Position,Position,Position,Marker Quality,...    <- data kind
    Frame,Time,X,Y,Z,W,X,Y,Z,,X,Y,Z,,...                            <- 'Time (Seconds)' from 1.23 on
    0,0.000000,0.000035,...

Markers are the Position X/Y/Z columns of 'Marker' and 'Rigid Body Marker'
columns (a rigid body's own pose, marker quality and error columns are not
markers), named from the Name row. Unlabeled markers ('Unlabeled:108',
'Unlabeled 1000') are left out unless include_unlabeled=True. Blank cells are
gaps. Rate: Export Frame Rate, else Capture Frame Rate, else the Time column.
Units: Length Units. Motive's space is Y-up.
"""

from __future__ import annotations

import csv
import math
import re

import numpy as np

from ...errors import TrackFormatError
from ..track import Track
from ._textrows import fill_blanks, fit_line, numeric_lines, place_frames, shown, split_lines, unit_code, whole_gaps
from .common import OptionError, Reader, decode_text, first_line, head_text, header_or_time_rate, read_bytes

# Header keys this reader uses (matched without regard to case).
_META = (
    "Format Version",
    "Capture Frame Rate",
    "Export Frame Rate",
    "Total Exported Frames",
    "Length Units",
    "Coordinate Space",
    "Rotation Type",
)
_MARKER_TYPES = {"marker": "Marker", "rigid body marker": "Rigid Body Marker"}
# Types whose columns are not marker positions; anything else is reported as ignored.
_OTHER_TYPES = {
    "rigid body",
    "bone",
    "bone marker",
    "skeleton",
    "force plate",
    "analog",
    "device",
    "trained markerset",
    "trained markerset marker",
    "camera",
}
_ROW_LABELS = ("type", "name", "id", "parent")
_UNLABELED = re.compile(r"^unlabeled[\s:_-]*\d+$", re.I)
# Rows between the header line and the Frame line: a blank line and at most five descriptors.
_MAX_HEADER_ROWS = 12
_KNOWN_VERSIONS = "1.1x to 1.2x"


def _split(line: str, line_no: int, path) -> list:
    if '"' not in line:
        return line.split(",")
    try:
        return next(csv.reader([line]), None) or [""]
    except csv.Error as e:
        raise TrackFormatError(f"cannot split the line into cells ({e})", path=path, line=line_no) from None


class _Header:
    """The key/value line, the descriptor rows and which columns are which marker."""

    def __init__(self, lines, path, include_unlabeled, warnings):
        self.path = path
        self.warnings = warnings
        h = next((i for i, line in enumerate(lines) if line.strip()), None)
        if h is None:
            raise TrackFormatError("the file is empty", path=path)
        self.meta_line = h + 1
        cells = [c.strip() for c in _split(lines[h], h + 1, path)]
        if cells[0].lower() != "format version":
            raise TrackFormatError(
                f"a Motive CSV export starts with 'Format Version', not {shown(lines[h])}", path=path, line=h + 1
            )
        self.meta = {}  # key -> (value, column index)
        known = {k.lower(): k for k in _META}
        for j, c in enumerate(cells):
            k = known.get(c.lower())
            if k is not None and k not in self.meta:
                self.meta[k] = (cells[j + 1] if j + 1 < len(cells) else "", j + 1)
        self._find_rows(lines, h)
        self._columns(include_unlabeled)

    def version_note(self):
        v = self.meta.get("Format Version", ("", 0))[0]
        if not re.match(r"^1\.[12]\d*$", v):
            self.warnings.append(
                f"Motive CSV format version {shown(v)}: this reader knows {_KNOWN_VERSIONS}; "
                "the layout matched, so it was read the same way"
            )

    def _find_rows(self, lines, h):
        path = self.path
        self.axis_line = None
        descriptors = []
        for i in range(h + 1, min(len(lines), h + 1 + _MAX_HEADER_ROWS)):
            if not lines[i].strip(" \t,"):
                continue
            cells = [c.strip() for c in _split(lines[i], i + 1, path)]
            if cells[0].lower() == "frame":
                self.axis_line = i + 1
                self.axis = cells
                break
            descriptors.append((i + 1, cells))
        if self.axis_line is None:
            end = min(len(lines), h + 1 + _MAX_HEADER_ROWS)
            ver = self.meta.get("Format Version", ("?", 0))[0]
            raise TrackFormatError(
                f"no 'Frame,Time,...' line in lines {h + 2}-{end}: a Motive CSV export "
                f"(format {ver}) has the rows Type, Name, ID and Position/Rotation there, "
                "then Frame,Time,X,Y,Z,...",
                path=path,
                line=h + 1,
            )
        if len(self.axis) < 2 or not self.axis[1].lower().startswith("time"):
            got = shown(self.axis[1]) if len(self.axis) > 1 else "nothing"
            raise TrackFormatError(
                f"the second column should be Time, not {got}", path=path, line=self.axis_line, column=2
            )
        self.width = len(self.axis)

        rows = {}
        unlabelled = []
        for ln, cells in descriptors:
            label = next((c.lower() for c in cells[:2] if c), "")
            if label in _ROW_LABELS:
                if label in rows:
                    raise TrackFormatError(
                        f"a second {label.capitalize()} row (the first is line {rows[label][0]})", path=path, line=ln
                    )
                rows[label] = (ln, cells)
            else:
                unlabelled.append((ln, cells))
        # The data-kind row (Rotation/Position) is the unlabelled one right above Frame.
        self.kind = None
        if (
            unlabelled
            and unlabelled[-1][0] == descriptors[-1][0]
            and any(c.lower() in ("position", "rotation") for c in unlabelled[-1][1][2:])
        ):
            self.kind = unlabelled.pop()
        free = [k for k in _ROW_LABELS if k not in rows]
        if len(unlabelled) > len(free):
            ln = unlabelled[len(free)][0]
            raise TrackFormatError(
                f"one row too many: a Motive CSV export has only the rows Type, Name, ID, "
                f"(Parent) and Position/Rotation above the Frame line (line {self.axis_line})",
                path=path,
                line=ln,
            )
        for (ln, cells), k in zip(unlabelled, free):
            rows[k] = (ln, cells)
        for need in ("type", "name"):
            if need not in rows:
                raise TrackFormatError(
                    f"no {need.capitalize()} row above the Frame line: a Motive CSV export "
                    "has the rows Type, Name, ID and Position/Rotation there",
                    path=path,
                    line=self.axis_line,
                )
        self.rows = rows

    def _cell(self, what, c):
        cells = self.rows[what][1] if what in self.rows else ()
        return cells[c] if c < len(cells) else ""

    def _columns(self, include_unlabeled):
        markers = self._markers(self._position_columns(), include_unlabeled)
        markers.sort(key=lambda m: m[2]["X"])
        self.names, self.cols, self.col_name = [], [], {}
        measured = {name for mtype, name, _ in markers if mtype == "Marker"}
        used = set()
        renamed = 0
        for mtype, name, axes in markers:
            final = name
            if mtype == "Rigid Body Marker" and name in measured:
                final = f"{name} (rigid body)"  # the solved position of a marker also listed as measured
            k = 2
            while final in used:
                final = f"{name} #{k}"
                k += 1
            renamed += final != name and mtype != "Rigid Body Marker"
            used.add(final)
            self.names.append(final)
            for a in "XYZ":
                self.cols.append(axes[a])
                self.col_name[axes[a]] = f"{final} {a}"
        if renamed:
            self.warnings.append(f"{renamed} marker names repeat; the repeats are numbered ('NAME #2')")

    def _position_columns(self) -> dict:
        """(type, name, id) -> {axis: column} of every marker's position columns."""
        path = self.path
        name_line = self.rows["name"][0]
        kinds = self.kind[1] if self.kind else []
        groups = {}  # (type, name, id) -> {axis: column}
        ignored_types = {}
        for c in range(2, self.width):
            t = self._cell("type", c)
            if not t:
                continue
            mtype = _MARKER_TYPES.get(t.lower())
            if mtype is None:
                if t.lower() not in _OTHER_TYPES:
                    ignored_types.setdefault(t, c)
                continue
            kind = kinds[c].lower() if c < len(kinds) else ""
            axis = self.axis[c].upper()
            if kind not in ("position", "") or axis not in ("X", "Y", "Z"):
                continue  # marker quality, error or rotation columns
            name = self._cell("name", c)
            if not name:
                raise TrackFormatError(
                    f"the {mtype} in this column has no name", path=path, line=name_line, column=c + 1
                )
            key = (mtype, name, self._cell("id", c))
            axes = groups.setdefault(key, {})
            if axis in axes:
                raise TrackFormatError(
                    f"{mtype} {name!r} has a second {axis} column (the first is column {axes[axis] + 1})",
                    path=path,
                    line=self.axis_line,
                    column=c + 1,
                )
            axes[axis] = c
        if ignored_types:
            shown_t = ", ".join(f"{t!r} (column {c + 1})" for t, c in ignored_types.items())
            self.warnings.append(f"ignored columns of unknown type {shown_t}")
        return groups

    def _markers(self, groups: dict, include_unlabeled: bool) -> list:
        """[(type, name, {axis: column})] of the markers to read, each with all of X, Y and Z."""
        path = self.path
        type_line = self.rows["type"][0]
        markers, unlabeled = [], []
        for (mtype, name, _), axes in groups.items():
            missing = [a for a in "XYZ" if a not in axes]
            if missing:
                raise TrackFormatError(
                    f"{mtype} {name!r} has no {', '.join(missing)} position column",
                    path=path,
                    line=self.axis_line,
                    column=min(axes.values()) + 1,
                )
            (unlabeled if mtype == "Marker" and _UNLABELED.match(name) else markers).append((mtype, name, axes))
        if unlabeled and not include_unlabeled:
            names = ", ".join(n for _, n, _ in unlabeled[:4]) + (", ..." if len(unlabeled) > 4 else "")
            self.warnings.append(
                f"left out {len(unlabeled)} unlabeled markers ({names}); include_unlabeled=True keeps them"
            )
        else:
            markers += unlabeled
        if not markers:
            what = (
                f"only {len(unlabeled)} unlabeled markers (include_unlabeled=True reads them)"
                if unlabeled
                else "no Marker or Rigid Body Marker position columns"
            )
            raise TrackFormatError(f"no markers to read: the file has {what}", path=path, line=type_line)
        return markers

    def label(self, c):
        if c < 2:
            return f"{c + 1} ({self.axis[c]})"
        return f"{c + 1} ({self.col_name.get(c, self.axis[c] if c < len(self.axis) else '')})"

    def number(self, key, *, count=False):
        """A header value as a number (None if absent); a bad one is an error at its cell."""
        if key not in self.meta or not self.meta[key][0]:
            return None
        s, j = self.meta[key]
        where = {"path": self.path, "line": self.meta_line, "column": f"{j + 1} ({key})"}
        try:
            if "_" in s or not s.isascii():
                raise ValueError
            v = float(s)
        except ValueError:
            raise TrackFormatError(f"{key} {shown(s)} is not a number", **where) from None
        if count:
            if not (math.isfinite(v) and v >= 0 and v == round(v)):
                raise TrackFormatError(f"{key} must be a whole number of at least 0, not {v:g}", **where)
            return int(v)
        if not (math.isfinite(v) and v > 0):
            raise TrackFormatError(f"{key} must be a positive number of frames per second, not {v:g}", **where)
        return v


def parse_text(text: str, path="", *, default_rate=None, include_unlabeled=False, warnings=None) -> Track:
    """A Track from Motive CSV text (``path`` only names the file in messages)."""
    if not isinstance(include_unlabeled, bool):
        raise OptionError(f"include_unlabeled must be True or False, got {include_unlabeled!r}")
    warnings = list(warnings or [])
    lines = split_lines(text)
    hd = _Header(lines, path, include_unlabeled, warnings)
    rows, line_no, short = _data_rows(lines, hd, path)
    if not rows:
        raise TrackFormatError("no frames after the header", path=path, line=hd.axis_line)
    hd.version_note()
    if short:
        warnings.append(f"{short} rows end early; their missing cells are gaps")

    line_no = np.asarray(line_no, dtype=np.int64)
    cols = [0, 1] + hd.cols
    vals = numeric_lines(rows, cols, line_no, ",", path=path, label=hd.label)
    del rows
    first, n_frames, index = place_frames(vals[:, 0], line_no, path=path, column=hd.label(0), warnings=warnings)
    n = len(hd.names)
    positions = np.full((n_frames, n, 3), np.nan)
    positions[index] = whole_gaps(vals[:, 2:].reshape(len(vals), n, 3), warnings)

    claim = hd.number("Total Exported Frames", count=True)
    if claim is not None and claim != len(vals):
        cut = ": it may be cut short" if claim > len(vals) else "; all are read"
        warnings.append(f"the header says Total Exported Frames {claim} but the file has {len(vals)} frame rows{cut}")

    rate, from_file = header_or_time_rate(
        hd.number("Export Frame Rate") or hd.number("Capture Frame Rate"),
        index,
        vals[:, 1],
        line_no,
        path=path,
        column=hd.label(1),
        default_rate=default_rate,
        what="frame rate",
        warnings=warnings,
    )

    units = _units(hd, warnings)
    return Track(
        names=hd.names,
        positions=positions,
        rate=float(rate),
        first_frame=first,
        units=units,
        up_axis="Y",
        source=str(path),
        rate_from_file=from_file,
        warnings=warnings,
        format="motive",
    )


def _data_rows(lines, hd, path) -> tuple:
    """(the frame rows after the header, blanks filled, their line numbers, how many end early)."""
    width = hd.width
    rows, line_no = [], []
    short = 0
    for i in range(hd.axis_line, len(lines)):
        line = lines[i]
        if not line.strip(" \t,"):
            continue  # blank, or spreadsheet padding of empty cells
        if '"' in line:
            # Quotes are cosmetic in data rows; a comma inside one would shift the columns.
            line = ",".join(c.replace(",", ";") for c in _split(line, i + 1, path))
        fitted, padded, bad = fit_line(line, ",", width)
        if fitted is None:
            cell = line.split(",")[bad - 1]
            raise TrackFormatError(
                f"{shown(cell)} is past the last column of the header ({width} columns, line {hd.axis_line})",
                path=path,
                line=i + 1,
                column=bad,
            )
        short += padded
        rows.append(fill_blanks(fitted, ","))
        line_no.append(i + 1)
    return rows, line_no, short


def _units(hd, warnings: list) -> str:
    """The Length Units as a unit code ('unknown' with a warning); a warning if not in global space."""
    units_word = hd.meta.get("Length Units", ("", 0))[0]
    units = unit_code(units_word) if units_word else None
    if units is None:
        why = f"unknown Length Units {shown(units_word)}" if units_word else "no Length Units in the header"
        warnings.append(f"{why}; the units are 'unknown' (set them on import)")
        units = "unknown"
    space = hd.meta.get("Coordinate Space", ("", 0))[0]
    if space and space.lower() != "global":
        warnings.append(f"Coordinate Space is {space}: positions are not in the capture volume's global space")
    return units


def load(path, *, default_rate=None, include_unlabeled=False) -> Track:
    """Read a Motive CSV export (see the module docstring). Problems raise TrackFormatError."""
    if not isinstance(include_unlabeled, bool):
        raise OptionError(f"include_unlabeled must be True or False, got {include_unlabeled!r}")
    text, warnings = decode_text(read_bytes(path), path, expected="Motive CSV text")
    return parse_text(text, path, default_rate=default_rate, include_unlabeled=include_unlabeled, warnings=warnings)


def sniff(head: bytes, path: str = "") -> bool:
    text = head_text(head)
    return text is not None and first_line(text).lstrip('"').lower().startswith("format version")


READER = Reader(
    name="motive",
    description="OptiTrack Motive CSV export (format 1.1x-1.2x)",
    extensions=(".csv",),
    sniff=sniff,
    load=load,
    priority=10,
)
