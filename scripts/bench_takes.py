"""Benchmark rows for compact takes and playback (imported by bench.py; not run on its own).

- reduce_keys on the real AnimFace takes: samples kept and the largest change (skipped without ../shared/data);
- the .blend of a 10,000-frame take at 30k vertices: one key per sample, reduced, reduced and compressed;
- playback ms/frame of the baked face at 10k / 30k / 100k vertices, reduced and not, beside an Armature
  route built in the same run (one translation bone per marker, the same SMOOTH weights, a still root
  bone holding 1 - sum w) as a ratio.
"""

from __future__ import annotations

import time
from contextlib import contextmanager
from pathlib import Path

import bpy
import numpy as np
from bench_common import Row, best_of, face_grid, remove_object, say

from addon.blender import anim, pipeline, vgroups
from addon.blender.faceobjects import bbox_diagonal
from addon.core.capture import sample

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
ANIMFACE = ("Cheeks", "Eyebrows")
PLAYBACK_FRAMES = 48  # frames evaluated per playback figure, spread over the take
ROOT_BONE = "FaceLBS.root"


@contextmanager
def shared_face(mesh_name, row):
    """The shared data's mesh imported into a scene at 60 fps (the AnimFace takes' rate), removed after;
    None (and a line) without ../shared/data."""
    mesh = SHARED / "meshes" / mesh_name
    if not mesh.exists():
        say(f"{row}: ../shared/data not found, skipped")
        yield None
        return
    scene = bpy.context.scene
    fps = scene.render.fps
    scene.render.fps = 60
    bpy.ops.wm.obj_import(filepath=str(mesh))
    ob = bpy.context.selected_objects[0]
    try:
        yield ob
    finally:
        scene.render.fps = fps
        remove_object(ob)


def animface(take):
    return SHARED / "face_mocap" / f"AnimFace_{take}MoCap_41markers_60Hz.csv"


def bench_reduce_animface(ctx):
    """Samples kept by reduce_keys (default tolerance) on the real AnimFace takes, markers and shape keys."""
    rows = []
    with shared_face("mediapipe_canonical_face_model.obj", "reduce_animface") as ob:
        if ob is None:
            return []
        size = bbox_diagonal(pipeline.rest_positions(ob))
        for take in ANIMFACE:
            t0 = time.perf_counter()
            res = pipeline.import_track(ob, animface(take), align="AUTO", units="CM", up_axis="Y")
            t_import = time.perf_counter() - t0
            mk = res.info["reduced"]
            pipeline.build_clusters(ob, method="EUCLIDEAN", falloff="PAPER_AXIS")
            t0 = time.perf_counter()
            keys = pipeline.bake(ob).info["reduced"]
            t_bake = time.perf_counter() - t0
            for what, red, t in (("marker", mk, t_import), ("shape-key", keys, t_bake)):
                rows.append(
                    Row(
                        f"reduce_keys AnimFace {take}: {what} keys {100 * red.fraction:.1f} % kept (goal <= 10 %)",
                        t,
                        notes=[]
                        if rows
                        else [
                            "reduce_keys: the import's / bake's whole time; kept % of the samples and the largest "
                            f"change (in % of the face size, tolerance 0.05 %): see the rows; largest change here "
                            f"{100 * red.error.max() / size:.4f} %"
                        ],
                    )
                )
            pipeline.clear(ob)
    return rows


def bench_production_head(ctx):
    """Build Clusters with the parts and the jaw, and the bake, on ICT-FaceKit's head with a real take."""
    with shared_face("ictfacekit_generic_neutral_mesh.obj", "production_head") as ob:
        if ob is None:
            return []
        pipeline.import_track(ob, animface(ANIMFACE[0]), align="AUTO", units="CM", up_axis="Y")
        out = {}
        t_build = best_of(ctx.repeat, lambda: out.update(res=pipeline.build_clusters(ob)))
        t_bake = best_of(ctx.repeat, lambda: out.update(baked=pipeline.bake(ob)))
        n, n_parts, n_keys = len(ob.data.vertices), len(out["res"].info["parts"]), len(out["baked"].info["keys"])
        return [
            Row(f"Build Clusters, ICT head ({n:,} v, {n_parts} parts, jaw, GEODESIC SMOOTH)", t_build, 1.0),
            Row(f"Bake with the jaw, ICT head ({ob.facelbs.n_frames} samples, {n_keys} keys)", t_bake, 1.0),
        ]


def _take_face(n):
    """A bench face of about n vertices (the take comes with _import_and_bake)."""
    return face_grid(n)[0]


def _import_and_bake(ob, track_path, reduce):
    pipeline.import_track(ob, track_path, align="NONE", reduce_keys=reduce)
    if not any(g.name.startswith("FP.") for g in ob.vertex_groups):
        pipeline.build_clusters(ob, method="EUCLIDEAN", falloff="PAPER_AXIS")
    return pipeline.bake(ob, reduce_keys=reduce)


def _smooth_take(ctx, ob, jitter):
    """The bench's take performed again with less marker noise (std in face sizes), as a CSV."""
    neutral = sample.place_markers(pipeline.rest_positions(ob), front_axis="-Y", up_axis="Z")
    take = sample.sample_performance(neutral, rate=24.0, seconds=ctx.n_frames / 24.0, seed=0, jitter=jitter)
    return Path(sample.write_csv(take, ctx.tmp / f"bench_take_jitter{jitter:g}.csv"))


def _sizes(ctx, ob, track_path) -> tuple:
    """({label: MB}, {label: seconds to save}) for one key per sample, reduced, reduced and compressed."""
    sizes, times = {}, {}
    for label, reduce, compress in (("every", False, False), ("reduced", True, False), ("packed", True, True)):
        if label != "packed":
            res = _import_and_bake(ob, track_path, reduce)
            if reduce:
                sizes["kept"] = res.info["reduced"].fraction
        path = ctx.tmp / f"take_{label}.blend"
        t0 = time.perf_counter()
        # The face, its empties and all they use (keys, groups, actions): not the bench's other faces.
        bpy.data.libraries.write(str(path), {ob, *ob.children}, compress=compress)
        times[label] = time.perf_counter() - t0
        sizes[label] = path.stat().st_size / 1e6
        path.unlink()
    return sizes, times


def bench_take_size(ctx):
    """The saved .blend of the 10,000-frame take at 30k vertices: one key per sample, reduced, and compressed;
    the bench's take (marker noise 0.05 % of the face size, as large as the tolerance) and a quieter one."""
    ob = _take_face(30_000)
    n_v = len(ob.data.vertices)
    rows = []
    try:
        for jitter in (0.0005, 0.0001):
            pipeline.clear(ob)  # one take in each file
            path = ctx.track_path if jitter == 0.0005 else _smooth_take(ctx, ob, jitter)
            sizes, times = _sizes(ctx, ob, path)
            every = sizes["every"]
            take = f"{ctx.n_frames:,}-frame take (noise {100 * jitter:g} %) at {n_v:,} vertices"
            for label, goal in (("every", ""), ("reduced", "; goal >= 3x"), ("packed", ", --compress; goal >= 10x")):
                kept = f", keys {100 * sizes['kept']:.0f} % kept" if label == "reduced" else ""
                size = f"{label} {sizes[label]:.1f} MB ({every / sizes[label]:.1f}x smaller{goal}{kept})"
                rows.append(Row(f"save a {take}: {size}", times[label]))
    finally:
        pipeline.clear(ob)
        remove_object(ob)
    rows[0].notes.append(
        "take size: the face with its empties written uncompressed (every: one key per sample, reduced: "
        "reduce_keys at 0.05 %) and compressed (--compress); the 100 key blocks alone are 36 MB at 30k vertices"
    )
    return rows


def _playback_ms(scene, frames, passes=3) -> float:
    """ms per frame of frame_set over the given frames (each one a full evaluation of what animates),
    the best of a few passes (a busy machine only ever slows it down)."""
    best = float("inf")
    for _ in range(passes):
        scene.frame_set(int(frames[-1]))
        t0 = time.perf_counter()
        for f in frames:
            scene.frame_set(int(f))
        best = min(best, 1e3 * (time.perf_counter() - t0) / len(frames))
    return best


def _armature_route(ob, names, dF, frames):
    """An armature driving a key-less copy of the face by the same weights: a translation bone per
    marker (group FP.<m>), a still root bone (group FaceLBS.root = 1 - sum w). Returns (copy, armature)."""
    scene = bpy.context.scene
    me = bpy.data.meshes.new_from_object(ob, preserve_all_data_layers=True)
    face = bpy.data.objects.new(ob.name + ".arm_route", me)
    scene.collection.objects.link(face)
    W = vgroups.read_groups(face, [f"FP.{m}" for m in names])
    vgroups.write_groups(face, {ROOT_BONE: np.clip(1.0 - W.sum(axis=1), 0.0, 1.0)})
    arm = bpy.data.armatures.new("bench_arm")
    rig = bpy.data.objects.new("bench_rig", arm)
    scene.collection.objects.link(rig)
    fps = pipeline.feature_points(ob)
    bpy.context.view_layer.objects.active = rig
    bpy.ops.object.mode_set(mode="EDIT")
    root = arm.edit_bones.new(ROOT_BONE)
    root.head, root.tail = (0, 0, 0), (0, 0.1, 0)
    for m in names:
        eb = arm.edit_bones.new(f"FP.{m}")
        head = np.array(fps[m].location)
        eb.head, eb.tail = tuple(head), tuple(head + (0, 0.05, 0))  # along +Y, roll 0: pose axes are the face's
    bpy.ops.object.mode_set(mode="OBJECT")
    for j, m in enumerate(names):
        for a in range(3):
            anim.write_fcurve(rig, f'pose.bones["FP.{m}"].location', a, frames, dF[:, j, a], default_action_name="rig")
    mod = face.modifiers.new("Armature", "ARMATURE")
    mod.object = rig
    return face, rig


def _playback_rows(ob, label, frames_all):
    """Playback of one face: its baked keys reduced and not (SMOOTH clusters), and the Armature route."""
    scene = bpy.context.scene
    frames = frames_all[np.linspace(0, len(frames_all) - 1, PLAYBACK_FRAMES).astype(int)]
    pipeline.build_clusters(ob, method="EUCLIDEAN", falloff="SMOOTH")
    res = pipeline.bake(ob, reduce_keys=False)
    t_every = _playback_ms(scene, frames)
    pipeline.bake(ob, reduce_keys=True)
    t_reduced = _playback_ms(scene, frames)
    names = pipeline.marker_names(ob)
    face, rig = _armature_route(ob, names, res.info["dF"], res.info["frames"])
    scene.collection.objects.unlink(ob)
    try:
        t_arm = _playback_ms(scene, frames)
    finally:
        scene.collection.objects.link(ob)
        remove_object(face)
        arm = rig.data
        bpy.data.objects.remove(rig)
        bpy.data.armatures.remove(arm)
    return [
        Row(
            f"playback {label}: keys {t_every:.1f} ms/frame, reduced {t_reduced:.1f}, Armature {t_arm:.1f} "
            f"(keys / Armature {t_reduced / t_arm:.1f}x)",
            t_reduced / 1e3,
        )
    ]


def bench_playback(ctx):
    """ms/frame playing the baked face at 10k / 30k / 100k vertices, reduced and not, beside an Armature route."""
    rows = []
    for n in (10_000, 30_000):
        ob = _take_face(n)
        try:
            _import_and_bake(ob, ctx.track_path, True)
            rows += _playback_rows(ob, f"{len(ob.data.vertices):,} vertices", pipeline.bake_frames(ob))
        finally:
            pipeline.clear(ob)
            remove_object(ob)
    ob = ctx.ob
    if not ob.facelbs.n_keys:
        pipeline.bake(ob)
    rows += _playback_rows(ob, f"{len(ob.data.vertices):,} vertices", pipeline.bake_frames(ob))
    rows[0].notes.append(
        "playback: frame_set over 48 frames spread over the take (Blender mixes the keys whose value is not 0); "
        "Armature: one translation bone per marker on a key-less copy, SMOOTH weights, a still root bone"
    )
    return rows


def bench_solve_shapes(ctx):
    """solve_shapes on ICT-FaceKit's head with its 47 keys: 10,000 frames x 33 markers, solve and keying."""
    ict = SHARED / "meshes" / "ictfacekit_generic_neutral_mesh.obj"
    if not ict.exists():
        say("solve_shapes: ../shared/data not found, skipped")
        return []
    from addon.core.deform.shapes import solve_shapes as solve_core

    z = np.load(SHARED / "meshes" / "ictfacekit_expressions47.npz")
    bpy.ops.wm.obj_import(filepath=str(ict))
    ob = bpy.context.selected_objects[0]
    try:
        rest = pipeline.rest_positions(ob)
        pipeline.add_keys(ob, z["names"], z["deltas"])
        at = sample.place_markers(rest[:9409], front_axis="Z", up_axis="Y")
        idx = np.array([np.argmin(np.linalg.norm(rest[:9409] - p, axis=1)) for p in at])
        rng = np.random.default_rng(0)
        F, K = ctx.n_frames, len(z["names"])
        t = np.arange(F)
        W = np.zeros((F, K))
        for c in np.arange(0.0, F, 12.0):
            W[:, rng.integers(K)] += rng.uniform(0.3, 1) * np.exp(-0.5 * ((t - c) / rng.uniform(12, 30)) ** 2)
        W = np.clip(W, 0, 1)
        pos = rest[idx][None] + np.einsum("fk,kmc->fmc", W, z["deltas"][:, idx].astype(np.float64))
        from addon.core.track import Track

        path = ctx.tmp / "solve_take.csv"
        sample.write_csv(Track(names=list(sample.FACE_MARKERS_33), positions=pos, rate=24.0), path)
        pipeline.import_track(ob, path, align="NONE", stabilize=False, reduce_keys=False)
        size = bbox_diagonal(rest)
        B = z["deltas"][:, idx].astype(np.float64)
        names = [str(n) for n in z["names"]]
        t_core = best_of(ctx.repeat, lambda: solve_core(pos - pos[0], B, names, size))
        # The same take with marker noise of 0.1 % of the face size (3D RMS): a larger curvature, more rounds.
        noisy = pos - pos[0] + rng.normal(0.0, 0.001 * size / np.sqrt(3), pos.shape)
        loud = solve_core(noisy, B, names, size)
        t_noisy = best_of(ctx.repeat, lambda: solve_core(noisy, B, names, size))
        out = {}
        t_all = best_of(ctx.repeat, lambda: out.update(res=pipeline.solve_shapes(ob)))
        res = out["res"]
    finally:
        remove_object(ob)
    sol = res.info["solve"]
    return [
        Row(
            f"solve_shapes ({F:,} frames x {K} keys x {len(idx)} markers)",
            t_all,
            1.0,
            notes=[
                f"solve_shapes: the core solve alone {t_core:.3f} s ({sol.rounds} ADMM rounds, curvature "
                f"{sol.curvature:.3g}); the rest reads the keys and curves and keys the weights; with 0.1 % marker "
                f"noise the core solve takes {t_noisy:.3f} s ({loud.rounds} rounds, curvature {loud.curvature:.3g})"
            ],  # fmt: skip
        )
    ]


def bench_batch_jobs(ctx):
    """The batch command line on 4 takes of the bench's frame count, 33 markers each, onto a 10,000-vertex
    face in one .blend: --jobs 1 (one process) against --jobs 2 (this process and one worker)."""
    import subprocess
    import sys

    face, verts = face_grid(10_000)
    quads = np.array([p.vertices[:] for p in face.data.polygons])
    remove_object(face)
    mesh, takes = ctx.tmp / "jobs_face.obj", ctx.tmp / "jobs_takes"
    with open(mesh, "w") as f:  # an OBJ the CLI imports: the scene stays what a user's would be
        np.savetxt(f, verts, fmt="v %.6f %.6f %.6f")
        np.savetxt(f, quads + 1, fmt="f %d %d %d %d")
    takes.mkdir(exist_ok=True)
    neutral = sample.place_markers(verts, front_axis="-Y", up_axis="Z")
    for k in range(4):
        take = sample.sample_performance(neutral, rate=24.0, seconds=ctx.n_frames / 24.0, seed=10 + k)
        sample.write_csv(take, takes / f"take{k + 1}.csv")
    cli = Path(__file__).resolve().parent / "facelbs.py"
    times = {}
    for jobs in (1, 2):
        cmd = [sys.executable, str(cli), "--mesh", str(mesh), "--track", str(takes), "--align", "NONE",
               "--no-stabilize", "--out", str(ctx.tmp / f"jobs{jobs}.blend"), "--jobs", str(jobs)]  # fmt: skip
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
        times[jobs] = time.perf_counter() - t0
        if proc.returncode != 0:
            raise RuntimeError(f"batch --jobs {jobs} failed: {proc.stderr[-1500:]}")
    return [
        Row(f"batch CLI, 4 takes x {ctx.n_frames:,} frames, --jobs 1", times[1]),
        Row(
            f"batch CLI, 4 takes x {ctx.n_frames:,} frames, --jobs 2",
            times[2],
            times[1],
            notes=[
                f"batch --jobs 2: {times[2]:.1f} s against {times[1]:.1f} s with --jobs 1 "
                f"({times[1] / times[2]:.2f}x); the goal: faster"
            ],
        ),  # fmt: skip
    ]
