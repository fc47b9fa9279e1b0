"""Marker -> feature point mappings: files, presets, applying them, guessing them from names."""

import json

import pytest

from addon.core import FaceLBSError
from addon.core.capture import mapping as MP
from addon.core.capture.sample import FACE_MARKERS_33, side
from addon.core.track import load_track

ANIMFACE = "face_mocap/AnimFace_CheeksMoCap_41markers_60Hz.csv"


def _write(tmp_path, text, name="map.json"):
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


def _doc(**extra):
    d = {
        "format": "facelbs-mapping",
        "version": 1,
        "name": "test",
        "mapping": {"LBrowIn": "Brow_L_In", "Jaw-R": "Jaw_R"},
    }
    d.update(extra)
    return d


# ---------------------------------------------------------------- files


def test_round_trip(tmp_path):
    p = tmp_path / "m.json"
    MP.save_mapping(
        {"LBrowIn": "Brow_L_In", "Jaw-R": "Jaw_R", "Nöse": "Nose_Tip"},
        p,
        name="mine",
        layout=FACE_MARKERS_33,
        stable=["ForeHead_M", "Nose_Bridge"],
    )
    doc = MP.load_mapping(p)
    assert doc == {
        "format": "facelbs-mapping",
        "version": 1,
        "name": "mine",
        "mapping": {"LBrowIn": "Brow_L_In", "Jaw-R": "Jaw_R", "Nöse": "Nose_Tip"},
        "layout": list(FACE_MARKERS_33),
        "stable": ["ForeHead_M", "Nose_Bridge"],
    }
    # Saving what was loaded gives the same file, byte for byte.
    q = tmp_path / "again.json"
    MP.save_mapping(doc, q)
    assert q.read_bytes() == p.read_bytes()
    assert not list(tmp_path.glob("*.tmp"))
    # Optional keys stay optional.
    MP.save_mapping({"a": "b"}, q)
    assert MP.load_mapping(q) == {"format": "facelbs-mapping", "version": 1, "name": "", "mapping": {"a": "b"}}


def test_bad_json_says_line_and_column(tmp_path):
    text = '{\n  "format": "facelbs-mapping",\n  "version": 1,\n  "mapping": {"a": "b",}\n}\n'
    with pytest.raises(FaceLBSError) as e:
        MP.load_mapping(_write(tmp_path, text))
    err = e.value
    assert err.path.endswith("map.json") and err.line == 4 and err.column == 24
    assert str(err).startswith("map.json, line 4, column 24: not valid JSON")


def test_unknown_key_is_refused_where_it_is(tmp_path):
    text = json.dumps(_doc(), indent=2)[:-2] + ',\n  "stabel": ["Nose_Bridge"]\n}'
    with pytest.raises(
        FaceLBSError,
        match=r"map.json, line 9, column 3: unknown key 'stabel' \(did you mean "
        r"'stable'\?\)",
    ):
        MP.load_mapping(_write(tmp_path, text))
    with pytest.raises(FaceLBSError, match="unknown key 'colour'; known keys: format, version"):
        MP.load_mapping(_write(tmp_path, json.dumps(_doc(colour="red"))))


@pytest.mark.parametrize(
    "change, message",
    [
        ({"format": "other"}, "'format' is 'other', not 'facelbs-mapping'"),
        ({"version": 2}, "version 2 is newer than this FaceLBS reads"),
        ({"version": "1"}, "'version' must be a whole number"),
        ({"name": 3}, "'name' must be text"),
        ({"mapping": ["a"]}, "'mapping' must be an object"),
        ({"mapping": {"a": ""}}, "marker 'a': the feature point name must be non-empty"),
        ({"mapping": {"a": 5}}, "marker 'a': the feature point name must be non-empty text, got 5"),
        ({"mapping": {"a": "X", "b": "X"}}, "marker 'b': markers 'a' and 'b' both map to 'X'"),
        ({"layout": ["Brow_L_In"]}, "marker 'Jaw-R': maps to 'Jaw_R', which is not in the file's 'layout'"),
        ({"layout": ["A", "A"]}, "'layout' lists 'A' twice"),
        ({"stable": ["Chin_M"]}, "stable name 'Chin_M' is not in the mapping's feature point names"),
        ({"stable": "Jaw_R"}, "'stable' must be a list of non-empty names"),
    ],
)
def test_bad_content(tmp_path, change, message):
    text = json.dumps(_doc(**change), indent=2)
    with pytest.raises(FaceLBSError, match=message) as e:
        MP.load_mapping(_write(tmp_path, text))
    assert e.value.path.endswith("map.json")


def test_error_points_at_the_offending_entry(tmp_path):
    text = json.dumps(_doc(mapping={"a": "X", "b": "Y", "c": "X"}), indent=2)
    with pytest.raises(FaceLBSError) as e:
        MP.load_mapping(_write(tmp_path, text))
    assert e.value.line == text.splitlines().index('    "c": "X"') + 1
    assert e.value.marker == "c"


def test_missing_key_duplicate_key_not_an_object_empty_missing_file(tmp_path):
    with pytest.raises(FaceLBSError, match="the key 'mapping' is missing"):
        MP.load_mapping(_write(tmp_path, '{"format": "facelbs-mapping", "version": 1}'))
    with pytest.raises(FaceLBSError, match="line 3, column 3: the key 'a' appears twice"):
        MP.load_mapping(
            _write(tmp_path, '{"format": "facelbs-mapping", "version": 1, "mapping": {\n  "a": "X",\n  "a": "Y"}}')
        )
    with pytest.raises(FaceLBSError, match="one JSON object, not a list"):
        MP.load_mapping(_write(tmp_path, "[1, 2]"))
    with pytest.raises(FaceLBSError, match="empty"):
        MP.load_mapping(_write(tmp_path, "  \n"))
    with pytest.raises(FaceLBSError, match="nope.json: no such mapping file"):
        MP.load_mapping(tmp_path / "nope.json")
    with pytest.raises(FaceLBSError, match="folder"):
        MP.load_mapping(tmp_path)
    p = tmp_path / "latin1.json"
    p.write_bytes(b'{"format": "facelbs-mapping",\n "name": "caf\xe9"}')
    with pytest.raises(FaceLBSError, match="line 2: not UTF-8"):
        MP.load_mapping(p)


def test_save_refuses_what_load_would_refuse(tmp_path):
    with pytest.raises(FaceLBSError, match="both map to 'X'"):
        MP.save_mapping({"a": "X", "b": "X"}, tmp_path / "m.json")
    with pytest.raises(FaceLBSError, match="cannot write"):
        MP.save_mapping({"a": "X"}, tmp_path / "no" / "dir" / "m.json")
    assert not (tmp_path / "m.json").exists()


# ---------------------------------------------------------------- applying


def test_apply_mapping_order_none_and_prefixes():
    m = {"LBrowIn": "Brow_L_In", "Jaw-R": "Jaw_R", "Face:Chin": "Chin_M"}
    names = ["Jaw-R", "Other", "Actor1:LBrowIn", "Chin"]
    assert MP.apply_mapping(names, m) == ["Jaw_R", None, "Brow_L_In", "Chin_M"]
    # A document works as well as the plain dict.
    assert MP.apply_mapping(names, _doc()) == ["Jaw_R", None, "Brow_L_In", None]
    with pytest.raises(FaceLBSError, match="marker 'B:LBrowIn': markers 'A:LBrowIn' and 'B:LBrowIn' both map"):
        MP.apply_mapping(["A:LBrowIn", "B:LBrowIn"], m)


def test_auto_mapping_uses_name_matching_and_a_base():
    names = ["Subject:LBrow_In", "brow-m", "JAW_R", "Jaw_L", "Blob"]
    got = MP.auto_mapping(names, FACE_MARKERS_33)
    assert got == {"Subject:LBrow_In": "Brow_L_In", "brow-m": "Brow_M", "JAW_R": "Jaw_R", "Jaw_L": "Jaw_L"}
    # A base mapping takes precedence, and its targets are not offered to the name matcher again.
    got = MP.auto_mapping(names, FACE_MARKERS_33, base={"Blob": "Nose_Tip", "Jaw_L": "Chin_L"})
    assert got["Blob"] == "Nose_Tip" and got["Jaw_L"] == "Chin_L" and got["JAW_R"] == "Jaw_R"
    assert len(set(got.values())) == len(got)


# ---------------------------------------------------------------- presets


def test_presets_ship_inside_the_package():
    assert MP.PRESETS_DIR.parent.name == "capture" and MP.PRESETS_DIR.parent.parent.name == "core"
    assert {"optitrack_face_33", "animface_41"} <= set(MP.list_presets())
    for name in MP.list_presets():
        doc = MP.load_preset(name)  # every shipped preset loads cleanly
        assert doc["name"]
    assert MP.preset_path("optitrack_face_33.json") == MP.preset_path("optitrack_face_33")
    with pytest.raises(FaceLBSError, match="no mapping preset 'nope'; presets: .*optitrack_face_33"):
        MP.preset_path("nope")
    with pytest.raises(FaceLBSError, match="no mapping preset"):
        MP.preset_path("../core/presets/optitrack_face_33")


def test_optitrack_33_preset_is_the_sample_layout():
    doc = MP.load_preset("optitrack_face_33")
    assert doc["layout"] == list(FACE_MARKERS_33)
    assert MP.apply_mapping(FACE_MARKERS_33, doc) == list(FACE_MARKERS_33)
    assert MP.stable_markers(FACE_MARKERS_33, doc) == ["ForeHead_L", "ForeHead_M", "ForeHead_R", "Nose_Bridge"]
    # Prefixed capture names (Motive's 'Face:Brow_L_In') resolve too.
    assert MP.apply_mapping(["Face:" + n for n in FACE_MARKERS_33], doc) == list(FACE_MARKERS_33)


def test_real_animface_names_against_the_33_layout(shared_data):
    tr = load_track(shared_data / ANIMFACE)
    assert tr.n_markers == 41
    # Names alone: only the three forehead markers are spelled the same way in both layouts.
    auto = MP.auto_mapping(tr.names, FACE_MARKERS_33)
    assert auto == {"ForeHead_M": "ForeHead_M", "ForeHead_L": "ForeHead_L", "ForeHead_R": "ForeHead_R"}
    # The shipped AnimFace preset covers the whole 33 layout; 8 eye-corner/outer-cheek markers stay out.
    doc = MP.load_preset("animface_41")
    got = MP.apply_mapping(tr.names, doc)
    mapped = [t for t in got if t is not None]
    assert sorted(mapped) == sorted(FACE_MARKERS_33)
    assert sorted(n for n, t in zip(tr.names, got) if t is None) == sorted(
        [
            "Leye_Up",
            "Leye_Inside",
            "Leye_Outside",
            "Reye_Up",
            "Reye_Inside",
            "Reye_Outside",
            "Lcheek_Outside",
            "Rcheek_Outside",
        ]
    )
    # And the preset agrees with the capture's geometry: the face looks along +Z with Y up, so the
    # character's left is +X; every *_L target sits left of its *_R twin, and above/below hold.
    p = dict(zip(tr.names, tr.positions[0]))
    at = {t: p[n] for n, t in zip(tr.names, got) if t is not None}
    lefts = [t for t in FACE_MARKERS_33 if side(t) == 1]
    assert len(lefts) == 13
    for t in lefts:
        twin = "_".join("R" if part == "L" else part for part in t.split("_"))
        assert at[t][0] > at[twin][0], t
    assert (
        at["ForeHead_M"][1]
        > at["Brow_M"][1]
        > at["Nose_Tip"][1]
        > at["Lip_Upper_M"][1]
        > at["Lip_Lower_M"][1]
        > at["Chin_M"][1]
    )
    assert MP.stable_markers(tr.names, doc) == ["ForeHead_M", "ForeHead_L", "ForeHead_R", "NoseTop"]
