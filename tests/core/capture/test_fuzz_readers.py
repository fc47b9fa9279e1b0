"""Seeded mutation fuzzing of every marker-track reader (pure Python, no bpy).

For each format (wide CSV, long CSV, TRC, Motive CSV, C3D) small synthetic seed
files are damaged in 2,000+ reproducible ways: bit flips, inserted / deleted
bytes, truncation, duplicated chunks, and huge, negative or non-numeric values
written into the header fields that size things (NumFrames 4000000000, C3D
POINT:USED / DATA_START / frame counts, ...). Every damaged file must either
load as a sane Track or raise FaceLBSError, within a second, and no load may
allocate much more than the file's size justifies (numpy allocations are
traced by tracemalloc). The real files in ../shared/data are extra seeds when
present (small slices of the text files, the smallest C3D whole).

A failure lists (format, mutation number, operations); mutation(fmt, k) rebuilds
that exact input.
"""

import re
import struct
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from addon.core.capture.readers import UNITS
from addon.core.errors import FaceLBSError
from addon.core.track import Track, load_track

SHARED_DATA = Path(__file__).resolve().parents[3].parent / "shared" / "data"  # as tests/conftest.py

MUTATIONS = 2000  # per format, over its synthetic seeds
REAL_MUTATIONS = 60  # per real seed file, when ../shared/data is present
TIME_LIMIT = 1.0  # seconds per input (a robustness bound, not a speed benchmark)
ALLOC_FACTOR = 50  # peak allocation during one load <= 50 x file size + 1 MB
ALLOC_SLACK = 1 << 20

# Values written into header fields: huge, negative, zero, fractional and not numbers.
TEXT_VALUES = (
    b"4000000000",
    b"-4000000000",
    b"99999999999999999999999",
    b"65535",
    b"99999",
    b"-1",
    b"0",
    b"1e308",
    b"-1e308",
    b"1e-300",
    b"nan",
    b"inf",
    b"-inf",
    b"2.5",
    b"",
    b"x",
    b"0x10",
    b"1_0",
)
INT16_VALUES = (32767, -32768, -1, 0, 1, 255, 256, 0x7F00)
FLOAT_VALUES = (1e38, -1e38, float("nan"), float("inf"), -float("inf"), 0.0, -1.0, 1e-38, 4e9)
BYTE_VALUES = (0, 1, 2, 0x7F, 0x80, 0xFF)
ALPHABET = np.frombuffer(b',;\t\n\r" .-+eE0123456789XYZ_:#\x00\xff\xc3', dtype=np.uint8)


# ---------------------------------------------------------------- seeds


def _rng_track(n_frames, n_markers, seed):
    rng = np.random.default_rng(seed)
    pos = rng.normal(0.0, 100.0, (n_frames, n_markers, 3)).round(3)
    pos[rng.random((n_frames, n_markers)) < 0.1] = np.nan
    return pos


def _cell(v):
    return "" if np.isnan(v) else f"{v:.3f}"


def wide_csv(n_frames=15, n_markers=3, seed=0):
    pos = _rng_track(n_frames, n_markers, seed)
    names = [f"M{k}" for k in range(n_markers)]
    lines = ["Frame,Time," + ",".join(f"{nm}_{a}" for nm in names for a in "XYZ")]
    for f in range(n_frames):
        lines.append(f"{f},{f / 60:.5f}," + ",".join(_cell(v) for v in pos[f].ravel()))
    return ("\n".join(lines) + "\n").encode()


def long_csv(n_frames=10, n_markers=3, seed=1):
    pos = _rng_track(n_frames, n_markers, seed)
    lines = ["frame,marker,x,y,z,time"]
    for f in range(n_frames):
        for m in range(n_markers):
            if not np.isnan(pos[f, m, 0]):
                lines.append(f"{f},M{m}," + ",".join(_cell(v) for v in pos[f, m]) + f",{f / 30:.5f}")
    return ("\n".join(lines) + "\n").encode()


def trc_file(n_frames=15, n_markers=3, seed=2, crlf=False):
    pos = _rng_track(n_frames, n_markers, seed)
    names = [f"M{k}" for k in range(n_markers)]
    lines = [
        "PathFileType\t4\t(X/Y/Z)\tseed.trc",
        "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\tOrigNumFrames",
        f"100.00\t100.00\t{n_frames}\t{n_markers}\tmm\t100.00\t1\t{n_frames}",
        "Frame#\tTime\t" + "".join(f"{nm}\t\t\t" for nm in names),
        "\t\t" + "\t".join(f"X{k}\tY{k}\tZ{k}" for k in range(1, n_markers + 1)),
        "",
    ]
    for f in range(n_frames):
        row = f"{f + 1}\t{f / 100:.3f}\t" + "\t".join(_cell(v) for v in pos[f].ravel())
        lines.append(row.rstrip("\t") if f % 4 == 3 else row)  # some short rows
    nl = "\r\n" if crlf else "\n"
    return (nl.join(lines) + nl).encode()


def motive_file(n_frames=15, seed=3, version="1.21"):
    pos = _rng_track(n_frames, 4, seed)
    labelled = version >= "1.23"
    types = ["Rigid Body"] * 7 + ["Rigid Body Marker"] * 4 + ["Marker"] * 9
    names = (
        ["RB"] * 7
        + ["RB:Marker1"] * 4
        + ["RB:Marker1"] * 3
        + ["Jaw"] * 3
        + ["Unlabeled:5" if version < "1.23" else "Unlabeled 1000"] * 3
    )
    kinds = ["Rotation"] * 4 + ["Position"] * 3 + ["Position"] * 3 + ["Marker Quality"] + ["Position"] * 9
    axes = list("XYZWXYZXYZ") + [""] + list("XYZ" * 3)
    time_name = "Time (Seconds)" if labelled else "Time"
    lines = [
        f"Format Version,{version},Take Name,seed,Capture Frame Rate,120.000000,Export Frame Rate,"
        f"120.000000,Total Frames in Take,{n_frames},Total Exported Frames,{n_frames},Rotation Type,"
        "Quaternion,Length Units,Millimeters,Coordinate Space,Global",
        "",
    ]
    for label, row in (
        ("Type", types),
        ("Name", names),
        ("ID", ["1"] * 7 + ["2"] * 4 + ["3"] * 3 + ["4"] * 3 + ["5"] * 3),
    ):
        lines.append(("," + label if labelled else ",") + "," + ",".join(row))
    lines.append(",," + ",".join(kinds))
    lines.append(f"Frame,{time_name}," + ",".join(axes))
    for f in range(n_frames):
        rb = "0.1,0.2,0.3,0.9,1.0,2.0,3.0"
        cells = [_cell(v) for v in pos[f].ravel()]
        row = [rb] + cells[0:3] + ["0.99"] + cells[3:12]
        lines.append(f"{f},{f / 120:.6f}," + ",".join(row))
    return ("\n".join(lines) + "\n").encode()


def c3d_file(tmp_path, processor="intel", storage="float", analog_channels=0, seed=4):
    from addon.core.capture.readers.c3d import write_c3d

    pos = _rng_track(12, 3, seed)
    track = Track(names=["Sub:A", "Sub:B", "C"], positions=pos, rate=50.0, first_frame=1, units="mm")
    p = tmp_path / f"seed_{processor}_{storage}_{analog_channels}.c3d"
    write_c3d(p, track, processor=processor, storage=storage, analog_channels=analog_channels)
    return p.read_bytes()


# ---------------------------------------------------------------- header fields to damage


def text_fields(data: bytes, fmt: str) -> list:
    """Byte spans of the values that size or time things, per format."""
    spans = []
    text = data.decode("latin-1")
    if fmt == "trc" and text.count("\n") >= 3:
        start = text.index("\n", text.index("\n") + 1) + 1  # the values line (DataRate ... NumFrames ...)
        end = text.index("\n", start)
        for v in re.finditer(r"[^\t\r\n]+", text[start:end]):
            spans.append((start + v.start(), start + v.end()))
    elif fmt == "motive" and "\n" in text:
        end = text.index("\n")
        for key in (
            "Capture Frame Rate",
            "Export Frame Rate",
            "Total Frames in Take",
            "Total Exported Frames",
            "Format Version",
        ):
            i = text.index(key, 0, end) + len(key) + 1
            spans.append((i, text.index(",", i)))
    # Frame numbers (first cell of data rows) and times (second) for every text format.
    for m in re.finditer(r"\n(\d+)[,\t](\d+\.\d+)", text):
        spans.append(m.span(1))
        spans.append(m.span(2))
    return spans


def c3d_fields(data: bytes, found=None) -> list:
    """(offset, kind, endian) of the C3D header words and POINT/ANALOG parameters that size things.

    found: a set that receives the (group, parameter) names walked."""
    proc = {84: "<", 85: "<", 86: ">"}
    pblock = data[0]
    pstart = (pblock - 1) * 512
    e = proc.get(data[pstart + 3], "<")
    fields = [(0, "u8", e), (pstart + 2, "u8", e)]  # parameter block, count
    fields += [(o, "i16", e) for o in (2, 4, 6, 8, 10, 16, 18)]  # points, analogs, frames, DATA_START
    fields += [(o, "f32", e) for o in (12, 20)]  # scale, rate
    groups, i = {}, pstart + 4
    while i + 4 < len(data):
        nlen, gid = struct.unpack_from("bb", data, i)
        nlen = abs(nlen)
        if nlen == 0:
            break
        name = data[i + 2 : i + 2 + nlen].decode("latin-1").upper()
        off_pos = i + 2 + nlen
        (nxt,) = struct.unpack_from(e + "h", data, off_pos)
        if gid < 0:
            groups[-gid] = name
        else:
            group = groups.get(gid, "?")
            if found is not None:
                found.add((group, name))
            typ, ndim = struct.unpack_from("bB", data, off_pos + 2)
            dims_at = off_pos + 4
            body = dims_at + ndim
            fields.append((off_pos + 3, "u8", e))  # number of dimensions
            fields += [(dims_at + d, "u8", e) for d in range(ndim)]  # each dimension
            if (group, name) in {
                ("POINT", "USED"),
                ("POINT", "FRAMES"),
                ("POINT", "DATA_START"),
                ("ANALOG", "USED"),
                ("POINT", "SCALE"),
                ("POINT", "RATE"),
                ("ANALOG", "RATE"),
                ("TRIAL", "ACTUAL_START_FIELD"),
                ("TRIAL", "ACTUAL_END_FIELD"),
            }:
                kind = {2: "i16", 4: "f32", 1: "u8"}.get(abs(typ))
                if kind:
                    fields.append((body, kind, e))
        fields.append((off_pos, "i16", e))  # the next-item offset
        if nxt == 0:
            break
        i = off_pos + nxt
    return fields


def write_field(data: bytearray, field, rng) -> str:
    if len(field) == 3:  # a binary field: (offset, kind, byte order)
        off, kind, e = field
        if off >= len(data):
            return "field past end"
        if kind == "u8":
            v = int(rng.choice(BYTE_VALUES))
            data[off] = v
        elif kind == "i16" and off + 2 <= len(data):
            v = int(rng.choice(INT16_VALUES))
            struct.pack_into(e + "h", data, off, v)
        elif kind == "f32" and off + 4 <= len(data):
            v = float(rng.choice(FLOAT_VALUES))
            struct.pack_into(e + "f", data, off, v)
        else:
            return "field past end"
        return f"set {kind}@{off}={v}"
    a, b = field  # a text field: the byte span of its value
    v = TEXT_VALUES[int(rng.integers(len(TEXT_VALUES)))]
    data[a:b] = v
    return f"set {a}:{b}={v.decode()!r}"


# ---------------------------------------------------------------- mutations


def mutate(seed: bytes, fields: list, rng) -> tuple:
    """(damaged bytes, what was done): a header field first (offsets still valid), then byte damage."""
    data = bytearray(seed)
    ops = []
    if fields and rng.random() < 0.45:
        for _ in range(int(rng.integers(1, 3))):
            ops.append(write_field(data, fields[int(rng.integers(len(fields)))], rng))
    n_ops = int(rng.integers(0 if ops else 1, 4))
    for _ in range(n_ops):
        op = int(rng.integers(8))
        n = len(data)
        pos = int(rng.integers(n + 1))
        if op == 0 and n:  # bit flips
            for _ in range(int(rng.integers(1, 9))):
                i = int(rng.integers(n))
                data[i] ^= 1 << int(rng.integers(8))
            ops.append(f"flip@{pos}")
        elif op == 1:  # insert bytes (text-ish or random)
            k = int(rng.integers(1, 6))
            ins = (
                bytes(rng.choice(ALPHABET, k)) if rng.random() < 0.6 else bytes(rng.integers(0, 256, k, dtype=np.uint8))
            )
            data[pos:pos] = ins
            ops.append(f"insert@{pos}:{ins!r}")
        elif op == 2:  # delete a range
            k = int(rng.integers(1, 64))
            del data[pos : pos + k]
            ops.append(f"delete@{pos}+{k}")
        elif op == 3:  # truncate
            del data[pos:]
            ops.append(f"truncate@{pos}")
        elif op == 4 and n:  # duplicate a chunk somewhere
            a = int(rng.integers(n))
            b = min(n, a + int(rng.integers(1, 400)))
            at = int(rng.integers(n + 1))
            data[at:at] = data[a:b]
            ops.append(f"dup {a}:{b}@{at}")
        elif op == 5 and n:  # overwrite a byte with an edge value
            i = int(rng.integers(n))
            data[i] = int(rng.choice(BYTE_VALUES))
            ops.append(f"byte@{i}")
        elif op == 6:  # other digits: the layout survives, the values change
            digits = [i for i in range(n) if 48 <= data[i] <= 57]
            for i in rng.choice(digits, min(len(digits), int(rng.integers(1, 6))), replace=False) if digits else ():
                data[int(i)] = int(rng.integers(48, 58))
            ops.append("digits")
        elif op == 7:  # truncate at a line end (a cut-short export)
            ends = [i for i in range(n) if data[i] == 10]
            if ends:
                del data[int(rng.choice(ends)) + 1 :]
            ops.append("truncate-line")
    return bytes(data), ops


# ---------------------------------------------------------------- the check


def check_track(t):
    assert isinstance(t, Track)
    p = t.positions
    assert isinstance(p, np.ndarray) and p.dtype == np.float64 and p.ndim == 3
    assert p.shape[0] >= 1 and p.shape[1] >= 1 and p.shape[2] in (2, 3)
    assert p.shape[1] == len(t.names) and len(set(t.names)) == len(t.names)
    assert all(isinstance(n, str) for n in t.names)
    assert not np.isinf(p).any()
    assert np.isfinite(t.rate) and t.rate > 0
    assert isinstance(t.first_frame, int)
    assert t.units in UNITS and t.up_axis in (None, "Y", "Z")


def run(fmt, seeds, count, tmp_path, stats):
    """Damage the seeds `count` times in turn; return a list of failures."""
    failures = []
    path = tmp_path / f"fuzz_{fmt}.bin"
    for k in range(count):
        data, ops = mutation_of(seeds, k)
        path.write_bytes(data)
        tracemalloc.reset_peak()
        before = tracemalloc.get_traced_memory()[0]
        t0 = time.perf_counter()
        outcome = None
        try:
            track = load_track(path)
        except FaceLBSError as e:
            msg = str(e)
            outcome = "error"
            if not msg or "unexpected" in msg:
                failures.append((fmt, k, ops, f"safety-net message: {msg}"))
        except Exception as e:  # noqa: BLE001 - the point of the test
            failures.append((fmt, k, ops, f"{type(e).__name__}: {e}"))
        else:
            outcome = "ok"
            try:
                check_track(track)
            except AssertionError as e:
                failures.append((fmt, k, ops, f"insane track: {track.summary()} {e}"))
        elapsed = time.perf_counter() - t0
        peak = tracemalloc.get_traced_memory()[1] - before
        if elapsed > TIME_LIMIT:
            failures.append((fmt, k, ops, f"took {elapsed:.2f} s"))
        if peak > ALLOC_FACTOR * len(data) + ALLOC_SLACK:
            failures.append((fmt, k, ops, f"allocated {peak} bytes for a {len(data)}-byte file"))
        if outcome:
            stats[outcome] += 1
    return failures


def mutation_of(seeds, k):
    """The k-th damaged input over a list of (seed bytes, fields): reproducible on its own."""
    seed, fields = seeds[k % len(seeds)]
    return mutate(seed, fields, np.random.default_rng([len(seed), k]))


def _text_seeds(fmt, blobs):
    return [(b, text_fields(b, fmt)) for b in blobs]


def synthetic_seeds(fmt, tmp_path):
    if fmt == "csv-wide":
        return _text_seeds("csv", [wide_csv(), wide_csv(6, 2, seed=7)])
    if fmt == "csv-long":
        return _text_seeds("csv", [long_csv(), long_csv(5, 2, seed=8)])
    if fmt == "trc":
        return _text_seeds("trc", [trc_file(), trc_file(6, 2, seed=9, crlf=True)])
    if fmt == "motive":
        return _text_seeds("motive", [motive_file(), motive_file(8, seed=10, version="1.23")])
    if fmt == "c3d":
        blobs = [
            c3d_file(tmp_path),
            c3d_file(tmp_path, storage="int"),
            c3d_file(tmp_path, processor="sgi"),
            c3d_file(tmp_path, processor="dec", storage="int"),
            c3d_file(tmp_path, analog_channels=2),
        ]
        found = set()
        seeds = [(b, c3d_fields(b, found)) for b in blobs]
        # The fields that size the data must be among those damaged.
        assert {("POINT", "USED"), ("POINT", "FRAMES"), ("POINT", "DATA_START"), ("ANALOG", "USED")} <= found
        return seeds
    raise AssertionError(fmt)


def _head_lines(path, n):
    with open(path, "rb") as f:
        return b"".join(f.readline() for _ in range(n))


def real_seeds(fmt):
    """Small real seeds: the first lines of the real text files, the smallest real C3D whole."""
    d = SHARED_DATA
    if fmt == "csv-wide":
        files = [(d / "face_mocap" / "AnimFace_CheeksMoCap_41markers_60Hz.csv", 8)]
    elif fmt == "trc":
        files = [(d / "trc" / "btk_ballet_reduced.trc", 16), (d / "trc" / "btk_Truncated.trc", None)]
    elif fmt == "motive":
        files = [(d / "motive_csv" / "hmv-s16_sample_optitrack_take_v1.21.csv", 30)]
    elif fmt == "c3d":
        files = [(d / "c3d" / "btk_Eb015pi.c3d", None)]
    else:
        return []
    seeds = []
    for path, n in files:
        if path.is_file():
            blob = path.read_bytes() if n is None else _head_lines(path, n)
            seeds.append((blob, c3d_fields(blob) if fmt == "c3d" else text_fields(blob, fmt)))
    return seeds


FORMATS = ("csv-wide", "csv-long", "trc", "motive", "c3d")


@pytest.fixture(scope="module")
def traced():
    assert callable(load_track)  # warm imports so they are not counted in the first load
    tracemalloc.start()
    yield
    tracemalloc.stop()


@pytest.mark.parametrize("fmt", FORMATS)
def test_fuzz(fmt, tmp_path, traced):
    seeds = synthetic_seeds(fmt, tmp_path)
    for blob, _ in seeds:  # every seed is a good file of its format
        p = tmp_path / "seed.bin"
        p.write_bytes(blob)
        check_track(load_track(p))
    stats = {"ok": 0, "error": 0}
    failures = run(fmt, seeds, MUTATIONS, tmp_path, stats)
    real = real_seeds(fmt) if SHARED_DATA.is_dir() else []
    if real:
        failures += run(fmt + "-real", real, REAL_MUTATIONS * len(real), tmp_path, stats)
    shown = "\n".join(f"  {f} #{k} {ops}: {why}" for f, k, ops, why in failures[:15])
    assert not failures, f"{len(failures)} bad outcomes of {sum(stats.values())} inputs:\n{shown}"
    # The damage must exercise both paths: some inputs still load, most are refused.
    assert stats["ok"] >= 50 and stats["error"] >= 200, stats
