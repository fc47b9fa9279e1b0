"""The FaceLBS demo: Suzanne acts out the built-in sample performance, from a real capture file.

    .venv/bin/python scripts/demo.py [--out out] [--no-video] [--video-frames A-B] [--no-contact]
                                     [--method EUCLIDEAN|GEODESIC] [--falloff SMOOTH|PAPER_AXIS|LINEAR]

(or just ``bash scripts/demo.sh``). Builds a subdivided Suzanne, places the 33
sample markers on her face, writes the sample take (neutral, smile, surprise,
jaw open, with head motion, marker jitter and a short gap) as a C3D file in
millimetres (out/demo_take.c3d), and runs the real pipeline from that file, the
way scripts/facelbs.py does: import (fit onto the face, head stabilization, the
head motion onto an empty the face follows), build clusters (seam-free SMOOTH
weights; --falloff PAPER_AXIS for the paper's), bake. Adds a camera
and lights in front of the face, saves out/demo.blend (set up to render
out/demo.mp4 with `blender -b out/demo.blend -a`), renders out/demo.mp4
(Workbench) and a contact sheet of the key poses (out/demo_contact.png).

The .blend plays and renders without the add-on: shape keys, an action, an
empty and a Child Of constraint.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
for p in (ROOT, ROOT / "scripts"):
    if str(p) not in sys.path:
        sys.path.insert(0, str(p))

import bpy  # noqa: E402
import facelbs as cli  # noqa: E402  (scripts/facelbs.py: the pipeline run, camera and render helpers)
import numpy as np  # noqa: E402

from addon.core.capture import mapping, sample  # noqa: E402

FPS = 24
SECONDS = 8.0
SUBSURF_LEVELS = 2  # Suzanne's 507 vertices -> 7,958
FACE_NAME = "Suzanne"
TAKE_NAME = "demo_take"
PRESET = "optitrack_face_33"  # the marker layout of FACE_MARKERS_33
# The head turns +-12 degrees (left during the smile, right during the jaw opening) and nods 4.
HEAD_TURN, HEAD_NOD = 12.0, 4.0
# A short dropout the import fills (fill_gaps, up to 10 frames): the left upper cheek, 7 frames.
GAP = ("Cheek_L_Upper", 70, 7)
# Seam-free weights: the paper's hard clusters (PAPER_AXIS) tear Suzanne's mouth open at the jaw.
FALLOFF = "SMOOTH"
VIDEO_SIZE = (480, 480)
# Workbench anti-aliasing for the movie: FXAA keeps 192 frames at 480x480 to about 15-30 s on a
# 2-core machine without a GPU (8 samples take three times as long); the contact sheet uses 8.
VIDEO_AA = "FXAA"
CONTACT_COLUMNS = 3
CONTACT_CELL = (400, 400)

_t0 = time.perf_counter()


def say(msg: str) -> None:
    print(f"[demo {time.perf_counter() - _t0:5.1f}s] {msg}", flush=True)


def build_suzanne():
    bpy.ops.mesh.primitive_monkey_add(size=2.0, location=(0.0, 0.0, 0.0))
    ob = bpy.context.active_object
    ob.name = ob.data.name = FACE_NAME
    mod = ob.modifiers.new("Subdivision", "SUBSURF")
    mod.levels = SUBSURF_LEVELS
    with bpy.context.temp_override(object=ob, active_object=ob):
        bpy.ops.object.modifier_apply(modifier=mod.name)
    ob.data.shade_smooth()
    return ob


def vertex_coords(ob) -> np.ndarray:
    me = ob.data
    buf = np.empty(3 * len(me.vertices), dtype=np.float32)
    me.vertices.foreach_get("co", buf)
    return buf.reshape(-1, 3).astype(np.float64)


def write_take(take, out: Path) -> Path:
    """The take as a capture file: C3D in millimetres, as capture systems write it."""
    from addon.core.capture.readers.c3d import write_c3d

    path = out / "demo_take.c3d"
    # Blender units are metres; capture systems write millimetres (POINT:UNITS 'mm').
    write_c3d(path, dataclasses.replace(take, positions=take.positions * 1000.0, units="mm"))
    return path


def add_lights(scene, ob):
    """A key and a fill area light aimed at the face (for Eevee/Cycles; Workbench has its own)."""
    target = ob.matrix_world.translation
    for name, energy, size, loc in (
        ("Key Light", 400.0, 3.0, (2.5, -4.0, 3.0)),
        ("Fill Light", 120.0, 4.0, (-3.0, -3.5, 0.5)),
    ):
        data = bpy.data.lights.new(name, "AREA")
        data.energy = energy
        data.size = size
        light = bpy.data.objects.new(name, data)
        scene.collection.objects.link(light)
        light.location = loc
        # An area light shines along its local -Z.
        light.rotation_euler = (target - light.location).to_track_quat("-Z", "Y").to_euler()
    if scene.world is None:
        scene.world = bpy.data.worlds.new("World")
    scene.world.color = (0.05, 0.05, 0.06)


def render_contact_sheet(scene, cells, path):
    """Render ``cells`` [(label, scene frame)] with Workbench and tile them into one PNG, reading order."""
    r = scene.render
    w, h = CONTACT_CELL
    r.engine = "BLENDER_WORKBENCH"
    r.resolution_x, r.resolution_y, r.resolution_percentage = w, h, 100
    cli.set_output_format(scene, "cell.png")
    rows = math.ceil(len(cells) / CONTACT_COLUMNS)
    sheet = np.ones((rows * h, CONTACT_COLUMNS * w, 4), dtype=np.float32)
    with tempfile.TemporaryDirectory() as tmp:
        for i, (_label, frame) in enumerate(cells):
            scene.frame_set(frame)
            r.filepath = os.path.join(tmp, f"cell{i}.png")
            bpy.ops.render.render(write_still=True)
            img = bpy.data.images.load(r.filepath)
            px = np.empty(w * h * 4, dtype=np.float32)
            img.pixels.foreach_get(px)
            bpy.data.images.remove(img)
            # Image rows run bottom-up; the sheet's first row is its top.
            row, col = divmod(i, CONTACT_COLUMNS)
            y0 = (rows - 1 - row) * h
            sheet[y0 : y0 + h, col * w : (col + 1) * w] = px.reshape(h, w, 4)
    out = bpy.data.images.new("FaceLBS contact sheet", CONTACT_COLUMNS * w, rows * h, alpha=True)
    out.pixels.foreach_set(sheet.ravel())
    out.filepath_raw = os.fspath(path)
    out.file_format = "PNG"
    out.save()
    bpy.data.images.remove(out)


def _size(path) -> str:
    n = os.path.getsize(path)
    return f"{n / 1e6:.1f} MB" if n >= 1e6 else f"{n / 1e3:.0f} kB"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(ROOT / "out"), help="output folder (default: <repo>/out)")
    ap.add_argument("--no-video", action="store_true", help="skip the movie render")
    ap.add_argument("--video-frames", metavar="A-B", help="render only these frames into the movie")
    ap.add_argument("--no-contact", action="store_true", help="skip the contact-sheet render")
    ap.add_argument("--method", default="EUCLIDEAN", help="clustering method (default EUCLIDEAN, the paper's)")
    ap.add_argument(
        "--falloff",
        default=FALLOFF,
        help=f"weight falloff (default {FALLOFF}; PAPER_AXIS is the paper's, with its seams)",
    )
    args = ap.parse_args(argv)
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    blend_path = out / "demo.blend"
    video_path = out / "demo.mp4"
    contact_path = out / "demo_contact.png"
    video_frames = cli.parse_frames(args.video_frames, "--video-frames") if args.video_frames else None

    say(f"Blender {bpy.app.version_string}, output folder {out}")
    bpy.ops.wm.read_factory_settings(use_empty=True)
    api = cli.load_addon()
    try:
        return _run(api, args, out, blend_path, video_path, contact_path, video_frames)
    finally:
        # bpy 4.5 as a module hangs at interpreter exit while add-on classes are registered.
        api.unregister()


def _run(api, args, out, blend_path, video_path, contact_path, video_frames) -> int:
    scene = bpy.context.scene
    scene.render.fps, scene.render.fps_base = FPS, 1.0
    scene.frame_start = 1

    ob = build_suzanne()
    verts = vertex_coords(ob)
    say(f"Suzanne subdivided to {len(verts):,} vertices")

    neutral = sample.place_markers(verts, front_axis="-Y", up_axis="Z", layout="SUZANNE")
    take = sample.sample_performance(
        neutral,
        rate=FPS,
        seconds=SECONDS,
        seed=0,
        jitter=0.0005,
        gap=GAP,
        head_motion=True,
        head_turn=HEAD_TURN,
        head_nod=HEAD_NOD,
    )
    take_path = write_take(take, out)
    say(
        f"sample performance: {take.summary()}, head motion on, "
        f"gap {GAP[0]} frames {GAP[1]}-{GAP[1] + GAP[2] - 1} -> {take_path}"
    )

    # The markers this layout's preset calls stable (forehead, nose bridge): they move only with
    # the skull. The automatic choice would also take the lower eyelids, which the smile lifts.
    stable = ", ".join(mapping.stable_markers(take.names, mapping.load_preset(PRESET)))
    bpy.context.view_layer.objects.active = ob
    ob.select_set(True)
    cli.run_pipeline(
        api,
        ob,
        str(take_path),
        # AUTO fits the millimetre take onto Suzanne; the head motion goes onto an empty the face follows.
        align="AUTO",
        take_name=TAKE_NAME,
        stabilize=True,
        head_motion="EMPTY",
        stable_markers=stable,
        method=args.method.upper(),
        falloff=args.falloff.upper(),
        scene=scene,
        log=lambda step, msg: say(f"{step}: {msg}"),
    )
    s = ob.facelbs
    # The fit must have put the markers on Suzanne's face: feature points where they were placed.
    fps = api.pipeline.feature_points(ob)
    got = np.array([tuple(fps[m].location) for m in sample.FACE_MARKERS_33])
    miss = float(np.linalg.norm(got - neutral, axis=1).max()) / sample.face_size(neutral)
    if miss > 0.02:
        raise SystemExit(
            f"demo: the take did not land on Suzanne's face (feature points up to "
            f"{100 * miss:.1f}% of the face size from the markers)"
        )
    say(f"feature points within {100 * miss:.3f}% of the face size of where the markers were placed")

    scene.frame_start = int(math.floor(s.bake_frame_start))
    scene.frame_end = int(math.ceil(s.bake_frame_end))
    scene.render.resolution_x, scene.render.resolution_y = VIDEO_SIZE
    scene.render.resolution_percentage = 100
    cli.add_front_camera(scene, ob, margin=1.25)
    add_lights(scene, ob)
    keys = sample.key_frames(FPS, SECONDS)
    first = scene.frame_start
    poses = [(name, first + keys[name]) for name in ("neutral", "smile", "surprise", "jaw_open")]
    say("pose frames: " + ", ".join(f"{n} {f}" for n, f in poses))

    # Saved ready to render: `blender -b demo.blend -a` writes demo.mp4 beside it.
    cli.set_engine(scene, "workbench")
    scene.display.render_aa = VIDEO_AA
    scene.render.filepath = "//" + video_path.name
    cli.set_output_format(scene, video_path.name)
    scene.frame_set(first + keys["smile"])
    bpy.ops.wm.save_as_mainfile(filepath=str(blend_path), check_existing=False)
    say(f"saved {blend_path}")

    if not args.no_video:
        saved = scene.frame_start, scene.frame_end
        if video_frames is not None:
            scene.frame_start, scene.frame_end = video_frames
        t = time.perf_counter()
        cli.render_animation(scene, str(video_path), log=lambda step, msg: say(f"{step}: {msg}"))
        say(f"movie {video_path}: {scene.frame_end - scene.frame_start + 1} frames in {time.perf_counter() - t:.1f} s")
        scene.frame_start, scene.frame_end = saved

    cells = []
    if not args.no_contact:
        cells = poses + [
            ("smile->surprise", (poses[1][1] + poses[2][1]) // 2),
            ("back to neutral", first + int(0.78 * (take.n_frames - 1))),
        ]
        scene.display.render_aa = "8"
        render_contact_sheet(scene, cells, contact_path)
        say(f"contact sheet {contact_path}")

    print()
    print("FaceLBS demo done:")
    print(f"  take ({take_path.suffix[1:].upper()})       {take_path}   ({_size(take_path)})")
    print(
        f"  scene            {blend_path}   ({_size(blend_path)}; frames {scene.frame_start}-"
        f"{scene.frame_end}, plays and renders without the add-on)"
    )
    if not args.no_video:
        print(f"  movie            {video_path}   ({_size(video_path)})")
    if not args.no_contact:
        print(f"  contact sheet    {contact_path}   ({_size(contact_path)}: {', '.join(n for n, _f in cells)})")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
