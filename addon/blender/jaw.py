"""The jaw in the bake: the parts that ride on it and the skin's share of it (vertex group FaceLBS.Jaw,
written by Build Clusters: 1 on the parts, the share on the skin) and the markers that measure it
(ob.facelbs.jaw_markers) -> four more channels for the bake's keys, "FaceLBS.Jaw rot X.<axis>" ...
"FaceLBS.Jaw move.<axis>", whose mix is the jaw's rigid motion times the group's weight (core.deform.jaw),
and the markers' motion less their share of it. The channels' weights are computed from the rest
positions and the group, not read from a group of their own."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..core.capture.names import parse_marker_list
from ..core.deform import jaw as corejaw
from ..core.deform import weights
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


@dataclass
class JawChannels:
    """What the jaw adds to a bake besides its dF: reach {key name: the factor the key reduction's tolerance
    is divided by} and weights {pseudo group: (N,) float32, what its keys read in place of a group}."""

    reach: dict = field(default_factory=dict)
    weights: dict = field(default_factory=dict)


def extend(ob, names, dF, plan, groups=None, markers=None) -> tuple:
    """(names, dF, plan, groups, markers, JawChannels) with the jaw's channels added when the face has jaw
    parts and markers: names + CHANNELS, dF (F, M + 4, 3): the markers' motion less their share of the
    jaw's (their feature points' weight in FaceLBS.Jaw), then the fitted motion; plan + the channels' (j,
    axis, pseudo group), and an incremental bake's groups / markers with what changes when what they read
    changed (a jaw marker's curve, the FaceLBS.Jaw group; None stays None: the whole bake). Unchanged
    otherwise (no channels)."""
    idx = [j for j in jaw_marker_indices(ob, names) if np.isfinite(dF[:, j]).all()]
    if not idx or JAW_GROUP not in ob.vertex_groups:
        return names, dF, plan, groups, markers, JawChannels()
    member = vgroups.read_groups(ob, [JAW_GROUP])[:, 0].astype(np.float64)
    if not member.any():
        return names, dF, plan, groups, markers, JawChannels()
    fps = feature_points(ob)
    rest_fp = local_positions(ob, [fps[names[j]] for j in idx])
    rot, t = corejaw.jaw_motion(rest_fp, rest_fp[None] + dF[:, idx], corejaw.PRIOR)
    rest = rest_positions(ob)
    centre = corejaw.jaw_centre(rest, member)
    off = corejaw.jaw_offsets(rot, t, centre)
    w = corejaw.jaw_weights(rest, member, centre).astype(np.float32)
    # Each channel's curves REACH times tighter than a marker's, per unit of its largest weight (v - c).
    reach = {key_name(c, a): REACH * max(1.0, float(np.abs(w[:, b]).max())) for b, c in enumerate(corejaw.CHANNELS)
             for a in range(3)}  # fmt: skip
    channels = JawChannels(reach, {g: w[:, b] for b, g in enumerate(_PSEUDO)})
    # The skin moves by its share of the jaw: the markers' weights carry what is left of their motion.
    have = [j for j, n in enumerate(names) if n in fps]
    fpv = weights.nearest_vertices(rest, local_positions(ob, [fps[names[j]] for j in have]))
    shares = np.zeros(len(names))
    shares[have] = member[fpv]
    points = np.zeros((len(names), 3))
    points[have] = rest[fpv]
    dF = corejaw.residual_offsets(dF, off, points, shares, centre)
    if markers is not None and {names[j] for j in idx} & set(markers):
        markers = set(markers) | set(corejaw.CHANNELS) | {n for n, sh in zip(names, shares) if sh > 0}
    if groups is not None and JAW_GROUP in groups:
        groups = set(groups) | set(_PSEUDO)
        markers = set(markers or ()) | set(names)  # a share painted at a feature point changes its marker's curve
    m = len(names)
    extra = [(m + b, a, g) for b, g in enumerate(_PSEUDO) for a in range(3)]
    names = list(names) + list(corejaw.CHANNELS)
    return names, np.concatenate([dF, off], axis=1), plan + extra, groups, markers, channels


def is_pseudo(group) -> bool:
    return group in _PSEUDO


def group_weights(ob, gnames, computed=None) -> np.ndarray:
    """(N, len(gnames)) float32: the vertex groups' weights, and for the jaw's channels the computed ones
    (JawChannels.weights)."""
    real = [g for g in gnames if not is_pseudo(g)]
    if len(real) == len(gnames):  # no jaw channels: the groups as read (no copy of the whole array)
        return vgroups.read_groups(ob, real)
    W = np.zeros((len(ob.data.vertices), len(gnames)), dtype=np.float32)
    if real:
        W[:, [gnames.index(g) for g in real]] = vgroups.read_groups(ob, real)
    for g in gnames:
        if is_pseudo(g):
            W[:, gnames.index(g)] = computed[g]
    return W


def write_jaw_group(ob, parts, skin=None, keep=False) -> int:
    """The FaceLBS.Jaw group: weight 1 on the parts that ride on the jaw and the skin's share (N,) of it if
    given (no jaw parts: the group goes; keep: the group stays as it is); the number of jaw parts."""
    on = [p.vertices for p in parts if p.kind == corejaw.JAW]
    if keep and on:
        return len(on)
    vgroups.remove_groups(ob, [JAW_GROUP])
    if on:
        w = np.zeros(len(ob.data.vertices)) if skin is None else np.array(skin, dtype=np.float64)
        w[np.concatenate(on)] = 1.0
        vgroups.write_groups(ob, {JAW_GROUP: w})
    return len(on)
