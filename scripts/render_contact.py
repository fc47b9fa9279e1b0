"""Contact sheet of a real capture retargeted onto a real face (the README's pictures).

    .venv/bin/python scripts/render_contact.py [--out docs/animface_contact.png] [--cells 4] [--size 320]
                                               [--head-motion] [--falloff PAPER_AXIS,SMOOTH]
    .venv/bin/python scripts/render_contact.py --face ict [--take Cheeks] [--rows GEODESIC:SMOOTH,SHAPES]
    .venv/bin/python scripts/render_contact.py --face ict --mouth --rows EUCLIDEAN:PAPER_AXIS:SKIN,GEODESIC:SMOOTH

Imports Blender's OBJ of the MediaPipe canonical face (../shared/data/meshes), puts the AnimFace
'Cheeks' capture on it with the add-on's defaults for a 3D take (align AUTO, head stabilization;
the CSV is in centimetres with Y up and says neither), and for each falloff (one row each; the
paper's hard PAPER_AXIS clusters and the seam-free SMOOTH weights by default) builds the clusters,
bakes, and renders the neutral frame plus the take's most expressive frames (spread over the take)
with Workbench from a camera in front of the face, tiled into one PNG with the frame number and the
falloff on each cell. --head-motion also keys the removed head motion (the face then turns like the actor's).

--face ict: ICT-FaceKit's head with its 47 expression targets as shape keys instead, framed on the markers;
a row SHAPES is the take solved onto those keys (solve_shapes), SHAPES+LBS with the residual baked on top,
any other row a bake with that falloff (METHOD:FALLOFF picks the cluster method too; METHOD:FALLOFF:SKIN
takes every part of the head as skin, as FaceLBS did before it knew a head's parts). --mouth frames the
mouth and chin at the moments the chin moves most.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import bpy  # noqa: E402
import numpy as np  # noqa: E402

import addon  # noqa: E402
from addon.blender import pipeline  # noqa: E402

DATA = ROOT.parent / "shared" / "data"
TAKE = DATA / "face_mocap" / "AnimFace_{}MoCap_41markers_60Hz.csv"
MESH = DATA / "meshes" / "mediapipe_canonical_face_model.obj"
ICT = DATA / "meshes" / "ictfacekit_generic_neutral_mesh.obj"
ICT_KEYS = DATA / "meshes" / "ictfacekit_expressions47.npz"


def pick_frames(ob, n_cells, only=None):
    """The neutral sample and the take's most expressive samples (of the markers whose names contain
    ``only``, if given), at least a (cells + 1)-th of the take apart."""
    pos = pipeline.sample_markers(ob)
    if only:
        pos = pos[:, [j for j, m in enumerate(pipeline.marker_names(ob)) if only.lower() in m.lower()]]
    motion = np.nanmax(np.linalg.norm(pos - pos[ob.facelbs.neutral_frame], axis=2), axis=1)
    picks = [ob.facelbs.neutral_frame]
    gap = len(pos) / (n_cells + 1)  # different moments of the take, not one pose twice
    for k in np.argsort(-np.nan_to_num(motion), kind="stable"):
        if len(picks) == n_cells:
            break
        if all(abs(int(k) - q) >= gap for q in picks):
            picks.append(int(k))
    return [picks[0]] + sorted(picks[1:]), motion


def world_points(ob, local):
    m = np.array(ob.matrix_world)
    return local @ m[:3, :3].T + m[:3, 3]


def setup_view(scene, ob, size, on_markers=False, names=None):
    """An orthographic camera in front of the face (world -Y), a label in its corner, Workbench; framed
    on the whole mesh, or on the feature points (a head with its back and inner parts; names: only the
    ones whose names contain one of these)."""
    bpy.context.view_layer.update()
    pts = world_points(ob, pipeline.rest_positions(ob))
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    if on_markers:
        fps = pipeline.feature_points(ob)
        fps = {m: o for m, o in fps.items() if not names or any(n in m.lower() for n in names)}
        fp = np.array([o.matrix_world.translation for o in fps.values()])
        mid, half = 0.5 * (fp.min(axis=0) + fp.max(axis=0)), 0.5 * (fp.max(axis=0) - fp.min(axis=0))
        lo[[0, 2]], hi[[0, 2]] = (mid - 1.15 * half)[[0, 2]], (mid + 1.15 * half)[[0, 2]]
    centre = 0.5 * (lo + hi)
    extent = max(hi[0] - lo[0], hi[2] - lo[2]) * 1.12
    cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    scene.collection.objects.link(cam)
    cam.data.type = "ORTHO"
    cam.data.ortho_scale = extent
    cam.data.clip_end = 10 * extent
    cam.location = (centre[0], lo[1] - 3 * extent, centre[2])
    cam.rotation_euler = (math.pi / 2, 0.0, 0.0)  # looking along +Y at the face
    scene.camera = cam
    label = bpy.data.objects.new("Label", bpy.data.curves.new("Label", "FONT"))
    scene.collection.objects.link(label)
    label.data.size = 0.055 * extent
    label.parent = cam
    label.location = (-0.46 * extent, -0.46 * extent, -extent)
    r = scene.render
    r.engine = "BLENDER_WORKBENCH"
    r.resolution_x = r.resolution_y = size
    r.resolution_percentage = 100
    r.image_settings.file_format = "PNG"
    r.image_settings.color_mode = "BW"  # one colour anyway: a third of the PNG
    r.image_settings.color_depth = "8"
    r.image_settings.compression = 100
    r.dither_intensity = 0.0  # no noise: smaller PNG
    shading = scene.display.shading
    shading.light = "STUDIO"
    shading.color_type = "OBJECT"
    shading.show_cavity = True
    ob.color = (0.8, 0.62, 0.52, 1.0)
    label.color = (0.02, 0.02, 0.02, 1.0)
    scene.view_settings.view_transform = "Standard"  # the colours as given: a light background
    if scene.world is None:
        scene.world = bpy.data.worlds.new("World")
    scene.world.color = (0.9, 0.9, 0.9)
    return label


def render_row(scene, ob, samples, label, size, tag):
    """(size, len(samples) * size, 4) pixels: the samples side by side."""
    frames = pipeline.bake_frames(ob)
    cols = len(samples)
    sheet = np.ones((size, cols * size, 4), dtype=np.float32)
    with tempfile.TemporaryDirectory() as tmp:
        for i, k in enumerate(samples):
            f = int(round(frames[k]))
            scene.frame_set(f)
            label.data.body = f"{tag}, frame {f}" + (" (neutral)" if k == ob.facelbs.neutral_frame else "")
            scene.render.filepath = os.path.join(tmp, f"cell{i}.png")
            bpy.ops.render.render(write_still=True)
            img = bpy.data.images.load(scene.render.filepath)
            px = np.empty(size * size * 4, dtype=np.float32)
            img.pixels.foreach_get(px)
            bpy.data.images.remove(img)
            sheet[:, i * size : (i + 1) * size] = px.reshape(size, size, 4)
            print(f"  {tag} cell {i + 1}/{len(samples)}: scene frame {f}", flush=True)
    return sheet


def save_sheet(scene, rows, path):
    sheet = np.concatenate(rows[::-1], axis=0)  # image rows run bottom-up: first row on top
    if scene.render.image_settings.color_mode == "RGB":
        sheet = np.round(sheet * 40.0) / 40.0  # 41 levels a channel: a third of the PNG, the same picture
    out = bpy.data.images.new("contact", sheet.shape[1], sheet.shape[0])
    out.pixels.foreach_set(sheet.ravel())
    # Through the scene's settings: 8-bit grey at full compression keeps the sheet small for the README.
    out.save_render(os.fspath(path), scene=scene)
    bpy.data.images.remove(out)


def add_ict_keys(ob) -> int:
    """ICT-FaceKit's expression targets as the face's own shape keys, at rest (value 0)."""
    z = np.load(ICT_KEYS)
    return len(pipeline.add_keys(ob, z["names"], z["deltas"]))


def make_row(ob, scene, row):
    """Animate the face as one row asks: a bake with a falloff (METHOD:FALLOFF; METHOD:FALLOFF:SKIN with
    every part of the head taken as skin, as before FaceLBS knew parts), or SHAPES[+LBS]."""
    if row.startswith("SHAPES"):
        res = pipeline.solve_shapes(ob, residual="LBS" if row.endswith("+LBS") else "NONE", scene=scene)
        for w in res.warnings:
            print("warning:", w)
        return res.message
    method, falloff, *rest = row.split(":") if ":" in row else ("EUCLIDEAN", row)
    if rest == ["SKIN"] and not len(ob.facelbs.parts):
        pipeline.build_clusters(ob, method=method, falloff=falloff)  # the parts list, to set their kinds
    for part in ob.facelbs.parts:  # the kinds Build Clusters keeps (the list of an earlier build)
        part.kind = "SKIN" if rest == ["SKIN"] else part.found
    print(pipeline.build_clusters(ob, method=method, falloff=falloff).message)
    return pipeline.bake(ob, scene=scene).message


# Colours of the parts for --mouth (a colour attribute, Workbench's vertex colours): teeth and eyes ivory,
# gums and tongue red, the rest skin.
KIND_COLOURS = {"SKIN": (0.8, 0.62, 0.52), "ON_SKIN": (0.3, 0.22, 0.2), "RIGID": (0.95, 0.93, 0.85),
                "JAW": (0.95, 0.93, 0.85)}  # fmt: skip
GUMS = (0.75, 0.3, 0.3)


def colour_parts(ob, scene) -> None:
    """The head's parts as Build Clusters finds them, in colour (the sheet then in RGB)."""
    parts = pipeline.build_clusters(ob).info["parts"]
    col = np.zeros((len(ob.data.vertices), 4), dtype=np.float32)
    col[:, 3] = 1.0
    for p in parts:
        big = p.kind == "JAW" and len(p.vertices) > 1000  # the gums and tongue: one island, the largest
        col[p.vertices, :3] = GUMS if big else KIND_COLOURS[p.kind]
    attr = ob.data.color_attributes.new("parts", "FLOAT_COLOR", "POINT")
    attr.data.foreach_set("color", col.ravel())
    ob.data.color_attributes.active_color = attr
    scene.display.shading.color_type = "VERTEX"
    scene.render.image_settings.color_mode = "RGB"


def row_label(row) -> str:
    return row.replace("SHAPES", "shape keys").replace(":SKIN", ", all skin").replace(":", " ")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(ROOT / "docs" / "animface_contact.png"))
    ap.add_argument("--cells", type=int, default=4, help="frames per row (the neutral one first)")
    ap.add_argument("--size", type=int, default=320, help="pixels per cell (square)")
    ap.add_argument("--head-motion", action="store_true", help="key the removed head motion too")
    ap.add_argument(
        "--falloff",
        "--rows",
        dest="rows",
        default=None,
        help="one row each: cluster weights (PAPER_AXIS: the paper's hard clusters; SMOOTH; LINEAR; "
        "METHOD:FALLOFF), SHAPES, SHAPES+LBS (default PAPER_AXIS,SMOOTH; with --face ict GEODESIC:SMOOTH,SHAPES)",
    )
    ap.add_argument("--face", choices=("mediapipe", "ict"), default="mediapipe")
    ap.add_argument("--take", choices=("Cheeks", "Eyebrows"), default="Cheeks")
    ap.add_argument("--mouth", action="store_true", help="framed on the mouth and chin, at the jaw's widest")
    args = ap.parse_args(argv)
    take, mesh = Path(str(TAKE).format(args.take)), ICT if args.face == "ict" else MESH
    rows = args.rows or ("GEODESIC:SMOOTH,SHAPES" if args.face == "ict" else "PAPER_AXIS,SMOOTH")
    if not take.is_file() or not mesh.is_file():
        print(f"render_contact: needs {take} and {mesh}", file=sys.stderr)
        return 2
    out = Path(args.out).resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    addon.register()
    try:
        scene = bpy.context.scene
        scene.render.fps, scene.render.fps_base = 60, 1.0
        bpy.ops.wm.obj_import(filepath=str(mesh))
        ob = bpy.context.selected_objects[0]
        bpy.context.view_layer.objects.active = ob
        ob.data.shade_smooth()
        if args.face == "ict":
            print(f"{add_ict_keys(ob)} expression shape keys on {ob.name}")
        res = pipeline.import_track(
            ob, take, align="AUTO", units="CM", up_axis="Y", head_motion="EMPTY" if args.head_motion else "NONE"
        )
        print(res.message)
        for w in res.warnings:
            print("warning:", w)
        samples, motion = pick_frames(ob, args.cells, "chin" if args.mouth else None)
        size = ob.facelbs.align_face_size
        print(
            "cells: "
            + ", ".join(
                f"sample {k} (largest marker motion {100 * motion[k] / size:.1f}% of the face)" for k in samples
            )
        )
        label = setup_view(scene, ob, args.size, args.face == "ict", ("mouth", "chin") if args.mouth else None)
        if args.mouth:
            colour_parts(ob, scene)
        sheet = []
        for row in [r.strip().upper() for r in rows.split(",") if r.strip()]:
            print(make_row(ob, scene, row))
            sheet.append(render_row(scene, ob, samples, label, args.size, row_label(row)))
        save_sheet(scene, sheet, out)
        print(f"contact sheet {out} ({out.stat().st_size // 1024} KB)")
    finally:
        addon.unregister()  # bpy 4.5 hangs at exit with classes still registered
    return 0


if __name__ == "__main__":
    sys.exit(main())
