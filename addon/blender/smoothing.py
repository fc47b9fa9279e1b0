"""Smooth Weights: groups the user painted smoothed as Build Clusters smooths its own (core surface_weights
.smooth_painted): over the surface the clusters were built on (no weight crosses the lip gap or leaves the
skin), the feature points held, in [0, 1], each vertex's weights summing to at most 1, local; the parts on
the skin take the smoothed skin's weights where they sit, and the take playing is re-baked for them."""

from __future__ import annotations

import numpy as np

from ..core.deform import parts as headparts
from ..core.deform import surface_weights, weights
from ..core.errors import FaceLBSError
from . import vgroups
from .bake import bake, take_is_baked
from .clusters import apply_part_kinds, cluster_domain, head_parts, mask_of
from .faceobjects import (
    Result,
    check_face,
    check_track,
    face_up,
    feature_points,
    local_positions,
    marker_names,
    mesh_connectivity,
    rest_positions,
)

RINGS = surface_weights.RINGS
_FAMILIES = ("", ".X", ".Y", ".Z")  # one group a marker, or one an axis: a vertex sums to 1 within each


def marker_groups(ob) -> dict:
    """{group: (marker, family)} of the track's FP groups the face has."""
    out = {}
    for m in marker_names(ob):
        for g in weights.group_names(m, "LINEAR") + weights.group_names(m, "PAPER_AXIS"):
            if g in ob.vertex_groups:
                out[g] = (m, g[len(weights.GROUP_PREFIX) + len(m) :])
    return out


def _surface(ob, names):
    """(rest, tris, parts, clustered mask or None, bound, feature-point vertex per marker name)."""
    rest = rest_positions(ob)
    edges, tris = mesh_connectivity(ob)
    if edges is None:
        raise FaceLBSError(f"{ob.name!r} has no edges: Smooth Weights smooths over the surface")
    fps = feature_points(ob)
    have = [m for m in names if m in fps]
    pos = local_positions(ob, [fps[m] for m in have])
    parts = apply_part_kinds(ob, head_parts(ob, rest, edges, tris, pos, face_up(ob)))
    bound, clustered = cluster_domain(len(rest), parts, mask_of(ob, ob.facelbs.built_mask_group, strict=False))
    graph = surface_weights.mesh_graph(rest, edges, None, clustered)
    fpv = dict(zip(have, weights.nearest_vertices(rest, pos, clustered)))
    return rest, tris, parts, graph, bound, fpv


def smooth_weights(ob, *, groups=None, rings=RINGS) -> Result:
    """Smooth the FP groups named in ``groups`` (None: all of the track's) as they are now; rings: how far
    the smoothing reaches, in edge rings. The take playing is re-baked for them (info["bake"])."""
    check_face(ob)
    check_track(ob)
    own = marker_groups(ob)
    if not own:
        raise FaceLBSError(f"{ob.name!r} has no FP groups to smooth: build clusters first (FaceLBS panel, step 3)")
    chosen = list(own) if groups is None else list(dict.fromkeys(groups))
    bad = [g for g in chosen if g not in own]
    if bad:
        raise FaceLBSError(f"{bad[0]!r} is not a group of a marker of {ob.name!r}'s track (FP.<marker>)")
    if not rings > 0:
        raise FaceLBSError(f"the smoothing reach must be above 0 rings, not {rings}")
    rest, tris, parts, graph, bound, fpv = _surface(ob, marker_names(ob))
    binding = headparts.bind(rest, tris, parts) if bound else None
    held = np.array(sorted(set(fpv.values())), dtype=np.int64)
    out = {}
    for fam in _FAMILIES:
        family = [g for g, (_m, f) in own.items() if f == fam]
        mine = [g for g in family if g in chosen]
        if not mine:
            continue
        w = vgroups.read_groups(ob, family).astype(np.float64)
        sel = np.array([g in chosen for g in family])
        own_v = np.array([fpv.get(own[g][0], -1) for g in mine], dtype=np.int64)
        new = surface_weights.smooth_painted(w[:, sel], graph, held, own_v, w[:, ~sel].sum(axis=1), rings)
        if binding is not None:  # lashes and shells take the smoothed skin's weights where they sit
            new = headparts.bind_to_skin(new, rest, tris, parts, binding)
        out.update({g: new[:, i] for i, g in enumerate(mine)})
    active = ob.vertex_groups.active.name if ob.vertex_groups.active is not None else None
    vgroups.write_groups(ob, out)
    if active in ob.vertex_groups:  # rewritten groups are new ones: the painter's group stays active
        ob.vertex_groups.active_index = ob.vertex_groups[active].index
    msg = f"Smoothed {len(out)} groups over {rings:g} edge rings"
    info = {"groups": list(out)}
    if take_is_baked(ob):
        res = bake(ob, groups=list(out))
        msg += f"; {res.message[0].lower()}{res.message[1:]}"
        info["bake"] = res
    return Result(msg, [], info)
