"""Marker -> feature point mappings in Blender (mapping_ui): the face's pairs, guessing them, JSON files and
the shipped presets, renaming a take to its feature points, the sub-panel; headless."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from blhelpers import activate, evaluated_coords, write_wide_csv  # noqa: E402
from test_retarget2d import (  # noqa: E402
    NAMES,
    add_feature_points,
    animface_names,
    generic_take,
    import_2d,
    layout_take,
    make_head,
    to_pixels,
)

from addon.blender import anim, mapping_ui, pipeline, retarget2d  # noqa: E402
from addon.core.capture import mapping, sample  # noqa: E402

OPERATORS = [c for c in mapping_ui.CLASSES if issubclass(c, bpy.types.Operator)]


def renamed(name):
    """A capture's own spelling of a layout name: 'Brow_L_In' -> 'Actor:LBrow_In', 'Brow_M' -> 'Actor:brow_m'."""
    parts = name.split("_")
    side = [p for p in parts if p in ("L", "R")]
    rest = "_".join(p for p in parts if p not in ("L", "R"))
    return f"Actor:{side[0]}{rest}" if side else f"Actor:{name.lower()}"


def stripped(name):
    return name.split(":", 1)[1]


def import_3d(tmp_path, ob, names, pos, name="take3d"):
    csv = write_wide_csv(tmp_path / f"{name}.csv", names, pos, rate=30.0)
    activate(ob)
    assert bpy.ops.facelbs.import_track(filepath=str(csv), align="NONE", stabilize=False, reduce_keys=False) == {
        "FINISHED"
    }
    return csv


def pairs_of(ob):
    return [(p.marker, p.feature_point) for p in ob.facelbs_mapping.pairs]


def set_pairs(ob, items):
    mapping_ui.set_pairs(ob.facelbs_mapping, items)


# ---------------------------------------------------------------- registration and UI


def test_registered(scene):
    assert isinstance(bpy.types.Object.bl_rna.properties["facelbs_mapping"], bpy.types.PointerProperty)
    ob = make_head(scene)
    pg = ob.facelbs_mapping
    assert (pg.depth_2d, pg.view_axis, pg.y_down, pg.stable, len(pg.pairs)) == ("SURFACE", "-Y", False, "", 0)
    assert bpy.types.FACELBS_PT_mapping.bl_parent_id == "FACELBS_PT_main"
    assert hasattr(bpy.types, "FACELBS_UL_mapping")
    assert {c.bl_idname for c in OPERATORS} == {
        "facelbs.mapping_auto",
        "facelbs.mapping_load",
        "facelbs.mapping_save",
        "facelbs.mapping_apply",
    }
    for cls in OPERATORS:
        assert {"REGISTER", "UNDO"} <= set(cls.bl_options)
        assert getattr(bpy.ops.facelbs, cls.bl_idname.split(".")[1]).get_rna_type() is not None
    presets = mapping.list_presets()
    assert "optitrack_face_33" in presets
    load = bpy.ops.facelbs.mapping_load.get_rna_type().properties["preset"]
    assert [i.identifier for i in load.enum_items] == ["FILE"] + presets
    auto = bpy.ops.facelbs.mapping_auto.get_rna_type().properties["source"]
    assert [i.identifier for i in auto.enum_items] == ["FEATURE_POINTS"] + presets


class _Layout:
    """Stands in for a UILayout: checks that every property and operator the panel names exists."""

    def __init__(self, log):
        object.__setattr__(self, "log", log)

    def __setattr__(self, key, value):
        self.log.append(("set", key, value))

    def _sub(self, *args, **kw):
        return _Layout(self.log)

    column = row = box = _sub

    def label(self, text="", **kw):
        self.log.append(("label", text))

    def separator(self, **kw):
        pass

    def prop(self, data, name, **kw):
        assert name in data.bl_rna.properties, name
        self.log.append(("prop", name))

    def template_list(self, ul, list_id, data, prop, active_data, active_prop, **kw):
        assert hasattr(bpy.types, ul)
        assert prop in data.bl_rna.properties and active_prop in active_data.bl_rna.properties
        self.log.append(("list", ul))

    @staticmethod
    def _op(idname):
        mod, name = idname.split(".")
        return getattr(getattr(bpy.ops, mod), name).get_rna_type()

    def operator(self, idname, **kw):
        self._op(idname)
        self.log.append(("op", idname))

    def operator_menu_enum(self, idname, prop, **kw):
        assert prop in self._op(idname).properties
        self.log.append(("menu", idname, prop))


def test_panel_and_list_draw(scene, tmp_path):
    ob = make_head(scene)
    neutral, pos, _bvh = generic_take(ob)
    import_3d(tmp_path, ob, NAMES, pos)
    set_pairs(ob, [(NAMES[0], "Brow_M"), ("NotInTake", "Chin_M")])
    log = []
    bpy.types.FACELBS_PT_mapping.draw(SimpleNamespace(layout=_Layout(log)), bpy.context)
    props = {e[1] for e in log if e[0] == "prop"}
    assert {"depth_2d", "view_axis", "y_down", "stable"} <= props
    assert ("list", "FACELBS_UL_mapping") in log
    assert ("menu", "facelbs.mapping_auto", "source") in log and ("menu", "facelbs.mapping_load", "preset") in log
    assert ("op", "facelbs.mapping_save") in log and ("op", "facelbs.mapping_apply") in log
    assert ("label", "Mapping: none") in log
    assert bpy.types.FACELBS_PT_mapping.poll(bpy.context)
    # The list: a marker in the take drawn active, one not in it dimmed.
    pg = ob.facelbs_mapping
    for item, active in zip(pg.pairs, (True, False)):
        row_log = []
        mapping_ui.FACELBS_UL_mapping.draw_item(None, bpy.context, _Layout(row_log), pg, item, 0, pg, "pair_index")
        assert ("set", "active", active) in row_log and ("prop", "feature_point") in row_log
        assert ("label", item.marker) in row_log


# ---------------------------------------------------------------- load and save


def test_load_the_shipped_optitrack_preset(scene):
    ob = make_head(scene)
    assert bpy.ops.facelbs.mapping_load(preset="optitrack_face_33") == {"FINISHED"}
    pg = ob.facelbs_mapping
    assert len(pg.pairs) == 33
    assert pairs_of(ob) == [(n, n) for n in sample.FACE_MARKERS_33]
    assert pg.preset == "OptiTrack-style face, 33 markers"
    assert pg.stable == "ForeHead_L, ForeHead_M, ForeHead_R, Nose_Bridge"
    assert pg.layout.split(", ") == list(sample.FACE_MARKERS_33)
    # Its stable names (feature points) become the take's stable markers at a 2D lift.
    assert retarget2d.settings(ob)["stable"] == pg.stable


def test_save_and_load_round_trip(scene, tmp_path):
    ob = make_head(scene)
    pg = ob.facelbs_mapping
    items = [
        ("LBrowIn", "Brow_L_In"),
        ("RBrowIn", "Brow_R_In"),
        ("Head1", "ForeHead_M"),
        ("Nose1", "Nose_Bridge"),
        ("Ünïcode", "Chin_M"),
        ("Loose", ""),
    ]
    set_pairs(ob, items)
    pg.stable = "Head1, Nose_Bridge"  # a marker name and a feature-point name
    pg.preset = "My capture"
    path = tmp_path / "mine"  # .json is added
    assert bpy.ops.facelbs.mapping_save(filepath=str(path)) == {"FINISHED"}
    saved = tmp_path / "mine.json"
    doc = mapping.load_mapping(saved)
    assert doc["mapping"] == {m: t for m, t in items if t}
    assert doc["name"] == "My capture" and doc["stable"] == ["ForeHead_M", "Nose_Bridge"]
    assert "layout" not in doc
    assert json.loads(saved.read_text(encoding="utf-8"))["format"] == "facelbs-mapping"

    set_pairs(ob, [])
    pg.stable = pg.preset = ""
    assert bpy.ops.facelbs.mapping_load(filepath=str(saved)) == {"FINISHED"}
    assert pairs_of(ob) == [(m, t) for m, t in items if t]
    assert pg.stable == "ForeHead_M, Nose_Bridge" and pg.preset == "My capture"

    # A loaded preset saves with its layout, under another name if given.
    assert bpy.ops.facelbs.mapping_load(preset="animface_41") == {"FINISHED"}
    out = tmp_path / "af.json"
    assert bpy.ops.facelbs.mapping_save(filepath=str(out), mapping_name="AnimFace copy") == {"FINISHED"}
    a, b = mapping.load_mapping(out), mapping.load_preset("animface_41")
    assert a["name"] == "AnimFace copy"
    assert (a["mapping"], a["layout"], a["stable"]) == (b["mapping"], b["layout"], b["stable"])


@pytest.mark.parametrize(
    "text, match",
    [
        (
            '{"format": "facelbs-mapping", "version": 1,\n "mapping": {"A": "B",}}',
            r"bad\.json, line 2, column \d+: not valid JSON",
        ),
        ('{"format": "something", "version": 1, "mapping": {}}', "this is not a FaceLBS mapping file"),
        ('{"format": "facelbs-mapping", "version": 1, "mapping": {"A": "X", "B": "X"}}', "both map to 'X'"),
        ("", "the mapping file is empty"),
    ],
)
def test_bad_file_is_reported(scene, tmp_path, text, match):
    ob = make_head(scene)
    set_pairs(ob, [("Keep", "Me")])
    bad = tmp_path / "bad.json"
    bad.write_text(text, encoding="utf-8")
    with pytest.raises(RuntimeError, match=match):
        bpy.ops.facelbs.mapping_load(filepath=str(bad))
    assert pairs_of(ob) == [("Keep", "Me")]  # nothing changed


def test_missing_file_and_empty_mapping_are_reported(scene, tmp_path):
    ob = make_head(scene)
    with pytest.raises(RuntimeError, match="no such mapping file"):
        bpy.ops.facelbs.mapping_load(filepath=str(tmp_path / "nope.json"))
    with pytest.raises(RuntimeError, match="no mapping file given"):
        bpy.ops.facelbs.mapping_load(filepath="")
    with pytest.raises(RuntimeError, match="the mapping is empty"):
        bpy.ops.facelbs.mapping_save(filepath=str(tmp_path / "empty.json"))
    assert not (tmp_path / "empty.json").exists()
    with pytest.raises(RuntimeError, match="has no FaceLBS track"):
        bpy.ops.facelbs.mapping_auto(source="optitrack_face_33")
    set_pairs(ob, [("A", "B")])
    with pytest.raises(RuntimeError, match="has no FaceLBS track"):
        bpy.ops.facelbs.mapping_apply()
    assert pairs_of(ob) == [("A", "B")]


# ---------------------------------------------------------------- auto mapping


def test_auto_mapping_on_renamed_markers(scene, tmp_path):
    ob = make_head(scene)
    neutral, pos, _bvh = layout_take(ob)
    names = [renamed(n) for n in sample.FACE_MARKERS_33]
    import_3d(tmp_path, ob, names, pos)
    take = pipeline.marker_names(ob)
    assert take == [stripped(n) for n in names]  # the import strips 'Actor:'
    assert bpy.ops.facelbs.mapping_auto(source="optitrack_face_33") == {"FINISHED"}
    assert pairs_of(ob) == list(zip(take, sample.FACE_MARKERS_33))
    pg = ob.facelbs_mapping
    assert pg.stable == "ForeHead_L, ForeHead_M, ForeHead_R, Nose_Bridge"

    # Against the face's feature points: a face whose feature points have the layout's names, and a new
    # capture file (names read from it) with the capture's spelling plus one marker that matches nothing.
    ob2 = make_head(scene, "Head2")
    import_3d(tmp_path, ob2, list(sample.FACE_MARKERS_33), pos, name="layout")
    other = tmp_path / "capture.csv"
    write_wide_csv(other, names + ["Actor:Ear"], np.concatenate([pos, pos[:, :1]], axis=1), rate=30.0)
    activate(ob2)
    assert bpy.ops.facelbs.mapping_auto(source="FEATURE_POINTS", filepath=str(other)) == {"FINISHED"}
    got = dict(pairs_of(ob2))
    assert got.pop("Actor:Ear") == ""
    assert got == dict(zip(names, sample.FACE_MARKERS_33))


def test_2d_import_finds_feature_points_through_the_mapping(scene, tmp_path):
    """The face has feature points with the layout's names; a video's markers have the capture's names."""
    ob = make_head(scene)
    neutral, pos, bvh = layout_take(ob)
    add_feature_points(ob, sample.FACE_MARKERS_33, neutral)
    names = animface_names()
    activate(ob)
    assert bpy.ops.facelbs.mapping_load(preset="animface_41") == {"FINISHED"}
    tr_names = names
    from addon.core.track import Track

    r = retarget2d.lift_details(
        ob, Track(names=tr_names, positions=to_pixels(pos), rate=30.0), 0, mapping=retarget2d.settings(ob)["mapping"]
    )
    assert r.sources == [retarget2d.SOURCE_FEATURE_POINT] * 33
    np.testing.assert_allclose(r.feature_points, neutral, atol=1e-6)  # through float32 matrices
    got = import_2d(tmp_path, ob, names, to_pixels(pos), depth="SURFACE")
    size = float(np.ptp(pos, axis=(0, 1)).max())
    assert np.abs(got - pos).max() / size < 1e-5
    # Now rename the take to the feature points, so a bake uses the layout's names.
    assert bpy.ops.facelbs.mapping_apply() == {"FINISHED"}
    assert pipeline.marker_names(ob) == list(sample.FACE_MARKERS_33)
    np.testing.assert_array_equal(pipeline.sample_markers(ob), got)


# ---------------------------------------------------------------- apply (rename)


def own_fcurve_paths(ob):
    key = ob.data.shape_keys
    return sorted(fc.data_path for fc in anim.fcurves(key) if fc.data_path.startswith('key_blocks["FaceLBS.'))


def baked(tmp_path, ob, names, pos):
    import_3d(tmp_path, ob, names, pos)
    activate(ob)
    assert bpy.ops.facelbs.build_clusters(method="EUCLIDEAN", falloff="PAPER_AXIS") == {"FINISHED"}
    assert bpy.ops.facelbs.bake() == {"FINISHED"}


def test_apply_renames_the_take_everywhere(scene, tmp_path):
    ob = make_head(scene)
    neutral, pos, _bvh = layout_take(ob)
    names = [renamed(n) for n in sample.FACE_MARKERS_33]
    baked(tmp_path, ob, names, pos)
    old = pipeline.marker_names(ob)
    frames = pipeline.bake_frames(ob)
    k = int(np.argmax(np.abs(pos - pos[0]).sum(axis=(1, 2))))
    before = evaluated_coords(ob, frames[k])
    markers_before = pipeline.sample_markers(ob)
    n_keys = len(ob.data.shape_keys.key_blocks)
    paths_before = own_fcurve_paths(ob)
    assert paths_before and all(any(f'"FaceLBS.{m}.' in p for m in old) for p in paths_before)

    assert bpy.ops.facelbs.mapping_auto(source="optitrack_face_33") == {"FINISHED"}
    assert bpy.ops.facelbs.mapping_apply() == {"FINISHED"}
    new = list(sample.FACE_MARKERS_33)
    assert pipeline.marker_names(ob) == new
    mk, fp = pipeline.marker_empties(ob), pipeline.feature_points(ob)
    assert sorted(mk) == sorted(new) and sorted(fp) == sorted(new)
    for m in new:
        assert mk[m].name == f"{ob.name}.MK.{m}" and fp[m].name == f"{ob.name}.FP.{m}"
        assert mk[m].animation_data.action.name == f"{ob.name}.MK.{m}"
        for g in (f"FP.{m}.X", f"FP.{m}.Y", f"FP.{m}.Z"):
            assert g in ob.vertex_groups
    assert not [g.name for g in ob.vertex_groups if any(g.name.startswith(f"FP.{o}.") for o in old)]
    kb = ob.data.shape_keys.key_blocks
    assert len(kb) == n_keys
    assert not [b.name for b in kb if any(b.name.startswith(f"FaceLBS.{o}.") for o in old)]
    paths = own_fcurve_paths(ob)
    assert len(paths) == len(paths_before)
    assert all(p[len('key_blocks["') : p.index('"]')] in kb for p in paths)
    # Same animation, new names.
    np.testing.assert_array_equal(pipeline.sample_markers(ob), markers_before)
    np.testing.assert_array_equal(evaluated_coords(ob, frames[k]), before)
    # A re-bake uses the new names and gives the same face; clear removes everything.
    assert bpy.ops.facelbs.build_clusters(method="EUCLIDEAN", falloff="PAPER_AXIS") == {"FINISHED"}
    assert bpy.ops.facelbs.bake() == {"FINISHED"}
    assert len(ob.data.shape_keys.key_blocks) == n_keys
    np.testing.assert_allclose(evaluated_coords(ob, frames[k]), before, atol=1e-6)
    # Applying again has nothing left to do.
    assert bpy.ops.facelbs.mapping_apply() == {"FINISHED"}
    assert pipeline.marker_names(ob) == new
    assert bpy.ops.facelbs.clear() == {"FINISHED"}
    assert not [g.name for g in ob.vertex_groups if g.name.startswith("FP.")]
    assert ob.data.shape_keys is None or not [b for b in ob.data.shape_keys.key_blocks if b.name.startswith("FaceLBS.")]


def test_apply_swaps_and_refuses_clashes(scene, tmp_path):
    ob = make_head(scene)
    neutral, pos, _bvh = generic_take(ob)
    baked(tmp_path, ob, NAMES, pos)
    frames = pipeline.bake_frames(ob)
    before = pipeline.sample_markers(ob)
    face = evaluated_coords(ob, frames[10])
    # A swap and a chain in one go.
    set_pairs(ob, [("M00", "M01"), ("M01", "M00"), ("M02", "Brow"), ("M03", "M02")])
    assert bpy.ops.facelbs.mapping_apply() == {"FINISHED"}
    new = pipeline.marker_names(ob)
    assert new[:4] == ["M01", "M00", "Brow", "M02"] and new[4:] == NAMES[4:]
    np.testing.assert_array_equal(pipeline.sample_markers(ob), before)  # item j keeps its curves
    mk = pipeline.marker_empties(ob)
    np.testing.assert_allclose(np.array(mk["M01"].location), before[0, 0], atol=1e-6)  # was M00's
    np.testing.assert_array_equal(evaluated_coords(ob, frames[10]), face)
    assert not [o.name for o in bpy.data.objects if ".0" in o.name or "~facelbs" in o.name]

    def state():
        return (
            pipeline.marker_names(ob),
            sorted(g.name for g in ob.vertex_groups),
            sorted(ob.data.shape_keys.key_blocks.keys()),
            sorted(o.name for o in bpy.data.objects),
        )

    # Clashes: two markers onto one name, a name held by an unmapped marker, a group of the user's.
    for items, match in [
        ([("M04", "X"), ("M05", "X")], "both map to feature point 'X'"),
        ([("M04", "M05")], "would both be called 'M05'"),
        ([("M04", "Y" * 70)], "too long"),
    ]:
        set_pairs(ob, items)
        s0 = state()
        with pytest.raises(RuntimeError, match=match):
            bpy.ops.facelbs.mapping_apply()
        assert state() == s0
    ob.vertex_groups.new(name="FP.Jaw.Y")
    set_pairs(ob, [("M04", "Jaw")])
    s0 = state()
    with pytest.raises(RuntimeError, match="already has a vertex group 'FP.Jaw.Y'"):
        bpy.ops.facelbs.mapping_apply()
    assert state() == s0
    with pytest.raises(RuntimeError, match="the mapping is empty"):
        set_pairs(ob, [("M04", "")])
        bpy.ops.facelbs.mapping_apply()
