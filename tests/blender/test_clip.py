"""Movie-clip tracks <-> Track, on real footage: a Workbench render of bright squares
moving on known paths, loaded as an image-sequence (and an AVI) movie clip."""

from __future__ import annotations

import math

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")
cv2 = pytest.importorskip("cv2")

from blhelpers import activate, make_face  # noqa: E402
from bpy_extras.object_utils import world_to_camera_view  # noqa: E402
from mathutils import Vector  # noqa: E402

from addon.blender import anim, pipeline  # noqa: E402
from addon.blender import clip as clipmod
from addon.core.errors import FaceLBSError  # noqa: E402
from addon.core.track import Track  # noqa: E402

W, H = 160, 120
N_FRAMES = 8
NAMES = ("Brow", "Lip", "Chin")
SIZE = np.array([W, H], dtype=np.float64)


def _square(name, side):
    # A square in the XZ plane: the camera looks along +Y at it.
    a = side / 2
    me = bpy.data.meshes.new(name)
    me.from_pydata([(-a, 0, -a), (a, 0, -a), (a, 0, a), (-a, 0, a)], [], [(0, 1, 2, 3)])
    return bpy.data.objects.new(name, me)


def _paths():
    """World positions (frames, markers, 3) of the squares: off the vertical centre so y-up and y-down differ."""
    k = np.arange(N_FRAMES, dtype=np.float64)[:, None]
    x = np.array([[-1.2, 0.2, 1.0]]) + 0.08 * k * np.array([[1.0, -1.0, 0.5]])
    z = np.array([[0.9, -0.5, -1.0]]) + 0.04 * k * np.array([[-1.0, 1.0, 0.5]])
    return np.stack([x, np.zeros_like(x), z], axis=2)


@pytest.fixture(scope="module")
def footage(tmp_path_factory):
    """PNG frames 1..8 of the squares and their normalised clip positions (frames, markers, 2), y up."""
    out = tmp_path_factory.mktemp("footage")
    bpy.ops.wm.read_factory_settings(use_empty=True)
    sc = bpy.context.scene
    sc.render.engine = "BLENDER_WORKBENCH"
    sc.render.resolution_x, sc.render.resolution_y, sc.render.resolution_percentage = W, H, 100
    sc.render.image_settings.file_format = "PNG"
    sc.display.shading.light = "FLAT"
    sc.display.shading.color_type = "SINGLE"
    sc.display.shading.single_color = (1.0, 1.0, 1.0)
    sc.view_settings.view_transform = "Standard"
    sc.world = bpy.data.worlds.new("Black")
    sc.world.color = (0.0, 0.0, 0.0)
    cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
    cam.data.type = "ORTHO"
    cam.data.ortho_scale = 4.0
    cam.location = (0.0, -10.0, 0.0)
    cam.rotation_euler = (math.pi / 2, 0.0, 0.0)
    sc.collection.objects.link(cam)
    sc.camera = cam
    objs = [_square(n, 0.3) for n in NAMES]
    for o in objs:
        sc.collection.objects.link(o)
    world = _paths()
    uv = np.empty((N_FRAMES, len(NAMES), 2))
    for k in range(N_FRAMES):
        for j, o in enumerate(objs):
            o.location = tuple(world[k, j])
        bpy.context.view_layer.update()
        for j in range(len(NAMES)):
            uv[k, j] = world_to_camera_view(sc, cam, Vector(world[k, j]))[:2]
        sc.render.filepath = str(out / f"frame_{k + 1:04d}.png")
        bpy.ops.render.render(write_still=True)
    return {"dir": out, "first": out / "frame_0001.png", "uv": uv}


@pytest.fixture
def clip(scene, footage):
    return bpy.data.movieclips.load(str(footage["first"]))


def add_track(obj, name, uv_by_frame):
    """A Blender track with markers at {clip frame: (u, v)} (normalised, y up)."""
    frames = sorted(uv_by_frame)
    t = obj.tracks.new(name=name, frame=frames[0])
    t.markers[0].co = uv_by_frame[frames[0]]
    for f in frames[1:]:
        t.markers.insert_frame(f, co=uv_by_frame[f])
    return t


def camera(c):
    return next(o for o in c.tracking.objects if o.is_camera)


def tracked_clip(c, uv):
    """The three squares tracked on clip frames 1..8; Lip muted on 4, Chin with no marker on 6."""
    cam = camera(c)
    for j, name in enumerate(NAMES):
        frames = [f for f in range(1, N_FRAMES + 1) if not (name == "Chin" and f == 6)]
        add_track(cam, name, {f: tuple(uv[f - 1, j]) for f in frames})
    cam.tracks["Lip"].markers.find_frame(4).mute = True
    expected = uv.astype(np.float32).astype(np.float64) * SIZE
    expected[3, 1] = np.nan
    expected[5, 2] = np.nan
    return expected


# ---------------------------------------------------------------- clip -> Track


def test_footage_is_a_real_image_sequence_clip(clip, footage):
    assert clip.source == "SEQUENCE"
    assert tuple(clip.size) == (W, H)
    assert clip.frame_duration == N_FRAMES
    assert clip.fps == 0.0  # image sequences carry no rate


def test_track_from_clip_pixels_gaps_rate_names(scene, clip, footage):
    expected = tracked_clip(clip, footage["uv"])
    # Blender would show Chin's frame-5 marker on frame 6: that is not a sample.
    chin = camera(clip).tracks["Chin"]
    assert chin.markers.find_frame(6) is None and chin.markers.find_frame(6, exact=False).frame == 5

    tr = clipmod.track_from_clip(clip)
    assert tr.names == list(NAMES)
    assert tr.positions.shape == (N_FRAMES, 3, 2)
    np.testing.assert_array_equal(tr.positions, expected)
    assert np.isnan(tr.positions[3, 1]).all() and np.isnan(tr.positions[5, 2]).all()
    assert np.isfinite(tr.positions).sum() == (N_FRAMES * 3 - 2) * 2
    assert tr.first_frame == 1 and tr.rate == 30.0 and tr.rate_from_file is False
    assert (tr.units, tr.up_axis, tr.format, tr.dims) == ("px", "Y", "movieclip", 2)
    assert tr.source == str(footage["first"])
    assert any("30 fps used" in w for w in tr.warnings)
    assert any("y up" in w for w in tr.warnings)


def test_pixels_are_y_up_on_the_footage(scene, clip, footage):
    """The squares are where the track says: image row (top-down) = height - y."""
    tracked_clip(clip, footage["uv"])
    tr = clipmod.track_from_clip(clip)
    for k in range(N_FRAMES):
        img = cv2.imread(str(footage["dir"] / f"frame_{k + 1:04d}.png"), cv2.IMREAD_GRAYSCALE)
        assert img.shape == (H, W)
        for j in range(3):
            x, y = tr.positions[k, j]
            if np.isnan(x):
                continue
            assert img[int(H - y), int(x)] > 200, (k, NAMES[j])
            assert img[int(y), int(x)] < 30, (k, NAMES[j])  # y read as down would miss
    assert (img > 200).mean() < 0.05  # mostly black frame


def test_frame_start_maps_clip_frames_to_scene_frames(scene, clip):
    clip.frame_start = 11  # clip frame 1 plays on scene frame 11
    add_track(camera(clip), "A", {3: (0.25, 0.5), 5: (0.75, 0.5)})
    add_track(camera(clip), "B", {4: (0.5, 0.125)})
    tr = clipmod.track_from_clip(clip)
    assert tr.first_frame == 13  # clip frame 3 -> scene frame 13 -> index 0
    assert tr.n_frames == 3
    np.testing.assert_array_equal(tr.positions[:, 0], [[40, 60], [np.nan, np.nan], [120, 60]])
    np.testing.assert_array_equal(tr.positions[:, 1], [[np.nan, np.nan], [80, 15], [np.nan, np.nan]])


def test_track_offset_is_part_of_the_position(scene, clip):
    t = add_track(camera(clip), "A", {1: (0.25, 0.5), 2: (0.5, 0.5)})
    t.offset = (0.0625, -0.125)  # the tracked point sits off the pattern centre
    tr = clipmod.track_from_clip(clip)
    np.testing.assert_array_equal(tr.positions[:, 0], [[50, 45], [90, 45]])


def test_tracking_object_and_selection(scene, clip):
    add_track(camera(clip), "CamTrack", {1: (0.5, 0.5)})
    face = clip.tracking.objects.new("Face")
    a = add_track(face, "Jaw", {2: (0.25, 0.25), 3: (0.3125, 0.25)})
    b = add_track(face, "Nose", {2: (0.5, 0.75)})
    tr = clipmod.track_from_clip(clip, "Face")
    assert tr.names == ["Jaw", "Nose"] and tr.first_frame == 2 and tr.n_frames == 2
    np.testing.assert_array_equal(tr.positions[:, 1], [[80, 90], [np.nan, np.nan]])
    assert clipmod.track_from_clip(clip).names == ["CamTrack"]
    assert clipmod.track_from_clip(clip, "").names == ["CamTrack"]

    a.select, b.select = False, True
    tr = clipmod.track_from_clip(clip, "Face", selected_only=True)
    assert tr.names == ["Nose"] and tr.first_frame == 2 and tr.n_frames == 1
    b.select = False
    with pytest.raises(FaceLBSError, match="'Face' has no selected tracks"):
        clipmod.track_from_clip(clip, "Face", selected_only=True)
    with pytest.raises(FaceLBSError, match=r"no tracking object 'Head' \(it has 'Camera', 'Face'\)"):
        clipmod.track_from_clip(clip, "Head")


def test_clip_without_tracks_is_an_error(scene, clip):
    with pytest.raises(FaceLBSError, match=f"movie clip '{clip.name}', tracking object 'Camera' has no tracks"):
        clipmod.track_from_clip(clip)


def test_only_muted_markers_give_an_all_gap_marker(scene, clip):
    add_track(camera(clip), "A", {1: (0.5, 0.5), 3: (0.25, 0.5)})
    t = add_track(camera(clip), "B", {2: (0.5, 0.5)})
    t.markers[0].mute = True
    tr = clipmod.track_from_clip(clip)
    assert tr.n_frames == 3 and np.isnan(tr.positions[:, 1]).all()
    np.testing.assert_array_equal(tr.positions[[0, 2], 0], [[80, 60], [40, 60]])


@pytest.fixture
def movie(scene, footage):
    """The same footage as a 25 fps MJPEG AVI."""
    path = footage["dir"] / "take.avi"
    if not path.exists():
        w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (W, H))
        for k in range(N_FRAMES):
            w.write(cv2.imread(str(footage["dir"] / f"frame_{k + 1:04d}.png")))
        w.release()
    return bpy.data.movieclips.load(str(path))


def test_movie_file_gives_its_rate(scene, movie, footage):
    assert movie.source == "MOVIE" and movie.fps == 25.0 and tuple(movie.size) == (W, H)
    tracked_clip(movie, footage["uv"])
    tr = clipmod.track_from_clip(movie)
    assert tr.rate == 25.0 and tr.rate_from_file is True
    # The scene is at 30 fps: the user is told the keys will drift from the clip.
    assert any("runs at 25 fps, the scene at 30 fps" in w for w in tr.warnings)
    scene.render.fps = 25
    assert not any("drift" in w for w in clipmod.track_from_clip(movie).warnings)


# ---------------------------------------------------------------- Track -> clip


def holey_track(first_frame=5, rate=30.0):
    """4 markers x 10 frames with leading, inner, trailing and total gaps; rows 0 and 9 empty."""
    rng = np.random.default_rng(3)
    p = np.column_stack([rng.uniform(-5, W + 5, 40), rng.uniform(-5, H + 5, 40)]).reshape(10, 4, 2)
    p[0] = p[9] = np.nan  # no marker at all on the take's first and last rows
    p[3:6, 1] = np.nan  # inner gap
    p[:3, 2] = np.nan  # leading gap (from row 0)
    p[7:, 2] = np.nan  # trailing gap
    p[:, 3] = np.nan  # a marker never seen
    p[4, 0, 1] = np.nan  # one coordinate missing is a gap too
    return Track(
        names=["Brow", "Lip", "Chin", "Ear"], positions=p, rate=rate, first_frame=first_frame, units="px", up_axis="Y"
    )


def test_write_clip_tracks_round_trip(scene, clip):
    clip.frame_start = 3
    src = holey_track(first_frame=5)
    assert clipmod.write_clip_tracks(clip, src, "Face") == src.names
    face = clip.tracking.objects["Face"]
    assert [t.name for t in face.tracks] == src.names

    back = clipmod.track_from_clip(clip, "Face")
    assert back.names == src.names
    assert back.first_frame == 5 and back.n_frames == 10
    gaps = np.isnan(src.positions).any(axis=2)
    want = (src.positions / SIZE).astype(np.float32).astype(np.float64) * SIZE
    want[gaps] = np.nan
    np.testing.assert_array_equal(back.positions, want)
    np.testing.assert_allclose(back.positions, np.where(gaps[..., None], np.nan, src.positions), rtol=1e-6, atol=1e-5)

    # Exact from then on: Blender's float32 values go through unchanged.
    clipmod.write_clip_tracks(clip, back, "Again")
    again = clipmod.track_from_clip(clip, "Again")
    np.testing.assert_array_equal(again.positions, back.positions)
    assert (again.first_frame, again.names) == (back.first_frame, back.names)


def test_written_gaps_show_as_gaps_in_blender(scene, clip):
    clip.frame_start = 3
    src = holey_track(first_frame=5)  # row i -> clip frame 3 + i
    clipmod.write_clip_tracks(clip, src)
    tracks = camera(clip).tracks
    ok = np.isfinite(src.positions).all(axis=2)
    for j, name in enumerate(src.names):
        t = tracks[name]
        for i in range(10):
            m = t.markers.find_frame(3 + i, exact=False)  # what the Movie Clip Editor shows
            assert m.mute == (not ok[i, j]), (name, i)
            if ok[i, j]:
                assert m.frame == 3 + i
                np.testing.assert_allclose(np.array(m.co) * SIZE, src.positions[i, j], rtol=1e-6, atol=1e-5)
        # Before and after the take the track is off, not held.
        assert t.markers.find_frame(0, exact=False).mute or ok[0, j]
        assert t.markers.find_frame(3 + 20, exact=False).mute or ok[9, j]
        # Markers a user can track from: the search area is the track's, not empty.
        n = len(t.markers)
        smax = np.empty(2 * n, dtype=np.float32)
        t.markers.foreach_get("search_max", smax)
        assert (smax > 0).all()
        assert tuple(t.offset) == (0.0, 0.0)
    # Only what is needed: Brow (rows 1-8, row 4 half-missing) has 8 samples + 3 muted markers.
    assert len(tracks["Brow"].markers) == 7 + 3
    assert len(tracks["Ear"].markers) == 2


def test_doubtful_samples_are_written_as_disabled_markers(scene, clip):
    """A sample the extractor is not sure of (confidence below DOUBTFUL) is a muted marker at its place:
    the Movie Clip Editor shows it disabled for review, and a re-import takes it as a gap."""
    import dataclasses

    from addon.core.capture.video.tracking import DOUBTFUL

    clip.frame_start = 3
    src = holey_track(first_frame=5)
    ok = np.isfinite(src.positions).all(axis=2)
    conf = np.where(ok, 0.9, 0.0)
    doubtful = np.zeros_like(ok)
    doubtful[[2, 6], 0] = ok[[2, 6], 0]
    assert doubtful.sum() == 2
    conf[doubtful] = 0.5 * DOUBTFUL
    clipmod.write_clip_tracks(clip, dataclasses.replace(src, confidence=conf), "Review")
    t = clip.tracking.objects["Review"].tracks[src.names[0]]
    for i in np.flatnonzero(doubtful[:, 0]):
        m = t.markers.find_frame(3 + int(i), exact=True)
        assert m is not None and m.mute
        np.testing.assert_allclose(np.array(m.co) * SIZE, src.positions[i, 0], rtol=1e-6, atol=1e-5)
    back = clipmod.track_from_clip(clip, "Review")
    assert np.isnan(back.positions[doubtful[:, 0], 0]).all()
    kept = ok[:, 0] & ~doubtful[:, 0]
    assert np.isfinite(back.positions[kept, 0]).all()


def test_write_refuses_to_overwrite_unless_replace(scene, clip):
    src = holey_track(first_frame=1)
    clipmod.write_clip_tracks(clip, src)
    before = clipmod.track_from_clip(clip).positions.copy()
    short = Track(
        names=["Lip"],
        positions=np.array([[[10.0, 30.0]], [[40.0, 60.0]]]),
        rate=30.0,
        first_frame=4,
        units="px",
        up_axis="Y",
    )
    with pytest.raises(FaceLBSError, match="already has tracks 'Lip'"):
        clipmod.write_clip_tracks(clip, short)
    np.testing.assert_array_equal(clipmod.track_from_clip(clip).positions, before)

    clipmod.write_clip_tracks(clip, short, replace=True)
    lip = camera(clip).tracks["Lip"]
    assert [m.frame for m in lip.markers] == [4, 5]
    assert len(camera(clip).tracks) == 4  # rewritten in place, no Lip.001
    tr = clipmod.track_from_clip(clip, selected_only=False)
    np.testing.assert_array_equal(tr.positions[3:5, 1], [[10, 30], [40, 60]])  # exact in float32
    assert np.isnan(np.delete(tr.positions[:, 1], [3, 4], axis=0)).all()  # the old take is gone
    np.testing.assert_array_equal(tr.positions[:, [0, 2, 3]], before[:, [0, 2, 3]])


@pytest.mark.parametrize(
    "change, match",
    [
        (dict(positions=np.zeros((3, 1, 3))), "only 2D tracks"),
        (dict(units="m"), "needs pixels"),
        (dict(names=["A", "A"], positions=np.zeros((3, 2, 2))), "appears twice"),
        (dict(names=["x" * 64]), "longer than 63 bytes"),
        (dict(names=[""]), "empty name"),
        (dict(first_frame=-1), r"clip frames -1-1, outside"),
        (dict(positions=np.zeros((0, 1, 2))), "no samples"),
    ],
)
def test_write_rejects_bad_tracks(scene, clip, change, match):
    args = dict(names=["A"], positions=np.zeros((3, 1, 2)), rate=30.0, first_frame=1, units="px", up_axis="Y")
    args.update(change)
    with pytest.raises(FaceLBSError, match=match):
        clipmod.write_clip_tracks(clip, Track(**args))
    assert len(camera(clip).tracks) == 0


def test_write_makes_the_tracking_object_or_refuses_its_name(scene, clip):
    tr = Track(names=["A"], positions=np.full((2, 1, 2), 40.0), rate=30.0, first_frame=1, units="px", up_axis="Y")
    with pytest.raises(FaceLBSError, match="cannot be a tracking object name"):
        clipmod.write_clip_tracks(clip, tr, "x" * 70)
    assert [o.name for o in clip.tracking.objects] == ["Camera"]  # nothing left behind
    clipmod.write_clip_tracks(clip, tr, "Face")
    assert [o.name for o in clip.tracking.objects] == ["Camera", "Face"]
    assert not clip.tracking.objects["Face"].is_camera and len(camera(clip).tracks) == 0


def test_write_refuses_another_rate_than_the_movie(scene, movie):
    tr = Track(names=["A"], positions=np.zeros((3, 1, 2)), rate=30.0, first_frame=1, units="px", up_axis="Y")
    with pytest.raises(FaceLBSError, match="runs at 25 fps but the track at 30 Hz"):
        clipmod.write_clip_tracks(movie, tr)
    tr.rate = 25.0
    clipmod.write_clip_tracks(movie, tr)
    assert clipmod.track_from_clip(movie).names == ["A"]


# ---------------------------------------------------------------- operator


@pytest.fixture
def clip_op(registered):
    """The import operator registered (the add-on registers it once integrated)."""
    mine = not hasattr(bpy.types, "FACELBS_OT_import_clip")
    if mine:
        for cls in clipmod.CLASSES:
            bpy.utils.register_class(cls)
    yield bpy.ops.facelbs.import_clip
    if mine:
        for cls in reversed(clipmod.CLASSES):
            bpy.utils.unregister_class(cls)


def test_operator_class():
    for cls in clipmod.CLASSES:
        assert cls.bl_idname == "facelbs.import_clip"
        assert {"REGISTER", "UNDO"} <= set(cls.bl_options)


def test_operator_polls_for_a_face_and_a_clip(scene, footage, clip_op):
    assert not clip_op.poll()
    activate(make_face(scene))
    assert not clip_op.poll()  # no movie clip yet
    bpy.data.movieclips.load(str(footage["first"]))
    assert clip_op.poll()


def test_operator_reports_bad_input(scene, clip, clip_op):
    activate(make_face(scene))
    with pytest.raises(RuntimeError, match="there is no movie clip 'Nope'"):
        clip_op(clip="Nope")
    with pytest.raises(RuntimeError, match="has no tracks"):
        clip_op(clip=clip.name)
    add_track(camera(clip), "A", {1: (0.5, 0.5)})
    with pytest.raises(RuntimeError, match="no tracking object 'Head'"):
        clip_op(clip=clip.name, tracking_object="Head")
    assert not pipeline.marker_empties(bpy.context.active_object)


def test_operator_imports_clip_tracks_onto_the_face(scene, clip, footage, clip_op):
    if not hasattr(pipeline, "import_track_data"):
        pytest.skip("pipeline.import_track_data (a Track, not a path) is not in the pipeline yet")
    clip.frame_start = 21
    expected = tracked_clip(clip, footage["uv"])
    ob = activate(make_face(scene))
    assert clip_op(clip=clip.name, align="NONE", neutral_frame=0, reduce_keys=False) == {"FINISHED"}
    s = ob.facelbs
    assert [m.name for m in s.markers] == list(NAMES)
    assert s.has_track and s.dims == 2 and s.units == "px" and s.n_frames == N_FRAMES
    assert s.take == clip.name
    empties = pipeline.marker_empties(ob)
    assert sorted(empties) == sorted(NAMES)
    scene_frames = 21 + np.arange(N_FRAMES, dtype=np.float64)  # clip frame 1 is scene frame 21
    for j, name in enumerate(NAMES):
        ok = np.isfinite(expected[:, j, 0])
        e = empties[name]
        # A 2D track is the face's front plane: x -> local X, y -> local Z, nothing on Y.
        for axis, col in ((0, 0), (2, 1)):
            frames, values = anim.read_fcurve(e, "location", axis)
            np.testing.assert_array_equal(frames, scene_frames[ok])
            np.testing.assert_allclose(values, expected[ok, j, col], rtol=1e-6)
        assert anim.read_fcurve(e, "location", 1) is None
