"""Feature points and clusters on the face: snapping the feature-point empties, and the paper's fp-NN
clusters (or GEODESIC / SMOOTH weights) written as vertex groups FP.<marker>[.X/.Y/.Z]."""

from __future__ import annotations

import functools
import json

import numpy as np

from ..core.deform import jaw as corejaw
from ..core.deform import parts as headparts
from ..core.deform import weights
from ..core.errors import FaceLBSError
from ..core.take.plan import named
from . import vgroups
from .faceobjects import (
    SNAP_ELEMENTS,
    Result,
    all_group_names,
    check_face,
    check_track,
    face_up,
    feature_points,
    local_positions,
    marker_names,
    mesh_connectivity,
    place,
    rest_positions,
)
from .jaw import JAW_GROUP, write_jaw_group
from .progress import Progress


def snap_feature_points(ob) -> Result:
    """Move every feature point onto the mesh vertex nearest its current position."""
    check_face(ob)
    check_track(ob)
    fps = feature_points(ob)
    if not fps:
        raise FaceLBSError(f"{ob.name!r} has no feature points: import a track first")
    rest = rest_positions(ob)
    if len(rest) == 0:
        raise FaceLBSError(f"{ob.name!r} has no vertices")
    objs = list(fps.values())
    idx = weights.nearest_vertices(rest, local_positions(ob, objs))
    for o, vi in zip(objs, idx):
        place(ob, o, rest[vi])
    return Result(f"Snapped {len(objs)} feature points to vertices", info={"vertices": idx})


def has_clusters(ob) -> bool:
    """True if every marker of the face's track has its vertex groups (as the clusters were last built):
    a later take with the same markers can be baked on them as they are, painted weights and all."""
    s = ob.facelbs
    names = marker_names(ob)
    if not s.built_falloff or not names:
        return False
    have = set(ob.vertex_groups.keys())
    return all(g in have for m in names for g in weights.group_names(m, s.built_falloff))


def set_snapping(scene, settings, enable) -> None:
    """Scene snapping to vertices / nearest face while on; the user's own setting back when off."""
    ts = scene.tool_settings
    applied = settings.snap_applied
    if enable and not applied:
        settings.saved_use_snap = ts.use_snap
        settings.saved_snap_elements = ",".join(sorted(ts.snap_elements))
        ts.use_snap = True
        ts.snap_elements = SNAP_ELEMENTS
        settings.snap_applied = True
    elif not enable and applied:
        ts.use_snap = settings.saved_use_snap
        ts.snap_elements = set(filter(None, settings.saved_snap_elements.split(","))) or {"INCREMENT"}
        settings.snap_applied = False


# The defaults of Build Clusters everywhere (panel, operator, command line, pipeline): seam-free weights over
# the surface. The paper's hard per-axis clusters (EUCLIDEAN, PAPER_AXIS) tear lips and chin into facets
# on real captures; they are one choice away, and what reproduces the paper asks for them.
METHOD, FALLOFF = "GEODESIC", "SMOOTH"


def build_clusters(ob, *, method=METHOD, falloff=FALLOFF, mask_group="", replace_painted=False, context=None) -> Result:
    """Clusters around the feature points' current positions, as vertex groups (default: GEODESIC, SMOOTH;
    the paper's: method='EUCLIDEAN', falloff='PAPER_AXIS'). A group the user painted since Build Clusters
    wrote it is kept as it is unless replace_painted."""
    check_face(ob)
    s = check_track(ob)
    names = marker_names(ob)
    fps = feature_points(ob)
    use = [m for m in names if m in fps]
    if not use:
        raise FaceLBSError(f"{ob.name!r} has no feature points: re-import the track")
    warnings = [f"marker {m!r} has no feature point: no cluster" for m in names if m not in fps]
    rest = rest_positions(ob)
    if len(rest) == 0:
        raise FaceLBSError(f"{ob.name!r} has no vertices")
    mask = mask_of(ob, mask_group)
    pos = local_positions(ob, [fps[m] for m in use])
    with Progress(len(use) + 1, context) as prog:
        edges, tris = mesh_connectivity(ob)
        up = face_up(ob)
        parts = keep_part_kinds(ob, head_parts(ob, rest, edges, tris, pos, up))
        bound, clustered = cluster_domain(len(rest), parts, mask)
        surface = method == "GEODESIC" or falloff in weights.SURFACE_FALLOFFS
        cw = weights.build_clusters(rest, pos, falloff=falloff, method=method, mask=clustered,
                                    edges=edges if surface else None, tris=tris if surface else None)  # fmt: skip
        binding = headparts.bind(rest, tris, parts) if bound else None
        if binding is not None and cw.full is not None:  # lashes and shells follow the skin where they sit
            cw.full = headparts.bind_to_skin(cw.full, rest, tris, parts, binding)
        elif binding is not None:
            cw.labels, cw.weights = headparts.bind_hard(cw.labels, cw.weights, rest, tris, parts)
        jaw_idx = corejaw.jaw_markers(use, pos, up)
        share = jaw_share(cw, rest, tris, parts, jaw_idx, up, binding)
        wanted = [g for m in use for g in weights.group_names(m, falloff)] + [JAW_GROUP]
        kept = set() if replace_painted else painted_groups(ob, wanted)
        n_jaw = write_jaw_group(ob, parts, share, keep=JAW_GROUP in kept)
        s.jaw_markers = ", ".join(use[i] for i in jaw_idx) if n_jaw else ""
        prog.step()
        # Only this take's names: a user's group that merely starts with FP. stays.
        vgroups.remove_groups(ob, [g for g in all_group_names(names) if g not in kept])
        written = {}
        for j, m in enumerate(use):
            new = {g: cw.group_values(j, c) for c, g in enumerate(weights.group_names(m, falloff)) if g not in kept}
            vgroups.write_groups(ob, new)
            written.update(new)
            prog.step()
        if n_jaw and JAW_GROUP not in kept:
            written[JAW_GROUP] = vgroups.read_groups(ob, [JAW_GROUP])[:, 0]
        remember_written(ob, written, kept)
        n_groups = len(wanted) - 1
    for j, m in enumerate(use):
        place(ob, fps[m], rest[cw.centroid_index[j]])

    s.cluster_method = s.built_method = method
    s.cluster_falloff = s.built_falloff = falloff
    s.cluster_mask_group = s.built_mask_group = mask_group
    s.n_groups = n_groups
    sizes = np.bincount(cw.labels[cw.labels >= 0], minlength=len(use))
    warnings += lonely_markers(cw, use, sizes)
    msg = (
        f"Built {len(use)} clusters ({falloff}, {n_groups} groups) over "
        f"{int((cw.labels >= 0).sum())} vertices; smallest {int(sizes.min())}, largest {int(sizes.max())}"
    )
    if len(parts) > 1:
        msg += f"; parts: {headparts.parts_report(parts)}" + ("; the parts on the skin bound to it" if bound else "")
    if n_jaw:
        msg += f"; the jaw's {n_jaw} parts follow {s.jaw_markers}"
        if share is not None and JAW_GROUP not in kept:
            msg += f", and the skin by its share ({int((share > 0).sum()):,} vertices)"
    if kept:
        msg += (f"; kept {len(kept)} groups you painted ({', '.join(sorted(kept)[:4])}"
                f"{', ...' if len(kept) > 4 else ''}): Replace Painted rebuilds them")  # fmt: skip
    return Result(msg, warnings, {"clusters": cw, "markers": use, "parts": parts})


@functools.lru_cache(maxsize=4)
def _pattern(n) -> np.ndarray:
    return np.sin(np.arange(n, dtype=np.float64))


def _fingerprint(w) -> list:
    """Two numbers that change with any change of a group's weights (as stored: float32 in [0, 1])."""
    w = np.clip(np.asarray(w, dtype=np.float32), 0.0, 1.0).astype(np.float64)
    return [float(w.sum()), float(w @ _pattern(len(w)))]


def remember_written(ob, written, kept=()) -> None:
    """Record what Build Clusters wrote into each group ({name: (N,) weights}); the kept groups' records stay."""
    s = ob.facelbs
    old = json.loads(s.written_groups) if s.written_groups else {}
    s.written_groups = json.dumps({**{g: old[g] for g in kept if g in old},
                                   **{g: _fingerprint(w) for g, w in written.items()}})  # fmt: skip


def painted_groups(ob, names) -> set:
    """The groups among names that differ from what Build Clusters last wrote into them: the user's strokes
    (a group it has no record of, as in a file from before the records, counts as its own)."""
    old = json.loads(ob.facelbs.written_groups) if ob.facelbs.written_groups else {}
    have = [g for g in names if g in old and g in ob.vertex_groups]
    if not have:
        return set()
    w = vgroups.read_groups(ob, have)
    return {g for i, g in enumerate(have) if not np.allclose(_fingerprint(w[:, i]), old[g], rtol=1e-9, atol=1e-9)}


def mask_of(ob, mask_group, strict=True) -> np.ndarray | None:
    """(N,) bool: the vertices of the mask group (None: no mask); strict: a missing or empty group is an
    error, else no mask."""
    if not mask_group or (not strict and mask_group not in ob.vertex_groups):
        return None
    if mask_group not in ob.vertex_groups:
        raise FaceLBSError(f"mask group {mask_group!r} is not a vertex group of {ob.name!r}")
    mask = vgroups.read_groups(ob, [mask_group])[:, 0] > 0
    if strict and not mask.any():
        raise FaceLBSError(f"mask group {mask_group!r} has no vertices with weight > 0")
    return mask


def cluster_domain(n, parts, mask) -> tuple:
    """(bound, clustered): whether the parts on the skin are bound to it (they are, unless a mask rules),
    and the vertices clustered (core parts.clustered): rigid parts never bend, and the parts on the skin
    take its weights, so neither is clustered."""
    bound = mask is None and any(p.kind == headparts.ON_SKIN for p in parts)
    return bound, headparts.clustered(n, parts, mask, bound)


FEW = 2  # a marker whose weights reach its own vertex alone moves a spike, not a part of the face


def lonely_markers(cw, names, sizes) -> list:
    """Warnings for the markers that own no vertex (their feature point on another marker's vertex) or
    only a few (sizes: each cluster's vertices; the weights' reach where there are weights over the
    surface)."""
    reach = (cw.full > 0).sum(axis=0) if cw.full is not None else sizes
    cidx = np.asarray(cw.centroid_index)
    out = []
    none = [j for j in range(len(names)) if reach[j] == 0]
    if none:
        owner = {int(v): names[j] for j, v in enumerate(cidx)}  # the last marker on a vertex owns it
        shared = [f"{names[j]} (on {owner[int(cidx[j])]}'s vertex)" if owner[int(cidx[j])] != names[j]
                  else names[j] for j in none]  # fmt: skip
        out.append(f"{len(none)} markers own no vertex and move nothing: {named(shared)}; move their feature "
                   "points apart (step 2) or leave them out (Markers)")  # fmt: skip
    few = [names[j] for j in range(len(names)) if 0 < reach[j] < FEW]
    if few:
        out.append(f"{len(few)} markers move their own vertex alone, a spike rather than a part of the face: "
                   f"{named(few)}; a finer mesh, seam-free weights or their feature points moved help")  # fmt: skip
    return out


def jaw_share(cw, rest, tris, parts, jaw_idx, up, binding=None) -> np.ndarray | None:
    """(N,) the skin's share of the jaw (core.deform.jaw.skin_share; the parts on the skin, bound by
    ``binding``, take the skin's share where they sit), or None: no parts on the jaw, or weights that are
    not SMOOTH's."""
    if cw.field is None or not any(p.kind == corejaw.JAW for p in parts):
        return None
    share = corejaw.skin_share(cw.field, rest[cw.centroid_index], jaw_idx, up)
    if binding is None:
        return share
    return headparts.bind_to_skin(share[:, None], rest, tris, parts, binding)[:, 0]


def apply_part_kinds(ob, parts) -> list:
    """The parts with the kind the user gave any of them (ob.facelbs.parts, matched by first vertex and
    size); each part's kind as found is kept in its ``found``."""
    chosen = {(p.first_vertex, p.n_vertices): p.kind for p in ob.facelbs.parts if p.kind != p.found}
    for part in parts:
        part.found = part.kind
        key = (int(part.vertices[0]), len(part.vertices))
        if key in chosen:
            part.kind, part.why = chosen[key], f"set by you ({part.found.lower()} by its geometry)"
    return parts


def keep_part_kinds(ob, parts) -> list:
    """The parts with the kind the user gave any of them kept (apply_part_kinds), and the list of parts
    (ob.facelbs.parts) rewritten from them."""
    s = ob.facelbs
    parts = apply_part_kinds(ob, parts)
    s.parts.clear()
    if len(parts) < 2:
        return parts
    for part in parts:
        item = s.parts.add()
        item.name, item.found, item.kind = part.name, part.found, part.kind
        item.first_vertex, item.n_vertices = int(part.vertices[0]), len(part.vertices)
    return parts


def _group_names(ob, names) -> bool:
    """Where a material says nothing, a vertex group of the user's that does (Teeth, Eyelashes ...) names the
    vertices it holds (weight over 0.5), in place in names; True if any did."""
    groups = [g.name for g in ob.vertex_groups
              if headparts.name_hint(g.name) and not g.name.startswith(("FP.", "FaceLBS."))]  # fmt: skip
    if not groups:
        return False
    w = vgroups.read_groups(ob, groups)
    uniq, inv = np.unique(names.astype(str), return_inverse=True)
    quiet = np.array([not headparts.name_hint(u) for u in uniq], dtype=bool)[inv]
    take = quiet & (w.max(axis=1) > 0.5)
    names[take] = np.asarray(groups, dtype=object)[np.argmax(w[take], axis=1)]
    return bool(take.any())


def head_parts(ob, rest, edges, tris, feature_points, up) -> list:
    """The face's mesh islands as skin, parts on the skin, rigid parts and rigid parts on the jaw (core.deform
    parts, jaw; up: the face's up axis), their names from the materials and groups; [] for a point cloud."""
    if edges is None or tris is None:
        return []
    feature_vertices = weights.nearest_vertices(rest, feature_points)
    me = ob.data
    mi = np.empty(len(me.loop_triangles), dtype=np.int32)
    me.loop_triangles.foreach_get("material_index", mi)
    slots = [sl.material.name if sl.material is not None else "" for sl in ob.material_slots] or [""]
    names = np.empty(len(rest), dtype=object)
    names[:] = ""
    names[tris.ravel()] = np.asarray(slots, dtype=object)[np.clip(np.repeat(mi, 3), 0, len(slots) - 1)]
    named = _group_names(ob, names)
    parts = headparts.classify_parts(rest, edges, tris, feature_vertices, names=names if any(slots) or named else None)
    return corejaw.split_jaw(parts, rest, feature_points, up) if len(parts) > 1 else parts
