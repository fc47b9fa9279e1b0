"""The jaw in the bake: the parts that ride on it (vertex group FaceLBS.Jaw, written by Build Clusters)
and the markers that measure it (ob.facelbs.jaw_markers) -> four more channels for the bake's keys,
"FaceLBS.Jaw rot X.<axis>" ... "FaceLBS.Jaw move.<axis>", whose mix is the jaw's rigid motion exactly
(core.deform.jaw). Their weights are computed from the rest positions, not read from a group."""

from __future__ import annotations

import numpy as np

from ..core.capture.names import parse_marker_list
from ..core.deform import jaw as corejaw
from . import vgroups
from .faceobjects import feature_points, key_name, local_positions, marker_empties, rest_positions

JAW_GROUP = "FaceLBS.Jaw"
# What the bake's keys read for the channels in place of a vertex group: the jaw group times (v - c).
_PSEUDO = tuple(f"{JAW_GROUP}|{b}" for b in range(len(corejaw.CHANNELS)))
# The jaw's curves keep (nearly) every sample: an error in one of them bends the teeth.
REACH = 1e3


def jaw_marker_indices(ob, names) -> list:
    """Indices into names of the markers that measure the jaw (and have a feature point and a marker empty)."""
    picked = parse_marker_list(ob.facelbs.jaw_markers) or []
    have = set(feature_points(ob)) & set(marker_empties(ob))
    return [names.index(m) for m in picked if m in names and m in have]


def _member(ob) -> np.ndarray:
    return vgroups.read_groups(ob, [JAW_GROUP])[:, 0].astype(np.float64)


def extend(ob, names, dF, plan) -> tuple:
    """(names, dF, plan, reach) with the jaw's channels added when the face has jaw parts and markers:
    names + CHANNELS, dF (F, M + 4, 3) with the fitted motion, plan + their (j, axis, pseudo group), and
    reach {key name: the factor the key reduction's tolerance is divided by}. Unchanged otherwise."""
    idx = [j for j in jaw_marker_indices(ob, names) if np.isfinite(dF[:, j]).all()]
    if not idx or JAW_GROUP not in ob.vertex_groups:
        return names, dF, plan, {}
    member = _member(ob)
    if not member.any():
        return names, dF, plan, {}
    fps = feature_points(ob)
    rest_fp = local_positions(ob, [fps[names[j]] for j in idx])
    rot, t = corejaw.jaw_motion(rest_fp, rest_fp[None] + dF[:, idx], corejaw.PRIOR)
    off = corejaw.jaw_offsets(rot, t, corejaw.jaw_centre(rest_positions(ob), member))
    m = len(names)
    extra = [(m + b, a, g) for b, g in enumerate(_PSEUDO) for a in range(3)]
    reach = {key_name(c, a): REACH for c in corejaw.CHANNELS for a in range(3)}
    return list(names) + list(corejaw.CHANNELS), np.concatenate([dF, off], axis=1), plan + extra, reach


def is_pseudo(group) -> bool:
    return group in _PSEUDO


def group_weights(ob, gnames) -> np.ndarray:
    """(N, len(gnames)) float32: the vertex groups' weights, and for the jaw's channels their computed ones."""
    real = [g for g in gnames if not is_pseudo(g)]
    W = np.zeros((len(ob.data.vertices), len(gnames)), dtype=np.float32)
    if real:
        W[:, [gnames.index(g) for g in real]] = vgroups.read_groups(ob, real)
    pseudo = [g for g in gnames if is_pseudo(g)]
    if pseudo:
        rest = rest_positions(ob)
        member = _member(ob)
        jw = corejaw.jaw_weights(rest, member, corejaw.jaw_centre(rest, member))
        for g in pseudo:
            W[:, gnames.index(g)] = jw[:, _PSEUDO.index(g)]
    return W


def write_jaw_group(ob, parts) -> int:
    """The FaceLBS.Jaw group: weight 1 on the parts that ride on the jaw (none: the group goes); their count."""
    on = [p.vertices for p in parts if p.kind == corejaw.JAW]
    vgroups.remove_groups(ob, [JAW_GROUP])
    if on:
        w = np.zeros(len(ob.data.vertices))
        w[np.concatenate(on)] = 1.0
        vgroups.write_groups(ob, {JAW_GROUP: w})
    return len(on)


def touched(ob, names, groups, markers) -> tuple:
    """(groups, markers) of an incremental bake with the jaw's channels added where what they read
    changed: a jaw marker's curve, or the FaceLBS.Jaw group (None stays None: the whole bake)."""
    if markers is not None and {names[j] for j in jaw_marker_indices(ob, names)} & set(markers):
        markers = set(markers) | set(corejaw.CHANNELS)
    if groups is not None and JAW_GROUP in groups:
        groups = set(groups) | set(_PSEUDO)
    return groups, markers
