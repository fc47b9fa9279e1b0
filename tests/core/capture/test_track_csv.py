"""The generic CSV marker-track reader and the reader registry (pure Python, no bpy)."""

import csv
import math
import os
import subprocess
import sys

import numpy as np
import pytest
from filehelpers import format_error, write_file

from addon.core.capture import readers
from addon.core.capture.readers import csv_tracks
from addon.core.errors import FaceLBSError, TrackFormatError
from addon.core.track import Track, load_track

ANIMFACE = {
    "AnimFace_CheeksMoCap_41markers_60Hz.csv": (
        1499,
        (17.925124, 71.320392, 5.767638),
        (13.701833, 84.085211, 3.542926),
    ),
    "AnimFace_EyebrowsMoCap_41markers_60Hz.csv": (
        902,
        (17.568738, 69.921326, 4.653061),
        (13.626424, 84.494305, 3.44776),
    ),
}


def write(tmp_path, text, name="take.csv", encoding="utf-8"):
    return write_file(tmp_path, text, name, encoding)


def fails(tmp_path, text, name="take.csv", **kw):
    return format_error(tmp_path, text, name, **kw)


# ---------------------------------------------------------------- real AnimFace captures


@pytest.mark.parametrize("fname", sorted(ANIMFACE))
def test_animface_takes(shared_data, fname):
    path = shared_data / "face_mocap" / fname
    n_frames, mouth_lend_499, forehead_0 = ANIMFACE[fname]
    track = load_track(path, default_rate=25.0)

    assert isinstance(track, Track)
    assert track.n_markers == 41 and track.n_frames == n_frames and track.dims == 3
    assert track.positions.dtype == np.float64
    assert track.rate == 60.0 and track.rate_from_file
    assert track.first_frame == 0
    assert track.units == "unknown" and track.format == "csv"
    assert track.source == str(path)
    assert track.warnings == []
    assert track.gap_fraction == 0.0
    for name in ("ForeHead_M", "Leyebrow_Inside", "Mouth_Lend", "NoseHead_L", "Chin_R2"):
        assert name in track.names
    assert track.names[0] == "ForeHead_M" and track.names[31] == "Mouth_Lend"

    # Known cells, copied from the raw text: line 2 (frame 0) and line 501 (frame 499).
    np.testing.assert_array_equal(track.positions[0, 0], forehead_0)
    np.testing.assert_array_equal(track.positions[499, track.names.index("Mouth_Lend")], mouth_lend_499)

    # Every cell against an independent parse of the raw text.
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    header, body = rows[0], rows[1:]
    assert [h[:-2] for h in header[2::3]] == track.names
    raw = np.array([[float(c) for c in r[2:]] for r in body])
    np.testing.assert_array_equal(track.positions.reshape(n_frames, -1), raw)
    assert [int(r[0]) for r in body] == list(range(n_frames))


def test_animface_units_override(shared_data):
    path = shared_data / "face_mocap" / "AnimFace_EyebrowsMoCap_41markers_60Hz.csv"
    track = load_track(path, units="cm", up_axis="Y")
    assert track.units == "cm" and track.up_axis == "Y"
    assert "41 markers, 902 frames at 60 Hz, 3D, units cm" in track.summary()


# ---------------------------------------------------------------- wide layout


def test_wide_3d_with_time(tmp_path):
    p = write(
        tmp_path,
        "Frame,Time (Seconds),Jaw_X,Jaw_Y,Jaw_Z,Lip_L_X,Lip_L_Y,Lip_L_Z\n"
        "10,0.0,1,2,3,4,5,6\n"
        "11,0.04,1.5,2.5,3.5,4.5,5.5,6.5\n"
        "12,0.08,-1e-3,2E2,3,4,5,6\n",
    )
    t = load_track(p, default_rate=60)
    assert t.names == ["Jaw", "Lip_L"]
    assert t.first_frame == 10 and t.n_frames == 3 and t.dims == 3
    assert t.rate == 25.0 and t.rate_from_file and t.warnings == []
    np.testing.assert_array_equal(t.positions[1], [[1.5, 2.5, 3.5], [4.5, 5.5, 6.5]])
    np.testing.assert_array_equal(t.positions[2, 0], [-0.001, 200.0, 3.0])


def test_wide_2d_without_time_uses_default_rate(tmp_path):
    p = write(tmp_path, "Frame,A_X,A_Y,B_X,B_Y\n0,1,2,3,4\n1,5,6,7,8\n")
    t = load_track(p, default_rate=30)
    assert t.dims == 2 and t.names == ["A", "B"]
    assert t.rate == 30.0 and not t.rate_from_file
    assert len(t.warnings) == 1 and "no Time column" in t.warnings[0] and "30 fps" in t.warnings[0]
    np.testing.assert_array_equal(t.positions[1], [[5, 6], [7, 8]])


def test_rate_fallback_without_default_is_24(tmp_path):
    p = write(tmp_path, "Frame,A_X,A_Y\n0,1,2\n")
    t = load_track(p)
    assert t.rate == 24.0 and not t.rate_from_file
    assert "24 fps" in t.warnings[0]


def test_single_time_value_falls_back(tmp_path):
    t = load_track(write(tmp_path, "Frame,Time,A_X,A_Y\n0,0.0,1,2\n"), default_rate=50)
    assert t.rate == 50.0 and not t.rate_from_file
    assert "fewer than two" in t.warnings[0]


def test_suffix_case_separators_and_axis_order(tmp_path):
    p = write(tmp_path, "frame,jaw_z,jaw_x,jaw_y,Lip:X,Lip:Y,Lip:Z,Nose.X,Nose.Y,Nose.Z\n1,3,1,2,4,5,6,7,8,9\n")
    t = load_track(p)
    assert t.names == ["jaw", "Lip", "Nose"]
    np.testing.assert_array_equal(t.positions[0], [[1, 2, 3], [4, 5, 6], [7, 8, 9]])


def test_gaps_blank_nan_and_partial(tmp_path):
    p = write(
        tmp_path, "Frame,A_X,A_Y,A_Z,B_X,B_Y,B_Z\n0,,,,1,2,3\n1,nan,NaN,NAN,4,5,6\n2,7,,9,10,11,12\n3,13,14,15,,,\n"
    )
    t = load_track(p)
    pos = t.positions
    assert np.isnan(pos[0, 0]).all() and np.isnan(pos[1, 0]).all()
    assert np.isnan(pos[2, 0]).all()  # partially blank: the whole sample is a gap
    assert np.isnan(pos[3, 1]).all()
    np.testing.assert_array_equal(pos[2, 1], [10, 11, 12])
    np.testing.assert_array_equal(pos[3, 0], [13, 14, 15])
    assert t.gap_fraction == pytest.approx(4 / 8)
    assert any("1 samples had some but not all" in w for w in t.warnings)


def test_missing_frame_numbers_are_gap_rows(tmp_path):
    p = write(tmp_path, "Frame,Time,A_X,A_Y\n1,0.01,1,1\n2,0.02,2,2\n4,0.04,4,4\n")
    t = load_track(p)
    assert t.first_frame == 1 and t.n_frames == 4
    assert np.isnan(t.positions[2]).all()
    np.testing.assert_array_equal(t.positions[[0, 1, 3], 0, 0], [1, 2, 4])
    assert t.rate == 100.0  # the time step over two frame numbers counts as two frames
    assert any("1 frame numbers are missing" in w for w in t.warnings)


def test_wide_rows_out_of_order_are_placed_by_frame(tmp_path):
    p = write(tmp_path, "Frame,Time,A_X,A_Y\n3,0.3,3,3\n1,0.1,1,1\n2,0.2,2,2\n")
    t = load_track(p)
    assert t.first_frame == 1 and t.rate == 10.0
    np.testing.assert_array_equal(t.positions[:, 0, 0], [1, 2, 3])


def test_negative_frames_and_float_integers(tmp_path):
    t = load_track(write(tmp_path, "Frame,A_X,A_Y\n-2.0,1,1\n-1,2,2\n0,3,3\n"))
    assert t.first_frame == -2 and t.n_frames == 3


def test_time_rounding_snaps_and_ms_unit(tmp_path):
    rows = "".join(f"{i},{i / 120:.6f},{i},0\n" for i in range(500))
    assert load_track(write(tmp_path, "Frame,Time (s),A_X,A_Y\n" + rows)).rate == 120.0
    rows = "".join(f"{i},{i * 1000 / 30:.3f},{i},0\n" for i in range(100))
    t = load_track(write(tmp_path, "Frame,Time (ms),A_X,A_Y\n" + rows, name="ms.csv"))
    assert t.rate == 30.0 and t.rate_from_file


def test_ntsc_rate(tmp_path):
    rows = "".join(f"{i},{i * 1001 / 30000:.6f},{i},0\n" for i in range(300))
    t = load_track(write(tmp_path, "Frame,Time,A_X,A_Y\n" + rows))
    assert t.rate == pytest.approx(30000 / 1001, rel=1e-12)


def test_jittery_time_uses_median_step(tmp_path):
    times = [0.0, 0.01, 0.02, 0.03, 0.1, 0.11, 0.12]  # one late stamp
    rows = "".join(f"{i},{tt},{i},0\n" for i, tt in enumerate(times))
    t = load_track(write(tmp_path, "Frame,Time,A_X,A_Y\n" + rows))
    assert t.rate == 100.0
    assert any("median" in w for w in t.warnings)


def test_semicolon_decimal_comma(tmp_path):
    p = write(tmp_path, "Frame;Time;A_X;A_Y;A_Z\n0;0,0;1,5;2;3\n1;0,5;4;5,25;6\n")
    t = load_track(p)
    assert t.rate == 2.0
    np.testing.assert_array_equal(t.positions[:, 0], [[1.5, 2, 3], [4, 5.25, 6]])


def test_tab_delimited_utf16_from_excel(tmp_path):
    text = "Frame\tA_X\tA_Y\r\n0\t1.5\t2\r\n1\t3\t4\r\n"
    p = write(tmp_path, b"\xff\xfe" + text.encode("utf-16-le"), name="excel.txt")
    t = load_track(p)
    np.testing.assert_array_equal(t.positions[:, 0], [[1.5, 2], [3, 4]])


def test_bom_crlf_trailing_comma_and_blank_lines(tmp_path):
    text = "\ufeffFrame,Time,A_X,A_Y,\r\n0,0,1,2,\r\n1,0.5,3,4,\r\n\r\n,,,,\r\n\r\n"
    t = load_track(write(tmp_path, text))
    assert t.names == ["A"] and t.n_frames == 2 and t.rate == 2.0
    np.testing.assert_array_equal(t.positions[:, 0], [[1, 2], [3, 4]])


def test_trailing_comma_only_in_rows_and_spaces(tmp_path):
    t = load_track(write(tmp_path, "Frame, A_X , A_Y\n0, 1 , 2 ,\n1,3,4\n"))
    assert t.names == ["A"]
    np.testing.assert_array_equal(t.positions[:, 0], [[1, 2], [3, 4]])


def test_quoted_cells(tmp_path):
    t = load_track(write(tmp_path, '"Frame","Time","Jaw, left_X","Jaw, left_Y"\n"0","0","1.5",""\n1,0.1,3,4\n'))
    assert t.names == ["Jaw, left"] and t.rate == 10.0
    assert np.isnan(t.positions[0, 0]).all()
    np.testing.assert_array_equal(t.positions[1, 0], [3, 4])


def test_windows_1252_names(tmp_path):
    p = write(tmp_path, "Frame,Lèvre_X,Lèvre_Y\n0,1,2\n".encode("cp1252"))
    t = load_track(p)
    assert t.names == ["Lèvre"]
    assert any("Windows-1252" in w for w in t.warnings)


def test_unknown_columns_are_ignored_with_warning(tmp_path):
    t = load_track(write(tmp_path, "Frame,Note,A_X,A_Y\n0,hello,1,2\n"))
    assert t.names == ["A"]
    assert any("'Note' (column 2)" in w for w in t.warnings)


def test_content_not_extension_decides(tmp_path):
    t = load_track(write(tmp_path, "Frame,A_X,A_Y\n0,1,2\n", name="capture.dat"))
    assert t.format == "csv" and t.n_markers == 1


# ---------------------------------------------------------------- long layout


def test_long_format_shuffled_with_missing_pair(tmp_path):
    rng = np.random.default_rng(7)
    frames, markers = range(5, 9), ["Jaw", "Lip", "Nose"]
    truth = {(f, m): (f * 10 + i, f * 10 + i + 0.5, -f) for f in frames for i, m in enumerate(markers)}
    del truth[(7, "Lip")]
    items = list(truth.items())
    rng.shuffle(items)
    text = "Frame,Marker,Time,X,Y,Z\n" + "".join(
        f"{f},{m},{(f - 5) / 100:.2f},{x},{y},{z}\n" for (f, m), (x, y, z) in items
    )
    t = load_track(write(tmp_path, text))
    assert sorted(t.names) == sorted(markers)
    assert t.names[0] == items[0][0][1]  # order of first appearance
    assert t.first_frame == 5 and t.n_frames == 4 and t.dims == 3
    assert t.rate == 100.0 and t.rate_from_file
    for (f, m), xyz in truth.items():
        np.testing.assert_array_equal(t.positions[f - 5, t.names.index(m)], xyz)
    assert np.isnan(t.positions[2, t.names.index("Lip")]).all()
    assert int(np.isnan(t.positions[..., 0]).sum()) == 1
    assert any("1 (frame, marker) pairs are not listed" in w for w in t.warnings)


def test_long_format_2d_no_time(tmp_path):
    t = load_track(write(tmp_path, "frame;label;x;y\n0;A;1;2\n0;B;3;4\n2;A;5;6\n"), default_rate=12)
    assert t.dims == 2 and t.names == ["A", "B"] and t.n_frames == 3
    assert t.rate == 12.0 and not t.rate_from_file
    assert np.isnan(t.positions[1]).all() and np.isnan(t.positions[2, 1]).all()
    np.testing.assert_array_equal(t.positions[2, 0], [5, 6])


# ---------------------------------------------------------------- rejected files


def test_x_without_y(tmp_path):
    msg = fails(tmp_path, "Frame,Jaw_X,Jaw_Z,Lip_X,Lip_Y,Lip_Z\n0,1,2,3,4,5\n")
    assert "line 1, column 2 (Jaw_X)" in msg and "no Jaw_Y column" in msg


def test_mixed_2d_and_3d_markers(tmp_path):
    msg = fails(tmp_path, "Frame,A_X,A_Y,B_X,B_Y,B_Z\n0,1,2,3,4,5\n")
    assert "line 1, column 2 (A_X)" in msg and "no A_Z" in msg


def test_no_frame_column(tmp_path):
    msg = fails(tmp_path, "Time,A_X,A_Y\n0,1,2\n")
    assert "line 1" in msg and "no Frame column" in msg


def test_no_marker_columns(tmp_path):
    msg = fails(tmp_path, "Frame,Time,Notes\n0,0,x\n")
    assert "line 1" in msg and "no marker columns" in msg


def test_headerless_numbers(tmp_path):
    msg = fails(tmp_path, "0,1,2\n1,3,4\n")
    assert "line 1" in msg and "numbers, not column names" in msg


def test_text_in_a_number(tmp_path):
    rows = "".join(f"{i},{i / 10},1,2,3\n" for i in range(10))
    msg = fails(tmp_path, "\nFrame,Time,Jaw_X,Jaw_Y,Jaw_Z\n" + rows + "10,1.0,1,abc,3\n")
    assert "take.csv, line 13, column 4 (Jaw_Y): 'abc' is not a number" == msg


def test_text_in_a_number_message_format(tmp_path):
    rows = "".join(f"{i},{i / 10},3,1,2\n" for i in range(10))
    msg = fails(tmp_path, "Frame,Time,Jaw_Z,Jaw_X,Jaw_Y\n" + rows + "10,1.0,3,1,abc\n")
    assert msg == "take.csv, line 12, column 5 (Jaw_Y): 'abc' is not a number"


def test_bad_number_in_quoted_and_semicolon_files(tmp_path):
    msg = fails(tmp_path, 'Frame,A_X,A_Y\n"0","1","x1"\n')
    assert msg == "take.csv, line 2, column 3 (A_Y): 'x1' is not a number"
    msg = fails(tmp_path, "Frame;A_X;A_Y\n0;1,2,3;2\n", name="semi.csv")
    assert msg == "semi.csv, line 2, column 2 (A_X): '1,2,3' is not a number"


def test_infinite_value(tmp_path):
    msg = fails(tmp_path, "Frame,A_X,A_Y\n0,1,2\n1,inf,2\n")
    assert "line 3, column 2 (A_X): 'inf' is not a finite number" in msg


def test_underscore_number_rejected(tmp_path):
    msg = fails(tmp_path, "Frame,A_X,A_Y\n0,1_0,2\n")
    assert "line 2, column 2 (A_X): '1_0' is not a number" in msg


@pytest.mark.parametrize("row, count, word", [("1,2,3,4,5", 5, "too many"), ("1,2", 2, "too few")])
def test_ragged_rows(tmp_path, row, count, word):
    msg = fails(tmp_path, f"Frame,A_X,A_Y,A_Z\n0,1,2,3\n{row}\n")
    assert f"line 3: {word} cells: {count}, expected 4 as in the header (line 1)" in msg


def test_ragged_quoted_row(tmp_path):
    msg = fails(tmp_path, 'Frame,A_X,A_Y\n0,"1",2\n1,"2"\n')
    assert "line 3: too few cells: 2, expected 3" in msg


@pytest.mark.parametrize("content", [b"", b"\n\r\n  \n", b"\xef\xbb\xbf", b",,,\n,,\n"])
def test_empty_file(tmp_path, content):
    msg = fails(tmp_path, content)
    assert "empty" in msg


def test_header_only(tmp_path):
    msg = fails(tmp_path, "Frame,Time,A_X,A_Y,A_Z\n\n")
    assert "line 1" in msg and "not followed by any frames" in msg


def test_duplicate_marker(tmp_path):
    msg = fails(tmp_path, "Frame,Jaw_X,Jaw_Y,Lip_X,Lip_Y,Jaw_X,Jaw_Y\n0,1,2,3,4,5,6\n")
    assert "line 1, column 6 (Jaw_X)" in msg and "'Jaw' appears twice" in msg and "column 2 (Jaw_X)" in msg


def test_duplicate_marker_other_separator(tmp_path):
    msg = fails(tmp_path, "Frame,Jaw_X,Jaw_Y,Jaw:X,Jaw:Y\n0,1,2,3,4\n")
    assert "column 4 (Jaw:X)" in msg and "appears twice" in msg


def test_two_frame_columns(tmp_path):
    msg = fails(tmp_path, "Frame,frame,A_X,A_Y\n0,0,1,2\n")
    assert "line 1, column 2 (frame)" in msg and "second frame column" in msg


def test_blank_header_cell(tmp_path):
    msg = fails(tmp_path, "Frame,,A_X,A_Y\n0,0,1,2\n")
    assert "line 1, column 2" in msg and "no name" in msg


def test_duplicate_frame(tmp_path):
    msg = fails(tmp_path, "Frame,A_X,A_Y\n0,1,2\n1,1,2\n2,1,2\n1,1,2\n")
    assert "line 5, column 1 (Frame): frame 1 appears twice (first on line 3)" in msg


@pytest.mark.parametrize(
    "cell, what",
    [
        ("1.5", "'1.5' is not a whole frame number"),
        ("", "the frame number is blank"),
        ("x", "'x' is not a number"),
        ("nan", "'nan' is not a whole frame number"),
    ],
)
def test_bad_frame_number(tmp_path, cell, what):
    msg = fails(tmp_path, f"Frame,A_X,A_Y\n0,1,2\n{cell},1,2\n")
    assert f"line 3, column 1 (Frame): {what}" in msg


def test_huge_frame_jump(tmp_path):
    msg = fails(tmp_path, "Frame,A_X,A_Y\n0,1,2\n1,1,2\n999999999,1,2\n")
    assert "line 4, column 1 (Frame)" in msg and "jump from 1 to 999999999 (line 3)" in msg


def test_non_increasing_time(tmp_path):
    msg = fails(tmp_path, "Frame,Time (Seconds),A_X,A_Y\n0,0.0,1,2\n1,0.1,1,2\n2,0.1,1,2\n")
    assert "line 4, column 2 (Time (Seconds)): time 0.1 is not after 0.1 (frame 1, line 3)" in msg


def test_time_going_back(tmp_path):
    msg = fails(tmp_path, "Frame,Time,A_X,A_Y\n0,0.0,1,2\n1,0.2,1,2\n2,0.1,1,2\n")
    assert "line 4, column 2 (Time)" in msg and "not after 0.2" in msg


def test_long_duplicate_pair(tmp_path):
    msg = fails(tmp_path, "frame,marker,x,y\n0,A,1,2\n0,B,1,2\n1,A,1,2\n0,A,3,4\n")
    assert "line 5, frame 0, marker 'A': this frame and marker were already given on line 2" in msg


def test_long_missing_axis_column(tmp_path):
    msg = fails(tmp_path, "frame,marker,x,z\n0,A,1,2\n")
    assert "line 1" in msg and "missing: y" in msg


def test_long_blank_marker_name(tmp_path):
    msg = fails(tmp_path, "frame,marker,x,y\n0,A,1,2\n0, ,1,2\n")
    assert "line 3, column 2 (marker): the marker name is blank" in msg


def test_long_time_disagrees_within_frame(tmp_path):
    msg = fails(tmp_path, "frame,marker,time,x,y\n0,A,0.0,1,2\n0,B,0.0,1,2\n1,A,0.1,1,2\n1,B,0.2,1,2\n")
    assert "line 5, column 3 (time): frame 1 has time 0.2 here but 0.1 on line 4" in msg


def test_long_bad_number(tmp_path):
    msg = fails(tmp_path, "frame,marker,x,y\n0,A,1,2\n1,A,1,?\n")
    assert msg == "take.csv, line 3, column 4 (y): '?' is not a number"


def test_binary_files(tmp_path):
    msg = fails(tmp_path, b"\x89PNG\r\n\x1a\n" + bytes(range(256)) * 4, name="face.png")
    assert "PNG image" in msg
    msg = fails(tmp_path, bytes([0, 1, 2, 3, 250, 251, 252]) * 100, name="blob.csv")
    assert "binary data starting 00 01 02 03" in msg
    msg = fails(tmp_path, b"PK\x03\x04" + b"\x00" * 100, name="book.xlsx")
    assert "ZIP archive" in msg and "export it as CSV" in msg


def test_text_then_binary(tmp_path):
    msg = fails(tmp_path, b"Frame,A_X,A_Y\n0,1,2\n1,\x00\x01,2\n")
    assert "byte 0x00 on line 3" in msg and "not a text file" in msg
    rows = "".join(f"{i},{i}.25,{i}.5\n" for i in range(8000)).encode()  # past the sniffed head
    msg = fails(tmp_path, b"Frame,A_X,A_Y\n" + rows + b"8000,\x00,1\n", name="long.csv")
    assert "line 8002" in msg and "not a text file" in msg


def test_other_text_formats_are_named(tmp_path):
    # TRC and Motive CSV have their own readers (test_trc.py, test_motive.py): they report these.
    msg = fails(tmp_path, "PathFileType\t4\t(X/Y/Z)\tballet.trc\n", name="ballet.trc")
    assert "line 2 should hold the header keys" in msg
    msg = fails(tmp_path, "Format Version,1.21,Take Name,x\n\nType,Marker\n", name="motive.csv")
    assert "no 'Frame,Time,...' line" in msg
    msg = fails(tmp_path, "hello world\nthis is prose\n", name="notes.txt")
    assert "text starting 'hello world'" in msg


def test_missing_file_and_folder(tmp_path):
    missing = tmp_path / "nope.csv"
    with pytest.raises(FaceLBSError) as info:
        load_track(missing)
    assert str(missing) in str(info.value) and "not found" in str(info.value)
    with pytest.raises(FaceLBSError) as info:
        load_track(tmp_path)
    assert "folder" in str(info.value) and str(tmp_path) in str(info.value)


def test_bad_options_are_programming_errors(tmp_path):
    p = write(tmp_path, "Frame,A_X,A_Y\n0,1,2\n")
    for kw in (
        {"default_rate": 0},
        {"default_rate": math.nan},
        {"default_rate": "30"},
        {"units": "inches"},
        {"up_axis": "X"},
        {"delimiter": ",,"},
    ):
        with pytest.raises(ValueError):
            load_track(p, **kw)
    with pytest.raises(TypeError):
        load_track(p, colour="red")


def test_explicit_delimiter(tmp_path):
    p = write(tmp_path, "Frame|A_X|A_Y\n0|1|2\n")
    t = load_track(p, delimiter="|")
    np.testing.assert_array_equal(t.positions[0, 0], [1, 2])


def test_mutated_bytes_only_give_track_format_errors(tmp_path):
    """Random damage to a valid file: it loads or fails with a message, never another exception."""
    good = (
        "Frame,Time,Jaw_X,Jaw_Y,Jaw_Z,Lip_X,Lip_Y,Lip_Z\n"
        + "".join(f"{i},{i / 60:.4f},{i}.5,-{i},1e-2,,{i},3\n" for i in range(12))
    ).encode()
    rng = np.random.default_rng(1234)
    alphabet = np.frombuffer(b',;\t\n\r"\x00 .-eE0123456789abcXYZ_\xff\xc3', dtype=np.uint8)
    outcomes = {"ok": 0, "error": 0}
    for k in range(400):
        data = bytearray(good)
        for _ in range(int(rng.integers(1, 4))):
            op, pos = int(rng.integers(3)), int(rng.integers(len(data)))
            if op == 0:
                data[pos] = int(rng.choice(alphabet))
            elif op == 1:
                del data[pos : pos + int(rng.integers(1, 30))]
            else:
                data[pos:pos] = bytes(rng.choice(alphabet, int(rng.integers(1, 4))))
        p = tmp_path / f"m{k}.csv"
        p.write_bytes(bytes(data))
        try:
            t = load_track(p)
        except TrackFormatError as e:
            assert str(e).startswith(f"m{k}.csv") and "unexpected" not in str(e), str(e)
            outcomes["error"] += 1
        else:
            assert t.positions.ndim == 3 and t.positions.shape[1] == len(t.names) and t.rate > 0
            outcomes["ok"] += 1
    assert outcomes["ok"] > 10 and outcomes["error"] > 100, outcomes


# ---------------------------------------------------------------- registry


def test_registry_dispatches_on_content(tmp_path, monkeypatch):
    names = [r.name for r in readers.readers()]
    assert names[-1] == "csv" and {"c3d", "trc", "motive"} <= set(names)  # the generic table is tried last
    p = write(tmp_path, "MAGIC1\nwhatever\n", name="x.csv")
    with pytest.raises(TrackFormatError):
        load_track(p)

    def load_magic(path, *, default_rate=None, scale=1.0):
        return Track(names=["m"], positions=np.full((2, 1, 3), scale), rate=default_rate or 10.0)

    magic = readers.Reader(
        name="magic",
        description="magic test format",
        extensions=(".mg",),
        sniff=lambda head, path: head.startswith(b"MAGIC1"),
        load=load_magic,
        priority=10,
    )
    monkeypatch.setattr(readers, "_REGISTRY", list(readers._REGISTRY))
    readers.register(magic)
    order = readers.readers()
    assert magic in order and order.index(magic) < order.index(readers.find_reader(b"Frame,A_X\n"))
    assert readers.find_reader(b"MAGIC1\nwhatever\n") is magic
    t = load_track(p, default_rate=5.0, scale=2.0, units="mm")
    assert t.rate == 5.0 and t.positions[0, 0, 0] == 2.0 and t.units == "mm"
    assert t.format == "magic" and t.source == str(p)
    csv_file = write(tmp_path, "Frame,A_X,A_Y\n0,1,2\n", name="plain.csv")
    assert load_track(csv_file).format == "csv"


def test_safety_net_reports_reader_bugs_as_format_errors(tmp_path, monkeypatch):
    def broken(path, *, default_rate=None):
        raise IndexError("list index out of range")

    monkeypatch.setattr(
        readers, "_REGISTRY", [readers.Reader("broken", "broken format", (), lambda h, p: True, broken)]
    )
    with pytest.raises(TrackFormatError) as info:
        load_track(write(tmp_path, "x,y\n"))
    assert "take.csv" in str(info.value) and "IndexError" in str(info.value)


def test_parse_text_directly():
    t = csv_tracks.parse_text("Frame,A_X,A_Y\n0,1,2\n", "mem.csv", default_rate=10)
    assert t.rate == 10.0 and t.source == "mem.csv"
    with pytest.raises(TrackFormatError, match=r"^mem.csv, line 2"):
        csv_tracks.parse_text("Frame,A_X,A_Y\n0,1\n", "mem.csv")


def test_readers_work_without_bpy(shared_data, tmp_path):
    """Import and read in a fresh interpreter where `import bpy` fails."""
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    path = shared_data / "face_mocap" / "AnimFace_EyebrowsMoCap_41markers_60Hz.csv"
    code = (
        "import sys\n"
        "class Block:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name == 'bpy' or name.startswith('bpy.'):\n"
        "            raise ImportError('bpy blocked')\n"
        "sys.meta_path.insert(0, Block())\n"
        f"sys.path.insert(0, {root!r})\n"
        "from addon.core.track import load_track\n"
        f"t = load_track({str(path)!r})\n"
        "assert 'bpy' not in sys.modules\n"
        "print(t.n_markers, t.n_frames, t.rate)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["41", "902", "60.0"]


def test_first_repeat_in_the_file_is_reported(tmp_path):
    msg = fails(tmp_path, "Frame,A_X,A_Y\n5,1,2\n1,1,2\n1,1,2\n5,1,2\n")
    assert "line 4, column 1 (Frame): frame 1 appears twice (first on line 3)" in msg
    msg = fails(tmp_path, "frame,marker,x,y\n5,B,1,2\n1,A,1,2\n1,A,1,2\n5,B,1,2\n", name="long.csv")
    assert "line 4, frame 1, marker 'A'" in msg
