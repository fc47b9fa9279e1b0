"""The capture onto the face's own shape keys: their deltas at the feature points and the take's marker
motion go to the core's solve (core.deform.shapes); the weights are keyed on those keys' values in the
take's own action FaceLBS.<take>, and with residual='LBS' what the shapes leave over is baked on top
by the paper's method (bake with offsets). The user's keys are never changed, only animated in the take."""

from __future__ import annotations

import time

import numpy as np

from ..core.deform.arkit import arkit_keys
from ..core.deform.shapes import CURVATURE, SMOOTHING, SPARSITY, eligible
from ..core.deform.shapes import solve_shapes as solve_core
from ..core.deform.weights import nearest_vertices
from ..core.errors import FaceLBSError
from ..core.take import reduce as keyreduce
from . import anim
from .bake import bake, bake_inputs, set_key_options
from .faceobjects import (
    FC_PREFIX,
    KEY_PREFIX,
    SHAPES_GROUP,
    Result,
    bbox_diagonal,
    check_face,
    check_track,
    feature_points,
    key_path,
    local_positions,
    rest_positions,
)
from .takes import assign_take, ensure_take, push_user_action, rest_unkeyed

RESIDUALS = ("NONE", "LBS")


def candidate_keys(ob) -> list:
    """The face's own shape keys a solve can drive: every key but the reference and FaceLBS's."""
    key = ob.data.shape_keys
    if key is None:
        return []
    ref = key.reference_key
    return [kb.name for kb in key.key_blocks if kb != ref and not kb.name.startswith(KEY_PREFIX)]


def add_keys(ob, names, deltas) -> list:
    """The face's own shape keys from their offsets (K, n, 3) to its rest positions (an expression set kept
    as arrays, as ICT-FaceKit's), each at rest (value 0); a Basis first if the face has none."""
    rest = rest_positions(ob)
    if ob.data.shape_keys is None:
        ob.shape_key_add(name="Basis", from_mix=False)
    made = []
    for name, d in zip(names, deltas):
        kb = ob.shape_key_add(name=str(name), from_mix=False)
        kb.points.foreach_set("co", (rest + d).astype(np.float32).ravel())
        kb.value = 0.0  # a new key's value is 1 in Blender 5
        made.append(kb.name)
    return made


def key_offsets(ob, names, vertices, basis, lengths=False) -> tuple:
    """((K, M, 3) each named key's offset from the reference key (basis: its positions) at the given
    vertices (face-local), (K,) the largest offset of each key over the whole mesh[, (N, K) float32 every
    vertex's offset length in each key, with lengths])."""
    key = ob.data.shape_keys
    n = len(basis)
    buf = np.empty(3 * n, dtype=np.float32)
    out = np.empty((len(names), len(vertices), 3))
    reach = np.zeros(len(names))
    norms = np.empty((n, len(names)), dtype=np.float32) if lengths else None
    for k, name in enumerate(names):
        key.key_blocks[name].points.foreach_get("co", buf)
        delta = buf.reshape(n, 3) - basis
        out[k] = delta[vertices]
        length = np.sqrt((delta**2).sum(axis=1))
        reach[k] = length.max() if n else 0.0
        if lengths:
            norms[:, k] = length
    return (out, reach, norms) if lengths else (out, reach)


def weight_curves(ob, frames, weights, lengths, size) -> tuple:
    """([(frames, values)] per column of weights (F, K), the reduction or None, the most any vertex can be
    off the unreduced weights' face or None): reduced (ob.facelbs.reduce_keys) so that no vertex moves by
    more than the tolerance off it, all keys together. A weight error e_k moves vertex v by at most
    e_k |d_k(v)| (lengths (N, K): |d_k(v)|), so the keys' errors scaled by 1 / their largest offset (each
    key's share by its size) sum at a vertex to the tolerance at most."""
    s = ob.facelbs
    tol = keyreduce.key_tolerance(s.reduce_keys, s.key_tolerance, size)
    reach = np.maximum(lengths.max(axis=0).astype(np.float64), 1e-12 * size) if len(lengths) else np.zeros(0)
    crowd = float((lengths / reach.astype(np.float32)).sum(axis=1).max()) if lengths.size else 1.0
    scale = reach * max(crowd, 1.0)
    curves, red = keyreduce.reduce_scaled(frames, weights, tol, scale)
    if red is None:
        return curves, None, None
    # red.error is each key's weight error times its scale: back to weights, then summed on each vertex.
    bound = float((lengths @ (red.error / scale).astype(np.float32)).max()) if lengths.size else 0.0
    return curves, red, bound


_seen_cache: dict = {}


def visible_keys(ob) -> tuple:
    """(seen, left_out): the face's own keys the feature points see and the ones they cannot, for the
    panel; remembered per face, its keys and feature points, so a redraw reads no shape key."""
    have = candidate_keys(ob)
    fps = feature_points(ob)
    if not have or not fps:
        return [], []
    markers = sorted(fps)
    sig = (ob.session_uid, len(ob.data.vertices), tuple(have), tuple(tuple(fps[m].location) for m in markers))
    if _seen_cache.get("sig") != sig:
        rest = rest_positions(ob)
        verts = nearest_vertices(rest, local_positions(ob, [fps[m] for m in markers]))
        used, left, _pairs = eligible(key_offsets(ob, have, verts, rest)[0], have, bbox_diagonal(rest))
        _seen_cache.clear()
        _seen_cache.update(sig=sig, out=([n for n, u in zip(have, used) if u], list(left)))
    return _seen_cache["out"]


def _parse_keys(keys, have):
    if keys is None or (isinstance(keys, str) and not keys.strip()):
        return None
    names = [k.strip() for k in keys.split(",")] if isinstance(keys, str) else list(keys)
    missing = [k for k in names if k not in have]
    if missing:
        raise FaceLBSError(f"the face has no shape key {missing[0]!r} to solve for (its keys: {', '.join(have)})")
    return names


def _chosen_keys(ob, keys) -> tuple:
    """(the keys a solve may use, the ones asked for or None for every eligible one)."""
    have = candidate_keys(ob)
    if not have:
        raise FaceLBSError(f"{ob.name!r} has no shape keys of its own to solve for (only a Basis or FaceLBS's)")
    if isinstance(keys, str) and keys.strip().upper() == "ARKIT":
        # ARKit's 52 in any spelling, the ones the markers can see.
        have = list(arkit_keys(have).values())
        if not have:
            raise FaceLBSError(f"{ob.name!r} has none of ARKit's 52 shape keys (jawOpen, mouthSmileLeft, ...)")
        keys = None
    return have, _parse_keys(keys, have)


def _feature_vertices(ob, names, rest):
    """(M,) the vertex nearest each marker's feature point; FaceLBSError if a marker has none."""
    fps = feature_points(ob)
    missing = [m for m in names if m not in fps]
    if missing:
        raise FaceLBSError(f"marker {missing[0]!r} has no feature point: import the track again")
    return nearest_vertices(rest, local_positions(ob, [fps[m] for m in names]))


def solve_shapes(ob, *, keys=None, residual="NONE", smoothing=SMOOTHING, sparsity=SPARSITY, curvature=CURVATURE,
                 reduce_keys=None, key_tolerance=None, scene=None, context=None) -> Result:  # fmt: skip
    """Key the face's own shape keys (all eligible ones, ``keys``: 'a, b' or a list, or 'ARKIT': ARKit's 52
    in any common spelling) to follow the take.

    residual='LBS': what they cannot explain is baked on top with the face's clusters (FaceLBS keys),
    so the feature points follow the markers exactly; 'NONE': the shapes alone (the take's FaceLBS
    curves, if any, are taken out of it). curvature=None chooses the penalty on the weights' bending
    from the take's own noise (cross-validation); a number fixes it. reduce_keys, key_tolerance (per cent
    of the face's size): fewer keys on the weight curves, as the bake's (None: the face's settings).
    Report: the fit error at the feature points per frame (median, max, % of the face size), the keys
    used and left out.
    """
    t0 = time.perf_counter()
    check_face(ob)
    s = check_track(ob)
    set_key_options(s, reduce_keys, key_tolerance)
    if residual not in RESIDUALS:
        raise FaceLBSError(f"unknown residual {residual!r}; expected one of {', '.join(RESIDUALS)}")
    have, wanted = _chosen_keys(ob, keys)
    names, frames, dF, _held, _gains, _plan, _group_warnings = bake_inputs(ob, s)
    warnings = []
    rest = rest_positions(ob)
    verts = _feature_vertices(ob, names, rest)
    size = bbox_diagonal(rest)
    B, _reach, lengths = key_offsets(ob, have, verts, rest, lengths=True)
    sol = solve_core(dF, B, have, size, smoothing=smoothing, sparsity=sparsity, curvature=curvature,
                     keys=wanted)  # fmt: skip
    curves, red, bound = weight_curves(ob, frames, sol.weights[:, sol.used], lengths[:, sol.used], size)
    key = ob.data.shape_keys
    take = s.take or "take"
    pushed = push_user_action(ob, key)
    item = ensure_take(ob, key, take)
    act = item.action
    assign_take(key, act)
    s.bake_frame_start = item.frame_start = float(frames[0])
    s.bake_frame_end = item.frame_end = float(frames[-1])
    item.n_markers = len(names)
    s.take_index = list(s.takes).index(item)
    column = np.cumsum(sol.used) - 1
    dropped = []
    for k, name in enumerate(have):
        path = key_path(name)
        if sol.used[k]:
            anim.write_fcurve(key, path, 0, *curves[column[k]], group=SHAPES_GROUP,
                              default_action_name=act.name)  # fmt: skip
        elif anim.remove_fcurves(key, lambda fc, p=path: fc.data_path == p):
            dropped.append(name)
    if residual == "LBS":
        lbs = bake(ob, scene=scene, context=context, offsets=sol.residual)
        warnings = warnings + lbs.warnings
    else:
        anim.remove_fcurves(key, lambda fc: fc.data_path.startswith(FC_PREFIX))
        dropped += [kb.name for kb in key.key_blocks if kb.name.startswith(KEY_PREFIX)]
    rest_unkeyed(key, dropped)  # what no curve drives now rests, not where the last frame left it
    err = 100 * sol.error / size
    used = [n for n, u in zip(have, sol.used) if u]
    msg = (
        f"Solved {len(frames)} frames onto {len(used)} shape keys in {time.perf_counter() - t0:.2f} s; fit at the "
        f"feature points {np.median(err):.3f} % median, {err.max():.3f} % max of the face size"
    )
    how = "from the take's noise" if curvature is None else "as given"
    msg += f"; curvature {sol.curvature:.3g} ({how})"
    msg += "; the rest baked by LBS on top" if residual == "LBS" else "; shapes only"
    if sol.left_out:
        msg += f"; left out: {', '.join(sol.left_out)}"
    if red is not None:
        msg += f"; {keyreduce.reduction_note('weight', red, size, bound)}"
    if pushed:
        msg += f"; {pushed}"
    warnings = warnings + [f"{a} and {b} move the markers alike: their weights share the motion" for a, b in sol.alike]
    warnings += sol.notes
    info = {"solve": sol, "keys": used, "frames": frames, "vertices": verts, "error_pct": err, "reduced": red}
    return Result(msg, warnings, info)
