"""Import options: gap filling, jitter filter, rate mapping,
frame range and offset, marker selection, prefixes, units; gaps that hold the neutral offset in
the bake; the import summary; File > Import and drag-and-drop; real capture files end to end."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from blhelpers import (  # noqa: E402
    activate,
    dense_weights_from_groups,
    evaluated_coords,
    make_face,
    mesh_coords,
    synthetic_track,
    write_wide_csv,
)

from addon.blender import anim, operators, panel, pipeline  # noqa: E402
from addon.core.capture import processing  # noqa: E402
from addon.core.capture.readers.c3d import write_c3d  # noqa: E402
from addon.core.deform import lbs  # noqa: E402
from addon.core.errors import FaceLBSError  # noqa: E402
from addon.core.track import Track, load_track  # noqa: E402


def smooth_track(rest, n_markers=3, n_frames=101, rate=100.0, seed=0, amplitude=0.05):
    """Markers near mesh points moving smoothly in time (about 1 Hz): (names, (F, M, 3))."""
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(rest), size=n_markers, replace=False)
    t = (np.arange(n_frames) / rate)[:, None, None]
    freq = rng.uniform(0.5, 1.5, size=(1, n_markers, 3))
    phase = rng.uniform(0, 2 * np.pi, size=(1, n_markers, 3))
    pos = rest[idx][None] + amplitude * (np.sin(2 * np.pi * freq * t + phase) - np.sin(phase))
    return [f"M{j:02d}" for j in range(n_markers)], pos


def run_import(path, **options):
    options.setdefault("align", "NONE")
    options.setdefault("stabilize", False)  # synthetic markers have no rigid head to stabilize
    return bpy.ops.facelbs.import_track(filepath=str(path), **options, reduce_keys=False)


def keys(ob, marker, axis):
    """(frames, values) of a marker empty's location curve."""
    return anim.read_fcurve(pipeline.marker_empties(ob)[marker], "location", axis)


def key_positions(ob, names, axes=(0, 1, 2)):
    """(F, M, 3) from the marker curves, for markers keyed on every sample."""
    cols = [[keys(ob, m, a)[1] for a in axes] for m in names]
    return np.stack([np.stack(c, axis=1) for c in cols], axis=1)


def reference(ob, rest, names, dF):
    return rest + lbs.offsets(dense_weights_from_groups(ob, names), dF)


# ---------------------------------------------------------------- timing


def test_default_resamples_to_the_scene_rate(scene, tmp_path):
    scene.render.fps = 24
    ob = make_face(scene)
    names, pos = smooth_track(mesh_coords(ob), rate=100.0)  # 101 samples = 1 s
    csv = write_wide_csv(tmp_path / "fast.csv", names, pos, rate=100.0)
    assert run_import(csv) == {"FINISHED"}
    want = processing.resample(load_track(csv), 24.0)  # what the core gives
    assert want.n_frames == 25
    s = ob.facelbs
    assert (s.n_frames, s.rate, s.source_rate, s.source_frames, s.frame_step) == (25, 24.0, 100.0, 101, 1.0)
    assert s.rate_mode == "RESAMPLE"
    for j, m in enumerate(names):
        for a in range(3):
            f, v = keys(ob, m, a)
            np.testing.assert_array_equal(f, 1 + np.arange(25))  # one key on every scene frame
            np.testing.assert_allclose(v, want.positions[:, j, a], atol=1e-6)
    # Not just the first samples: 24 fps frame 7 is 100 Hz sample 29.17.
    assert abs(want.positions[7, 0, 0] - pos[7, 0, 0]) > 1e-4
    assert "captured at 100 Hz" in s.summary and "at 24 Hz" in s.summary


def test_time_keeps_every_sample_placed_by_time(scene, tmp_path):
    scene.render.fps = 24
    scene.frame_start = 5
    ob = make_face(scene)
    names, pos = smooth_track(mesh_coords(ob), rate=100.0)
    csv = write_wide_csv(tmp_path / "fast.csv", names, pos, rate=100.0)
    assert run_import(csv, rate_mode="TIME") == {"FINISHED"}
    s = ob.facelbs
    assert (s.n_frames, s.rate, s.rate_mode) == (101, 100.0, "TIME")
    assert s.frame_step == pytest.approx(0.24)
    k = np.arange(101)
    for j, m in enumerate(names):
        f, v = keys(ob, m, 1)
        np.testing.assert_allclose(f, 5 + k * 24 / 100, atol=1e-5)  # frame_start + k * fps / rate
        np.testing.assert_allclose(v, pos[:, j, 1], atol=1e-6)
    assert (s.key_frame_start, s.key_frame_end) == (5.0, pytest.approx(29.0))
    assert scene.render.fps == 24


@pytest.mark.parametrize(
    "rate, fps, base", [(100.0, 100, 1.0), (30000 / 1001, 30, 1.001), (25.0, 25, 1.0)], ids=["100", "29.97", "25"]
)
def test_set_scene_sets_the_scene_rate_and_keys_one_to_one(scene, tmp_path, rate, fps, base):
    ob = make_face(scene)
    names, pos = smooth_track(mesh_coords(ob), n_frames=40, rate=rate)
    csv = write_wide_csv(tmp_path / "take.csv", names, pos, rate=rate)
    res = pipeline.import_track(ob, csv, align="NONE", stabilize=False, rate_mode="SET_SCENE", reduce_keys=False)
    assert (scene.render.fps, scene.render.fps_base) == (fps, pytest.approx(base, rel=1e-7))
    assert pipeline.scene_fps(scene) == pytest.approx(rate, rel=1e-6)
    assert "scene frame rate set from 30" in res.message
    s = ob.facelbs
    assert (s.n_frames, s.frame_step) == (40, 1.0)
    f, v = keys(ob, names[0], 0)
    np.testing.assert_array_equal(f, 1 + np.arange(40))
    np.testing.assert_allclose(v, pos[:, 0, 0], atol=1e-6)


def test_scene_rate_for():
    assert pipeline.scene_rate_for(24.0) == (24, 1.0)
    assert pipeline.scene_rate_for(29.97) == (30, 1.001)  # printed NTSC rate
    assert pipeline.scene_rate_for(24000 / 1001) == (24, 1.001)
    fps, base = pipeline.scene_rate_for(47.5)
    assert fps == 48 and fps / base == pytest.approx(47.5)
    assert pipeline.scene_rate_for(0.5) == (1, 2.0)


def test_frame_range_offset_and_neutral_frame_index_the_processed_take(scene, tmp_path):
    ob = make_face(scene)
    rest = mesh_coords(ob)
    names, pos = synthetic_track(rest, n_markers=4, n_frames=30, seed=3)
    csv = write_wide_csv(tmp_path / "numbered.csv", names, pos, first_frame=100)  # file frames 100-129
    assert run_import(csv, frame_range_start=105, frame_range_end=114, frame_offset=20, neutral_frame=2) == {"FINISHED"}
    s = ob.facelbs
    assert (s.n_frames, s.source_frames, s.neutral_frame) == (10, 30, 2)
    for j, m in enumerate(names):
        f, v = keys(ob, m, 2)
        np.testing.assert_array_equal(f, 1 + 20 + np.arange(10))  # scene start + offset + k
        np.testing.assert_allclose(v, pos[5:15, j, 2], atol=1e-6)
    assert "(105-114)" in s.summary
    # The neutral frame is sample 2 of the kept range: file frame 107.
    from addon.core.deform import weights

    idx = weights.nearest_vertices(rest, pos[7])
    fp = pipeline.feature_points(ob)
    for j, m in enumerate(names):
        np.testing.assert_allclose(fp[m].location, rest[idx[j]], atol=1e-6)
    assert bpy.ops.facelbs.build_clusters(method="EUCLIDEAN", falloff="PAPER_AXIS") == {"FINISHED"}
    assert bpy.ops.facelbs.bake() == {"FINISHED"}
    np.testing.assert_allclose(evaluated_coords(ob, 23), rest, atol=1e-6)  # at rest on the neutral
    np.testing.assert_allclose(evaluated_coords(ob, 28), reference(ob, rest, names, pos[12] - pos[7]), atol=1e-5)

    # An open end (0) runs to the take's end; a negative offset starts before the scene.
    res = pipeline.import_track(
        ob, csv, align="NONE", stabilize=False, frame_range=(120, None), frame_offset=-5, reduce_keys=False
    )
    assert s.n_frames == 10 and s.key_frame_start == -4.0
    assert any("before the scene's start frame" in w for w in res.warnings)


def test_frame_range_and_neutral_frame_errors_are_clear(scene, tmp_path):
    ob = make_face(scene)
    names, pos = synthetic_track(mesh_coords(ob), n_frames=30)
    csv = write_wide_csv(tmp_path / "numbered.csv", names, pos, first_frame=100)
    with pytest.raises(
        RuntimeError,
        match=r"numbered.csv: frame range 200-250 selects no frames: "
        r"the take has frames 100-129",
    ):
        run_import(csv, frame_range_start=200, frame_range_end=250)
    # 10 samples kept: neutral frame 10 is past them although the file has 30.
    with pytest.raises(RuntimeError, match=r"neutral frame 10 is outside the take.*0\.\.9") as err:
        run_import(csv, frame_range_start=100, frame_range_end=109, neutral_frame=10)
    assert "Traceback" not in str(err.value)
    with pytest.raises(FaceLBSError, match="rate mode 'FAST'"):
        pipeline.import_track(ob, csv, rate_mode="FAST", reduce_keys=False)
    assert not ob.facelbs.has_track and not ob.children


def test_resampled_neutral_frame_counts_resampled_samples(scene, tmp_path):
    scene.render.fps = 24
    ob = make_face(scene)
    names, pos = smooth_track(mesh_coords(ob), rate=100.0)  # 101 samples -> 25 at 24 fps
    csv = write_wide_csv(tmp_path / "fast.csv", names, pos, rate=100.0)
    with pytest.raises(RuntimeError, match=r"neutral frame 30 is outside the take.*0\.\.24"):
        run_import(csv, neutral_frame=30)
    assert run_import(csv, neutral_frame=24) == {"FINISHED"}


# ---------------------------------------------------------------- markers


def test_marker_selection_keeps_the_named_markers_in_order(scene, tmp_path):
    ob = make_face(scene)
    names, pos = synthetic_track(mesh_coords(ob), n_markers=5)
    csv = write_wide_csv(tmp_path / "take.csv", names, pos)
    assert run_import(csv, markers=" M03, M01 ,") == {"FINISHED"}
    assert [m.name for m in ob.facelbs.markers] == ["M03", "M01"]
    assert sorted(pipeline.marker_empties(ob)) == ["M01", "M03"]
    np.testing.assert_allclose(keys(ob, "M01", 0)[1], pos[:, 1, 0], atol=1e-6)
    with pytest.raises(RuntimeError, match=r"unknown marker 'M1' \(did you mean") as err:
        run_import(csv, markers="M1")
    assert "take.csv" in str(err.value)


def _subject_c3d(tmp_path, rest, n_frames=20):
    names, pos = synthetic_track(rest, n_markers=3, n_frames=n_frames, seed=8)
    pos = pos + np.array([0.0, 2.0, 0.0])  # away from (0, 0, 0), which C3D reads as a gap
    labels = [f"Anna:{m}" for m in ("Jaw", "Brow", "Chin")]
    path = tmp_path / "anna.c3d"
    write_c3d(path, Track(names=labels, positions=pos, rate=30.0, first_frame=1, units="mm"))
    return path, pos


def test_strip_prefixes_on_a_c3d_with_subject_labels(scene, tmp_path):
    ob = make_face(scene)
    path, pos = _subject_c3d(tmp_path, mesh_coords(ob))
    assert load_track(path).names[0] == "Anna:Jaw"  # the file keeps the prefix
    assert run_import(path) == {"FINISHED"}
    s = ob.facelbs
    assert [m.name for m in s.markers] == ["Jaw", "Brow", "Chin"]
    assert sorted(pipeline.marker_empties(ob)) == ["Brow", "Chin", "Jaw"]
    assert (s.units, s.n_frames, s.rate) == ("mm", 20, 30.0)
    np.testing.assert_allclose(keys(ob, "Brow", 1)[1], pos[:, 1, 1], atol=1e-5)

    assert run_import(path, strip_prefixes=False) == {"FINISHED"}
    assert [m.name for m in s.markers] == ["Anna:Jaw", "Anna:Brow", "Anna:Chin"]
    # With stripping, a selection may use the short or the full name.
    assert run_import(path, markers="Chin, Anna:Jaw") == {"FINISHED"}
    assert [m.name for m in s.markers] == ["Chin", "Jaw"]


def test_units_override(scene, tmp_path):
    ob = make_face(scene)
    path, pos = _subject_c3d(tmp_path, mesh_coords(ob))
    assert run_import(path, units="CM") == {"FINISHED"}
    assert ob.facelbs.units == "cm" and "units cm" in ob.facelbs.summary
    np.testing.assert_allclose(keys(ob, "Jaw", 0)[1], pos[:, 0, 0], atol=1e-5)  # a label: nothing scaled


# ---------------------------------------------------------------- gaps and jitter


def test_fill_gaps_fills_short_gaps_only(scene, tmp_path):
    ob = make_face(scene)
    rest = mesh_coords(ob)
    names, pos = smooth_track(rest, n_frames=40, rate=30.0, seed=2)
    holey = pos.copy()
    holey[10:13, 0] = np.nan  # 3 frames
    holey[20:32, 1] = np.nan  # 12 frames: longer than the default 10
    csv = write_wide_csv(tmp_path / "holes.csv", names, holey)
    assert run_import(csv) == {"FINISHED"}
    want, report = processing.fill_gaps(load_track(csv), 10, "pchip")
    s = ob.facelbs
    f, v = keys(ob, names[0], 0)
    np.testing.assert_array_equal(f, 1 + np.arange(40))  # the short gap is keyed now
    np.testing.assert_allclose(v, want.positions[:, 0, 0], atol=1e-6)
    np.testing.assert_allclose(v[10:13], pos[10:13, 0, 0], atol=2e-3)  # close to the truth
    assert (s.markers[0].filled, len(s.markers[0].gaps), s.markers[0].gap_fraction) == (3, 0, 0.0)
    f1, _ = keys(ob, names[1], 0)
    np.testing.assert_array_equal(f1, 1 + np.setdiff1d(np.arange(40), np.arange(20, 32)))
    assert [(g.start, g.length) for g in s.markers[1].gaps] == [(20, 12)]
    assert s.markers[1].gap_fraction == pytest.approx(12 / 40) and s.markers[1].filled == 0

    # Linear fills with straight lines; max_gap 2 leaves the 3-frame gap open; off fills nothing.
    assert run_import(csv, fill_method="LINEAR") == {"FINISHED"}
    v = keys(ob, names[0], 2)[1]
    np.testing.assert_allclose(v[10:13], np.interp([10, 11, 12], [9, 13], holey[[9, 13], 0, 2]), atol=1e-6)
    assert run_import(csv, max_gap=2) == {"FINISHED"}
    assert [(g.start, g.length) for g in s.markers[0].gaps] == [(10, 3)]
    assert run_import(csv, fill_gaps=False, max_gap=50) == {"FINISHED"}
    assert len(s.markers[0].gaps) == 1 and len(s.markers[1].gaps) == 1
    assert all(m.filled == 0 for m in s.markers)


def test_filter_reduces_jitter(scene, tmp_path):
    scene.render.fps = 60
    ob = make_face(scene)
    names, clean = smooth_track(mesh_coords(ob), n_frames=180, rate=60.0, seed=5)
    noisy = clean + np.random.default_rng(1).normal(scale=0.004, size=clean.shape)
    csv = write_wide_csv(tmp_path / "jitter.csv", names, noisy, rate=60.0)

    def rms(x):
        return float(np.sqrt(np.mean((x - clean) ** 2)))

    assert run_import(csv) == {"FINISHED"}  # off by default
    raw = key_positions(ob, names)
    np.testing.assert_allclose(raw, noisy, atol=1e-6)
    assert run_import(csv, filter_jitter=True, cutoff_hz=4.0) == {"FINISHED"}
    smooth = key_positions(ob, names)
    want = processing.filter_jitter(load_track(csv), 4.0, 2, "butterworth")
    np.testing.assert_allclose(smooth, want.positions, atol=1e-6)
    assert rms(smooth) < 0.5 * rms(raw)
    assert run_import(csv, filter_jitter=True, cutoff_hz=4.0, filter_method="ONE_EURO") == {"FINISHED"}
    euro = key_positions(ob, names)
    assert rms(euro) < 0.8 * rms(raw) and not np.allclose(euro, smooth, atol=1e-4)
    with pytest.raises(RuntimeError, match=r"jitter.csv: the jitter filter cutoff 40 Hz must be .*below half"):
        run_import(csv, filter_jitter=True, cutoff_hz=40.0)


# ---------------------------------------------------------------- gaps in the bake


def _gap_take(scene, tmp_path, ob):
    """3 markers, 40 frames at 30 Hz: marker 0 lost for 15 frames (10-24), marker 1 for 3 (30-32)."""
    rest = mesh_coords(ob)
    names, pos = smooth_track(rest, n_frames=40, rate=30.0, seed=6, amplitude=0.08)
    holey = pos.copy()
    holey[10:25, 0] = np.nan
    holey[30:33, 1] = np.nan
    csv = write_wide_csv(tmp_path / "gappy.csv", names, holey)
    assert run_import(csv) == {"FINISHED"}
    filled, _ = processing.fill_gaps(load_track(csv), 10, "pchip")
    dF = filled.positions - filled.positions[0]
    dF[np.isnan(dF)] = 0.0  # the long gap holds the neutral offset
    return rest, names, pos, filled.positions, dF


def test_long_gap_bakes_to_rest_and_short_filled_gap_to_the_motion(scene, tmp_path):
    ob = make_face(scene)
    rest, names, pos, filled, dF = _gap_take(scene, tmp_path, ob)
    s = ob.facelbs
    assert [(g.start, g.length) for g in s.markers[0].gaps] == [(10, 15)]
    assert len(s.markers[1].gaps) == 0 and s.markers[1].filled == 3
    expected_mask = np.zeros((40, 3), dtype=bool)
    expected_mask[10:25, 0] = True
    np.testing.assert_array_equal(pipeline.gap_mask(ob), expected_mask)

    assert bpy.ops.facelbs.build_clusters(method="EUCLIDEAN", falloff="PAPER_AXIS") == {"FINISHED"}
    res = pipeline.bake(ob)
    assert "1 markers held at rest" in res.message
    np.testing.assert_array_equal(res.info["dF"][10:25, 0], 0.0)
    for k in (5, 12, 20, 31, 36):
        np.testing.assert_allclose(
            evaluated_coords(ob, 1 + k), reference(ob, rest, names, dF[k]), atol=1e-5, err_msg=f"sample {k}"
        )
    # The check can fail: bridging the long gap (what the marker empty shows) is different ...
    bridged = dF.copy()
    bridged[20, 0] = np.array([np.interp(20, [9, 25], filled[[9, 25], 0, a]) for a in range(3)]) - filled[0, 0]
    assert np.abs(reference(ob, rest, names, bridged[20]) - evaluated_coords(ob, 21)).max() > 1e-3
    # ... and inside the short gap marker 1 moves with the filled motion, not at rest.
    assert np.abs(dF[31, 1]).max() > 1e-3
    held = dF.copy()
    held[31, 1] = 0.0
    assert np.abs(reference(ob, rest, names, held[31]) - evaluated_coords(ob, 32)).max() > 1e-4


def test_gaps_survive_saving_and_follow_the_animators_keys(scene, tmp_path):
    ob = make_face(scene)
    rest, names, pos, filled, dF = _gap_take(scene, tmp_path, ob)
    assert bpy.ops.facelbs.build_clusters(method="EUCLIDEAN", falloff="PAPER_AXIS") == {"FINISHED"}
    assert bpy.ops.facelbs.bake() == {"FINISHED"}
    path = tmp_path / "gappy.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path), check_existing=False)
    bpy.ops.wm.open_mainfile(filepath=str(path))
    ob = activate(bpy.data.objects["Face"])
    assert [(g.start, g.length) for g in ob.facelbs.markers[0].gaps] == [(10, 15)]
    assert pipeline.gap_mask(ob)[10:25, 0].all()
    assert bpy.ops.facelbs.bake() == {"FINISHED"}
    np.testing.assert_allclose(evaluated_coords(ob, 21), reference(ob, rest, names, dF[20]), atol=1e-5)

    # Thinning marker 2's keys (every other one) makes no gap: its curve is interpolated.
    e2 = pipeline.marker_empties(ob)[names[2]]
    frames = 1.0 + np.arange(40)
    for a in range(3):
        anim.write_fcurve(e2, "location", a, frames[::2], filled[::2, 2, a])
    assert not pipeline.gap_mask(ob)[:, 2].any()
    # The animator keys marker 0 through its gap: their keys are the data there now.
    e0 = pipeline.marker_empties(ob)[names[0]]
    for a in range(3):
        anim.write_fcurve(e0, "location", a, frames, pos[:, 0, a])
    assert not pipeline.gap_mask(ob).any()
    assert bpy.ops.facelbs.bake() == {"FINISHED"}
    edited = filled.copy()
    edited[:, 0] = pos[:, 0]
    for a in range(3):
        edited[1::2, 2, a] = np.interp(np.arange(1, 40, 2), np.arange(0, 40, 2), filled[::2, 2, a])
    edited[39, 2] = filled[38, 2]  # held after the last key
    dF2 = edited - edited[0]
    for k in (15, 20, 33):
        np.testing.assert_allclose(evaluated_coords(ob, 1 + k), reference(ob, rest, names, dF2[k]), atol=1e-5)


def test_neutral_frame_inside_a_gap_is_flagged_and_still_rests(scene, tmp_path):
    ob = make_face(scene)
    rest = mesh_coords(ob)
    names, pos = smooth_track(rest, n_frames=30, rate=30.0, seed=9)
    holey = pos.copy()
    holey[:15, 0] = np.nan  # marker 0 is seen from sample 15 on only
    csv = write_wide_csv(tmp_path / "late.csv", names, holey)
    res = pipeline.import_track(ob, csv, align="NONE", stabilize=False, neutral_frame=3, reduce_keys=False)
    assert any("missing at the neutral frame 3" in w and "M00" in w for w in res.warnings)
    # Its feature point sits where its curve is at the neutral frame (held from its first key).
    from addon.core.deform import weights

    vi = weights.nearest_vertices(rest, pos[15, 0][None])[0]
    np.testing.assert_allclose(pipeline.feature_points(ob)["M00"].location, rest[vi], atol=1e-6)
    assert bpy.ops.facelbs.build_clusters(method="EUCLIDEAN", falloff="PAPER_AXIS") == {"FINISHED"}
    assert bpy.ops.facelbs.bake() == {"FINISHED"}
    np.testing.assert_allclose(evaluated_coords(ob, 4), rest, atol=1e-6)
    dF = pos - pos[3]
    dF[:15, 0] = 0.0
    dF[15:, 0] = pos[15:, 0] - pos[15, 0]
    np.testing.assert_allclose(evaluated_coords(ob, 26), reference(ob, rest, names, dF[25]), atol=1e-5)


def test_gap_mask_with_fractional_key_steps(scene, tmp_path):
    scene.render.fps = 24
    ob = make_face(scene)
    names, pos = smooth_track(mesh_coords(ob), rate=100.0)
    pos[40:70, 1] = np.nan  # 30 samples, longer than max_gap
    pos[95:, 2] = np.nan  # trailing
    csv = write_wide_csv(tmp_path / "fast.csv", names, pos, rate=100.0)
    res = pipeline.import_track(ob, csv, align="NONE", stabilize=False, rate_mode="TIME", reduce_keys=False)
    want = np.isnan(pos[..., 0])
    np.testing.assert_array_equal(res.info["gaps"], want)
    np.testing.assert_array_equal(pipeline.gap_mask(ob), want)
    f, _ = keys(ob, names[1], 0)
    assert len(f) == 101 - 30


# ---------------------------------------------------------------- summary and report


def test_summary_is_reported_and_stored(scene, tmp_path, capfd):
    ob = make_face(scene)
    names, pos = smooth_track(mesh_coords(ob), n_frames=40, rate=30.0, seed=2)
    pos[10:13, 0] = np.nan
    pos[20:35, 1] = np.nan
    csv = write_wide_csv(tmp_path / "holes.csv", names, pos)
    capfd.readouterr()
    assert run_import(csv) == {"FINISHED"}
    out = capfd.readouterr().out
    s = ob.facelbs
    info = [line for line in out.splitlines() if line.startswith("Info: ")]
    warnings = [line for line in out.splitlines() if line.startswith("Warning: ")]
    assert len(info) == 1 and s.summary in info[0]
    assert info[0].startswith("Info: Imported holes: ")
    assert len(warnings) == s.n_warnings >= 2
    for part in (
        "3 markers",
        "40 frames (0-39)",
        "at 30 Hz",
        "units unknown",
        f"{100 * 15 / 120:.1f}% gaps",
        "3 samples filled",
        f"{s.n_warnings} warnings",
    ):
        assert part in s.summary, part
    assert any("unfilled gaps" in w and "M01 (38%)" in w for w in warnings)
    res = pipeline.import_track(ob, csv, align="NONE", stabilize=False, reduce_keys=False)
    assert res.message.startswith(f"Imported holes: {s.summary}; keys on scene frames 1-40")
    assert len(res.warnings) == s.n_warnings


# ---------------------------------------------------------------- UI: panel, dialog, menu, drop


class _Layout:
    """Records labels (with icons) and checks every property, operator and panel it is given."""

    def __init__(self, log):
        self._log = log
        self.use_property_split = self.use_property_decorate = self.active = self.enabled = True

    def _child(self, *args, **kwargs):
        return _Layout(self._log)

    row = column = box = split = _child

    def panel(self, idname, default_closed=False):
        self._log.append(("panel", idname))
        return _Layout(self._log), _Layout(self._log)

    def label(self, text="", icon="NONE", **kwargs):
        self._log.append((text, icon))

    def separator(self, **kwargs):
        pass

    def prop(self, data, name, **kwargs):
        assert name in data.bl_rna.properties, name
        self._log.append(("prop", name))

    def prop_search(self, data, name, search_data, search_name, **kwargs):
        assert name in data.bl_rna.properties and search_name in search_data.bl_rna.properties

    def template_list(self, list_type, list_id, data, name, active_data, active_name, **kwargs):
        assert hasattr(bpy.types, list_type) and name in data.bl_rna.properties

    def operator(self, idname, text="", **kwargs):
        mod, name = idname.split(".")
        getattr(getattr(bpy.ops, mod), name).get_rna_type()
        self._log.append(("operator", idname, text))
        return SimpleNamespace()


def _texts(log):
    return [e[0] for e in log if len(e) == 2 and e[0] not in ("panel", "prop")]


def test_panel_shows_the_summary_and_flags_gaps(scene, tmp_path):
    ob = make_face(scene)
    rest, names, *_ = _gap_take(scene, tmp_path, ob)
    log = []
    bpy.types.FACELBS_PT_main.draw(SimpleNamespace(layout=_Layout(log)), bpy.context)
    texts = _texts(log)
    lines = panel._wrapped(ob.facelbs.summary)
    assert len(lines) > 1 and " ".join(lines) == ob.facelbs.summary
    i = texts.index(lines[0])
    assert texts[i : i + len(lines)] == lines  # the whole summary, in order
    assert ("1 markers with unfilled gaps: held at rest there", "ERROR") in log
    # The marker list: gap % and what was filled, the unfilled one flagged.
    s = ob.facelbs
    rows = {}
    for item in s.markers:
        row = []
        bpy.types.FACELBS_UL_markers.draw_item(None, bpy.context, _Layout(row), s, item, 0, s, "marker_index")
        rows[item.name] = row
    # Each row ends with the marker's bake gain (editable).
    assert rows[names[0]] == [(names[0], "ERROR"), ("38% gaps", "NONE"), ("prop", "gain")]
    assert rows[names[1]] == [(names[1], "EMPTY_AXIS"), ("filled 3", "NONE"), ("prop", "gain")]
    assert rows[names[2]] == [(names[2], "EMPTY_AXIS"), ("prop", "gain")]


def _op_self(**values):
    rna = bpy.ops.facelbs.import_track.get_rna_type()
    props = {p.identifier: getattr(p, "default", None) for p in rna.properties if p.identifier != "rna_type"}
    props.update(values)
    return SimpleNamespace(bl_rna=rna, **props)


def test_import_dialog_lays_out_every_option_in_sections():
    log = []
    op = _op_self()
    op.layout = _Layout(log)
    operators.FACELBS_OT_import_track.draw(op, bpy.context)
    panels = [e[1] for e in log if e[0] == "panel"]
    assert len(panels) == 6
    assert [t for t in _texts(log)] == ["Alignment", "Retargeting", "Gaps & Jitter", "Timing", "Markers", "Keyframes"]
    drawn = {e[1] for e in log if e[0] == "prop"}
    expected = {
        "reduce_keys",
        "key_tolerance",
        "align",
        "neutral_frame",
        "neutral_frame_end",
        "up_axis",
        "orientation",
        "mesh_up",
        "stabilize",
        "stable_markers",
        "head_motion",
        "gain",
        "local_scale",
        "fill_gaps",
        "max_gap",
        "fill_method",
        "filter_jitter",
        "cutoff_hz",
        "filter_method",
        "rate_mode",
        "frame_range_start",
        "frame_range_end",
        "frame_offset",
        "markers",
        "strip_prefixes",
        "include_unlabeled",
        "units",
        "take_name",
    }
    assert drawn == expected


def test_operator_defaults():
    rna = bpy.ops.facelbs.import_track.get_rna_type().properties
    got = {
        k: rna[k].default
        for k in (
            "align",
            "neutral_frame",
            "fill_gaps",
            "max_gap",
            "fill_method",
            "filter_jitter",
            "cutoff_hz",
            "filter_method",
            "rate_mode",
            "frame_range_start",
            "frame_range_end",
            "frame_offset",
            "markers",
            "strip_prefixes",
            "include_unlabeled",
            "units",
        )
    }
    assert got == {
        "align": "AUTO",
        "neutral_frame": 0,
        "fill_gaps": True,
        "max_gap": 10,
        "fill_method": "PCHIP",
        "filter_jitter": False,
        "cutoff_hz": pytest.approx(10.0),
        "filter_method": "BUTTERWORTH",
        "rate_mode": "RESAMPLE",
        "frame_range_start": 0,
        "frame_range_end": 0,
        "frame_offset": 0,
        "markers": "",
        "strip_prefixes": True,
        "include_unlabeled": False,
        "units": "FILE",
    }
    assert {i.identifier for i in rna["rate_mode"].enum_items} == {"RESAMPLE", "TIME", "SET_SCENE"}
    assert {i.identifier for i in rna["units"].enum_items} == {"FILE", "M", "CM", "MM", "PX", "UNKNOWN"}
    # A remembered path would make the next File > Import skip the browser.
    assert rna["filepath"].is_skip_save


class _WM:
    def __init__(self):
        self.calls = []

    def fileselect_add(self, op):
        self.calls.append("fileselect")

    def invoke_props_dialog(self, op, **kwargs):
        self.calls.append(("dialog", kwargs.get("confirm_text")))
        return {"RUNNING_MODAL"}


def test_invoke_opens_the_browser_or_after_a_drop_the_options_dialog():
    wm = _WM()
    ctx = SimpleNamespace(window_manager=wm)
    assert operators.FACELBS_OT_import_track.invoke(_op_self(filepath=""), ctx, None) == {"RUNNING_MODAL"}
    assert wm.calls == ["fileselect"]
    wm.calls.clear()
    operators.FACELBS_OT_import_track.invoke(_op_self(filepath="/takes/a.c3d"), ctx, None)
    assert wm.calls == [("dialog", "Import")]


def test_file_import_menu_entry_is_registered(scene):
    funcs = bpy.types.TOPBAR_MT_file_import._dyn_ui_initialize()
    assert funcs.count(operators.menu_func_import) == 1
    log = []
    operators.menu_func_import(SimpleNamespace(layout=_Layout(log)), bpy.context)
    assert log == [
        ("operator", "facelbs.import_track", "Facial Marker Track (.c3d, .csv, .mp4, .trc, ...)"),
        ("operator", "facelbs.extract_video", "Facial Markers from Video (.mp4, .mov, images, ...)"),
    ]


def test_file_handler_is_registered_for_track_files(scene):
    fh = bpy.types.FACELBS_FH_marker_track
    assert fh.bl_import_operator == "facelbs.import_track"
    exts = fh.bl_file_extensions.split(";")
    assert {".c3d", ".trc", ".csv", ".mp4", ".mov", ".png"} <= set(exts) and len(exts) == len(set(exts))
    assert issubclass(fh, bpy.types.FileHandler) and fh.is_registered

    def ctx(area_type, ob):
        return SimpleNamespace(area=None if area_type is None else SimpleNamespace(type=area_type), active_object=ob)

    face = make_face(scene)
    empty = bpy.data.objects.new("E", None)
    assert fh.poll_drop(ctx("VIEW_3D", face))
    assert not fh.poll_drop(ctx("IMAGE_EDITOR", face))
    assert not fh.poll_drop(ctx("VIEW_3D", empty))
    assert not fh.poll_drop(ctx("VIEW_3D", None))
    assert not fh.poll_drop(ctx(None, face))


def test_unregister_removes_menu_entry_and_file_handler(scene):
    import addon

    menu = bpy.types.TOPBAR_MT_file_import
    addon.unregister()
    try:
        assert operators.menu_func_import not in menu._dyn_ui_initialize()
        assert not hasattr(bpy.types, "FACELBS_FH_marker_track")
        assert not hasattr(bpy.types, "FACELBS_OT_import_clip")
        assert not hasattr(bpy.types.Object, "facelbs")
    finally:
        addon.register()
    assert menu._dyn_ui_initialize().count(operators.menu_func_import) == 1
    assert hasattr(bpy.types, "FACELBS_FH_marker_track")
    assert hasattr(bpy.types, "FACELBS_OT_import_clip")  # the movie-clip importer registers with us


# ---------------------------------------------------------------- the Track API (movie clips use it)


def test_import_track_data_from_memory(scene):
    ob = make_face(scene)
    pos = np.array([[[0.1, 0.2], [-0.1, -0.3]], [[np.nan, np.nan], [-0.1, -0.35]], [[0.15, 0.2], [-0.05, -0.3]]])
    tr = Track(
        names=["Brow", "Chin"],
        positions=pos,
        rate=25.0,
        first_frame=7,
        units="px",
        up_axis="Y",
        source="/clips/shot.mov",
        format="movieclip",
    )
    res = pipeline.import_track_data(
        ob, tr, align="NONE", take_name="shot", frame_start=21, frame_offset=2, reduce_keys=False
    )
    s = ob.facelbs
    assert (s.take, s.units, s.dims, s.n_frames, s.rate_mode) == ("shot", "px", 2, 3, "TIME")
    f, v = keys(ob, "Brow", 0)
    step = 30.0 / 25.0  # time mapping: the scene is at 30 fps
    np.testing.assert_allclose(f, [23, 23 + 2 * step], atol=1e-6)
    np.testing.assert_allclose(v, [0.1, 0.15], atol=1e-6)
    assert [(g.start, g.length) for g in s.markers[0].gaps] == [(1, 1)]
    assert "Imported shot: 2 markers, 3 frames" in res.message
    assert np.isnan(tr.positions[1, 0, 0])  # the caller's track is untouched
    with pytest.raises(FaceLBSError, match="neutral frame 3 is outside"):
        pipeline.import_track_data(ob, tr, neutral_frame=3, reduce_keys=False)
    pipeline.import_track_data(ob, tr, align="NONE", set_scene_rate=True, reduce_keys=False)
    assert scene.render.fps == 25
    np.testing.assert_allclose(keys(ob, "Chin", 2)[0], [1, 2, 3])


# ---------------------------------------------------------------- real capture files


def _resampled_frames(n, src, dst):
    return math.floor((n - 1) * dst / src + 1e-9) + 1


def test_real_c3d_end_to_end(scene, shared_data):
    ob = make_face(scene)
    path = shared_data / "c3d" / "btk_Eb015pi.c3d"
    assert run_import(path) == {"FINISHED"}
    s = ob.facelbs
    assert (len(s.markers), s.source_frames, s.source_rate, s.rate, s.units) == (26, 450, 50.0, 30.0, "mm")
    assert s.n_frames == _resampled_frames(450, 50.0, 30.0) == 270
    assert len(pipeline.marker_empties(ob)) == 26
    assert any(m.gap_fraction > 0 or m.filled > 0 for m in s.markers)  # 1.9 % gaps in this trial
    assert "26 markers" in s.summary and "units mm" in s.summary
    assert run_import(path, rate_mode="TIME") == {"FINISHED"}
    assert (s.n_frames, s.rate) == (450, 50.0) and s.frame_step == pytest.approx(0.6)
    assert bpy.ops.facelbs.build_clusters(method="EUCLIDEAN", falloff="PAPER_AXIS") == {"FINISHED"}
    assert bpy.ops.facelbs.bake() == {"FINISHED"}
    assert s.n_keys > 0


def test_real_trc_end_to_end(scene, shared_data):
    ob = make_face(scene)
    assert run_import(shared_data / "trc" / "btk_ballet_reduced.trc") == {"FINISHED"}
    s = ob.facelbs
    assert (len(s.markers), s.n_frames, s.source_frames, s.rate, s.frame_step) == (41, 100, 100, 30.0, 1.0)
    assert (s.key_frame_start, s.key_frame_end) == (1.0, 100.0)
    assert all(m.gap_fraction == 0 and m.filled == 0 for m in s.markers)


def test_real_motive_csv_end_to_end(scene, shared_data):
    ob = make_face(scene)
    path = shared_data / "motive_csv" / "hmv-s16_sample_optitrack_take_v1.21.csv"
    assert run_import(path) == {"FINISHED"}
    s = ob.facelbs
    assert (len(s.markers), s.source_frames, s.source_rate, s.units) == (6, 250, 120.0, "m")
    assert s.n_frames == _resampled_frames(250, 120.0, 30.0) == 63
    assert "Marker1" in [m.name for m in s.markers]  # 'Rigid Body 1:Marker1' stripped
    assert run_import(path, include_unlabeled=True, rate_mode="SET_SCENE") == {"FINISHED"}
    assert len(s.markers) == 12 and s.n_frames == 250 and scene.render.fps == 120
    assert any(len(m.gaps) for m in s.markers)  # unlabeled markers come and go


def test_real_trc_with_unlabelled_columns(scene, shared_data):
    """BTK's Gait.trc: NumMarkers 66, 33 named markers, extra unlabelled columns on 218 rows."""
    ob = make_face(scene)
    path = shared_data / "trc" / "btk_Gait.trc"
    assert run_import(path, align="NONE", rate_mode="SET_SCENE") == {"FINISHED"}
    s = ob.facelbs
    assert (len(s.markers), s.source_frames, s.source_rate, s.units) == (33, 487, 100.0, "mm")
    assert run_import(path, align="NONE", rate_mode="SET_SCENE", include_unlabeled=True) == {"FINISHED"}
    names = [m.name for m in s.markers]
    assert len(names) > 33 and names[33] == "Unlabeled1"
    assert all(len(m.gaps) or m.gap_fraction == 1.0 for m in s.markers[33:])  # they come and go


def test_operator_dialog_and_cli_come_from_import_options(scene):
    """One declaration: every ImportOptions field is an operator property with its default, choices and
    words, the dialog draws each in its section, and the command line has a flag for each it offers."""
    import sys
    from pathlib import Path

    from addon.core.take.options import ImportOptions, option_fields

    rna = bpy.ops.facelbs.import_track.get_rna_type().properties
    for f, opt in option_fields():
        p = rna[f.name]
        assert p.name == opt.label and p.description == opt.description, f.name
        assert p.default == pytest.approx(f.default, rel=1e-7) if f.type == "float" else p.default == f.default, f.name
        if opt.items:
            assert [i.identifier for i in p.enum_items] == [i[0] for i in opt.items], f.name
    # The operator's values make exactly the options, and a changed value comes through.
    op = _op_self(gain=2.5, rate_mode="TIME", markers="A, B")
    from addon.blender import options_ui

    got = options_ui.options_of(op)
    assert got == ImportOptions(gain=2.5, rate_mode="TIME", markers="A, B")
    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "scripts"))
    import facelbs as cli

    flags = {a.dest for a in cli.build_parser()._actions}
    assert {f.name for f, opt in option_fields() if opt.cli} <= flags
    args = cli.build_parser().parse_args(
        ["--mesh", "x.obj", "--track", "t.csv", "--rate-mode", "time", "--no-fill-gaps", "--gain", "2"]
    )
    args.neutral_value, args.take_name = 0, None
    assert cli.import_options(args) == ImportOptions(rate_mode="TIME", fill_gaps=False, gain=2.0)
