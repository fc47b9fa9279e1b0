"""Face markers from rendered footage: a Workbench render of a head with small flat-coloured dot
spheres acting out expressions and a head turn (one dot hidden for a few frames: a blink),
encoded to MP4 with OpenCV, then extracted (addon.core.video) and checked against the dots'
projections (bpy_extras.object_utils.world_to_camera_view); also the import operator and a
movie clip on the same file."""

from __future__ import annotations

import math

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")
cv2 = pytest.importorskip("cv2")

from blhelpers import activate, make_face  # noqa: E402
from bpy_extras.object_utils import world_to_camera_view  # noqa: E402

from addon.blender import clip as clipmod  # noqa: E402
from addon.blender import operators, pipeline
from addon.core.capture import video  # noqa: E402
from addon.core.track import load_track  # noqa: E402

W, H = 640, 480
N_FRAMES = 30
FPS = 24
HEAD = (0.80, 0.78, 1.05)  # ellipsoid semi-axes: lateral, depth, height (mesh units)
DOT_R = 0.02  # about 4.6 px at the camera's 2.8-unit width
BLINK = ("Brow_L", range(11, 16))  # scene frames the dot is hidden on (1-based)
SKIN = (0.62, 0.38, 0.27, 1.0)  # linear RGB; Standard view transform
COLOURS = {
    "white": (1.0, 1.0, 1.0, 1.0),
    "green": (0.05, 0.8, 0.08, 1.0),
    "blue": (0.04, 0.2, 1.0, 1.0),
    "yellow": (1.0, 0.85, 0.02, 1.0),
}

# Dots: name -> (longitude, latitude) in degrees on the head (0, 0 = the front, +x = the actor's left
# = the image's right), and the expression that moves them (d longitude, d latitude at full strength).
DOTS = {
    "Fore_L": ((22, 38), (0, 2)),
    "Fore_R": ((-22, 38), (0, 2)),
    "Brow_L": ((24, 22), (0, 5)),
    "Brow_R": ((-24, 22), (0, 5)),
    "Brow_M": ((0, 24), (0, 3)),
    "Nose": ((0, 2), (0, 0)),
    "Cheek_L": ((32, -6), (3, 3)),
    "Cheek_R": ((-32, -6), (-3, 3)),
    "Mouth_L": ((17, -24), (6, 4)),
    "Mouth_R": ((-17, -24), (-6, 4)),
    "Lip_Up": ((0, -18), (0, 1)),
    "Lip_Low": ((0, -32), (0, -6)),
    "Chin": ((0, -45), (0, -7)),
    "Jaw_L": ((30, -36), (1, -5)),
    "Jaw_R": ((-30, -36), (-1, -5)),
}


def _ellipsoid_point(lon, lat, lift):
    """The point at (longitude, latitude) on the head ellipsoid (the face looks along -Y), moved
    ``lift`` along the surface normal."""
    a, b, c = HEAD
    lo, la = math.radians(lon), math.radians(lat)
    p = np.array([a * math.cos(la) * math.sin(lo), -b * math.cos(la) * math.cos(lo), c * math.sin(la)])
    n = p / np.array([a * a, b * b, c * c])
    return p + lift * n / np.linalg.norm(n)


def _sphere_mesh(name, radius, segments=32, rings=16, scale=(1.0, 1.0, 1.0)):
    import bmesh

    me = bpy.data.meshes.new(name)
    bm = bmesh.new()
    bmesh.ops.create_uvsphere(bm, u_segments=segments, v_segments=rings, radius=radius)
    bm.to_mesh(me)
    bm.free()
    co = np.empty(3 * len(me.vertices), dtype=np.float32)
    me.vertices.foreach_get("co", co)
    me.vertices.foreach_set("co", (co.reshape(-1, 3) * np.array(scale, dtype=np.float32)).ravel())
    me.update()
    return me


def _strength(f):
    """Expression strength on scene frame f: smooth up from frame 6 to 18, back to 0 by frame 28."""
    t = np.clip((f - 6) / 12.0, 0, 1) if f < 18 else np.clip((28 - f) / 10.0, 0, 1)
    return t * t * (3 - 2 * t)


def _key_all(obj, path, values, frames):
    """Keys for a float vector property, one per frame, through fcurve keyframe_points (no per-key inserts)."""
    values = np.asarray(values, dtype=np.float64)
    act = obj.animation_data_create()
    if act.action is None:
        act.action = bpy.data.actions.new(f"{obj.name}Action")
    for i in range(values.shape[1]):
        fc = _fcurve(obj, path, i)
        fc.keyframe_points.add(len(frames))
        co = np.empty(2 * len(frames), dtype=np.float32)
        co[0::2] = frames
        co[1::2] = values[:, i]
        fc.keyframe_points.foreach_set("co", co)
        fc.keyframe_points.foreach_set("interpolation", np.full(len(frames), 0, dtype=np.int32))  # CONSTANT
        fc.update()


def _fcurve(obj, path, index):
    ad = obj.animation_data
    action = ad.action
    if hasattr(action, "fcurve_ensure_for_datablock"):
        return action.fcurve_ensure_for_datablock(obj, path, index=index)
    return action.fcurves.new(path, index=index)  # pragma: no cover - older Blender


@pytest.fixture(scope="module")
def footage(tmp_path_factory):
    """The rendered take: PNG frames, an MP4 of them, and each dot's projected centre per frame."""
    out = tmp_path_factory.mktemp("face_footage")
    bpy.ops.wm.read_factory_settings(use_empty=True)
    sc = bpy.context.scene
    sc.render.engine = "BLENDER_WORKBENCH"
    sc.render.resolution_x, sc.render.resolution_y, sc.render.resolution_percentage = W, H, 100
    sc.render.fps, sc.render.fps_base = FPS, 1.0
    sc.frame_start, sc.frame_end = 1, N_FRAMES
    sc.display.shading.light = "FLAT"
    sc.display.shading.color_type = "OBJECT"
    sc.display.render_aa = "5"
    sc.view_settings.view_transform = "Standard"
    sc.render.image_settings.file_format = "PNG"
    sc.world = bpy.data.worlds.new("Backdrop")
    sc.world.color = (0.05, 0.07, 0.12)
    cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
    cam.data.type = "ORTHO"
    cam.data.ortho_scale = 2.8
    cam.location = (0.0, -10.0, 0.05)
    cam.rotation_euler = (math.pi / 2, 0.0, 0.0)
    sc.collection.objects.link(cam)
    sc.camera = cam

    head = bpy.data.objects.new("Head", _sphere_mesh("Head", 1.0, 64, 32, HEAD))
    head.color = SKIN
    sc.collection.objects.link(head)
    # Dark eyes and red lips: features the default detection must not take for dots.
    eye_me = _sphere_mesh("Eye", 0.07, 24, 12, (1.0, 0.5, 0.6))
    for side in (-1, 1):
        eye = bpy.data.objects.new(f"Eye{side}", eye_me)
        eye.location = tuple(_ellipsoid_point(22 * side, 10, 0.0))
        eye.color = (0.02, 0.02, 0.03, 1.0)
        eye.parent = head
        sc.collection.objects.link(eye)
    lips = bpy.data.objects.new("Lips", _sphere_mesh("Lips", 0.16, 32, 16, (1.0, 0.35, 0.22)))
    lips.location = tuple(_ellipsoid_point(0, -25, -0.03))
    lips.color = (0.5, 0.06, 0.07, 1.0)
    lips.parent = head
    sc.collection.objects.link(lips)

    frames = np.arange(1, N_FRAMES + 1, dtype=np.float64)
    strength = np.array([_strength(f) for f in frames])
    turn = np.radians(14.0) * np.sin(2 * np.pi * (frames - 1) / N_FRAMES)  # head turn (Z)
    nod = np.radians(6.0) * np.sin(2 * np.pi * (frames - 1) / N_FRAMES * 1.5)  # and nod (X)
    _key_all(head, "rotation_euler", np.stack([nod, np.zeros_like(nod), turn], 1), frames)
    _key_all(
        head,
        "location",
        np.stack([0.04 * np.sin(frames / 5), np.zeros_like(frames), 0.03 * np.cos(frames / 7)], 1),
        frames,
    )

    dot_me = _sphere_mesh("Dot", DOT_R, 24, 12)
    objs = {}
    for k, (name, ((lon, lat), (dlon, dlat))) in enumerate(DOTS.items()):
        ob = bpy.data.objects.new(name, dot_me)
        ob.color = list(COLOURS.values())[k % 4]
        ob.parent = head
        sc.collection.objects.link(ob)
        # Centred a hair above the surface along its normal, so no part of the sphere sinks in.
        loc = np.array([_ellipsoid_point(lon + s * dlon, lat + s * dlat, DOT_R + 0.002) for s in strength])
        _key_all(ob, "location", loc, frames)
        objs[name] = ob
    blink_name, blink_frames = BLINK
    hidden = np.isin(frames, list(blink_frames)).astype(np.float64)
    _key_all(objs[blink_name], "hide_render", hidden[:, None], frames)

    names = list(DOTS)
    truth = np.empty((N_FRAMES, len(names), 2))
    visible = np.ones((N_FRAMES, len(names)), dtype=bool)
    for i, f in enumerate(frames.astype(int)):
        sc.frame_set(int(f))
        for j, name in enumerate(names):
            u, v, _d = world_to_camera_view(sc, cam, objs[name].matrix_world.translation)
            truth[i, j] = (u * W, v * H)  # Track pixels: (0, 0) at the bottom-left corner, y up
            visible[i, j] = not objs[name].hide_render
    sc.render.filepath = str(out / "frame_")
    bpy.ops.render.render(animation=True)
    first = out / "frame_0001.png"
    imgs = [cv2.imread(str(out / f"frame_{k:04d}.png")) for k in range(1, N_FRAMES + 1)]
    mp4 = out / "face.mp4"
    vw = cv2.VideoWriter(str(mp4), cv2.VideoWriter_fourcc(*"mp4v"), float(FPS), (W, H))
    for img in imgs:
        vw.write(img)
    vw.release()
    return {"dir": out, "first": first, "mp4": mp4, "truth": truth, "visible": visible, "names": names}


def _compare(track, footage):
    """(errors (frames, dots) px, column of the track for each dot). Dots are matched to the
    track's markers on the neutral frame (0); every frame then checks identities."""
    truth, visible = footage["truth"], footage["visible"]
    p = track.positions
    d0 = np.linalg.norm(p[0][:, None] - truth[0][None], axis=-1)
    col = d0.argmin(0)
    assert len(set(col.tolist())) == truth.shape[1], "two dots matched to one marker"
    err = np.linalg.norm(p[:, col] - truth, axis=-1)
    # No identity swaps: on every frame a marker is nearest its own dot, by a wide margin.
    for i in range(len(p)):
        ok = visible[i] & np.isfinite(p[i, col, 0])
        d = np.linalg.norm(p[i, col][ok][:, None] - truth[i][ok][None], axis=-1)
        assert (d.argmin(1) == np.arange(ok.sum())).all(), f"identity swap on frame {i}"
    return err, col


def test_rendered_take_extracts_to_a_fraction_of_a_pixel(footage):
    tr = video.extract_track(footage["mp4"])
    assert tr.n_markers == len(DOTS), tr.warnings  # no eye, lip or edge taken for a dot
    assert tr.n_frames == N_FRAMES and tr.rate == FPS and tr.units == "px" and tr.up_axis == "Y"
    err, col = _compare(tr, footage)
    vis = footage["visible"]
    gaps = np.isnan(tr.positions[:, col, 0])
    np.testing.assert_array_equal(gaps, ~vis)  # gaps exactly where the dot was hidden
    e = err[vis]
    assert np.median(e) <= 0.3 and e.max() <= 1.5, (np.median(e), e.max())
    # The blinking dot has its name back after the blink (same column, right place).
    j = footage["names"].index(BLINK[0])
    after = max(BLINK[1])  # scene frame after the blink = index max(frames)
    assert err[after:, j].max() <= 1.5


def test_png_sequence_of_the_take(footage):
    tr = load_track(footage["first"], default_rate=FPS)
    assert tr.n_markers == len(DOTS) and tr.n_frames == N_FRAMES and tr.first_frame == 1
    err, col = _compare(tr, footage)
    vis = footage["visible"]
    np.testing.assert_array_equal(np.isnan(tr.positions[:, col, 0]), ~vis)
    assert np.median(err[vis]) <= 0.3 and err[vis].max() <= 1.5


def test_dot_centre_convention(footage):
    """The take's truth: world_to_camera_view's (0, 0) is the bottom-left corner, so (u * W, v * H)
    is a Track position; a dot on the camera's axis is found at the frame's centre."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    sc = bpy.context.scene
    sc.render.engine = "BLENDER_WORKBENCH"
    sc.render.resolution_x, sc.render.resolution_y, sc.render.resolution_percentage = 160, 120, 100
    sc.display.shading.light = "FLAT"
    sc.display.shading.color_type = "OBJECT"
    sc.display.render_aa = "16"
    sc.view_settings.view_transform = "Standard"
    sc.world = bpy.data.worlds.new("Skin")
    sc.world.color = SKIN[:3]
    cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
    cam.data.type = "ORTHO"
    cam.data.ortho_scale = 1.6
    cam.location, cam.rotation_euler = (0.0, -10.0, 0.0), (math.pi / 2, 0.0, 0.0)
    sc.collection.objects.link(cam)
    sc.camera = cam
    me = _sphere_mesh("Dot", 0.05, 24, 12)
    at = [(0.0, 0.0, 0.0), (0.41, 0.0, 0.27)]
    for k, p in enumerate(at):
        ob = bpy.data.objects.new(f"Dot{k}", me)
        ob.location, ob.color = p, (1.0, 1.0, 1.0, 1.0)
        sc.collection.objects.link(ob)
    sc.render.image_settings.file_format = "PNG"
    sc.render.filepath = str(footage["dir"] / "centre.png")
    bpy.ops.render.render(write_still=True)
    found = video.detect_markers(cv2.imread(sc.render.filepath))
    want = [
        world_to_camera_view(sc, cam, ob.matrix_world.translation) for ob in (sc.objects["Dot1"], sc.objects["Dot0"])
    ]
    want = np.array([(u * 160, v * 120) for u, v, _d in want])
    np.testing.assert_allclose(want[1], (80.0, 60.0), atol=1e-4)  # float32 matrices
    np.testing.assert_allclose(found, want, atol=0.1)  # Workbench's AA pattern: a few hundredths off


def test_import_operator_reads_the_video(scene, footage):
    assert "*.mp4" in operators._track_glob().split(";") and "*.png" in operators._track_glob().split(";")
    glob = bpy.ops.facelbs.import_track.get_rna_type().properties["filter_glob"].default
    assert "*.mp4" in glob.split(";")
    scene.render.fps = FPS
    ob = activate(make_face(scene))
    assert bpy.ops.facelbs.import_track(
        filepath=str(footage["mp4"]), align="NONE", fill_gaps=False, rate_mode="SET_SCENE"
    ) == {"FINISHED"}
    s = ob.facelbs
    assert s.has_track and s.dims == 2 and s.units == "px" and s.n_frames == N_FRAMES
    assert len(s.markers) == len(DOTS)
    assert sorted(pipeline.marker_empties(ob)) == sorted(m.name for m in s.markers)


def test_extracted_track_writes_into_a_movie_clip(scene, footage):
    tr = video.extract_track(footage["mp4"])
    clip = bpy.data.movieclips.load(str(footage["mp4"]))
    assert tuple(clip.size) == (W, H) and clip.fps == FPS
    scene.render.fps = FPS
    assert clipmod.write_clip_tracks(clip, tr, "Face") == tr.names
    back = clipmod.track_from_clip(clip, "Face")
    assert back.names == tr.names and back.first_frame == 1 and back.n_frames == N_FRAMES
    want = (tr.positions / [W, H]).astype(np.float32).astype(np.float64) * [W, H]
    np.testing.assert_array_equal(np.isnan(back.positions), np.isnan(tr.positions))
    ok = np.isfinite(tr.positions)
    np.testing.assert_allclose(back.positions[ok], want[ok], rtol=1e-6, atol=1e-4)
