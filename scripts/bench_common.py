"""What the benchmark rows share (bench.py, bench_takes.py): the row and context types, timing, the face grid."""

from __future__ import annotations

import gc
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import bpy
import numpy as np


@dataclass
class Row:
    step: str
    seconds: float
    target: float | None = None  # seconds; None: informational
    naive: float | None = None  # seconds for the naive way (possibly extrapolated)
    notes: list = field(default_factory=list)


@dataclass
class Context:
    ob: object
    track_path: Path
    n_frames: int
    repeat: int
    tmp: Path


def best_of(n, fn):
    """Best wall time of n runs of fn() (garbage collected in between, not during)."""
    best = math.inf
    for _ in range(n):
        gc.collect()
        gc.disable()
        try:
            t0 = time.perf_counter()
            fn()
            best = min(best, time.perf_counter() - t0)
        finally:
            gc.enable()
    return best


def once(fn):
    return best_of(1, fn)


def say(msg):
    print(f"[bench] {msg}", flush=True)


# ---------------------------------------------------------------- scene set-up


def face_grid(n_target: int):
    """A front-facing (XZ) quad grid of about n_target vertices with a face-like bulge toward -Y."""
    k = int(round(math.sqrt(n_target)))
    u = np.linspace(-1.0, 1.0, k)
    x, z = np.meshgrid(u, u)
    y = -0.35 * np.cos(1.2 * x) * np.cos(1.2 * z)
    verts = np.stack([x.ravel(), y.ravel(), 1.3 * z.ravel()], axis=1)
    q = np.arange(k * k).reshape(k, k)
    quads = np.stack([q[:-1, :-1], q[:-1, 1:], q[1:, 1:], q[1:, :-1]], axis=-1).reshape(-1, 4)
    me = bpy.data.meshes.new("BenchFace")
    me.vertices.add(len(verts))
    me.vertices.foreach_set("co", verts.astype(np.float32).ravel())
    me.loops.add(quads.size)
    me.loops.foreach_set("vertex_index", quads.astype(np.int32).ravel())
    me.polygons.add(len(quads))
    me.polygons.foreach_set("loop_start", (4 * np.arange(len(quads))).astype(np.int32))
    me.update()
    ob = bpy.data.objects.new("BenchFace", me)
    bpy.context.scene.collection.objects.link(ob)
    bpy.context.view_layer.objects.active = ob
    return ob, verts


def scratch_object(verts, name="naive"):
    """A bare copy of the face's vertices (no groups, no keys) for the naive ways."""
    me = bpy.data.meshes.new(name)
    me.vertices.add(len(verts))
    me.vertices.foreach_set("co", np.asarray(verts, dtype=np.float32).ravel())
    me.update()
    return bpy.data.objects.new(name, me)


def remove_object(ob):
    me = ob.data
    bpy.data.objects.remove(ob)
    if me.shape_keys is not None:
        bpy.data.batch_remove([me.shape_keys])
    bpy.data.meshes.remove(me)
