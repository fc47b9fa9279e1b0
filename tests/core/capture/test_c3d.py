"""The C3D reader and writer: real files from four capture systems, round trips in every
storage the standard allows, unusual layouts, and malformed files (pure Python, no bpy)."""

import struct
import warnings

import numpy as np
import pytest

from addon.core.capture.readers import OptionError, c3d, find_reader
from addon.core.capture.readers.c3d import dec_to_ieee, ieee_to_dec, split_subject, strip_subject, write_c3d
from addon.core.errors import FaceLBSError, TrackFormatError
from addon.core.track import Track, load_track

PROCESSORS = ("intel", "dec", "sgi")
STORAGES = ("float", "int")


def make_track(frames=40, markers=6, *, seed=0, gaps=0.1, first=0, names=None, units="mm", up_axis="Z", rate=120.0):
    rng = np.random.default_rng(seed)
    pos = rng.normal(0.0, 300.0, (frames, markers, 3))
    pos[rng.random((frames, markers)) < gaps] = np.nan
    names = names or [f"M{i:02d}" for i in range(markers)]
    return Track(names=list(names), positions=pos, rate=rate, first_frame=first, units=units, up_axis=up_axis)


def written(tmp_path, track, name="take.c3d", **kw):
    p = tmp_path / name
    write_c3d(p, track, **kw)
    return p


def fails(path, **kw):
    """The TrackFormatError message for a bad file; it must name the file and come from the reader's checks."""
    with pytest.raises(TrackFormatError) as info:
        load_track(path, **kw)
    msg = str(info.value)
    assert msg.startswith(path.name + ": "), msg
    assert "unexpected" not in msg, msg
    return msg


def value_at(buf, gid, name):
    """Byte offset of a parameter's data in a file written by write_c3d (parameters in block 2)."""
    nm = name.encode()
    i = bytes(buf).index(struct.pack("bb", len(nm), gid) + nm, 512)
    ndims = buf[i + 2 + len(nm) + 3]
    return i + 2 + len(nm) + 2 + 2 + ndims


def patch_u16(buf, gid, name, *values):
    at = value_at(buf, gid, name)
    struct.pack_into(f"<{len(values)}H", buf, at, *values)


def assert_same_points(got, track, tol=0.0):
    want = track.positions
    assert got.positions.dtype == np.float64 and got.positions.flags.c_contiguous
    assert got.positions.shape == want.shape
    np.testing.assert_array_equal(np.isnan(got.positions), np.isnan(want))
    ok = ~np.isnan(want)
    if tol == 0.0:
        np.testing.assert_array_equal(got.positions[ok], want.astype(np.float32).astype(np.float64)[ok])
    else:
        assert np.max(np.abs(got.positions[ok] - want[ok])) <= tol


# ---------------------------------------------------------------- real files


def raw_points(path, data_block, stride, n_points, dtype):
    """The (frames, points, 4) words of a data section, cut by hand from the numbers in data/README.md."""
    raw = np.frombuffer(path.read_bytes()[(data_block - 1) * 512 :], dtype=dtype)
    frames = raw.size // stride
    return raw[: frames * stride].reshape(frames, stride)[:, : 4 * n_points].reshape(frames, n_points, 4)


def test_eb015pi_intel_int(shared_data):
    path = shared_data / "c3d" / "btk_Eb015pi.c3d"
    t = load_track(path)
    assert (t.n_markers, t.n_frames, t.dims) == (26, 450, 3)
    assert t.rate == 50.0 and t.rate_from_file and t.first_frame == 1
    assert t.units == "mm" and t.up_axis == "Z" and t.format == "c3d" and t.source == str(path)
    assert t.warnings == []
    # 48 labels for 26 used points: the first 26.
    assert t.names[:4] == ["RFT1", "RFT2", "RFT3", "LFT1"] and t.names[-3:] == ["PV2", "PV3", "pv4"]
    n_gaps = int(np.isnan(t.positions[..., 0]).sum())
    assert n_gaps == 226 and round(100 * t.gap_fraction, 1) == 1.9  # README: 1.9 % gaps
    assert np.array_equal(np.isnan(t.positions).any(axis=2), np.isnan(t.positions).all(axis=2))
    # Block 11, int16, 26 x 4 point words + 16 analog channels x 200/50 Hz per frame.
    words = raw_points(path, 11, 4 * 26 + 16 * 4, 26, "<i2")[:450]
    gap = (words[..., 3] < 0) | (words[..., :3] == 0).all(axis=2)
    np.testing.assert_array_equal(np.isnan(t.positions[..., 0]), gap)
    scale = float(np.float32(1 / 12))  # POINT:SCALE
    np.testing.assert_allclose(t.positions[~gap], words[..., :3][~gap] * scale, rtol=0, atol=1e-9)


def test_eb015sr_sgi_float_is_the_same_trial(shared_data):
    pi = load_track(shared_data / "c3d" / "btk_Eb015pi.c3d")
    sr = load_track(shared_data / "c3d" / "btk_Eb015sr.c3d")
    assert (sr.n_markers, sr.n_frames, sr.rate, sr.first_frame) == (26, 450, 50.0, 1)
    assert sr.names == pi.names and sr.units == "mm" and sr.up_axis == "Z" and sr.warnings == []
    np.testing.assert_array_equal(np.isnan(sr.positions), np.isnan(pi.positions))
    ok = ~np.isnan(pi.positions)
    diff = np.abs(sr.positions[ok] - pi.positions[ok])
    assert diff.max() <= 0.5 / 12  # half the int quantum (POINT:SCALE 1/12 mm)
    assert np.abs(sr.positions[ok]).max() > 2000  # real trajectories, not zeros


def test_vicon_subject_prefixes(shared_data):
    path = shared_data / "c3d" / "ezc3d_Vicon.c3d"
    t = load_track(path)
    assert (t.n_markers, t.n_frames, t.rate, t.first_frame) == (51, 580, 100.0, 1)
    assert t.units == "mm" and t.up_axis == "Z"
    n_gaps = int(np.isnan(t.positions[..., 0]).sum())
    assert n_gaps == 305 and round(100 * t.gap_fraction, 1) == 1.0  # README: 1 % gaps
    # Full labels kept, prefixes exposed.
    assert t.names[0] == "boite:gauche_ext" and t.names[-1] == "Daphnee:LATH"
    subjects = [split_subject(n)[0] for n in t.names]
    assert subjects.count("boite") == 8 and subjects.count("Daphnee") == 43
    assert strip_subject(t.names[-1]) == "LATH"
    assert len(set(t.names)) == 51
    assert t.warnings == ["marker labels carry subject prefixes 'boite:' (8), 'Daphnee:' (43); kept in the names"]
    # Block 29, float, 51 x 4 point words + 38 analog channels x 2000/100 Hz per frame.
    words = raw_points(path, 29, 4 * 51 + 38 * 20, 51, "<f4")[:580]
    gap = (words[..., 3] < 0) | (words[..., :3] == 0).all(axis=2)
    np.testing.assert_array_equal(np.isnan(t.positions[..., 0]), gap)
    np.testing.assert_array_equal(t.positions[~gap], words[..., :3][~gap])


def test_mocap36_malformed_description(shared_data):
    path = shared_data / "c3d" / "btk_mocap36.c3d"
    t = load_track(path)
    assert (t.n_markers, t.n_frames, t.rate, t.first_frame) == (36, 1380, 100.0, 1)
    assert t.units == "mm" and t.up_axis is None and t.warnings == []
    # POINT:LABELS claims a 12-byte description that overlaps the next item; the walk goes on.
    assert t.names[:2] == ["Skeleton_Hip2", "Skeleton_Hip1"] and t.names[-1] == "Skeleton_RFoot2"
    assert "POINT:DESCRIPTIONS" in c3d._parse_params(path.read_bytes()[512 : 512 * 11], c3d.Format(84), [])
    n_gaps = int(np.isnan(t.positions[..., 0]).sum())
    assert n_gaps == 8244 and round(100 * t.gap_fraction, 1) == 16.6  # README: 16.6 % gaps
    words = raw_points(path, 12, 4 * 36, 36, "<f4")
    np.testing.assert_array_equal(t.positions[0, 0], words[0, 0, :3])


def test_dance_labels_past_the_counted_parameter_blocks(shared_data):
    pyc3d = pytest.importorskip("c3d", reason="py-c3d is not installed (pip install c3d==0.6.0, requirements-dev.txt)")
    path = shared_data / "c3d" / "btk_Dance.c3d"
    t = load_track(path)
    assert (t.n_markers, t.n_frames, t.first_frame, t.units, t.up_axis) == (40, 499, 1, "mm", "Z")
    assert t.rate == pytest.approx(65.05334, abs=1e-5)
    # Header block count 3, items up to block 7, data at block 8: the labels are read, not invented.
    assert t.warnings[0] == (
        "the C3D parameter section's header counts 3 blocks but its items run on to "
        "block 7 (the data starts at block 8); all of them were read"
    )
    assert not any("no label" in w for w in t.warnings), t.warnings
    assert t.names[:3] == ["Channel101", "Channel102", "Channel103"] and t.names[-1] == "Channel164"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # py-c3d notes DATA_START 0 and absent descriptions
        with open(path, "rb") as f:
            reader = pyc3d.Reader(f)
            frames = np.asarray([points.copy() for _, points, _ in reader.read_frames()])
    assert t.names == [s.strip() for s in reader.point_labels]
    assert frames.shape == (499, 40, 5) and t.rate == pytest.approx(float(reader.point_rate), rel=1e-7)
    gap = frames[..., 3] < 0
    np.testing.assert_array_equal(np.isnan(t.positions).any(axis=2), gap)
    # Both decode the same float32 words; allow one float32 ulp at the largest coordinate.
    tol = float(np.abs(frames[..., :3]).max()) * 2.0**-23
    np.testing.assert_allclose(t.positions[~gap], frames[..., :3][~gap].astype(np.float64), rtol=0, atol=tol)


def test_kistler_analog_only_is_refused(shared_data):
    msg = fails(shared_data / "c3d" / "ezc3dtf_Kistler.c3d")
    assert "no marker data" in msg and "16 analog channels only" in msg


# ---------------------------------------------------------------- round trips


@pytest.mark.parametrize("processor", PROCESSORS)
@pytest.mark.parametrize("storage", STORAGES)
def test_round_trip(tmp_path, processor, storage):
    track = make_track(first=7, up_axis="Y", units="cm", rate=59.94)
    p = written(tmp_path, track, processor=processor, storage=storage)
    data = p.read_bytes()
    assert data[0] == 2 and data[1] == 0x50 and data[512 + 3] == {"intel": 84, "dec": 85, "sgi": 86}[processor]
    assert struct.unpack(">H" if processor == "sgi" else "<H", data[2:4])[0] == 6
    assert len(data) % 512 == 0
    t = load_track(p)
    assert t.format == "c3d" and t.warnings == []
    assert t.names == track.names and t.first_frame == 7 and t.rate == 59.94 and t.rate_from_file
    assert t.units == "cm" and t.up_axis == "Y"
    tol = 0.0 if storage == "float" else np.nanmax(np.abs(track.positions)) / 32000 * 0.5001
    assert_same_points(t, track, tol)


def test_dec_float_encoding():
    # VAX F-float 1.0 is the longword 0x00004080: bytes 80 40 00 00.
    assert dec_to_ieee(b"\x80\x40\x00\x00")[0] == 1.0
    assert dec_to_ieee(b"\xc0\xc0\x00\x00")[0] == -1.5  # sign, exponent 129, mantissa .1 -> -0.75 * 2
    assert ieee_to_dec(np.float32([1.0])).tobytes() == b"\x80\x40\x00\x00"
    assert ieee_to_dec(np.float32([0.0])).tobytes() == b"\x00" * 4
    rng = np.random.default_rng(3)
    v = (rng.normal(size=2000) * 10.0 ** rng.integers(-30, 30, 2000)).astype(np.float32)
    np.testing.assert_array_equal(dec_to_ieee(ieee_to_dec(v).tobytes()), v)


def test_more_than_255_labels(tmp_path):
    track = make_track(frames=5, markers=300)
    p = written(tmp_path, track, storage="int")
    assert b"\x07\x01LABELS2" in p.read_bytes()
    t = load_track(p)
    assert t.names == track.names and t.warnings == []


@pytest.mark.parametrize("processor", PROCESSORS)
def test_data_section_not_after_parameters(tmp_path, processor):
    track = make_track()
    p = written(tmp_path, track, processor=processor, gap_blocks=3)
    data = p.read_bytes()
    nblocks = data[512 + 2]
    assert struct.unpack(">H" if processor == "sgi" else "<H", data[16:18])[0] == 2 + nblocks + 3
    assert data[(1 + nblocks) * 512 : (4 + nblocks) * 512] == b"\x00" * 1536
    assert_same_points(load_track(p), track)


def test_parameter_block_elsewhere(tmp_path):
    """Header byte 0 says where the parameters are: here block 3, after an empty block."""
    track = make_track()
    buf = bytearray(written(tmp_path, track).read_bytes())
    block = struct.unpack_from("<H", buf, 16)[0]
    patch_u16(buf, 1, "DATA_START", block + 1)
    buf[0] = 3
    struct.pack_into("<H", buf, 16, block + 1)
    p = tmp_path / "moved.c3d"
    p.write_bytes(bytes(buf[:512]) + b"\x00" * 512 + bytes(buf[512:]))
    assert_same_points(load_track(p), track)


def test_data_start_falls_back_to_header(tmp_path):
    track = make_track()
    buf = bytearray(written(tmp_path, track, gap_blocks=2).read_bytes())
    # No DATA_START parameter: header word 9 is used, silently.
    renamed = bytes(buf).replace(b"DATA_START", b"DATA_STARX", 1)
    p = tmp_path / "nods.c3d"
    p.write_bytes(renamed)
    t = load_track(p)
    assert t.warnings == []
    assert_same_points(t, track)
    # A DATA_START past the end: the header's block, with a warning.
    patch_u16(buf, 1, "DATA_START", 9999)
    p.write_bytes(buf)
    t = load_track(p)
    assert_same_points(t, track)
    assert any("POINT:DATA_START (9999)" in w for w in t.warnings)
    # Both wrong: a clear error.
    struct.pack_into("<H", buf, 16, 9998)
    p.write_bytes(buf)
    assert "data section start" in fails(p)


@pytest.mark.parametrize("storage", STORAGES)
@pytest.mark.parametrize("samples", (1, 3))
def test_analog_channels_are_skipped(tmp_path, storage, samples):
    track = make_track(markers=4, frames=30)
    p = written(tmp_path, track, storage=storage, analog_channels=5, analog_samples_per_frame=samples)
    data = p.read_bytes()
    assert struct.unpack_from("<H", data, 4)[0] == 5 * samples  # header word 3
    tol = 0.0 if storage == "float" else np.nanmax(np.abs(track.positions)) / 32000 * 0.5001
    t = load_track(p)
    assert t.warnings == []
    assert_same_points(t, track, tol)


@pytest.mark.parametrize("processor", PROCESSORS)
@pytest.mark.parametrize("channels, samples", ((0, 2), (5, 1), (5, 4)))
def test_analog_header_matches_analog_rate(tmp_path, processor, channels, samples):
    """The spec: ANALOG:RATE = POINT:RATE x header word 10, and word 3 = ANALOG:USED x word 10."""
    track = make_track(markers=3, frames=10, rate=24.0)
    p = written(tmp_path, track, processor=processor, analog_channels=channels, analog_samples_per_frame=samples)
    data = p.read_bytes()
    fmt = c3d.Format({"intel": 84, "dec": 85, "sgi": 86}[processor])
    hdr = c3d._Header(data[:512], fmt)
    params = c3d._parse_params(data[512:1024], fmt, [])
    per_frame = samples if channels else 1  # no channels: 1 per frame, never a 0 to divide by
    assert hdr.analog_samples == per_frame and hdr.analog_per_frame == channels * per_frame
    assert params.number("ANALOG:USED") == channels
    assert params.number("ANALOG:RATE") == params.number("POINT:RATE") * per_frame == 24.0 * per_frame
    assert load_track(p).warnings == []


def test_parameters_past_the_counted_blocks(tmp_path):
    """A block count smaller than the parameters: read up to the header's data start."""
    track = make_track(markers=100, frames=5, names=[f"Marker_{i:03d}" for i in range(100)])
    buf = bytearray(written(tmp_path, track).read_bytes())
    nblocks, data_block = buf[512 + 2], struct.unpack_from("<H", buf, 16)[0]
    assert nblocks == 3 and data_block == 5
    buf[512 + 2] = 1
    p = tmp_path / "undercounted.c3d"
    p.write_bytes(buf)
    t = load_track(p)
    assert t.names == track.names
    assert t.warnings == [
        (
            "the C3D parameter section's header counts 1 block but its items run on to block 4 "
            "(the data starts at block 5); all of them were read"
        )
    ]
    assert_same_points(t, track)


def test_first_frame(tmp_path):
    track = make_track(first=100)
    t = load_track(written(tmp_path, track))
    assert t.first_frame == 100
    assert struct.unpack_from("<H", written(tmp_path, track).read_bytes(), 6)[0] == 100  # header word 4
    # Beyond 16 bits the header word is capped and TRIAL:ACTUAL_START_FIELD holds the number.
    assert load_track(written(tmp_path, make_track(first=70000), name="late.c3d")).first_frame == 70000


def test_point_used_beyond_32767(tmp_path):
    """POINT:USED and the header's point count are unsigned: 40000 points (int16 -25536)."""
    track = make_track(frames=80000, markers=1, gaps=0.0, names=["only"])
    buf = bytearray(written(tmp_path, track).read_bytes())
    patch_u16(buf, 1, "USED", 40000)
    patch_u16(buf, 1, "FRAMES", 2)
    patch_u16(buf, 3, "ACTUAL_END_FIELD", 1, 0)
    struct.pack_into("<HHH", buf, 2, 40000, 0, 0)
    p = tmp_path / "wide.c3d"
    p.write_bytes(buf)
    t = load_track(p)
    assert (t.n_frames, t.n_markers) == (2, 40000)
    assert t.names[:2] == ["only", "Point2"] and t.names[-1] == "Point40000"
    assert t.warnings == ["39999 of the 40000 C3D points have no label; named Point<number>"]
    want = track.positions.astype(np.float32).reshape(2, 40000, 3)
    np.testing.assert_array_equal(t.positions, want)


def test_gaps_negative_residual_or_all_zero(tmp_path):
    track = make_track(frames=10, markers=3, gaps=0.0)
    buf = bytearray(written(tmp_path, track).read_bytes())
    start = (struct.unpack_from("<H", buf, 16)[0] - 1) * 512
    at = start + (1 * 12 + 0 * 4) * 4  # frame 1, point 0: residual -1, coordinates kept
    struct.pack_into("<f", buf, at + 12, -1.0)
    at = start + (2 * 12 + 1 * 4) * 4  # frame 2, point 1: x = y = z = 0, residual 0
    struct.pack_into("<3f", buf, at, 0.0, 0.0, 0.0)
    at = start + (3 * 12 + 2 * 4) * 4  # frame 3, point 2: x = 0 alone is a real sample
    struct.pack_into("<f", buf, at, 0.0)
    p = tmp_path / "gaps.c3d"
    p.write_bytes(buf)
    t = load_track(p)
    gaps = np.argwhere(np.isnan(t.positions[..., 0])).tolist()
    assert gaps == [[1, 0], [2, 1]]
    assert np.isnan(t.positions[1, 0]).all() and t.positions[3, 2, 0] == 0.0


def test_duplicate_names_get_a_suffix(tmp_path):
    track = make_track(markers=4, names=["A", "A", "B", "A_2"])
    t = load_track(written(tmp_path, track))
    assert t.names == ["A", "A_3", "B", "A_2"]
    assert t.warnings == ["duplicate C3D labels renamed: 'A' -> 'A_3'"]


def test_subject_helpers():
    assert split_subject("Sub01:LEye") == ("Sub01", "LEye")
    assert split_subject("LEye") == ("", "LEye")
    assert strip_subject("Sub01:LEye") == "LEye" and strip_subject("LEye") == "LEye"
    assert strip_subject("Sub01:") == "Sub01:"  # nothing after the colon: not a prefix


def test_header_only_file(tmp_path):
    """Without a POINT group, the header gives points, scale, rate, data start and frames."""
    track = make_track(first=5)
    buf = bytearray(written(tmp_path, track, storage="int").read_bytes())
    i = bytes(buf).index(b"\x05\xffPOINT")
    buf[i + 2 : i + 7] = b"POINX"
    p = tmp_path / "bare.c3d"
    p.write_bytes(buf)
    t = load_track(p)
    assert t.names == [f"Point{i}" for i in range(1, 7)] and t.rate == 120.0 and t.first_frame == 5
    assert t.units == "unknown" and t.up_axis is None
    assert_same_points(t, track, np.nanmax(np.abs(track.positions)) / 32000 * 0.5001)
    assert any("no POINT:UNITS" in w for w in t.warnings)


def test_locked_parameter_names(tmp_path):
    """A negative name length marks a locked item; it is read like any other."""
    track = make_track()
    buf = bytearray(written(tmp_path, track).read_bytes())
    i = bytes(buf).index(b"\x04\x01RATE", 512)
    buf[i] = 0xFC  # -4
    p = tmp_path / "locked.c3d"
    p.write_bytes(buf)
    t = load_track(p)
    assert t.rate == 120.0 and t.warnings == []


def test_bad_item_offset_stops_cleanly(tmp_path):
    track = make_track()
    buf = bytearray(written(tmp_path, track).read_bytes())
    i = bytes(buf).index(b"\x06\xfeANALOG", 512)
    struct.pack_into("<H", buf, i + 8, 60000)  # the ANALOG group's next-item offset: past the section
    p = tmp_path / "badoff.c3d"
    p.write_bytes(buf)
    t = load_track(p)
    assert_same_points(t, track)  # the POINT group before it is intact; the header gives the analog count
    assert any("points past the end of the parameter section" in w for w in t.warnings)
    struct.pack_into("<H", buf, i + 8, 1)  # pointing back into itself
    p.write_bytes(buf)
    assert any("bad next-item offset" in w for w in load_track(p).warnings)


def test_truncated_data_warns_and_reads_what_is_there(tmp_path):
    track = make_track(frames=100, markers=4, gaps=0.0)
    data = written(tmp_path, track).read_bytes()
    start = (struct.unpack_from("<H", data, 16)[0] - 1) * 512
    p = tmp_path / "cut.c3d"
    p.write_bytes(data[: start + 64 * 4 * 16 + 20])  # 64 whole frames and a bit
    t = load_track(p)
    assert t.n_frames == 64
    assert t.warnings == ["the C3D claims 100 frames (POINT:FRAMES) but the file holds only 64 (cut short?); read 64"]
    np.testing.assert_array_equal(t.positions, track.positions[:64].astype(np.float32))


def test_billions_of_frames_claimed(tmp_path):
    track = make_track(frames=20, markers=3, gaps=0.0)
    buf = bytearray(written(tmp_path, track).read_bytes())
    patch_u16(buf, 1, "FRAMES", 65535)
    patch_u16(buf, 3, "ACTUAL_START_FIELD", 1, 0)
    patch_u16(buf, 3, "ACTUAL_END_FIELD", 0xFFFF, 0xFFFF)
    p = tmp_path / "claims.c3d"
    p.write_bytes(buf)
    t = load_track(p)
    # The block padding after the 20 frames of 48 bytes holds one more (zero) frame: a gap.
    assert t.n_frames == 21 and np.isnan(t.positions[20:]).all()
    np.testing.assert_array_equal(t.positions[:20], track.positions.astype(np.float32))
    assert "claims 4294967295 frames" in t.warnings[0]


def test_absurd_layouts_are_refused(tmp_path):
    track = make_track(frames=3, markers=2)
    buf = bytearray(written(tmp_path, track).read_bytes())
    patch_u16(buf, 1, "USED", 65535)
    p = tmp_path / "huge.c3d"
    p.write_bytes(buf)
    msg = fails(p)
    assert "shorter than one frame" in msg and "65535 points" in msg

    # A million analog samples per frame: the header's count (which fits the file) wins...
    buf = bytearray(written(tmp_path, track, analog_channels=2).read_bytes())
    struct.pack_into("<f", buf, value_at(buf, 2, "RATE"), 120.0 * 1e6)
    p.write_bytes(buf)
    t = load_track(p)
    assert_same_points(t, track)
    assert t.warnings == [
        "the C3D parameters and header disagree about the data layout; "
        "the header's analog count fits the file and is used"
    ]
    # ... and when the header says so too, nothing fits.
    struct.pack_into("<H", buf, 4, 60000)
    p.write_bytes(buf)
    assert "shorter than one frame" in fails(p)


def test_malformed_headers(tmp_path):
    good = written(tmp_path, make_track()).read_bytes()
    p = tmp_path / "bad.c3d"

    p.write_bytes(good[:300])
    assert "header is cut short" in fails(p)

    buf = bytearray(good)
    buf[0] = 200
    p.write_bytes(buf)
    assert "parameter block 200" in fails(p)

    buf = bytearray(good)
    buf[512 + 3] = 99
    p.write_bytes(buf)
    assert "unknown C3D processor type 99" in fails(p)

    buf = bytearray(good)
    struct.pack_into("<f", buf, value_at(buf, 1, "SCALE"), 0.0)
    struct.pack_into("<f", buf, 12, 0.0)
    p.write_bytes(buf)
    assert "point scale is 0" in fails(p)

    p.write_bytes(good[: (struct.unpack_from("<H", good, 16)[0] - 1) * 512])  # no data section at all
    fails(p)


@pytest.mark.parametrize("processor", PROCESSORS)
def test_corrupt_and_truncated_files_fail_cleanly(tmp_path, processor):
    """Random damage to the header and parameters: a Track or one TrackFormatError, never another exception."""
    track = make_track(frames=12, markers=5)
    good = written(tmp_path, track, processor=processor, analog_channels=3).read_bytes()
    n_param = (good[512 + 2] + 1) * 512
    rng = np.random.default_rng({"intel": 1, "dec": 2, "sgi": 3}[processor])
    p = tmp_path / "bad.c3d"
    outcomes = {"track": 0, "error": 0}
    for k in range(250):
        buf = bytearray(good)
        if k % 5 == 0:
            buf = buf[: int(rng.integers(2, len(good)))]
            buf[1] = 0x50
        else:
            for at in rng.integers(0, n_param, int(rng.integers(1, 8))):
                buf[at] = int(rng.integers(0, 256))
        p.write_bytes(buf)
        if not c3d.sniff(bytes(buf[:65536])):
            continue
        try:
            t = load_track(p)
        except TrackFormatError as e:
            assert str(e).startswith("bad.c3d: ") and "unexpected" not in str(e), str(e)
            outcomes["error"] += 1
        else:
            assert t.positions.dtype == np.float64 and t.positions.ndim == 3
            outcomes["track"] += 1
    assert outcomes["track"] > 20 and outcomes["error"] > 20, outcomes


def test_dispatch_by_content_not_name(tmp_path):
    track = make_track()
    p = written(tmp_path, track, name="take.csv")
    assert load_track(p).format == "c3d"
    # Text whose second byte happens to be 'P' (0x50) is not a C3D.
    head = b"XPos_X,XPos_Y\n1,2\n"
    assert not c3d.sniff(head) and find_reader(head, "a.c3d").name != "c3d"
    assert c3d.sniff(p.read_bytes()[:65536])


def test_options_and_writer_arguments(tmp_path):
    p = written(tmp_path, make_track())
    with pytest.raises(OptionError):
        load_track(p, delimiter=";")
    assert load_track(p, delimiter=None).format == "c3d"  # a generic caller passing defaults
    assert load_track(p, units="m", up_axis="Y").units == "m"
    with pytest.raises(OptionError):
        write_c3d(tmp_path / "x.c3d", make_track(), processor="vax")
    with pytest.raises(OptionError):
        write_c3d(tmp_path / "x.c3d", make_track(), storage="double")
    flat = Track(names=["a"], positions=np.zeros((3, 1, 2)), rate=30.0)
    with pytest.raises(FaceLBSError, match="3D points"):
        write_c3d(tmp_path / "x.c3d", flat)
    with pytest.raises(FaceLBSError, match="cannot write"):
        write_c3d(tmp_path / "no" / "such" / "x.c3d", make_track())


def test_sniff_rules_out_lookalikes(tmp_path):
    png = b"\x89PNG\r\n\x1a\n" + bytes(range(256)) * 4  # byte 1 is 'P' = 0x50 too
    assert not c3d.sniff(png)
    good = written(tmp_path, make_track()).read_bytes()
    bad = bytearray(good[:4096])
    bad[512 + 3] = 0  # no processor type where the header says the parameters are...
    assert c3d.sniff(good[:4096]) and c3d.sniff(bytes(bad))  # ...but the parameter block's 0x50 key
    bad[512 + 1] = 0
    assert not c3d.sniff(bytes(bad))
    assert c3d.sniff(good[:600]) and c3d.sniff(good[:300])  # cut short: still claimed, so the error is about C3D
    cut = tmp_path / "cut.c3d"
    cut.write_bytes(good[:300])
    assert "header is cut short" in fails(cut)
