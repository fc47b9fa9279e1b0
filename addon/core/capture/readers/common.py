"""What every track reader shares: file access, text decoding, sniffing aids,
and the sample rate from a column of timestamps."""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ...errors import FaceLBSError, TrackFormatError


@dataclass(frozen=True)
class Reader:
    """One file format: how to recognise it and how to read it."""

    name: str  # short id, e.g. 'csv'
    description: str  # for messages and file-browser labels
    extensions: tuple  # typical file endings ('.csv', ...), for file-browser filters only
    sniff: Callable  # (head: bytes, path: str) -> bool
    load: Callable  # (path, *, default_rate=None, **options) -> Track
    priority: int = 0


class OptionError(ValueError):
    """A bad option from the calling code (not the file): a programming error."""


# Enough to recognise any format by its first bytes and to see a CSV header line.
SNIFF_BYTES = 64 * 1024
UNITS = ("m", "cm", "mm", "px", "unknown")
# How files spell the units (C3D POINT:UNITS, TRC and Motive headers), lower case.
UNIT_WORDS = {
    "mm": "mm",
    "millimeter": "mm",
    "millimeters": "mm",
    "millimetre": "mm",
    "millimetres": "mm",
    "cm": "cm",
    "centimeter": "cm",
    "centimeters": "cm",
    "centimetre": "cm",
    "centimetres": "cm",
    "m": "m",
    "meter": "m",
    "meters": "m",
    "metre": "m",
    "metres": "m",
    "px": "px",
    "pixels": "px",
}
UP_AXES = ("Y", "Z")
# Used when the file has no timing and the caller gives no scene rate.
FALLBACK_RATE = 24.0

# Bytes that never occur in text files (tab, LF, VT, FF, CR are text).
_CONTROL = bytes(range(0, 9)) + bytes(range(14, 32)) + b"\x7f"

# First bytes of files people pick by mistake, so the error can say what it got.
MAGIC = (
    (0, b"\x89PNG", "a PNG image"),
    (0, b"\xff\xd8\xff", "a JPEG image"),
    (0, b"GIF8", "a GIF image"),
    (0, b"PK\x03\x04", "a ZIP archive (an .xlsx spreadsheet is one: export it as CSV)"),
    (0, b"\xd0\xcf\x11\xe0", "an old Microsoft Office file (.xls: export it as CSV)"),
    (0, b"%PDF", "a PDF document"),
    (0, b"\x1f\x8b", "a gzip archive"),
    (0, b"BLENDER", "a .blend file"),
    (4, b"ftyp", "an MP4/MOV video"),
    (0, b"\x1a\x45\xdf\xa3", "a Matroska/WebM video"),
    (0, b"RIFF", "a RIFF file (AVI video or WAV audio)"),
)
# First words of text formats that have no reader yet, so the CSV reader refuses them by
# name (TRC and Motive CSV have readers now: their sniffers take those files first).
_TEXT_SIGNATURES = ()


def read_bytes(path, limit: int | None = None) -> bytes:
    """The file's bytes (the first ``limit`` only if given), or a FaceLBSError naming the path."""
    try:
        p = os.fspath(path)
    except TypeError:
        raise TypeError(f"path must be a str or os.PathLike, not {type(path).__name__}") from None
    try:
        with open(p, "rb") as f:
            return f.read() if limit is None else f.read(limit)
    except FileNotFoundError:
        raise FaceLBSError(f"file not found: {p}", path=p) from None
    except IsADirectoryError:
        raise FaceLBSError(f"{p} is a folder, not a file", path=p) from None
    except PermissionError:
        raise FaceLBSError(f"no permission to read {p}", path=p) from None
    except (OSError, ValueError) as e:  # ValueError: a NUL byte in the path
        reason = getattr(e, "strerror", None) or str(e)
        raise FaceLBSError(f"cannot read {p}: {reason}", path=p) from None


def _bom_codec(data: bytes):
    if data.startswith((b"\xff\xfe\x00\x00", b"\x00\x00\xfe\xff")):
        return "utf-32"
    if data.startswith((b"\xff\xfe", b"\xfe\xff")):
        return "utf-16"  # Excel's "Unicode text" export
    if data.startswith(b"\xef\xbb\xbf"):
        return "utf-8-sig"
    return None


def looks_binary(head: bytes) -> bool:
    """True for data that is not text (NUL bytes or more than a trace of control bytes)."""
    if _bom_codec(head) in ("utf-16", "utf-32"):
        return False
    if b"\x00" in head:
        return True
    n_control = len(head) - len(head.translate(None, _CONTROL))
    return n_control > max(2, len(head) // 200)


def head_text(head: bytes) -> str | None:
    """The head decoded leniently (it may end inside a character), or None if it is binary."""
    if looks_binary(head):
        return None
    codec = _bom_codec(head) or "utf-8"
    text = head.decode(codec, errors="replace")
    return text.lstrip("\ufeff")


def first_line(text: str) -> str:
    """The first line of text that is not blank ('' if none)."""
    for line in text.splitlines():
        if line.strip():
            return line.strip()
    return ""


def text_signature(text: str) -> str | None:
    """What a known non-generic text format is called, from its first line."""
    line = first_line(text)
    for word, what in _TEXT_SIGNATURES:
        if line.startswith(word):
            return what
    return None


def describe_head(head: bytes) -> str:
    """A short phrase for an error message: what the file looks like."""
    for offset, magic, what in MAGIC:
        if head[offset : offset + len(magic)] == magic:
            return what
    if len(head) >= 512 and head[1:2] == b"\x50":
        return "a C3D motion-capture file"
    text = head_text(head)
    if text is None:
        start = head[:16]
        if start.isascii() and len(start.translate(None, _CONTROL)) == len(start):
            at = next(i for i, b in enumerate(head) if bytes([b]) in _CONTROL)
            line = head.count(b"\n", 0, at) + 1
            return f"text with binary bytes in it (byte 0x{head[at]:02X} on line {line}), not a text file"
        return "binary data starting " + " ".join(f"{b:02X}" for b in head[:8])
    what = text_signature(text)
    if what:
        return what
    line = first_line(text)
    if not line:
        return "blank text"
    shown = line if len(line) <= 60 else line[:57] + "..."
    return f"text starting {shown!r}"


def decode_text(data: bytes, path, expected: str = "CSV text") -> tuple:
    """(text, warnings) of a whole text file; a binary file is a TrackFormatError."""
    codec = _bom_codec(data)
    warnings = []
    if codec in ("utf-16", "utf-32"):
        try:
            return data.decode(codec), warnings
        except UnicodeDecodeError as e:
            raise TrackFormatError(
                f"not valid {codec.upper()} text (bad bytes at offset {e.start})", path=path
            ) from None
    nul = data.find(b"\x00")
    if nul >= 0:
        raise TrackFormatError(
            f"not a text file (byte 0x00 at offset {nul}); expected {expected}",
            path=path,
            line=data.count(b"\n", 0, nul) + 1,
        )
    try:
        text = data.decode(codec or "utf-8")
    except UnicodeDecodeError:
        # Spreadsheets on Windows save ANSI CSV; only names can hold such bytes.
        try:
            text = data.decode("cp1252")
        except UnicodeDecodeError:
            text = data.decode("latin-1")
        warnings.append("the file is not UTF-8; read as Windows-1252 (check accented marker names)")
    return text.lstrip("\ufeff"), warnings


def check_options(default_rate, units, up_axis) -> None:
    """Validate the caller's options (programming errors, hence OptionError, a ValueError)."""
    if default_rate is not None:
        ok = isinstance(default_rate, (int, float, np.integer, np.floating)) and not isinstance(default_rate, bool)
        if not ok or not math.isfinite(default_rate) or default_rate <= 0:
            raise OptionError(f"default_rate must be a positive number or None, got {default_rate!r}")
    if units is not None and units not in UNITS:
        raise OptionError(f"units must be one of {UNITS}, got {units!r}")
    if up_axis is not None and up_axis not in UP_AXES:
        raise OptionError(f"up_axis must be one of {UP_AXES} or None, got {up_axis!r}")


def fallback_rate(default_rate, reason: str) -> tuple:
    """(rate, warning) when the file gives no timing."""
    if default_rate is None:
        return FALLBACK_RATE, f"{reason}; using {FALLBACK_RATE:g} fps (no scene rate was given)"
    return float(default_rate), f"{reason}; using the scene rate, {float(default_rate):g} fps"


_NTSC = tuple(k * 1000 / 1001 for k in (24, 30, 48, 60, 120, 240))


def snap_rate(rate: float) -> float:
    """Exact nominal rate when timestamps were printed rounded (60.0002 -> 60)."""
    for nominal in (round(rate),) + _NTSC:
        if nominal >= 1 and abs(rate - nominal) <= 1e-4 * nominal:
            return float(nominal)
    return float(rate)


def rate_from_times(frames, times, lines, *, path, column=None) -> tuple:
    """(rate or None, warnings) from timestamps in seconds.

    frames: increasing ints; times: their timestamps (NaN = unknown, skipped);
    lines: the file line of each, for the error when time does not increase.
    """
    frames = np.asarray(frames)
    times = np.asarray(times, dtype=np.float64)
    lines = np.asarray(lines)
    ok = np.isfinite(times)
    f, t, ln = frames[ok], times[ok], lines[ok]
    if f.size < 2:
        return None, []
    dt = np.diff(t)
    back = np.flatnonzero(dt <= 0)
    if back.size:
        i = int(back[0]) + 1
        raise TrackFormatError(
            f"time {t[i]:.10g} is not after {t[i - 1]:.10g} (frame {int(f[i - 1])}, line {int(ln[i - 1])}); "
            "time must increase with the frame number",
            path=path,
            line=int(ln[i]),
            column=column,
        )
    step = dt / np.diff(f).astype(np.float64)
    median = float(np.median(step))
    warnings = []
    if np.all(np.abs(step - median) <= 0.05 * median):
        # Even sampling: the whole span is immune to the rounding of single stamps.
        period = float(t[-1] - t[0]) / float(f[-1] - f[0])
    else:
        period = median
        warnings.append(
            f"time steps vary from {step.min():.6g} to {step.max():.6g} s; the rate comes from the median step"
        )
    rate = 1.0 / period if period > 0 else math.inf
    if not math.isfinite(rate):
        raise TrackFormatError(f"time steps of {period:.3g} s give no usable rate", path=path, column=column)
    rate = snap_rate(rate)
    if rate < 1.0:
        warnings.append(f"the time column gives {rate:.4g} Hz; if it is in milliseconds, name it e.g. 'Time (ms)'")
    return rate, warnings


def is_number(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def header_or_time_rate(rate, frames, times, lines, *, path, column, default_rate, what, warnings) -> tuple:
    """(rate, from_file) for the fixed-layout formats: the header's ``rate``, else one from the
    time column (frames/times/lines in file order), else the fallback; warnings are appended.
    ``what`` names the header value in messages ("DataRate")."""
    if rate is not None:
        return rate, True
    order = np.argsort(frames)
    rate, w = rate_from_times(frames[order], times[order], lines[order], path=path, column=column)
    warnings += w
    if rate is None:
        rate, w = fallback_rate(default_rate, f"no {what} in the header and too few times")
        warnings.append(w)
        return rate, False
    warnings.append(f"no {what} in the header; the rate comes from the Time column")
    return rate, True
