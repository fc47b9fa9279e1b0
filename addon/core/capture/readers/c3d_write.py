"""Writing C3D files (https://www.c3d.org) from a Track: any processor type, float or integer points.

The reader (c3d.py) re-exports write_c3d; tests and demos use it to make files in
every storage the standard allows, optionally with analog channels to skip.
"""

from __future__ import annotations

import math
import os
import struct

import numpy as np

from ...errors import FaceLBSError
from .c3d_format import BLOCK, KEY, Format, ieee_to_dec
from .common import OptionError

_PROCESSOR_CODES = {"intel": 84, "dec": 85, "sgi": 86, "mips": 86}
# Labels per POINT:LABELS/LABELS2/... parameter (a dimension is one byte).
_LABELS_PER_PARAM = 255


def _item_bytes(name: str, gid: int, payload: bytes, fmt: Format, last: bool) -> bytes:
    nm = name.encode("ascii")
    offset = 0 if last else 2 + len(payload)
    return struct.pack("bb", len(nm), gid) + nm + struct.pack(fmt.endian + "H", offset) + payload


def _param_payload(kind: int, dims: tuple, data: bytes) -> bytes:
    return struct.pack("bB", kind, len(dims)) + bytes(dims) + data + b"\x00"  # no description


class _ParamWriter:
    def __init__(self, fmt: Format):
        self.fmt = fmt
        self.items = []  # (name, gid, payload)

    def group(self, gid: int, name: str):
        self.items.append((name, -gid, b"\x00"))

    def ints(self, gid, name, values, scalar=False):
        v = np.asarray(values, dtype=np.int64).ravel()
        data = (v & 0xFFFF).astype(np.uint16).astype(self.fmt.endian + "u2").tobytes()
        self.items.append((name, gid, _param_payload(2, () if scalar else (v.size,), data)))

    def floats(self, gid, name, values, scalar=False):
        v = np.asarray(values, dtype=np.float32).ravel()
        data = ieee_to_dec(v).tobytes() if self.fmt.code == 85 else v.astype(self.fmt.f4).tobytes()
        self.items.append((name, gid, _param_payload(4, () if scalar else (v.size,), data)))

    def strings(self, gid, name, values, width=1):
        """A 2D character array (width x count) of space-padded strings."""
        enc = [s.encode("utf-8") for s in values]
        width = max([width] + [len(e) for e in enc])
        if width > 255:
            long = next(v for v, e in zip(values, enc) if len(e) > 255)
            raise FaceLBSError(f"a C3D label holds at most 255 bytes; {long[:40]!r}... is longer")
        self.items.append((name, gid, _param_payload(-1, (width, len(enc)), b"".join(e.ljust(width) for e in enc))))

    def string(self, gid, name, value):
        """A single string (a 1D character array)."""
        enc = value.encode("utf-8")
        self.items.append((name, gid, _param_payload(-1, (len(enc),), enc)))

    def section(self) -> bytes:
        return b"".join(
            _item_bytes(n, g, p, self.fmt, i == len(self.items) - 1) for i, (n, g, p) in enumerate(self.items)
        )


def _ints_to_words(v: int) -> list:
    return [v & 0xFFFF, (v >> 16) & 0xFFFF]


def write_c3d(
    path, track, *, processor="intel", storage="float", analog_channels=0, analog_samples_per_frame=2, gap_blocks=0
) -> None:
    """Write a Track as a C3D file.

    processor: 'intel', 'dec' or 'sgi' ('mips'): byte order and float encoding.
    storage: 'float' (POINT:SCALE < 0) or 'int' (int16 times a positive scale that
    spans the data, so the quantisation is max|coordinate| / 32000).
    analog_channels: that many synthetic analog channels (a deterministic pattern),
    analog_samples_per_frame samples each per point frame, so readers must skip them.
    gap_blocks: empty blocks left between the parameters and the data.
    Gaps (NaN) are written as x = y = z = 0 with residual -1; a real sample that
    quantises to exactly (0, 0, 0) reads back as a gap, as in any C3D.
    """
    proc = _check_options(processor, storage, analog_channels, analog_samples_per_frame, gap_blocks)
    fmt = Format(proc)
    pos, first, rate = _check_track(track)
    n_frames, n_points = pos.shape[:2]
    gap, scale = _gaps_and_scale(pos)
    is_float = storage == "float"
    n_analog = analog_channels * analog_samples_per_frame
    data = _data_bytes(pos, gap, scale, fmt, is_float, n_analog)
    # Spec: ANALOG:RATE = POINT:RATE x header word 10; no channels -> 1 per frame (as BTK), as 0 divides/decodes badly.
    per_frame = analog_samples_per_frame if analog_channels else 1
    pw = _point_params(track, fmt, n_frames, n_points, scale, is_float, rate)
    _analog_params(pw, analog_channels, rate * per_frame)
    pw.group(3, "TRIAL")
    pw.ints(3, "ACTUAL_START_FIELD", _ints_to_words(first))
    pw.ints(3, "ACTUAL_END_FIELD", _ints_to_words(first + n_frames - 1))
    psec, data_block = _param_section(pw, fmt, gap_blocks)
    h = _header(fmt, n_points, n_analog, first, n_frames, data_block, per_frame, -scale if is_float else scale, rate)
    pad = (-len(data)) % BLOCK
    try:
        with open(os.fspath(path), "wb") as f:
            f.write(h)
            f.write(psec)
            f.write(b"\x00" * (gap_blocks * BLOCK))
            f.write(data)
            f.write(b"\x00" * pad)
    except OSError as e:
        raise FaceLBSError(f"cannot write {os.fspath(path)}: {e.strerror or e}", path=path) from None


def _check_options(processor, storage, analog_channels, analog_samples_per_frame, gap_blocks) -> int:
    """The processor code for write_c3d's options; OptionError for one out of range."""
    proc = _PROCESSOR_CODES.get(str(processor).lower())
    if proc is None:
        raise OptionError(f"processor must be 'intel', 'dec' or 'sgi', got {processor!r}")
    if storage not in ("float", "int"):
        raise OptionError(f"storage must be 'float' or 'int', got {storage!r}")
    for label, v, top in (
        ("analog_channels", analog_channels, 255),
        ("analog_samples_per_frame", analog_samples_per_frame, 1000),
        ("gap_blocks", gap_blocks, 10000),
    ):
        if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or not 0 <= v <= top:
            raise OptionError(f"{label} must be an integer from 0 to {top}, got {v!r}")
    if analog_channels and not analog_samples_per_frame:
        raise OptionError("analog_samples_per_frame must be at least 1 with analog channels")
    return proc


def _check_track(track) -> tuple:
    """(positions, first frame, rate) of a track C3D can store; FaceLBSError saying why otherwise."""
    pos = np.asarray(track.positions, dtype=np.float64)
    if pos.ndim != 3 or pos.shape[2] != 3:
        raise FaceLBSError(f"C3D stores 3D points; the track's positions have shape {pos.shape}")
    n_frames, n_points = pos.shape[:2]
    if not 1 <= n_points <= 65535 or n_frames < 1:
        raise FaceLBSError(
            f"a C3D holds 1 to 65535 points and at least one frame; the track has {n_points} markers, {n_frames} frames"
        )
    if len(track.names) != n_points:
        raise FaceLBSError(f"the track has {len(track.names)} names for {n_points} markers")
    first = int(track.first_frame)
    if first < 0:
        raise FaceLBSError(f"C3D frame numbers are not negative; the track starts at frame {first}")
    rate = float(track.rate)
    if not (math.isfinite(rate) and rate > 0):
        raise FaceLBSError(f"the track's rate {rate!r} is not a positive number")
    return pos, first, rate


def _gaps_and_scale(pos) -> tuple:
    """(gap mask, int16 scale spanning the valid coordinates); FaceLBSError for infinite ones."""
    gap = np.isnan(pos).any(axis=2)
    valid = pos[~gap]
    if valid.size and not np.isfinite(valid).all():
        raise FaceLBSError("the track has infinite coordinates; C3D cannot store them")
    top = float(np.abs(valid).max()) if valid.size else 0.0
    scale = float(np.float32(top / 32000.0)) if top > 0 else 1.0
    if scale == 0.0:
        scale = float(np.finfo(np.float32).tiny)
    return gap, scale


def _data_bytes(pos, gap, scale, fmt: Format, is_float: bool, n_analog: int) -> bytes:
    """The data section: per frame x, y, z, residual of every point, then the analog samples."""
    n_frames, n_points = pos.shape[:2]
    stride = 4 * n_points + n_analog
    frame = np.zeros((n_frames, stride), dtype=np.float32 if is_float else np.int16)
    pts = frame[:, : 4 * n_points].reshape(n_frames, n_points, 4)
    xyz = np.where(gap[..., None], 0.0, pos)
    if is_float:
        pts[..., :3] = xyz
    else:
        pts[..., :3] = np.clip(np.rint(xyz / scale), -32767, 32767)
    pts[..., 3] = np.where(gap, -1, 0)
    if n_analog:
        # Numbers unlike the points: a reader that gets the stride wrong reads them as coordinates.
        f = np.arange(n_frames)[:, None]
        c = np.arange(n_analog)[None, :]
        frame[:, 4 * n_points :] = (f * 31 + c * 7) % 2001 - 1000 + 0.5 * is_float
    if is_float:
        if fmt.code == 85:
            data = ieee_to_dec(frame).tobytes()
        else:
            data = frame.astype(fmt.f4, copy=False).tobytes()
    else:
        data = frame.astype(fmt.i2, copy=False).tobytes()
    return data


def _point_params(track, fmt: Format, n_frames, n_points, scale, is_float, rate) -> _ParamWriter:
    """A parameter writer holding the POINT group."""
    names = [str(n) for n in track.names]
    pw = _ParamWriter(fmt)
    pw.group(1, "POINT")
    pw.ints(1, "USED", n_points, scalar=True)
    pw.floats(1, "SCALE", -scale if is_float else scale, scalar=True)
    pw.floats(1, "RATE", rate, scalar=True)
    pw.ints(1, "DATA_START", 0, scalar=True)  # patched below, once the section size is known
    pw.ints(1, "FRAMES", min(n_frames, 65535), scalar=True)
    if n_frames >= 65535:
        pw.floats(1, "LONG_FRAMES", n_frames, scalar=True)
    width = max([4] + [len(n.encode("utf-8")) for n in names])
    per = max(1, min(_LABELS_PER_PARAM, 32000 // width))
    for k in range(0, n_points, per):
        pw.strings(1, "LABELS" if k == 0 else f"LABELS{k // per + 1}", names[k : k + per], width)
    if track.units in ("m", "cm", "mm", "px"):
        pw.string(1, "UNITS", track.units)
    if track.up_axis in ("Y", "Z"):
        pw.string(1, "X_SCREEN", "+X")
        pw.string(1, "Y_SCREEN", "+" + track.up_axis)
    return pw


def _analog_params(pw: _ParamWriter, analog_channels: int, analog_rate: float) -> None:
    """The ANALOG group: ``analog_channels`` channels sampled at ``analog_rate``."""
    pw.group(2, "ANALOG")
    pw.ints(2, "USED", analog_channels, scalar=True)
    pw.floats(2, "RATE", analog_rate, scalar=True)
    if analog_channels:
        pw.strings(2, "LABELS", [f"A{i + 1}" for i in range(analog_channels)], 4)
        pw.floats(2, "SCALE", np.ones(analog_channels))
        pw.ints(2, "OFFSET", np.zeros(analog_channels, dtype=np.int64))
        pw.floats(2, "GEN_SCALE", 1.0, scalar=True)
        pw.strings(2, "UNITS", ["V"] * analog_channels, 4)


def _param_section(pw: _ParamWriter, fmt: Format, gap_blocks: int) -> tuple:
    """(the parameter section's bytes, the data's first block), POINT:DATA_START patched in."""
    body = pw.section()
    nblocks = -(-(4 + len(body) + 2) // BLOCK)
    if nblocks > 255:
        raise FaceLBSError(f"the C3D parameters need {nblocks} blocks; a C3D allows 255 (too many labels?)")
    data_block = 2 + nblocks + gap_blocks
    if data_block > 65535:
        raise FaceLBSError("the C3D data section would start beyond block 65535")
    ds_name = b"DATA_START"
    at = body.index(struct.pack("bb", len(ds_name), 1) + ds_name) + 2 + len(ds_name) + 2 + 2
    body = body[:at] + struct.pack(fmt.endian + "H", data_block) + body[at + 2 :]
    psec = (bytes([1, KEY, nblocks, fmt.code]) + body).ljust(nblocks * BLOCK, b"\x00")
    return psec, data_block


def _header(fmt: Format, n_points, n_analog, first, n_frames, data_block, per_frame, scale, rate) -> bytearray:
    """The 512-byte header block; ``scale`` is signed as POINT:SCALE (negative: float storage)."""
    h = bytearray(BLOCK)
    h[0], h[1] = 2, KEY
    e = fmt.endian
    struct.pack_into(e + "H", h, 2, n_points)
    struct.pack_into(e + "H", h, 4, min(n_analog, 65535))
    struct.pack_into(e + "H", h, 6, min(first, 65535))
    struct.pack_into(e + "H", h, 8, min(first + n_frames - 1, 65535))
    struct.pack_into(e + "H", h, 16, data_block)
    struct.pack_into(e + "H", h, 18, per_frame)
    for at, value in ((12, scale), (20, rate)):
        v = np.array([value], dtype=np.float32)
        h[at : at + 4] = ieee_to_dec(v).tobytes() if fmt.code == 85 else v.astype(fmt.f4).tobytes()
    return h
