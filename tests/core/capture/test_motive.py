"""The OptiTrack Motive CSV reader (pure Python, no bpy)."""

import csv
import tracemalloc

import numpy as np
import pytest
from filehelpers import format_error, write_file

from addon.core.capture import readers
from addon.core.capture.readers import motive
from addon.core.errors import TrackFormatError
from addon.core.track import Track, load_track

TAKE = "hmv-s16_sample_optitrack_take_v1.21.csv"
# Labelled markers of the real take, in file order: the rigid body's three solved marker
# positions ('Rigid Body Marker') and the three measured ones ('Marker').
TAKE_LABELLED = [
    "Rigid Body 1_1",
    "Rigid Body 1_2",
    "Rigid Body 1_3",
    "Rigid Body 1:Marker1",
    "Rigid Body 1:Marker2",
    "Rigid Body 1:Marker3",
]
TAKE_ALL = [
    "Rigid Body 1_1",
    "Rigid Body 1_2",
    "Rigid Body 1_3",
    "Unlabeled:108",
    "Unlabeled:110",
    "Unlabeled:111",
    "Rigid Body 1:Marker1",
    "Rigid Body 1:Marker2",
    "Rigid Body 1:Marker3",
    "Unlabeled:105",
    "Unlabeled:107",
    "Unlabeled:106",
]

META = {
    "Take Name": "T1",
    "Take Notes": "",
    "Capture Frame Rate": "240.000000",
    "Export Frame Rate": "120.000000",
    "Total Frames in Take": "3",
    "Total Exported Frames": "3",
    "Rotation Type": "Quaternion",
    "Length Units": "Millimeters",
    "Coordinate Space": "Global",
}
# (type, name, id, kind, axis) per column after Frame and Time.
COLS = (
    [("Rigid Body", "Head", "1", "Rotation", a) for a in "XYZW"]
    + [("Rigid Body", "Head", "1", "Position", a) for a in "XYZ"]
    + [("Rigid Body", "Head", "1", "Mean Marker Error", "")]
    + [("Rigid Body Marker", "Head:Marker1", "1", "Position", a) for a in "XYZ"]
    + [("Rigid Body Marker", "Head:Marker1", "1", "Marker Quality", "")]
    + [("Marker", "Head:Marker1", "2", "Position", a) for a in "XYZ"]
    + [("Marker", "Jaw", "3", "Position", a) for a in "XYZ"]
    + [("Marker", "Unlabeled 1000", "4", "Position", a) for a in "XYZ"]
)


def motive_text(
    cols=COLS, rows=None, *, version="1.23", meta=None, labelled=True, parent=False, time="Time (Seconds)", nl="\n"
):
    meta = dict(META if meta is None else meta)
    head = ",".join([f"Format Version,{version}"] + [f"{k},{v}" for k, v in meta.items()])
    if rows is None:
        rows = [[f"{k}.{c:02d}" for c in range(len(cols))] for k in range(3)]
    desc = [("Type", [c[0] for c in cols]), ("Name", [c[1] for c in cols]), ("ID", [c[2] for c in cols])]
    if parent:
        desc.append(("Parent", ["" for _ in cols]))
    lines = [head, ""]
    for label, cells in desc:
        lines.append(("," + label if labelled else ",") + "," + ",".join(cells))
    lines.append(",," + ",".join(c[3] for c in cols))
    lines.append(f"Frame,{time}," + ",".join(c[4] for c in cols))
    for k, row in enumerate(rows):
        lines.append(f"{k},{k / 120:.6f}," + ",".join("" if v is None else str(v) for v in row))
    return nl.join(lines) + nl


def write(tmp_path, text, name="take.csv"):
    return write_file(tmp_path, text, name)


def fails(tmp_path, text, name="take.csv", **kw):
    return format_error(tmp_path, text, name, **kw)


# ---------------------------------------------------------------- the real Motive 1.21 export


def _raw_take(path):
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    types, names, kinds, axes, body = rows[2], rows[3], rows[5], rows[6], rows[7:]
    return types, names, kinds, axes, body


def test_real_take_labelled(shared_data):
    path = shared_data / "motive_csv" / TAKE
    t = load_track(path)
    assert isinstance(t, Track) and t.format == "motive" and t.source == str(path)
    assert t.names == TAKE_LABELLED
    assert t.positions.shape == (250, 6, 3)
    assert t.rate == 120.0 and t.rate_from_file and t.first_frame == 0
    assert t.units == "m" and t.up_axis == "Y"
    assert t.gap_fraction == 0.0 and np.isfinite(t.positions).all()
    assert t.warnings == [
        "left out 6 unlabeled markers (Unlabeled:108, Unlabeled:110, Unlabeled:111, "
        "Unlabeled:105, ...); include_unlabeled=True keeps them"
    ]
    assert "Rigid Body 1" not in t.names  # the body's own pose is not a marker

    # Cells copied from the raw text: frame 0 of Rigid Body 1_1 and frame 249 of Rigid Body 1:Marker3.
    np.testing.assert_array_equal(t.positions[0, 0], (0.009986, 0.019136, 0.009807))
    types, names, kinds, axes, body = _raw_take(path)
    # Every marker column against an independent parse of the raw text.
    for k, nm in enumerate(t.names):
        cols = [c for c in range(len(names)) if names[c] == nm and kinds[c] == "Position"]
        assert [axes[c] for c in cols] == ["X", "Y", "Z"]
        raw = np.array([[float(r[c]) for c in cols] for r in body])
        np.testing.assert_array_equal(t.positions[:, k], raw)
    assert [int(r[0]) for r in body] == list(range(250))


def test_real_take_with_unlabeled(shared_data):
    t = load_track(shared_data / "motive_csv" / TAKE, include_unlabeled=True)
    assert t.names == TAKE_ALL and t.positions.shape == (250, 12, 3) and t.warnings == []
    assert int(np.isnan(t.positions).sum()) == 2250  # the file's blank (occluded) cells
    gaps = np.isnan(t.positions[..., 0])
    assert gaps.sum(axis=0).tolist() == [0] * 9 + [250] * 3  # 105, 107, 106 never seen
    assert t.gap_fraction == 0.25
    for nm in ("Unlabeled:108", "Unlabeled:110", "Unlabeled:111"):
        assert np.isfinite(t.positions[:, t.names.index(nm)]).all()
    np.testing.assert_array_equal(t.positions[0, t.names.index("Unlabeled:108")], (-0.724127, 0.716956, 2.824065))


# ---------------------------------------------------------------- synthetic exports


def test_format_1_23_labelled_rows_and_name_clash(tmp_path):
    t = load_track(write(tmp_path, motive_text(parent=True), name="take.txt"))
    assert t.format == "motive"
    # The rigid body's solved marker shares its name with the measured one in 1.23 exports.
    assert t.names == ["Head:Marker1 (rigid body)", "Head:Marker1", "Jaw"]
    assert t.units == "mm" and t.rate == 120.0 and t.up_axis == "Y"
    # Columns (after Frame, Time): RB 0-7, RB marker 8-10 (+11 quality), marker 12-14, Jaw 15-17.
    np.testing.assert_array_equal(t.positions[2, 0], [2.08, 2.09, 2.10])
    np.testing.assert_array_equal(t.positions[1, 2], [1.15, 1.16, 1.17])
    assert t.warnings == ["left out 1 unlabeled markers (Unlabeled 1000); include_unlabeled=True keeps them"]
    t = load_track(write(tmp_path, motive_text()), include_unlabeled=True)
    assert t.names[-1] == "Unlabeled 1000" and t.warnings == []


def test_format_1_1x_without_units_or_export_rate(tmp_path):
    meta = {"Take Name": "old", "Capture Frame Rate": "100.000000", "Total Frames in Take": "3"}
    t = load_track(write(tmp_path, motive_text(version="1.10", meta=meta, labelled=False, time="Time")))
    assert t.rate == 100.0 and t.units == "unknown" and t.n_markers == 3
    assert any("no Length Units" in w for w in t.warnings)
    assert load_track(write(tmp_path, motive_text(meta={"Length Units": "Centimeters"}))).units == "cm"
    t = load_track(write(tmp_path, motive_text(meta={"Length Units": "Meters"})))
    assert t.rate == 120.0 and t.rate_from_file and any("rate comes from the Time column" in w for w in t.warnings)
    t = load_track(write(tmp_path, motive_text(meta={"Length Units": "Furlongs"}, version="2.0")))
    assert any("unknown Length Units 'Furlongs'" in w for w in t.warnings)
    assert any("format version '2.0'" in w for w in t.warnings)


def test_blank_cells_and_short_rows_are_gaps(tmp_path):
    n = len(COLS)
    rows = [["1"] * n, ["1"] * n, ["1"] * n]
    rows[0][15:18] = [None, None, None]  # Jaw occluded in frame 0
    rows[1][13] = None  # one axis of Head:Marker1: the sample is a gap
    rows[2] = rows[2][:12]  # ends before the measured markers
    t = load_track(write(tmp_path, motive_text(rows=rows, meta={"Length Units": "Meters", "Export Frame Rate": "60"})))
    gap = np.isnan(t.positions[..., 0]).tolist()
    assert gap == [[False, False, True], [False, True, False], [False, True, True]]
    assert any("1 rows end early" in w for w in t.warnings)
    assert any("1 samples had some but not all" in w for w in t.warnings)


def test_claims_checked_not_trusted(tmp_path):
    meta = dict(META, **{"Total Exported Frames": "4000000000"})
    p = write(tmp_path, motive_text(meta=meta))
    tracemalloc.start()
    try:
        t = load_track(p)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert t.n_frames == 3 and peak < 1_000_000
    assert any(
        "Total Exported Frames 4000000000 but the file has 3 frame rows: it may be cut short" in w for w in t.warnings
    )


def test_local_space_and_unknown_types_warn(tmp_path):
    cols = COLS + [("Gizmo", "G", "9", "Position", "X")]
    rows = [["1"] * len(cols)] * 3
    t = load_track(write(tmp_path, motive_text(cols, rows, meta=dict(META, **{"Coordinate Space": "Local"}))))
    assert any("Coordinate Space is Local" in w for w in t.warnings)
    assert any("ignored columns of unknown type 'Gizmo' (column 24)" in w for w in t.warnings)


def test_sniff_and_options(tmp_path):
    assert motive.sniff(motive_text().encode()) and not motive.sniff(b"Frame,A_X,A_Y\n0,1,2\n")
    assert readers.find_reader(motive_text().encode()).name == "motive"
    p = write(tmp_path, motive_text())
    with pytest.raises(ValueError):
        load_track(p, include_unlabeled="yes")
    with pytest.raises(TypeError):
        load_track(p, delimiter=";")  # a CSV option, not a Motive one
    assert load_track(write(tmp_path, motive_text(nl="\r\n"))).n_frames == 3
    assert load_track(write(tmp_path, b"\xef\xbb\xbf" + motive_text().encode())).n_markers == 3


def _bad(cols=COLS, rows=None, **kw):
    return motive_text(cols, rows, **kw)


N = len(COLS)
BAD = [
    ("Format Version,1.21\n\n,,Marker\n", "line 1", "no 'Frame,Time,...' line in lines 2-4"),
    (_bad().replace("Frame,Time (Seconds)", "Frame,Clock"), "line 7, column 2", "should be Time, not 'Clock'"),
    (
        _bad(meta=dict(META, **{"Export Frame Rate": "fast"})),
        "line 1, column 10 (Export Frame Rate)",
        "Export Frame Rate 'fast' is not a number",
    ),
    (_bad(meta=dict(META, **{"Export Frame Rate": "0"})), "line 1, column 10 (Export Frame Rate)", "positive"),
    (
        _bad(meta=dict(META, **{"Total Exported Frames": "-3"})),
        "line 1, column 14 (Total Exported Frames)",
        "whole number",
    ),
    (_bad(rows=[["1"] * 16 + ["abc"] + ["1"]] + [["1"] * N] * 2), "line 8, column 19 (Jaw Y)", "'abc' is not a number"),
    (
        _bad(rows=[["1"] * 16 + ["-inf"] + ["1"]] + [["1"] * N] * 2),
        "line 8, column 19 (Jaw Y)",
        "'-inf' is not a finite number",
    ),
    (_bad(COLS[:-4], [["1"] * (N - 4)] * 3), "line 7, column 18", "Marker 'Jaw' has no Z position column"),
    (
        _bad(COLS + [("Marker", "Jaw", "3", "Position", "X")], [["1"] * (N + 1)] * 3),
        "line 7, column 24",
        "Marker 'Jaw' has a second X column (the first is column 18)",
    ),
    (
        _bad(COLS[:15] + [("Marker", "", "3", "Position", a) for a in "XYZ"], [["1"] * 18] * 3),
        "line 4, column 18",
        "the Marker in this column has no name",
    ),
    (
        _bad(COLS[:8] + COLS[-3:], [["1"] * 11] * 3),
        "line 3",
        "only 1 unlabeled markers (include_unlabeled=True reads them)",
    ),
    (_bad(COLS[:8], [["1"] * 8] * 3), "line 3", "no Marker or Rigid Body Marker position columns"),
    ("Format Version,1.21\n\nFrame,Time,X\n0,0,1\n", "line 3", "no Type row above the Frame line"),
    ("Format Version,1.21\n\n,,a\n,,b\n,,c\n,,d\n,,e\n,,Position\nFrame,Time,X\n", "line 7", "one row too many"),
    (_bad(rows=[["1"] * N] * 2 + [["1"] * N + ["", "5"]]), "line 10, column 25", "'5' is past the last column"),
    (_bad(rows=[]), "line 7", "no frames after the header"),
    (
        _bad().replace("\n2,0.016667,", "\n1,0.016667,"),
        "line 10, column 1 (Frame)",
        "frame 1 appears twice (first on line 9)",
    ),
    (
        _bad().replace("\n2,0.016667,", "\n900,0.016667,"),
        "line 10, column 1 (Frame)",
        "frame numbers jump from 1 (line 9) to 900",
    ),
    (_bad().replace("\n2,0.016667,", "\n,0.016667,"), "line 10, column 1 (Frame)", "the frame number is blank"),
    (_bad().replace(",Type,", ",type,").replace(",Name,", ",TYPE,"), "line 4", "a second Type row"),
]


@pytest.mark.parametrize("text, where, what", BAD)
def test_malformed(tmp_path, text, where, what):
    msg = fails(tmp_path, text)
    assert msg.startswith(f"take.csv, {where}: "), msg
    assert what in msg, msg


def test_parse_text_needs_the_format_line():
    with pytest.raises(TrackFormatError) as info:
        motive.parse_text("Frame,Time,A_X\n", "x.csv")
    assert str(info.value) == "x.csv, line 1: a Motive CSV export starts with 'Format Version', not 'Frame,Time,A_X'"
