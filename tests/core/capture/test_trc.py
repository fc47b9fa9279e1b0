"""The TRC marker-file reader (pure Python, no bpy)."""

import math

import numpy as np
import pytest
from filehelpers import format_error, write_file

from addon.core.capture import readers
from addon.core.capture.readers import trc
from addon.core.errors import TrackFormatError
from addon.core.track import Track, load_track

KEYS = "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\tOrigNumFrames"


def trc_text(
    names=("Jaw", "Lip"),
    frames=((1, 0.0, (1, 2, 3, 4, 5, 6)), (2, 0.01, (1.5, 2.5, 3.5, 4, 5, 6))),
    rate="100.00",
    n_frames=None,
    n_markers=None,
    units="mm",
    keys=KEYS,
    values=None,
    nl="\n",
):
    n_frames = len(frames) if n_frames is None else n_frames
    n_markers = len(names) if n_markers is None else n_markers
    values = values or f"{rate}\t{rate}\t{n_frames}\t{n_markers}\t{units}\t{rate}\t1\t{n_frames}"
    lines = [
        "PathFileType\t4\t(X/Y/Z)\ttake.trc",
        keys,
        values,
        "Frame#\tTime\t" + "".join(f"{nm}\t\t\t" for nm in names),
        "\t\t" + "\t".join(f"X{k}\tY{k}\tZ{k}" for k in range(1, len(names) + 1)),
        "",
    ]
    for f, t, xyz in frames:
        lines.append(f"{f}\t{t}\t" + "\t".join("" if v is None else str(v) for v in xyz))
    return nl.join(lines) + nl


def write(tmp_path, text, name="take.trc"):
    return write_file(tmp_path, text, name)


def fails(tmp_path, text, name="take.trc", **kw):
    return format_error(tmp_path, text, name, **kw)


# ---------------------------------------------------------------- real files (BTKData)


def test_ballet(shared_data):
    path = shared_data / "trc" / "btk_ballet_reduced.trc"
    t = load_track(path)
    assert isinstance(t, Track) and t.format == "trc" and t.source == str(path)
    assert (t.n_markers, t.n_frames, t.dims) == (41, 100, 3)
    assert t.rate == 30.0 and t.rate_from_file and t.first_frame == 1
    assert t.units == "mm" and t.up_axis is None
    assert t.warnings == [] and t.gap_fraction == 0.0
    assert t.names[:4] == ["RFHD", "LBHD", "RBHD", "C7"] and t.names[-2:] == ["RMT5", "LFHD"]
    assert len(set(t.names)) == 41

    # Cells copied from the raw text: frame 1 RFHD, frame 100 LBHD.
    np.testing.assert_array_equal(t.positions[0, 0], (93.08053, 1542.35255, -121.98482))
    np.testing.assert_array_equal(t.positions[99, 1], (96.76380, 1540.41728, 17.60477))

    # Every cell against an independent parse of the raw text.
    lines = path.read_text().splitlines()
    body = [ln.rstrip("\t").split("\t") for ln in lines[6:] if ln.strip()]
    assert [int(r[0]) for r in body] == list(range(1, 101))
    raw = np.array([[float(c) for c in r[2:]] for r in body])
    np.testing.assert_array_equal(t.positions.reshape(100, -1), raw)
    assert [nm for nm in lines[3].split("\t")[2:] if nm] == t.names


def test_truncated_file_fails_cleanly(shared_data):
    path = shared_data / "trc" / "btk_Truncated.trc"
    assert path.stat().st_size == 88
    with pytest.raises(TrackFormatError) as info:
        load_track(path)
    msg = str(info.value)
    assert msg.startswith("btk_Truncated.trc, line 2: the file ends here; line 3 should hold the values"), msg
    assert info.value.line == 2


def _gait(shared_data):
    path = shared_data / "trc" / "btk_Gait.trc"
    if not path.is_file():
        pytest.skip(f"BTKData's Gait.trc is not present at {path}")
    return path


def _raw_cells(path):
    """The frame rows as lists of cells, split here without the reader (CRLF, tab separated)."""
    lines = path.read_bytes().decode("ascii").split("\r\n")
    return lines, [ln.split("\t") for ln in lines[6:] if ln.strip()]


def _cell(row, c):
    return float(row[c]) if c < len(row) and row[c].strip() else math.nan


def test_gait_with_unlabelled_columns(shared_data):
    # NumMarkers 66 but 33 names; 218 rows have cells past the named markers (up to column 317).
    path = _gait(shared_data)
    t = load_track(path)
    assert (t.n_markers, t.n_frames, t.dims) == (33, 487, 3)
    assert t.rate == 100.0 and t.rate_from_file and t.first_frame == 1 and t.units == "mm"
    assert t.names[:4] == ["R.Shoulder", "R.Offset", "R.Elbow", "R.Wrist"] and t.names[-2:] == ["IJ", "PX"]
    assert len(t.warnings) == 1, t.warnings
    w = t.warnings[0]
    assert "NumMarkers 66" in w and "names 33 markers" in w and "218 rows carry unlabelled columns" in w, w
    assert "up to 216 columns, 72 markers" in w and "include_unlabeled=True" in w, w

    lines, body = _raw_cells(path)
    assert [nm for nm in lines[3].split("\t")[2:] if nm] == t.names
    assert [int(r[0]) for r in body] == list(range(1, 488))
    assert sum(any(c.strip() for c in r[101:]) for r in body) == 218
    # Cells read off the text: frame 160 R.Shoulder and PX (file line 166).
    np.testing.assert_allclose(t.positions[159, 0], (1860.02161, 130.71878, 1334.42603), rtol=0, atol=1e-9)
    np.testing.assert_allclose(t.positions[159, 32], (1771.98303, -13.40671, 1083.27441), rtol=0, atol=1e-9)
    assert np.isnan(t.positions[0]).all()  # frame 1: every named marker blank
    # Every named cell against the independent split (blank cells NaN, as BTK's occlusion).
    raw = np.array([[_cell(r, c) for c in range(2, 101)] for r in body]).reshape(487, 33, 3)
    raw[np.isnan(raw).any(axis=-1)] = np.nan
    np.testing.assert_allclose(t.positions, raw, rtol=1e-15, atol=0, equal_nan=True)


def test_gait_include_unlabeled(shared_data):
    path = _gait(shared_data)
    t = load_track(path)
    u = load_track(path, include_unlabeled=True)
    assert (u.n_markers, u.n_frames) == (33 + 72, 487)
    assert u.names[:33] == t.names and u.names[33:] == [f"Unlabeled{k}" for k in range(1, 73)]
    assert len(u.warnings) == 1 and "218 rows" in u.warnings[0] and "Unlabeled1..Unlabeled72" in u.warnings[0]
    np.testing.assert_array_equal(u.positions[:, :33], t.positions)  # the named part is the same read

    _, body = _raw_cells(path)
    # Frame 1 (line 7): its only cells are columns 201-206, markers 67 and 68 = Unlabeled34 and 35.
    np.testing.assert_allclose(u.positions[0, 66], (4012.05127, 112.96879, 1347.57288), rtol=0, atol=1e-9)
    np.testing.assert_allclose(u.positions[0, 67], (3072.72217, -147.32408, 758.08044), rtol=0, atol=1e-9)
    assert np.isnan(np.delete(u.positions[0], [66, 67], axis=0)).all()
    np.testing.assert_allclose(u.positions[439, 33], (-2160.40894, 130.37848, 1401.62415), rtol=0, atol=1e-9)
    # Rows that stop before a column give NaN there, like blank cells.
    raw = np.array([[_cell(r, c) for c in range(101, 317)] for r in body]).reshape(487, 72, 3)
    raw[np.isnan(raw).any(axis=-1)] = np.nan
    np.testing.assert_allclose(u.positions[:, 33:], raw, rtol=1e-15, atol=0, equal_nan=True)
    assert np.isnan(u.positions[:, 33:]).mean() > 0.9  # they come and go
    assert int(np.isnan(u.positions[:, 33:, 0]).all(axis=0).sum()) == 13  # slots no row fills


# ---------------------------------------------------------------- synthetic files


def test_basic_layout(tmp_path):
    t = load_track(write(tmp_path, trc_text(), name="take.txt"))  # picked by content, not by name
    assert t.format == "trc" and t.names == ["Jaw", "Lip"]
    assert t.positions.shape == (2, 2, 3) and t.rate == 100.0 and t.first_frame == 1
    np.testing.assert_array_equal(t.positions[1], [[1.5, 2.5, 3.5], [4, 5, 6]])
    assert t.warnings == []


def test_sniff():
    assert trc.sniff(trc_text().encode()) and trc.sniff(b"\xef\xbb\xbf\n" + trc_text().encode())
    assert not trc.sniff(b"Frame,A_X,A_Y\n0,1,2\n")
    assert not trc.sniff(b"\x00\x01PathFileType")
    assert readers.find_reader(trc_text().encode()).name == "trc"


def test_gaps_blank_cells_and_short_rows(tmp_path):
    frames = (
        (1, 0.0, (1, 2, 3, 4, 5, 6)),
        (2, 0.01, (None, None, None, 4, 5, 6)),  # Jaw blank
        (3, 0.02, (1, 2, 3)),  # short row: Lip missing
        (4, 0.03, (1, None, 3, 4, 5, 6)),
    )  # one axis blank: the whole sample is a gap
    t = load_track(write(tmp_path, trc_text(frames=frames)))
    gap = np.isnan(t.positions[..., 0])
    assert gap.tolist() == [[False, False], [True, False], [False, True], [True, False]]
    assert np.isnan(t.positions[gap]).all() and np.isfinite(t.positions[~gap]).all()
    assert any("1 rows end early" in w for w in t.warnings)
    assert any("1 samples had some but not all coordinates" in w for w in t.warnings)


def test_units_and_rate_from_header(tmp_path):
    for word, code in (("mm", "mm"), ("m", "m"), ("cm", "cm"), ("Meters", "m"), ("millimeters", "mm")):
        t = load_track(write(tmp_path, trc_text(units=word, rate="59.94")))
        assert t.units == code and t.rate == 59.94 and t.rate_from_file, word
    t = load_track(write(tmp_path, trc_text(units="inch")))
    assert t.units == "unknown" and any("unknown Units 'inch'" in w for w in t.warnings)
    assert load_track(write(tmp_path, trc_text(units="inch")), units="mm").units == "mm"


def test_keys_in_any_order_and_whitespace_separated(tmp_path):
    text = (
        "PathFileType 4 (X/Y/Z) take.trc\n"
        "Units NumMarkers DataRate NumFrames\n"
        "m 1 60 3\n"
        "Frame# Time Nose\n"
        "X1 Y1 Z1\n"
        "10 0.0 1 2 3\n11 0.0167 4 5 6\n12 0.0333 7 8 9\n"
    )
    t = load_track(write(tmp_path, text))
    assert t.names == ["Nose"] and t.rate == 60.0 and t.units == "m" and t.first_frame == 10
    np.testing.assert_array_equal(t.positions[:, 0, 2], [3, 6, 9])
    assert t.warnings == []


def test_crlf_and_bom(tmp_path):
    t = load_track(write(tmp_path, b"\xef\xbb\xbf" + trc_text(nl="\r\n").encode()))
    assert t.names == ["Jaw", "Lip"] and t.n_frames == 2


def test_claims_are_checked_not_trusted(tmp_path):
    import tracemalloc

    t = load_track(write(tmp_path, trc_text(n_frames=5)))
    assert t.n_frames == 2
    assert any("says NumFrames 5" in w and "cut short" in w for w in t.warnings)
    t = load_track(write(tmp_path, trc_text(n_frames=1)))
    assert any("says NumFrames 1" in w and "all are read" in w for w in t.warnings)
    t = load_track(write(tmp_path, trc_text(n_markers=7)))
    assert t.n_markers == 2 and any("NumMarkers 7" in w for w in t.warnings)
    p = write(tmp_path, trc_text(n_frames=4_000_000_000, n_markers=4_000_000_000))
    tracemalloc.start()
    try:
        t = load_track(p)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert t.n_frames == 2 and peak < 1_000_000


def test_rate_from_time_column_when_no_datarate(tmp_path):
    frames = [(i + 1, round(i / 25, 4), (i, i, i)) for i in range(5)]
    text = trc_text(names=("A",), frames=frames, keys="NumFrames\tNumMarkers\tUnits", values="5\t1\tmm")
    t = load_track(write(tmp_path, text))
    assert t.rate == 25.0 and t.rate_from_file
    assert any("rate comes from the Time column" in w for w in t.warnings)
    frames = [(1, "", (1, 2, 3))]
    text = trc_text(names=("A",), frames=frames, keys="NumFrames\tNumMarkers\tUnits", values="1\t1\tmm")
    t = load_track(write(tmp_path, text), default_rate=48)
    assert t.rate == 48.0 and not t.rate_from_file


def test_missing_frames_are_gaps_but_jumps_are_refused(tmp_path):
    frames = [(f, f / 100, (1, 2, 3)) for f in (1, 2, 5)]
    t = load_track(write(tmp_path, trc_text(names=("A",), frames=frames)))
    assert t.n_frames == 5 and np.isnan(t.positions[2:4]).all()
    assert any("2 frame numbers are missing" in w for w in t.warnings)
    frames = [(f, f / 100, (1, 2, 3)) for f in (1, 2, 400000)]
    msg = fails(tmp_path, trc_text(names=("A",), frames=frames))
    assert "line 9, column 1 (Frame#): frame numbers jump from 2 (line 8) to 400000" in msg


def test_two_d_and_unnamed_markers(tmp_path):
    text = (
        "PathFileType\t4\t(X/Y)\tt.trc\nDataRate\tNumFrames\tNumMarkers\tUnits\n50\t1\t3\tmm\n"
        "Frame#\tTime\tA\t\t\t\tC\t\n\t\tX1\tY1\tX2\tY2\tX3\tY3\n1\t0\t1\t2\t3\t4\t5\t6\n"
    )
    t = load_track(write(tmp_path, text))
    assert t.dims == 2 and t.names == ["A", "Marker2", "C"]
    np.testing.assert_array_equal(t.positions[0], [[1, 2], [3, 4], [5, 6]])
    assert any("1 markers have no name" in w for w in t.warnings)


@pytest.mark.parametrize(
    "text, where, what",
    [
        ("PathFileType\t4\t(X/Y/Z)\tt.trc\n", "line 1", "line 2 should hold the header keys"),
        ("PathFileType\t4\n\nDataRate\n", "line 2", "a blank line where the header keys"),
        ("PathFileType\t4\nhello\tworld\n30\n", "line 2", "should name the header values"),
        ("PathFileType\t4\nDataRate\tDataRate\n30\t30\n", "line 2, column 2", "DataRate appears twice"),
        (
            "PathFileType 4\nDataRate NumFrames Units\n30 2\n",
            "line 3",
            "2 values for the 3 keys on line 2 (no value for Units)",
        ),
        ("PathFileType\t4\nDataRate\tUnits\nFrame#\tTime\tA\n", "line 3", "it is the marker-name line"),
        (
            "PathFileType\t4\nDataRate\tUnits\nabc\tmm\n",
            "line 3, column 1 (DataRate)",
            "DataRate 'abc' is not a number",
        ),
        ("PathFileType\t4\nDataRate\tUnits\n-30\tmm\n", "line 3, column 1 (DataRate)", "positive number"),
        ("PathFileType\t4\nDataRate\tNumFrames\n30\t-2\n", "line 3, column 2 (NumFrames)", "whole number"),
        ("PathFileType\t4\nDataRate\tNumFrames\n30\t1.5\n", "line 3, column 2 (NumFrames)", "whole number"),
        ("PathFileType\t4\nDataRate\tUnits\n30\tmm\n", "line 3", "line 4 should hold the marker names"),
        ("PathFileType\t4\nDataRate\tUnits\n30\tmm\nA\tB\tC\n", "line 4", "should start with Frame# and Time"),
        ("PathFileType\t4\nDataRate\tUnits\n30\tmm\nFrame#\tTime\tA\n", "line 4", "the file ends after the marker"),
        (
            "PathFileType\t4\nDataRate\tUnits\n30\tmm\nFrame#\tTime\tA\n\t\tX1\tY1\tQ1\n",
            "line 5, column 5",
            "should hold X1 Y1 Z1 X2 ..., not 'Q1'",
        ),
        (
            "PathFileType\t4\nDataRate\tUnits\n30\tmm\nFrame#\tTime\tA\n\t\tX1\tZ1\tY1\n",
            "line 5, column 4",
            "expected Y1 here, found 'Z1'",
        ),
        (
            "PathFileType\t4\nDataRate\tUnits\n30\tmm\nFrame#\tTime\tA\tB\n\t\tX1\tY1\tZ1\tX2\n",
            "line 5",
            "the last marker has only 1 of its 3 coordinates",
        ),
        (
            "PathFileType\t4\nDataRate\tUnits\n30\tmm\nFrame#\tTime\tA\tB\n\t\tX1\tY1\tZ1\tX2\tY2\tZ2\tX3\tY3\tZ3\n",
            "line 4",
            "2 marker names, but line 5 has coordinates for 3 markers",
        ),
        (
            "PathFileType\t4\nDataRate\tUnits\n30\tmm\nFrame#\tTime\tA\t\t\tA\n\t\tX1\tY1\tZ1\tX2\tY2\tZ2\n1\n",
            "line 4",
            "marker 'A' appears twice (markers 1 and 2)",
        ),
        (
            "PathFileType\t4\nDataRate\tUnits\n30\tmm\nFrame#\tTime\tA\n\t\tX1\tY1\tZ1\n\n\n",
            "line 5",
            "no frames after the header",
        ),
        (
            "PathFileType\t4\nDataRate\tUnits\n30\tmm\nFrame#\tTime\tA\n\t\tX1\tY1\tZ1\n1\t0\t1\t2\t3\t4\n",
            "line 6, column 6",
            "'4' is past the last marker's columns",
        ),
        (
            "PathFileType\t4\nDataRate\tUnits\n30\tmm\nFrame#\tTime\tA\n\t\tX1\tY1\tZ1\n1\t0\t1\tabc\t3\n",
            "line 6, column 4 (A Y)",
            "'abc' is not a number",
        ),
        (
            "PathFileType\t4\nDataRate\tUnits\n30\tmm\nFrame#\tTime\tA\n\t\tX1\tY1\tZ1\n1\t0\t1\t1e999\t3\n",
            "line 6, column 4 (A Y)",
            "'1e999' is not a finite number",
        ),
        (
            "PathFileType\t4\nDataRate\tUnits\n30\tmm\nFrame#\tTime\tA\n\t\tX1\tY1\tZ1\n1\t0\t1\t2\t3\n1\t0\t1\t2\t3\n",
            "line 7, column 1 (Frame#)",
            "frame 1 appears twice (first on line 6)",
        ),
        (
            "PathFileType\t4\nDataRate\tUnits\n30\tmm\nFrame#\tTime\tA\n\t\tX1\tY1\tZ1\n\t0\t1\t2\t3\n",
            "line 6, column 1 (Frame#)",
            "the frame number is blank",
        ),
        (
            "PathFileType\t4\nDataRate\tUnits\n30\tmm\nFrame#\tTime\tA\n\t\tX1\tY1\tZ1\n1.5\t0\t1\t2\t3\n",
            "line 6, column 1 (Frame#)",
            "1.5 is not a whole frame number",
        ),
    ],
)
def test_malformed(tmp_path, text, where, what):
    msg = fails(tmp_path, text)
    assert msg.startswith(f"take.trc, {where}: "), msg
    assert what in msg, msg


def _wide_text(n_markers, rows):
    """Two named markers (Jaw, Lip) and rows of any width: the Gait.trc layout in small."""
    return trc_text(frames=[(k + 1, k / 100, cells) for k, cells in enumerate(rows)], n_markers=n_markers)


def test_unlabelled_columns_when_num_markers_says_more(tmp_path):
    named = (1, 2, 3, 4, 5, 6)
    rows = [named, named + (None, None, None, 7, 8, 9), named + (10, 11, 12), (None,) * 6 + (13, 14, 15)]
    p = write(tmp_path, _wide_text(3, rows))  # NumMarkers 3 < the extras' 4: no bound, as in Gait.trc
    t = load_track(p)
    assert t.names == ["Jaw", "Lip"] and t.positions.shape == (4, 2, 3)
    np.testing.assert_array_equal(t.positions[2], [[1, 2, 3], [4, 5, 6]])
    assert np.isnan(t.positions[3]).all()
    assert t.warnings == [
        (
            "the header says NumMarkers 3 (line 3) but names 2 markers; 3 rows carry unlabelled "
            "columns past the 2 named markers (up to 6 columns, 2 markers): only the 2 named "
            "markers are read (include_unlabeled=True adds the others)"
        )
    ]
    u = load_track(p, include_unlabeled=True)
    assert u.names == ["Jaw", "Lip", "Unlabeled1", "Unlabeled2"]
    nan = [np.nan] * 3
    np.testing.assert_array_equal(
        u.positions[:, 2:], [[nan, nan], [nan, [7, 8, 9]], [[10, 11, 12], nan], [[13, 14, 15], nan]]
    )
    assert len(u.warnings) == 1 and "read as markers Unlabeled1..Unlabeled2" in u.warnings[0]

    # A marker already called Unlabeled1 keeps its name; the extra one steps aside.
    text = _wide_text(3, rows).replace("Lip", "Unlabeled1")
    assert load_track(write(tmp_path, text), include_unlabeled=True).names == [
        "Jaw",
        "Unlabeled1",
        "Unlabeled1 #2",
        "Unlabeled2",
    ]
    # A partial group is a gap with the usual warning; a bad extra cell is named when read.
    u = load_track(write(tmp_path, _wide_text(3, [named + (1, 2)])), include_unlabeled=True)
    assert np.isnan(u.positions[0, 2]).all() and any("1 samples had some" in w for w in u.warnings)
    text = _wide_text(3, [named + (1, "x", 3)])
    assert load_track(write(tmp_path, text)).n_markers == 2  # left out, so not parsed (as BTK)
    msg = fails(tmp_path, text, include_unlabeled=True)
    assert "line 7, column 10 (Unlabeled1 Y): 'x' is not a number" in msg, msg


@pytest.mark.parametrize("n_markers, says", [(2, "NumMarkers 2"), (1, "NumMarkers 1"), (None, "no NumMarkers")])
def test_row_wider_than_the_header_allows(tmp_path, n_markers, says):
    named = (1, 2, 3, 4, 5, 6)
    text = _wide_text(n_markers or 2, [named, named + (None, 7.5)])
    if n_markers is None:
        text = text.replace("\tNumMarkers", "").replace("\t2\tmm", "\tmm")
    for flag in (False, True):
        msg = fails(tmp_path, text, include_unlabeled=flag)
        assert msg == (
            f"take.trc, line 8, column 10: '7.5' is past the last marker's columns: the header names "
            f"2 markers ({says}, line 3), 8 columns with Frame# and Time"
        ), msg


def test_include_unlabeled_refuses_a_runaway_row(tmp_path):
    # One damaged row must not widen every row to a table far larger than the file.
    rows = [(1, 2, 3)] * 2000 + [(1, 2, 3) + (None,) * 600_000 + (9, 9, 9)]
    text = trc_text(names=("A",), frames=[(k + 1, k / 100, c) for k, c in enumerate(rows)], n_markers=2)
    assert load_track(write(tmp_path, text)).n_markers == 1
    msg = fails(tmp_path, text, include_unlabeled=True)
    assert "line 2007: line 2007 is 600008 columns wide" in msg and "without include_unlabeled" in msg, msg


def test_nul_byte_message_names_trc(tmp_path):
    # The NUL is past the sniffed head, so the TRC reader sees it and names what it expected.
    rows = [(i, i / 100, (i, 1, 2)) for i in range(1, 4000)]
    data = trc_text(names=("A",), frames=rows).encode() + b"4000\t\x00\n"
    msg = fails(tmp_path, data)
    assert "expected TRC text" in msg and "line 4006" in msg


def test_direct_parse_and_options(tmp_path):
    t = trc.parse_text(trc_text(), "x.trc")
    assert t.names == ["Jaw", "Lip"] and t.source == "x.trc"
    assert load_track(write(tmp_path, trc_text()), include_unlabeled=True).names == ["Jaw", "Lip"]  # none there
    with pytest.raises(readers.OptionError, match="include_unlabeled must be True or False"):
        load_track(write(tmp_path, trc_text()), include_unlabeled="yes")
    with pytest.raises(TypeError):
        load_track(write(tmp_path, trc_text()), delimiter=",")  # a CSV option, not a TRC one
    assert math.isclose(load_track(write(tmp_path, trc_text()), up_axis="Z").rate, 100.0)
