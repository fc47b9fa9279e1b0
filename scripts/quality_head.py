"""FaceLBS on a production head, end to end with the defaults, against ground truth (`quality.py head`).

ICT-FaceKit's head (../shared/data/meshes) and the real AnimFace 41-marker layout where the default AUTO
align puts it (the Cheeks take imported, Build Clusters, the feature-point vertices read). Then:

- each expression target that moves some marker by at least 0.5 % of the face size, as a held pose of
  one track (the markers at their feature points moved by its deltas), imported with align NONE, no
  stabilization, no jitter filter, Build Clusters and Bake with the defaults; on the face skin (the
  vertices and edges of the M_Face faces):
    rel  = RMS(baked - true displacement) / RMS(true displacement)
    bend = p99.5 of |uniform Laplacian of the baked displacement| / the same of the true one
           (above 1 the bake creases where the real expression does not);
- the real takes (Cheeks, Eyebrows) baked with the defaults: every 10th sample whose displacement RMS
  is at least a quarter of the take's largest, its bend against that of the nearest natural face, the
  non-negative blend of the expressions that moves the feature points most like the bake does.

Needs bpy (the venvs); imported by quality.py, and by the tests for a few cases.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import bpy
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import addon  # noqa: E402
from addon.blender import pipeline  # noqa: E402
from addon.core.track import Track  # noqa: E402

DATA = ROOT.parent / "shared" / "data"
HEAD = "meshes/ictfacekit_generic_neutral_mesh.obj"
EXPRESSIONS = "meshes/ictfacekit_expressions47.npz"
TAKE = "face_mocap/AnimFace_{}MoCap_41markers_60Hz.csv"
TAKES = ("Cheeks", "Eyebrows")
SKIN_MATERIAL = "M_Face"
SEEN = 0.005  # an expression is measured if it moves some marker by this share of the face size
HOLD = 3  # samples each expression is held for; the middle one is measured
PERCENTILE = 99.5


def open_head(data=DATA):
    """ICT-FaceKit's head imported into an empty scene at 30 fps, active and selected."""
    if not _registered():
        addon.register()
    bpy.ops.wm.read_factory_settings(use_empty=True)
    if not _registered():
        addon.register()
    sc = bpy.context.scene
    sc.render.fps, sc.render.fps_base, sc.frame_start = 30, 1.0, 1
    bpy.ops.wm.obj_import(filepath=str(Path(data) / HEAD))
    ob = bpy.context.selected_objects[0]
    bpy.context.view_layer.objects.active = ob
    return ob


def _registered() -> bool:
    return hasattr(bpy.types.Object, "facelbs")


def face_skin(ob) -> tuple:
    """(vertices (V,), edges (E, 2)) of the faces with the skin material, read in bulk."""
    me = ob.data
    slots = [i for i, sl in enumerate(ob.material_slots) if sl.material and sl.material.name.startswith(SKIN_MATERIAL)]
    if not slots:
        raise RuntimeError(f"{ob.name!r} has no {SKIN_MATERIAL} material")
    n_poly = len(me.polygons)
    mi, start, total = (np.empty(n_poly, np.int32) for _ in range(3))
    me.polygons.foreach_get("material_index", mi)
    me.polygons.foreach_get("loop_start", start)
    me.polygons.foreach_get("loop_total", total)
    loop_edge = np.empty(len(me.loops), np.int32)
    me.loops.foreach_get("edge_index", loop_edge)
    ev = np.empty(2 * len(me.edges), np.int32)
    me.edges.foreach_get("vertices", ev)
    sel = np.isin(mi, slots)
    loops = np.concatenate([np.arange(a, a + t) for a, t in zip(start[sel], total[sel])])
    edges = ev.reshape(-1, 2)[np.unique(loop_edge[loops])].astype(np.int64)
    return np.unique(edges), edges


def laplacian_norm(d, verts, edges) -> np.ndarray:
    """|uniform Laplacian| of the field d (N, 3) at verts: each vertex minus the mean of its edge neighbours."""
    n = len(d)
    total = np.zeros((n, 3))
    count = np.zeros(n)
    for a, b in ((0, 1), (1, 0)):
        np.add.at(total, edges[:, a], d[edges[:, b]])
        np.add.at(count, edges[:, a], 1.0)
    lap = d - total / np.maximum(count, 1.0)[:, None]
    return np.linalg.norm(lap[verts], axis=1)


def rel_error(d, true, verts) -> float:
    return float(np.sqrt(((d[verts] - true[verts]) ** 2).sum(1).mean() / (true[verts] ** 2).sum(1).mean()))


def bend(d, true, verts, edges) -> float:
    ref = np.percentile(laplacian_norm(true, verts, edges), PERCENTILE)
    return float(np.percentile(laplacian_norm(d, verts, edges), PERCENTILE) / ref)


def evaluated(ob, frame) -> np.ndarray:
    """(N, 3) the evaluated mesh at a scene frame (subframes too)."""
    whole = int(np.floor(frame))
    bpy.context.scene.frame_set(whole, subframe=float(frame - whole))
    me = ob.evaluated_get(bpy.context.evaluated_depsgraph_get()).data
    buf = np.empty(3 * len(me.vertices), np.float32)
    me.vertices.foreach_get("co", buf)
    return buf.reshape(-1, 3).astype(np.float64)


def take_path(data, take) -> str:
    return str(Path(data) / TAKE.format(take))


def feature_vertices(data=DATA, take="Cheeks", build=None) -> tuple:
    """(marker names, their feature-point vertices): where the default AUTO align puts the take's layout."""
    ob = open_head(data)
    pipeline.import_track(ob, take_path(data, take), align="AUTO", units="CM", up_axis="Y")
    res = pipeline.build_clusters(ob, **(build or {}))
    return res.info["markers"], np.asarray(res.info["clusters"].centroid_index)


def load_expressions(data=DATA) -> tuple:
    with np.load(Path(data) / EXPRESSIONS) as z:
        return [str(n) for n in z["names"]], z["deltas"].astype(np.float64)


def expressions(names, vertices, data=DATA, build=None, which=None, fields=None) -> list:
    """[{name, rel, bend}] of each seen expression (or of those named in ``which``), baked as held poses of
    one track with the defaults (build: Build Clusters options instead); fields: a dict that gets each
    one's (baked, true) displacement (N, 3) by name."""
    enames, deltas = load_expressions(data)
    ob = open_head(data)
    rest = pipeline.rest_positions(ob)
    verts, edges = face_skin(ob)
    size = float(np.linalg.norm(np.ptp(rest[verts], axis=0)))
    picked = [i for i, n in enumerate(enames) if which is None or n in which]
    seen = [i for i in picked if np.linalg.norm(deltas[i][vertices], axis=1).max() >= SEEN * size]
    fp = rest[vertices]
    poses = [fp] + [fp + deltas[i][vertices] for i in seen for _ in range(HOLD)]
    track = Track(names=list(names), positions=np.stack(poses), rate=bpy.context.scene.render.fps)
    pipeline.import_track_data(ob, track, align="NONE", stabilize=False, filter_jitter=False)
    pipeline.build_clusters(ob, **(build or {}))
    pipeline.bake(ob)
    frames = pipeline.bake_frames(ob)
    rows = []
    for k, i in enumerate(seen):
        got = evaluated(ob, frames[1 + k * HOLD + HOLD // 2]) - rest
        true = deltas[i]
        rows.append({"name": enames[i], "rel": rel_error(got, true, verts), "bend": bend(got, true, verts, edges)})
        if fields is not None:
            fields[enames[i]] = (got, true)
    return rows


def take_frames(take, data=DATA, build=None, step=10, share=0.25) -> list:
    """[{frame, bend}] of a real take's moving samples (every ``step``-th whose displacement RMS on the skin
    is at least ``share`` of the take's largest): the bake's bend against the nearest blend of expressions."""
    from scipy.optimize import nnls

    _enames, deltas = load_expressions(data)
    ob = open_head(data)
    rest = pipeline.rest_positions(ob)
    verts, edges = face_skin(ob)
    pipeline.import_track(ob, take_path(data, take), align="AUTO", units="CM", up_axis="Y")
    vertices = np.asarray(pipeline.build_clusters(ob, **(build or {})).info["clusters"].centroid_index)
    pipeline.bake(ob)
    frames = pipeline.bake_frames(ob)[::step]
    got = np.stack([evaluated(ob, f) - rest for f in frames])
    rms = np.sqrt((got[:, verts] ** 2).sum(axis=2).mean(axis=1))
    basis = deltas[:, vertices].reshape(len(deltas), -1).T
    rows = []
    for k in np.flatnonzero(rms >= share * rms.max()):
        blend, _res = nnls(basis, got[k][vertices].ravel())
        natural = np.einsum("k,knc->nc", blend, deltas)
        rows.append({"frame": float(frames[k]), "bend": bend(got[k], natural, verts, edges)})
    return rows


def summary(rows, key) -> dict:
    v = np.array([r[key] for r in rows])
    return {"median": float(np.median(v)), "p90": float(np.percentile(v, 90)), "max": float(v.max()), "n": len(v)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="quality.py head", description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", default=str(DATA), help="the shared data folder (default: ../shared/data)")
    ap.add_argument("--method", help="Build Clusters method instead of the default")
    ap.add_argument("--falloff", help="Build Clusters falloff instead of the default")
    ap.add_argument("--no-takes", action="store_true", help="the expressions only")
    args = ap.parse_args(argv)
    if not (Path(args.data) / HEAD).is_file():
        print(f"error: {Path(args.data) / HEAD} not found (the shared data folder)", file=sys.stderr)
        return 2
    build = {k: v.upper() for k, v in (("method", args.method), ("falloff", args.falloff)) if v}
    t0 = time.perf_counter()
    names, vertices = feature_vertices(args.data, build=build)
    rows = expressions(names, vertices, args.data, build=build)
    print(f"{'expression':<18} {'rel':>6} {'bend':>6}")
    for r in rows:
        print(f"{r['name']:<18} {r['rel']:>6.3f} {r['bend']:>6.2f}")
    rel, bd = summary(rows, "rel"), summary(rows, "bend")
    worst = sorted(rows, key=lambda r: -r["bend"])[:3]
    print(
        f"{rel['n']} expressions seen: rel median {rel['median']:.3f} p90 {rel['p90']:.3f}; bend median "
        f"{bd['median']:.2f} p90 {bd['p90']:.2f} max {bd['max']:.2f} ("
        + ", ".join(f"{r['name']} {r['bend']:.2f}" for r in worst)
        + ")"
    )
    if not args.no_takes:
        for take in TAKES:
            s = summary(take_frames(take, args.data, build=build), "bend")
            print(
                f"{take}: {s['n']} moving frames, bend vs the nearest blend of expressions median "
                f"{s['median']:.2f} max {s['max']:.2f}"
            )
    print(f"({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
