"""Bend heat map: where a baked face creases and the real expression does not (the README's picture).

    .venv/bin/python scripts/render_bend.py [--out docs/ict_bend_heatmap.png] [--size 300]
                                            [--expressions jawLeft,mouthSmile_L] [--rows SHEPARD,SMOOTH]

ICT-FaceKit's head with the real AnimFace layout (quality_head: where the default AUTO align puts it), each
expression target baked as a held pose with each row's falloff (GEODESIC), and the true expression. Every
cell is the face as it moves, coloured by |uniform Laplacian of its displacement| (scripts/quality_head.py's
bend) on one scale per expression: black 0, yellow twice the true expression's 99.5th percentile; the
label gives the cell's bend (1: as smooth as the real face). Workbench, front view on the markers.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
for _p in (ROOT, ROOT / "scripts"):
    if str(_p) not in sys.path:
        sys.path.insert(0, str(_p))

import bpy  # noqa: E402
import numpy as np  # noqa: E402
import quality_head as qh  # noqa: E402
from render_contact import save_sheet, setup_view  # noqa: E402

from addon.blender import pipeline  # noqa: E402

# inferno-like stops: black, purple, red, orange, yellow
STOPS = np.array([[0.0, 0.0, 0.02], [0.34, 0.06, 0.43], [0.73, 0.21, 0.33], [0.98, 0.55, 0.04], [0.99, 1.0, 0.64]])


def colours(x) -> np.ndarray:
    """(N, 4) RGBA of values x in [0, 1] (clipped) on STOPS."""
    t = np.clip(x, 0.0, 1.0) * (len(STOPS) - 1)
    out = np.ones((len(t), 4), dtype=np.float32)
    for c in range(3):
        out[:, c] = np.interp(t, np.arange(len(STOPS)), STOPS[:, c])
    return out


def cell(scene, ob, rest, disp, value, skin, label, text, path) -> np.ndarray:
    """(size, size, 4) pixels of the face moved by disp (N, 3), its skin (N,) bool coloured by value (N,) in
    [0, 1], the rest grey."""
    ob.data.vertices.foreach_set("co", (rest + disp).astype(np.float32).ravel())
    ob.data.update()
    col = ob.data.color_attributes.get("bend") or ob.data.color_attributes.new("bend", "FLOAT_COLOR", "POINT")
    rgba = colours(value)
    rgba[~skin, :3] = 0.6
    col.data.foreach_set("color", rgba.ravel())
    ob.data.color_attributes.active_color = col
    label.data.body = text
    scene.render.filepath = str(path)
    bpy.ops.render.render(write_still=True)
    img = bpy.data.images.load(str(path))
    size = scene.render.resolution_x
    px = np.empty(size * size * 4, dtype=np.float32)
    img.pixels.foreach_get(px)
    bpy.data.images.remove(img)
    return px.reshape(size, size, 4)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(ROOT / "docs" / "ict_bend_heatmap.png"))
    ap.add_argument("--size", type=int, default=300, help="pixels per cell (square)")
    ap.add_argument("--expressions", default="jawLeft,mouthSmile_L")
    ap.add_argument("--rows", default="SHEPARD,SMOOTH", help="falloffs, one column each after the true face")
    ap.add_argument("--data", default=str(qh.DATA))
    args = ap.parse_args(argv)
    if not (Path(args.data) / qh.HEAD).is_file():
        print(f"render_bend: needs {Path(args.data) / qh.HEAD}", file=sys.stderr)
        return 2
    which = [e.strip() for e in args.expressions.split(",") if e.strip()]
    falloffs = [f.strip().upper() for f in args.rows.split(",") if f.strip()]
    names, vertices = qh.feature_vertices(args.data)
    baked = {}
    for f in falloffs:
        fields = {}
        rows = qh.expressions(names, vertices, args.data, build={"falloff": f}, which=which, fields=fields)
        baked[f] = (fields, {r["name"]: r["bend"] for r in rows})
    try:
        ob = qh.open_head(args.data)
        ob.data.shade_smooth()
        pipeline.import_track(ob, qh.take_path(args.data, "Cheeks"), align="AUTO", units="CM", up_axis="Y")
        scene = bpy.context.scene
        label = setup_view(scene, ob, args.size, on_markers=True)
        scene.display.shading.color_type = "VERTEX"
        scene.render.image_settings.color_mode = "RGB"
        rest = pipeline.rest_positions(ob)
        verts, edges = qh.face_skin(ob)
        skin = np.zeros(len(rest), bool)
        skin[verts] = True
        grid = []
        with tempfile.TemporaryDirectory() as tmp:
            for e in which:
                true = baked[falloffs[0]][0][e][1]
                lap_true = qh.laplacian_norm(true, np.arange(len(rest)), edges)
                scale = 2.0 * np.percentile(lap_true[verts], qh.PERCENTILE)
                row = [cell(scene, ob, rest, true, lap_true / scale, skin, label, f"{e}, true", Path(tmp) / "t.png")]
                for f in falloffs:
                    got = baked[f][0][e][0]
                    lap = qh.laplacian_norm(got, np.arange(len(rest)), edges) / scale
                    text = f"{e}, {f}: bend {baked[f][1][e]:.2f}"
                    row.append(cell(scene, ob, rest, got, lap, skin, label, text, Path(tmp) / f"{f}.png"))
                    print(f"  {text}", flush=True)
                grid.append(np.concatenate(row, axis=1))
        out = Path(args.out).resolve()
        out.parent.mkdir(parents=True, exist_ok=True)
        save_sheet(scene, grid, out)
        print(f"bend heat map {out} ({out.stat().st_size // 1024} KB)")
    finally:
        import addon

        addon.unregister()  # bpy 4.5 hangs at exit with classes still registered
    return 0


if __name__ == "__main__":
    sys.exit(main())
