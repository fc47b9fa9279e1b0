"""C3D motion-capture files (https://www.c3d.org): the reader; write_c3d (from c3d_write) is re-exported here.

Recognised by content: byte 1 of the file is 0x50 and byte 0 points at the
parameter block. Every storage the standard allows is read: Intel (processor 84),
DEC (85, VAX F-floats) and SGI/MIPS (86, big-endian); integer points (POINT:SCALE
> 0, int16 times the scale) and float points (POINT:SCALE < 0). Analog samples are
skipped. A sample with a negative residual or x = y = z = 0 is a gap (NaN).

Labels are kept whole ('Subject:Marker'); split_subject()/strip_subject() take
the prefix apart, and duplicates are made unique with a suffix (and a warning).

The parameter section is parsed defensively: items are walked by their next-item
offsets, which are bounds-checked; descriptions are never trusted (they are not
needed); an item that does not fit is dropped with a warning. The section runs up
to the header's data start when its own block count is smaller (some writers
undercount it). The data section is read with one np.fromfile into a (frames,
stride) array and the points are sliced out of it; the frame count is capped by
what the file size can hold.
"""

from __future__ import annotations

import math
import os
import struct

import numpy as np

from ...errors import FaceLBSError, TrackFormatError
from ..track import Track
from .c3d_format import BLOCK, KEY, PROCESSORS, Format, dec_to_ieee
from .c3d_format import ieee_to_dec as ieee_to_dec  # re-exported: c3d.ieee_to_dec is the public path
from .c3d_write import write_c3d as write_c3d  # re-exported: c3d.write_c3d is the public path
from .common import MAGIC, UNIT_WORDS, UNITS, OptionError, Reader, fallback_rate, looks_binary, read_bytes

# ---------------------------------------------------------------- subject prefixes


def split_subject(name: str) -> tuple:
    """('Subject', 'Marker') of a 'Subject:Marker' label; ('', name) without a prefix."""
    subject, sep, marker = name.partition(":")
    if not sep or not marker:
        return "", name
    return subject, marker


def strip_subject(name: str) -> str:
    """The marker part of a 'Subject:Marker' label (the label itself if it has no prefix)."""
    return split_subject(name)[1]


# ---------------------------------------------------------------- parameter section


class _Params:
    """The parameters of a C3D file: 'GROUP:NAME' -> (type, dims, data bytes)."""

    def __init__(self, items: dict, fmt: Format, extent: int = 0):
        self.items = items
        self.fmt = fmt
        self.extent = extent  # bytes of the section the walked items span

    def __contains__(self, key):
        return key in self.items

    def numbers(self, key):
        """A parameter's values as a flat float64 array (int16 read unsigned), or None."""
        item = self.items.get(key)
        if item is None:
            return None
        kind, _, data = item
        if kind == 1:
            return np.frombuffer(data, dtype=np.uint8).astype(np.float64)
        if kind == 2:
            return np.frombuffer(data, dtype=self.fmt.i2).astype(np.uint16).astype(np.float64)
        if kind == 4:
            return self.fmt.floats(data).astype(np.float64)
        return None

    def number(self, key):
        """The first value of a numeric parameter (None if absent, empty or not finite)."""
        v = self.numbers(key)
        if v is None or v.size == 0 or not math.isfinite(v[0]):
            return None
        return float(v[0])

    def word32(self, key):
        """A frame number stored as two unsigned int16 words (low, high), or None."""
        v = self.numbers(key)
        if v is None or v.size == 0 or not np.all(np.isfinite(v[:2])):
            return None
        return int(v[0]) + (int(v[1]) * 65536 if v.size > 1 and self.items[key][0] == 2 else 0)

    def strings(self, key):
        """A character parameter as a list of stripped strings, or None."""
        item = self.items.get(key)
        if item is None or item[0] != -1:
            return None
        _, dims, data = item
        if len(dims) < 2:
            return [_text(data)]
        width = dims[0]
        count = len(data) // width if width else 0
        return [_text(data[i * width : (i + 1) * width]) for i in range(count)]

    def string(self, key):
        s = self.strings(key)
        return s[0] if s else None


def _text(raw: bytes) -> str:
    raw = raw.split(b"\x00", 1)[0]
    try:
        s = raw.decode("utf-8")
    except UnicodeDecodeError:
        s = raw.decode("latin-1")
    return s.strip()


def _shown(name: str) -> str:
    """An item name fit for a message (a damaged section has binary bytes in its names)."""
    clean = "".join(c if c.isprintable() and c.isascii() else "?" for c in name)
    return repr(clean if len(clean) <= 24 else clean[:21] + "...")


def _parse_params(buf: bytes, fmt: Format, warnings: list) -> _Params:
    """Walk the group/parameter items of a parameter section (buf starts at its first byte)."""
    limit = len(buf)
    groups, raw = {}, []
    pos = extent = 4
    problem = None
    while pos + 2 <= limit:
        name_len = struct.unpack_from("b", buf, pos)[0]
        gid = struct.unpack_from("b", buf, pos + 1)[0]
        if name_len == 0 or gid == 0:
            break  # the end mark (or the zero padding after the last item)
        n = abs(name_len)  # negative: a locked item
        off_at = pos + 2 + n
        if off_at + 2 > limit:
            problem = f"item at byte {pos} runs past the end of the parameter section"
            break
        name = buf[pos + 2 : off_at].decode("latin-1").strip().upper()
        offset = struct.unpack_from(fmt.endian + "H", buf, off_at)[0]  # unsigned: items may exceed 32 KB
        nxt = off_at + offset if offset else None
        end = limit if nxt is None else min(nxt, limit)
        if nxt is not None and nxt <= off_at + 1:
            problem = f"item {_shown(name)} at byte {pos} has a bad next-item offset ({offset})"
            break
        if gid < 0:
            groups.setdefault(-gid, name)
            extent = max(extent, off_at + 2)
        else:
            body = off_at + 2
            item = _parse_item(buf, body, end, fmt)
            if item is None:
                warnings.append(
                    f"C3D parameter {_shown(name)} (group {gid}) at byte {pos} of the parameter "
                    "section does not fit its space; ignored"
                )
            else:
                raw.append((gid, name, item))
                extent = max(extent, body + 2 + len(item[1]) + len(item[2]))
        if nxt is None:
            break
        if nxt > limit:
            problem = f"item {_shown(name)} at byte {pos} points past the end of the parameter section"
            break
        pos = nxt
    if problem:
        warnings.append(f"C3D parameter section: {problem}; the parameters after it are ignored")
    items = {}
    for gid, name, item in raw:
        group = groups.get(gid)
        if group is not None:
            items.setdefault(f"{group}:{name}", item)
    return _Params(items, fmt, extent)


def _parse_item(buf: bytes, body: int, end: int, fmt: Format):
    """(type, dims, data) of the parameter whose type byte is at body, or None if it does not fit."""
    if body + 2 > end:
        return None
    kind = struct.unpack_from("b", buf, body)[0]
    ndims = buf[body + 1]
    if kind not in (-1, 1, 2, 4) or body + 2 + ndims > end:
        return None
    dims = tuple(buf[body + 2 : body + 2 + ndims])
    size = abs(kind) * math.prod(dims)
    start = body + 2 + ndims
    if start + size > end:  # the description after it is never trusted, the data must fit
        return None
    return kind, dims, bytes(buf[start : start + size])


# ---------------------------------------------------------------- reading


class _Header:
    def __init__(self, head: bytes, fmt: Format):
        w = struct.unpack_from(fmt.endian + "12H", head, 0)
        self.points = w[1]
        self.analog_per_frame = w[2]
        self.first = w[3]
        self.last = w[4]
        self.scale = fmt.float_at(head, 12)
        self.data_block = w[8]
        self.analog_samples = w[9]
        self.rate = fmt.float_at(head, 20)


def _fail(path, message):
    return TrackFormatError(message, path=path)


def _open_read(path, offset: int, size: int) -> bytes:
    try:
        with open(os.fspath(path), "rb") as f:
            f.seek(offset)
            return f.read(size)
    except OSError as e:
        raise FaceLBSError(f"cannot read {os.fspath(path)}: {e.strerror or e}", path=path) from None


def load(path, *, default_rate=None, **options) -> Track:
    """Read a C3D file's 3D points into a Track (see the module docstring).

    Every problem with the file raises TrackFormatError naming it and what is wrong.
    """
    unknown = sorted(k for k, v in options.items() if v is not None)
    if unknown:
        raise OptionError(f"the C3D reader takes no option {', '.join(unknown)}")
    # Damaged float words decode to NaN/inf: they become gaps or errors, not numpy warnings.
    with np.errstate(all="ignore"):
        return _load(path, default_rate)


def _load(path, default_rate) -> Track:
    warnings = []
    size, pblock, nblocks, fmt, hdr, params = _read_header_and_params(path, warnings)
    n_points = _point_count(path, params, hdr)
    rate, rate_from_file = _rate(params, hdr, default_rate, warnings)
    layouts, scale = _layouts(path, params, hdr, rate, warnings)

    # ---- data start
    data_block, ds_msg = _data_block(params, hdr, pblock, nblocks, size)
    if data_block is None:
        raise _fail(path, ds_msg)
    if ds_msg:
        warnings.append(ds_msg)
    data_off = (data_block - 1) * BLOCK
    data_bytes = size - data_off

    # ---- frames
    claimed, claim_src = _claimed_frames(params, hdr)
    is_float, analog_words, choice = _pick_layout(layouts, n_points, claimed, data_bytes)
    if choice != layouts[0][2]:
        warnings.append(
            f"the C3D parameters and header disagree about the data layout; {choice} fits the file and is used"
        )
    layout = (n_points, is_float, analog_words)
    n_frames, stride = _frame_count(path, claimed, claim_src, layout, data_off, data_bytes, warnings)
    positions, n_bad = _read_points(path, data_off, n_frames, stride, n_points, fmt, is_float, scale)
    if positions.shape[0] < n_frames:
        raise _fail(path, f"the C3D data section could not be read in full ({positions.shape[0]} of {n_frames} frames)")
    if n_bad:
        warnings.append(f"{n_bad} samples have non-finite coordinates; they are gaps")

    names = _names(params, n_points, warnings)
    first = params.word32("TRIAL:ACTUAL_START_FIELD")
    first_frame = first if first is not None and (first > 0 or hdr.first == 0) else hdr.first
    return Track(
        names=names,
        positions=positions,
        rate=rate,
        first_frame=int(first_frame),
        units=_units(params, warnings),
        up_axis=_up_axis(params, warnings),
        source=os.fspath(path),
        rate_from_file=rate_from_file,
        warnings=warnings,
        format="c3d",
    )


def _read_header_and_params(path, warnings: list) -> tuple:
    """(file size, parameter block, its block count, format, header, parameters) of a C3D file."""
    head = read_bytes(path, BLOCK)
    size = os.path.getsize(os.fspath(path))
    if len(head) < BLOCK:
        raise _fail(path, f"the C3D header is cut short ({len(head)} of {BLOCK} bytes)")
    if head[1] != KEY:
        raise _fail(path, f"not a C3D file (byte 2 is 0x{head[1]:02X}, not 0x50)")
    pblock = head[0]
    pstart = (pblock - 1) * BLOCK
    if pblock < 2 or pstart + 4 > size:
        raise _fail(
            path, f"the C3D header points at parameter block {pblock}, but the file has {max(size // BLOCK, 1)} blocks"
        )
    first4 = _open_read(path, pstart, 4)
    code = first4[3]
    if code not in PROCESSORS:
        raise _fail(
            path,
            f"unknown C3D processor type {code} (byte 4 of parameter block {pblock}; "
            "84 Intel, 85 DEC and 86 SGI/MIPS are defined)",
        )
    fmt = Format(code)
    hdr = _Header(head, fmt)
    nblocks = first4[2] or 1
    # The header's data start bounds the section too: some writers undercount its blocks.
    span = max(nblocks, min(hdr.data_block - pblock, 255))
    pbuf = _open_read(path, pstart, span * BLOCK)
    if len(pbuf) < nblocks * BLOCK:
        warnings.append(f"the C3D parameter section is cut short ({len(pbuf)} of {nblocks * BLOCK} bytes)")
    params = _parse_params(pbuf, fmt, warnings)
    if params.extent > nblocks * BLOCK:
        counted = f"{nblocks} block{'s' * (nblocks > 1)}"
        warnings.append(
            f"the C3D parameter section's header counts {counted} but its items run on to block "
            f"{pblock + (params.extent - 1) // BLOCK} (the data starts at block {hdr.data_block}); "
            "all of them were read"
        )
    return size, pblock, nblocks, fmt, hdr, params


def _point_count(path, params: _Params, hdr: _Header) -> int:
    """POINT:USED, else the header's count; TrackFormatError saying what the file holds if it is 0."""
    used = params.number("POINT:USED")
    n_points = int(used) if used is not None else hdr.points
    if n_points == 0:
        a_used = params.number("ANALOG:USED")
        if a_used:
            holds = f"it holds {int(a_used)} analog channels only"
        elif hdr.analog_per_frame:
            holds = f"it holds {hdr.analog_per_frame} analog samples per frame only"
        else:
            holds = "nor any analog data"
        src = "POINT:USED = 0" if used is not None else "the header gives 0 points and there is no POINT:USED"
        raise _fail(path, f"the C3D has no marker data ({src}; {holds})")
    return n_points


def _rate(params: _Params, hdr: _Header, default_rate, warnings: list) -> tuple:
    """(frame rate, whether the file gave it): POINT:RATE, else the header's, else the caller's default."""
    rate = params.number("POINT:RATE")
    rate_from_file = True
    if rate is None or not (0 < rate < 1e7):
        rate = hdr.rate if math.isfinite(hdr.rate) and 0 < hdr.rate < 1e7 else None
    if rate is None:
        rate, msg = fallback_rate(default_rate, "the C3D gives no frame rate (POINT:RATE)")
        rate_from_file = False
        warnings.append(msg)
    rate = _tidy_rate(rate)
    return rate, rate_from_file


def _layouts(path, params: _Params, hdr: _Header, rate: float, warnings: list) -> tuple:
    """([(float?, analog words per frame, source)] to try, most trusted first; |point scale|)."""
    # ---- storage: the sign of the scale
    scale = params.number("POINT:SCALE")
    scale_src = "POINT:SCALE"
    if scale is None or scale == 0:
        scale, scale_src = hdr.scale, "the header scale"
    if not math.isfinite(scale) or scale == 0:
        raise _fail(
            path,
            f"the C3D point scale is {scale:g} (POINT:SCALE and the header), so the "
            "storage (integer or float) and the units of the points are unknown",
        )
    is_float = scale < 0
    scale = abs(scale)
    header_float = hdr.scale < 0 if math.isfinite(hdr.scale) and hdr.scale != 0 else is_float

    # ---- analog words per frame (skipped, but part of the frame stride)
    layouts = [(is_float, _analog_words(params, hdr, rate, warnings), scale_src)]
    if header_float != is_float:
        layouts.append((header_float, layouts[0][1], "the header scale"))
    if hdr.analog_per_frame != layouts[0][1]:
        layouts.append((is_float, hdr.analog_per_frame, "the header's analog count"))
    return layouts, scale


def _frame_count(path, claimed, claim_src: str, layout: tuple, data_off: int, data_bytes: int, warnings: list):
    """(frames to read: the claimed count capped by what the data section holds, words per frame).

    layout: (points, float?, analog words per frame).
    """
    n_points, is_float, analog_words = layout
    word = 4 if is_float else 2
    stride = 4 * n_points + analog_words
    frame_bytes = stride * word
    available = data_bytes // frame_bytes
    if available == 0:
        raise _fail(
            path,
            f"the C3D data section (from byte {data_off}, {data_bytes} bytes) is shorter than "
            f"one frame ({frame_bytes} bytes: {n_points} points"
            f"{f' and {analog_words} analog samples' if analog_words else ''}, "
            f"{'float' if is_float else 'int16'})",
        )
    if claimed is None or claimed <= 0:
        n_frames = available
        warnings.append(f"the C3D gives no usable frame count; read the {available} frames the file holds")
    elif claimed > available:
        n_frames = available
        warnings.append(
            f"the C3D claims {claimed} frames ({claim_src}) but the file holds only "
            f"{available} (cut short?); read {available}"
        )
    else:
        n_frames = claimed
    return n_frames, stride


def _tidy_rate(rate: float) -> float:
    """A float32 rate as the decimal it was meant to be (59.94006 stays, 100.0 is 100)."""
    r = float(f"{rate:.7g}")
    return r if abs(r - rate) <= 1e-6 * abs(rate) else rate


def _analog_words(params: _Params, hdr: _Header, rate: float, warnings: list) -> int:
    """Analog values per point frame: ANALOG:USED x (ANALOG:RATE / POINT:RATE), else the header's count."""
    used = params.number("ANALOG:USED")
    if used is None:
        return hdr.analog_per_frame
    if used == 0:
        return 0
    arate = params.number("ANALOG:RATE")
    if arate is not None and arate > 0 and rate > 0:
        ratio = arate / rate
        k = round(ratio)
        if k >= 1 and abs(ratio - k) <= 1e-3 * k:
            return int(used) * k
    if hdr.analog_samples and hdr.analog_samples * int(used) == hdr.analog_per_frame:
        return hdr.analog_per_frame
    warnings.append(
        f"the C3D analog rate ({arate}) is not a whole multiple of the point rate ({rate:g}); "
        "the header's analog count is used"
    )
    return hdr.analog_per_frame


def _data_block(params: _Params, hdr: _Header, pblock: int, nblocks: int, size: int) -> tuple:
    """(first data block, warning or '') from POINT:DATA_START, else header word 9; (None, error) if neither works."""

    def in_file(b):
        return b is not None and b >= 2 and b != pblock and (b - 1) * BLOCK < size

    def clear(b):  # not inside the parameter section either (its block count may be wrong, though)
        return in_file(b) and not pblock <= b < pblock + nblocks

    ds = params.number("POINT:DATA_START")
    ds = int(ds) if ds is not None else None
    for test in (clear, in_file):
        if test(ds):
            return ds, ""
        if test(hdr.data_block):
            if ds is None:
                return hdr.data_block, ""
            return hdr.data_block, (
                f"POINT:DATA_START ({ds}) points outside the data; used the header's data block {hdr.data_block}"
            )
    shown = (
        f"POINT:DATA_START = {ds}, header block {hdr.data_block}"
        if ds is not None
        else f"header block {hdr.data_block}"
    )
    return None, (
        f"the C3D data section start ({shown}) is not in the file "
        f"({max(size // BLOCK, 1)} blocks, parameters in blocks {pblock}-{pblock + nblocks - 1})"
    )


def _claimed_frames(params: _Params, hdr: _Header) -> tuple:
    """(frames the file says it has, where that came from); (None, '') if nothing says."""
    frames = params.number("POINT:FRAMES")
    if frames is not None and 0 < frames < 65535:
        return int(frames), "POINT:FRAMES"
    start, end = params.word32("TRIAL:ACTUAL_START_FIELD"), params.word32("TRIAL:ACTUAL_END_FIELD")
    if start is not None and end is not None and end >= start:
        return end - start + 1, "TRIAL:ACTUAL_START/END_FIELD"
    long_frames = params.number("POINT:LONG_FRAMES")
    if long_frames is not None and long_frames >= 1:
        return int(min(long_frames, 2**62)), "POINT:LONG_FRAMES"
    if frames is not None:
        return int(frames), "POINT:FRAMES"
    if hdr.last >= hdr.first and (hdr.last or hdr.first):
        return hdr.last - hdr.first + 1, "the header's first/last frame"
    return None, ""


def _pick_layout(layouts: list, n_points: int, claimed, data_bytes: int) -> tuple:
    """The first (float?, analog words) whose claimed frames fit in the data; the first if none does."""
    if claimed is not None and claimed > 0:
        for is_float, analog, src in layouts:
            if claimed * (4 * n_points + analog) * (4 if is_float else 2) <= data_bytes:
                return is_float, analog, src
    return layouts[0]


def _read_points(path, offset, n_frames, stride, n_points, fmt, is_float, scale) -> tuple:
    """(positions (frames, points, 3) float64 with NaN gaps, count of non-finite samples)."""
    dtype = ("<u4" if fmt.code == 85 else fmt.f4) if is_float else fmt.i2
    try:
        with open(os.fspath(path), "rb") as f:
            f.seek(offset)
            data = np.fromfile(f, dtype=dtype, count=n_frames * stride)
    except OSError as e:
        raise FaceLBSError(f"cannot read {os.fspath(path)}: {e.strerror or e}", path=path) from None
    frames = data.size // stride
    data = data[: frames * stride].reshape(frames, stride)
    if is_float and fmt.code == 85:
        data = dec_to_ieee(data[:, : 4 * n_points]).reshape(frames, 4 * n_points)
    pts = data[:, : 4 * n_points].reshape(frames, n_points, 4)  # a view: x, y, z, residual
    positions = pts[..., :3].astype(np.float64)
    gap = pts[..., 3] < 0
    x, y, z = positions[..., 0], positions[..., 1], positions[..., 2]
    n_bad = 0
    if is_float:
        # x + y + z is not finite iff one of them is not (float32 values cannot overflow float64).
        bad = ~np.isfinite(x + y + z)  # elementwise, much faster than a reduction over axis 2
        n_bad = int(np.count_nonzero(bad & ~gap))
        gap |= bad
    else:
        positions *= scale
    gap |= (x == 0) & (y == 0) & (z == 0)
    positions[gap] = np.nan
    return positions, n_bad


def _names(params: _Params, n_points: int, warnings: list) -> list:
    labels = list(params.strings("POINT:LABELS") or [])
    k = 2
    while f"POINT:LABELS{k}" in params:
        labels += params.strings(f"POINT:LABELS{k}") or []
        k += 1
    labels = labels[:n_points]
    unnamed = [i for i in range(n_points) if i >= len(labels) or not labels[i]]
    labels += [""] * (n_points - len(labels))
    if unnamed:
        warnings.append(f"{len(unnamed)} of the {n_points} C3D points have no label; named Point<number>")
    for i in unnamed:
        labels[i] = f"Point{i + 1}"
    names = _unique(labels, warnings)
    subjects = {}
    for name in names:
        s = split_subject(name)[0]
        if s:
            subjects[s] = subjects.get(s, 0) + 1
    if subjects:
        shown = ", ".join(f"'{s}:' ({n})" for s, n in subjects.items())
        warnings.append(f"marker labels carry subject prefixes {shown}; kept in the names")
    return names


def _unique(labels: list, warnings: list) -> list:
    taken = set(labels)
    seen, out, renamed = set(), [], []
    for label in labels:
        name = label
        if name in seen:
            k = 2
            while f"{label}_{k}" in taken:
                k += 1
            name = f"{label}_{k}"
            taken.add(name)
            renamed.append(f"{label!r} -> {name!r}")
        seen.add(name)
        out.append(name)
    if renamed:
        more = f" and {len(renamed) - 5} more" if len(renamed) > 5 else ""
        warnings.append(f"duplicate C3D labels renamed: {', '.join(renamed[:5])}{more}")
    return out


def _units(params: _Params, warnings: list) -> str:
    raw = params.string("POINT:UNITS")
    if raw is None:
        warnings.append("the C3D has no POINT:UNITS; units unknown (C3D files are usually in mm)")
        return "unknown"
    units = UNIT_WORDS.get(raw.lower())
    if units is None or units not in UNITS:
        warnings.append(f"POINT:UNITS {raw!r} is not a length unit this version knows; units unknown")
        return "unknown"
    return units


def _up_axis(params: _Params, warnings: list):
    y = params.string("POINT:Y_SCREEN")
    if not y:
        return None
    axis = y.upper().lstrip("+")
    if axis in ("Y", "Z"):
        return axis
    warnings.append(f"POINT:Y_SCREEN is {y!r}; only +Y and +Z are used as the up axis, so none is set")
    return None


def sniff(head: bytes, path: str = "") -> bool:
    """A C3D header: byte 1 is 0x50, byte 0 a parameter block number, and the bytes are binary.

    0x50 is 'P', so PNG (89 'P' 'N' 'G') and other known formats are ruled out, and a
    parameter block inside the sniffed bytes must name a processor type or repeat the
    0x50 key (most writers put it there too), so a damaged processor byte still gets
    the C3D reader's message.
    """
    if len(head) < 2 or head[1] != KEY or head[0] < 1 or not looks_binary(head):
        return False
    if any(head[at : at + len(magic)] == magic for at, magic, _ in MAGIC):
        return False
    at = (head[0] - 1) * BLOCK
    # Beyond the sniffed bytes (or a file cut short): claim it, so the error is about the C3D.
    return at + 3 >= len(head) or head[at + 3] in PROCESSORS or head[at + 1] == KEY


READER = Reader(
    name="c3d",
    description="C3D motion capture (Intel, DEC or SGI; integer or float)",
    extensions=(".c3d",),
    sniff=sniff,
    load=load,
    priority=5,
)
