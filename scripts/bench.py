"""FaceLBS benchmark (not a test): the bulk paths against their targets and the naive way.

    .venv/bin/python scripts/bench.py [--vertices 100000] [--frames 10000] [--repeat 3] [--only bake]

A ~100k-vertex face-like grid, the 33 sample markers and a 10,000-frame sample
take (written as CSV to a temp folder and imported, untimed). Each benchmark
times its fast path (best of --repeat runs) and, where there is one, the naive
way beside it (one run) for the ratio. Prints a table; exits 0 whatever the
times (it reports missed targets, it does not fail on them). Runs in about a
minute.

To add a row: write ``def bench_x(ctx) -> list[Row]`` and append it to
BENCHMARKS. ``ctx`` (a Context) holds the object, take and helpers; a benchmark
may change the object's groups/keys but must leave it usable for the next one.
"""

from __future__ import annotations

import argparse
import gc
import math
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import bpy  # noqa: E402
import numpy as np  # noqa: E402

import addon  # noqa: E402
from addon.blender import anim, pipeline, vgroups  # noqa: E402
from addon.core.capture import sample  # noqa: E402
from addon.core.deform import weights  # noqa: E402

NAIVE_BAKE_FRAMES = 1000  # keyframe_insert is timed on this many frames, then scaled
NAIVE_BAKE_CO_MARKERS = 3  # per-vertex key co writes timed on this many markers' keys, then scaled


from bench_common import Context, Row, best_of, face_grid, once, remove_object, say, scratch_object  # noqa: E402


def feature_positions(ob):
    fps = pipeline.feature_points(ob)
    names = [m for m in pipeline.marker_names(ob) if m in fps]
    return names, np.array([tuple(fps[m].location) for m in names], dtype=np.float64)


# ---------------------------------------------------------------- benchmarks


def bench_import(ctx):
    t = once(lambda: pipeline.import_track(ctx.ob, ctx.track_path, align="NONE"))
    return [
        Row(
            f"import_track ({ctx.n_frames:,}-frame CSV)",
            t,
            notes=["informational: parse + 33 animated empties; not a target"],
        )
    ]


def _naive_clusters(ctx, falloff):
    """Same numpy clustering, then one vertex_group.add per vertex and group."""
    rest = pipeline.rest_positions(ctx.ob)
    names, pos = feature_positions(ctx.ob)
    tmp = scratch_object(rest)

    def run():
        cw = weights.build_clusters(rest, pos, falloff=falloff)
        for j, m in enumerate(names):
            members = np.flatnonzero(cw.labels == j).tolist()
            for c, g in enumerate(weights.group_names(m, falloff)):
                vg = tmp.vertex_groups.new(name=g)
                w = cw.weights[:, c].tolist()
                for i in members:
                    if w[i] > 0.0:
                        vg.add([i], w[i], "REPLACE")

    try:
        return once(run)
    finally:
        remove_object(tmp)


def _bench_clusters(ctx, falloff):
    t = best_of(ctx.repeat, lambda: pipeline.build_clusters(ctx.ob, method="EUCLIDEAN", falloff=falloff))
    n_groups = ctx.ob.facelbs.n_groups
    naive = _naive_clusters(ctx, falloff)
    return [Row(f"build_clusters {falloff} ({n_groups} groups)", t, 0.5, naive)]


def bench_clusters_linear(ctx):
    return _bench_clusters(ctx, "LINEAR")


def bench_clusters_paper(ctx):
    # Last of the cluster rows: the bake rows below bake these per-axis groups.
    return _bench_clusters(ctx, "PAPER_AXIS")


def _naive_bake(ctx, plan, dF, scale, W, basis, frames):
    """Per-vertex shape-key co writes and keyframe_insert per frame, on a scratch copy.

    Both are timed on a subset and scaled linearly: co writes on
    NAIVE_BAKE_CO_MARKERS markers' keys, keyframe_insert on NAIVE_BAKE_FRAMES frames
    of every key. (Linear is generous to keyframe_insert: inserting into a long
    curve does not get cheaper.)
    """
    tmp = scratch_object(basis)
    try:
        tmp.shape_key_add(name="Basis", from_mix=False)
        kbs = [tmp.shape_key_add(name=name, from_mix=False) for name, *_ in plan]
        co_subset = [i for i, (_n, j, _a, _c) in enumerate(plan) if j < NAIVE_BAKE_CO_MARKERS]

        def write_co():
            for i in co_subset:
                _name, j, a, c = plan[i]
                co = basis.copy()
                co[:, a] += W[:, c] * scale[j, a]
                data = kbs[i].data
                for v, p in enumerate(co.tolist()):
                    data[v].co = p

        t_co = once(write_co) * len(plan) / max(1, len(co_subset))

        nf = min(NAIVE_BAKE_FRAMES, len(frames))
        fr = frames[:nf].tolist()

        def insert_keys():
            for i, (_name, j, a, _c) in enumerate(plan):
                kb = kbs[i]
                vals = (dF[:nf, j, a] / scale[j, a]).tolist()
                for f, v in zip(fr, vals):
                    kb.value = v
                    kb.keyframe_insert("value", frame=f)

        t_keys = once(insert_keys) * len(frames) / nf
    finally:
        remove_object(tmp)
    return t_co + t_keys, len(co_subset), nf


def bench_bake(ctx):
    ob = ctx.ob
    t = best_of(ctx.repeat, lambda: pipeline.bake(ob))
    res = pipeline.bake(ob)  # untimed: the pieces the floor and the naive way need
    keys = res.info["keys"]
    dF, scale, frames = res.info["dF"], res.info["scales"], res.info["frames"]
    names = pipeline.marker_names(ob)
    kinfo = {}
    for j, m in enumerate(names):
        for a, ax in enumerate("XYZ"):
            kinfo[f"{pipeline.KEY_PREFIX}{m}.{ax}"] = (j, a, f"FP.{m}.{ax}")
    gnames = [kinfo[k][2] for k in keys]
    W = vgroups.read_groups(ob, gnames).astype(np.float64)
    basis = pipeline.rest_positions(ob)
    plan = [(k, kinfo[k][0], kinfo[k][1], c) for c, k in enumerate(keys)]
    key = ob.data.shape_keys

    # The floor: only the arithmetic and the bulk copies into existing keys and curves.
    def floor():
        for name, j, a, c in plan:
            co = basis.copy()
            co[:, a] += W[:, c] * scale[j, a]
            key.key_blocks[name].points.foreach_set("co", np.ascontiguousarray(co, dtype=np.float32).ravel())
            fc = anim.find_fcurve(key, pipeline.key_path(name))
            kv = np.empty(2 * len(frames), dtype=np.float32)
            kv[0::2] = frames
            kv[1::2] = dF[:, j, a] / scale[j, a]
            fc.keyframe_points.foreach_set("co", kv)

    t_floor = best_of(ctx.repeat, floor)
    act = ob.facelbs.takes[0].action.name

    # The bulk floor: what any bake must do, in bulk: read the groups, write the keys and dense curves.
    def bulk():
        Wg = vgroups.read_groups(ob, gnames)
        co = basis.astype(np.float32)
        for name, j, a, c in plan:
            col = co[:, a].copy()
            co[:, a] += Wg[:, c] * np.float32(scale[j, a])
            key.key_blocks[name].points.foreach_set("co", co.ravel())
            co[:, a] = col
            anim.write_fcurve(key, pipeline.key_path(name), 0, frames, dF[:, j, a] / scale[j, a],
                              group="FaceLBS", default_action_name=act)  # fmt: skip

    t_bulk = best_of(ctx.repeat, bulk)
    pipeline.bake(ob)  # the take as the bake makes it again (the floor wrote dense curves)

    naive, n_co, nf = _naive_bake(ctx, plan, dF, scale, W, basis, frames)
    n_keys = len(keys)
    return [
        Row(
            f"bake ({n_keys} keys x {len(frames):,} frames)",
            t,
            1.0,
            naive,
            [
                f"naive bake: per-vertex key.data[i].co timed on {NAIVE_BAKE_CO_MARKERS} markers' "
                f"{n_co} keys and scaled to {n_keys}; keyframe_insert timed on {nf:,} frames "
                f"and scaled linearly to {len(frames):,}"
            ],
        ),
        Row(
            "bake numpy floor (offsets + foreach_set)",
            t_floor,
            notes=[
                "floor: key offsets computed and copied into existing keys/curves; "
                "no group reading, no key or curve creation"
            ],
        ),
        Row(
            f"bake, reduction on, against its bulk floor ({t_bulk:.3f} s; goal 1.5x)",
            t,
            1.5 * t_bulk,
            notes=[f"bulk floor: the groups read, {n_keys} keys and their dense curves written in bulk; the bake "
                   f"is {t / t_bulk:.2f}x it"],
        ),
    ]  # fmt: skip


REBAKE_SIZES = (10_000, 30_000)  # beside the bench's own face
REBAKE_GOAL = {10_000: None, 30_000: 0.010, 100_000: 0.040}  # seconds, one painted group


def _time_rebake(ob, repeat, axis=".X") -> float:
    """Best time of pipeline.bake(ob, groups=[one group]) right after a stroke-like change to that group."""
    g = ob.vertex_groups[f"FP.{pipeline.marker_names(ob)[5]}{axis}"]
    members = list(range(0, len(ob.data.vertices), 97))[:50]
    k = [0]

    def paint_and_rebake():
        k[0] += 1
        g.add(members, 0.2 + 0.01 * (k[0] % 50), "REPLACE")
        t0 = time.perf_counter()
        res = pipeline.bake(ob, groups=[g.name])
        want = [f"FaceLBS.{g.name[3:]}"] if axis else [f"FaceLBS.{g.name[3:]}.{a}" for a in "XYZ"]
        assert res.info["partial"] and sorted(res.info["keys"]) == want, res.message
        return time.perf_counter() - t0

    return min(paint_and_rebake() for _ in range(max(3, repeat)))


def _live_row(ob, repeat) -> Row:
    """A weight change and the view-layer update after it, live on against live off."""
    from addon.blender import live

    g = ob.vertex_groups[f"FP.{pipeline.marker_names(ob)[7]}.Z"]
    ob.vertex_groups.active_index = g.index
    members = list(range(0, len(ob.data.vertices), 89))[:50]
    k = [0]

    def stroke():
        k[0] += 1
        g.add(members, 0.3 + 0.01 * (k[0] % 50), "REPLACE")
        bpy.context.view_layer.update()

    stroke()
    t_off = best_of(max(3, repeat), stroke)
    ob.facelbs.live = True
    n = len(live.history)
    t_on = best_of(max(3, repeat), stroke)
    ob.facelbs.live = False
    assert len(live.history) - n >= 3, "live did not re-bake"
    return Row(
        f"live: a weight change, then the view-layer update ({len(ob.data.vertices):,} vertices)",
        t_on,
        notes=[f"live's share: {t_on - t_off:.3f} s beside Blender's own update of the face ({t_off:.3f} s)"],
    )


def bench_rebake(ctx):
    """One painted group re-baked (pipeline.bake(groups=...)) at 10k / 30k / 100k vertices, and the bake
    operator's own cost beside the function's."""
    rows = []
    for n in REBAKE_SIZES:
        ob, verts = face_grid(n)
        neutral = sample.place_markers(verts, front_axis="-Y", up_axis="Z")
        take = sample.sample_performance(neutral, rate=24.0, seconds=1000 / 24.0, seed=0)
        path = Path(sample.write_csv(take, ctx.tmp / f"rebake_{n}.csv"))
        pipeline.import_track(ob, path, align="NONE")
        pipeline.build_clusters(ob, method="EUCLIDEAN", falloff="PAPER_AXIS")
        pipeline.bake(ob)
        rows.append((len(verts), _time_rebake(ob, ctx.repeat)))
        pipeline.clear(ob)
        remove_object(ob)
    ob = ctx.ob
    if not ob.facelbs.n_keys:
        pipeline.bake(ob)  # (bench_bake, when it ran, baked it already)
    rows.append((len(ob.data.vertices), _time_rebake(ob, ctx.repeat)))
    out = [
        Row(
            f"re-bake one painted group ({n:,} vertices, 99 keys)",
            t,
            REBAKE_GOAL.get(round(n, -4)),
            notes=[] if i else ["re-bake: read the one group, compare and rewrite its key; no curve is touched"],
        )
        for i, (n, t) in enumerate(rows)
    ]
    out.append(_live_row(ob, ctx.repeat))
    bpy.context.view_layer.objects.active = ob
    with bpy.context.temp_override(object=ob, active_object=ob):
        t_op = best_of(ctx.repeat, lambda: bpy.ops.facelbs.bake())
    t_fn = best_of(ctx.repeat, lambda: pipeline.bake(ob))
    out.append(
        Row(
            f"bake operator ({len(ob.data.vertices):,} vertices, {ctx.n_frames:,} frames)",
            t_op,
            notes=[
                f"the operator's own cost: {t_op - t_fn:.3f} s over pipeline.bake's {t_fn:.3f} s "
                "(bpy.ops evaluates the view layer before and after)"
            ],  # fmt: skip
        )
    )
    return out


def bench_defaults(ctx):
    """Build Clusters with the defaults (GEODESIC, SMOOTH: distances, the diffusion, the groups) on a 100k
    face in <= 3 s, and one painted group of them re-baked in <= 10 ms."""
    ob, verts = face_grid(100_000)
    neutral = sample.place_markers(verts, front_axis="-Y", up_axis="Z")
    take = sample.sample_performance(neutral, rate=24.0, seconds=1000 / 24.0, seed=0)
    pipeline.import_track(ob, Path(sample.write_csv(take, ctx.tmp / "defaults.csv")), align="NONE")
    res = {}
    t_build = best_of(ctx.repeat, lambda: res.update(r=pipeline.build_clusters(ob)))
    pipeline.bake(ob)
    t_rebake = _time_rebake(ob, ctx.repeat, axis="")
    full = res["r"].info["clusters"].full
    support = float((full > 0).mean(axis=0).mean())
    pipeline.clear(ob)
    remove_object(ob)
    n = f"{len(verts):,} vertices, {full.shape[1]} markers"
    return [
        Row(f"build_clusters defaults GEODESIC SMOOTH ({n})", t_build, 3.0,
            notes=[f"defaults: each group covers {100 * support:.0f} % of the face on average (local)"]),
        Row(f"re-bake one painted SMOOTH group ({n}, 3 keys)", t_rebake, 0.010),
    ]  # fmt: skip


def bench_c3d_load(ctx):
    """A 100-marker x 100,000-frame float C3D (160 MB) loads in <= 1 s."""
    from addon.core.capture.readers import c3d
    from addon.core.track import Track, load_track

    rng = np.random.default_rng(1)
    n_f, n_m = 100_000, 100
    pos = np.cumsum(rng.normal(scale=0.5, size=(n_f, n_m, 3)), axis=0).astype(np.float32)
    pos[rng.random((n_f, n_m)) < 0.01] = np.nan
    path = ctx.tmp / "bench_100x100k.c3d"
    c3d.write_c3d(
        path,
        Track(names=[f"M{i:03d}" for i in range(n_m)], positions=pos, rate=100.0, units="mm"),
        processor="intel",
        storage="float",
    )
    del pos
    gc.collect()
    t_bytes = best_of(ctx.repeat, lambda: path.read_bytes())
    t = best_of(ctx.repeat, lambda: load_track(path))
    size = path.stat().st_size / 1e6
    path.unlink()
    return [
        Row(
            f"load C3D ({n_m} markers x {n_f:,} frames, {size:.0f} MB)",
            t,
            1.0,
            notes=[f"reading the C3D's bytes alone: {t_bytes:.3f} s"],
        )
    ]


def _bench_video(path, n_frames, width=1280, height=720, fps=30.0, seed=2):
    """A 720p MPEG-4 (mp4v) take: the 33 sample markers as white, green, blue and yellow dots
    (radius 5 px, anti-aliased) swaying and smiling on shaded, textured skin."""
    import cv2

    rng = np.random.default_rng(seed)
    tex = cv2.GaussianBlur(rng.normal(0.0, 1.0, (height, width)).astype(np.float32), (0, 0), 3.0) * 25.0
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    shade = 0.75 + 0.25 * np.cos((xx - width / 2) / width * 2.5) * np.cos((yy - height / 2) / height * 2.0)
    skin = np.array([120, 150, 200], np.float32)  # BGR
    back = np.clip(skin * shade[..., None] + tex[..., None], 0, 255).astype(np.uint8)
    lay = np.array([sample.LAYOUTS["HUMAN"][n] for n in sample.FACE_MARKERS_33])
    base = np.c_[width / 2 + 260 * lay[:, 0], height / 2 + 300 - 600 * lay[:, 1]]  # image pixels, y down
    mouth = np.array([n.startswith(("Mouth", "Lip", "Chin", "Jaw")) for n in sample.FACE_MARKERS_33])
    colours = [(255, 255, 255), (60, 220, 60), (230, 120, 40), (40, 220, 230)]
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (width, height))
    for k in range(n_frames):
        t = k / fps
        p = base + [40 * math.sin(1.3 * t), 25 * math.sin(0.9 * t)]
        p[mouth, 1] += 12 * math.sin(2.1 * t) ** 2
        img = back.copy()
        for j, (x, y) in enumerate(p):
            cv2.circle(img, (int(round(16 * x)), int(round(16 * y))), 80, colours[j % 4], -1, cv2.LINE_AA, 4)
        vw.write(img)
    vw.release()


def bench_video(ctx):
    """Face markers from video, decoding included, >= 200 frames/s for 33 dots in 720p."""
    import cv2

    from addon.core.capture import video

    n = 300
    path = ctx.tmp / "bench_720p_33dots.mp4"
    _bench_video(path, n)

    def decode():
        cap = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG)
        while cap.read()[0]:
            pass
        cap.release()

    t_decode = best_of(ctx.repeat, decode)
    tracks = []
    t = best_of(ctx.repeat, lambda: tracks.append(video.extract_track(path)))
    tr = tracks[-1]
    path.unlink()
    return [
        Row(
            f"extract_track (1280x720 MP4, {n} frames, {tr.n_markers} dots)",
            t,
            n / 200.0,
            notes=[
                f"video: {n / t:.0f} frames/s extracted (target >= 200), decoding alone "
                f"{n / t_decode:.0f} frames/s; {100 * tr.gap_fraction:.1f}% gaps"
            ],
        )
    ]


def mesh_edges(ob):
    """(e, 2) vertex indices of the face's edges, one foreach_get."""
    me = ob.data
    e = np.empty(2 * len(me.edges), dtype=np.int32)
    me.edges.foreach_get("vertices", e)
    return e.reshape(-1, 2)


def bench_clusters_smooth(ctx):
    """GEODESIC + SMOOTH weights (surface distances, dense per-marker weights) in <= 5 s."""
    rest = pipeline.rest_positions(ctx.ob)
    names, pos = feature_positions(ctx.ob)
    cw = None

    def run():
        nonlocal cw
        cw = weights.build_clusters(rest, pos, falloff="SMOOTH", method="GEODESIC", edges=mesh_edges(ctx.ob))

    t = best_of(ctx.repeat, run)
    t_write = once(
        lambda: vgroups.write_groups(ctx.ob, {f"bench.smooth.{m}": cw.group_values(j, 0) for j, m in enumerate(names)})
    )
    vgroups.remove_groups(ctx.ob, [f"bench.smooth.{m}" for m in names])
    return [
        Row(
            f"SMOOTH weights GEODESIC ({len(names)} markers, core + edge read)",
            t,
            5.0,
            notes=[f"SMOOTH weights: writing the {len(names)} groups takes another {t_write:.3f} s"],
        )
    ]


from bench_takes import (  # noqa: E402
    bench_batch_jobs,
    bench_playback,
    bench_production_head,
    bench_reduce_animface,
    bench_solve_shapes,
    bench_take_size,
)

BENCHMARKS = [
    bench_c3d_load,
    bench_video,
    bench_import,
    bench_clusters_linear,
    bench_clusters_paper,
    bench_bake,
    bench_rebake,
    bench_clusters_smooth,
    bench_defaults,
    bench_reduce_animface,
    bench_production_head,
    bench_take_size,
    bench_playback,
    bench_solve_shapes,
    bench_batch_jobs,
]

SETUP = (bench_import, bench_clusters_paper)


# ---------------------------------------------------------------- report


def fmt_table(rows):
    head = ["step", "time (s)", "target", "met?", "naive (s)", "ratio"]
    body = []
    for r in rows:
        met = "" if r.target is None else ("yes" if r.seconds <= r.target else "NO")
        body.append(
            [
                r.step,
                f"{r.seconds:.3f}",
                "-" if r.target is None else f"<= {r.target:g}",
                met or "-",
                "-" if r.naive is None else f"{r.naive:.2f}",
                "-" if r.naive is None else f"{r.naive / r.seconds:.2g}x",
            ]
        )
    widths = [max(len(h), *(len(b[i]) for b in body)) for i, h in enumerate(head)]
    line = lambda cells: "| " + " | ".join(c.ljust(w) for c, w in zip(cells, widths)) + " |"  # noqa: E731
    out = [line(head), "|" + "|".join("-" * (w + 2) for w in widths) + "|"]
    out += [line(b) for b in body]
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="FaceLBS benchmark")
    ap.add_argument("--vertices", type=int, default=100_000)
    ap.add_argument("--frames", type=int, default=10_000)
    ap.add_argument("--repeat", type=int, default=3, help="runs of each fast path; the best counts")
    ap.add_argument("--only", action="append", metavar="NAME", help="(repeatable) run only bench_NAME, e.g. bake")
    args = ap.parse_args(argv)
    t_start = time.perf_counter()

    bpy.ops.wm.read_factory_settings(use_empty=True)
    addon.register()
    scene = bpy.context.scene
    scene.render.fps, scene.render.fps_base = 24, 1.0

    rows = []
    with tempfile.TemporaryDirectory(prefix="facelbs_bench_") as tmp:
        tmp = Path(tmp)
        ob, verts = face_grid(args.vertices)
        neutral = sample.place_markers(verts, front_axis="-Y", up_axis="Z")
        take = sample.sample_performance(neutral, rate=24.0, seconds=args.frames / 24.0, seed=0)
        track_path = Path(sample.write_csv(take, tmp / "bench_take.csv"))
        say(
            f"Blender {bpy.app.version_string}: {len(verts):,} vertices, {take.n_markers} markers, "
            f"{take.n_frames:,} frames ({track_path.stat().st_size / 1e6:.0f} MB CSV)"
        )
        ctx = Context(ob=ob, track_path=track_path, n_frames=take.n_frames, repeat=args.repeat, tmp=tmp)
        wanted = lambda b: not args.only or b.__name__.removeprefix("bench_") in args.only  # noqa: E731
        # The face's track and groups come from these two: they run for any later row.
        chosen = [b for b in BENCHMARKS if wanted(b) or (b in SETUP and any(map(wanted, BENCHMARKS)))]
        for bench in chosen:
            t0 = time.perf_counter()
            new = bench(ctx)
            rows += new
            say(
                f"{bench.__name__}: {', '.join(f'{r.seconds:.3f} s' for r in new)} "
                f"({time.perf_counter() - t0:.0f} s with naive runs)"
            )

    print()
    print(
        f"FaceLBS benchmark, Blender {bpy.app.version_string}, {len(verts):,} vertices, "
        f"{take.n_markers} markers, {take.n_frames:,} frames; fast paths: best of {args.repeat}"
    )
    print(fmt_table(rows))
    notes = [n for r in rows for n in r.notes]
    for n in notes:
        print(f"  * {n}")
    missed = [r for r in rows if r.target is not None and r.seconds > r.target]
    print()
    if missed:
        for r in missed:
            print(f"TARGET MISSED: {r.step}: {r.seconds:.3f} s > {r.target:g} s")
    else:
        print("All targets met.")
    print(f"(total bench time {time.perf_counter() - t_start:.0f} s)")
    return 0


if __name__ == "__main__":
    try:
        rc = main(sys.argv[1:])
    finally:
        # bpy 4.5 as a module hangs at interpreter exit while an operator class
        # is still registered.
        if hasattr(bpy.types, "FACELBS_OT_bake"):
            addon.unregister()
    sys.exit(0)
