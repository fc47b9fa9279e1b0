"""The parts of a production head: its mesh islands as the skin (where the feature points lie), parts that
sit on the skin (lashes, brow cards, tear and occlusion shells) and inner rigid parts (eyeballs, teeth,
gums, tongue). Geometry decides: a rigid part is a closed volume (hardly an open edge), a part on the skin
an open sheet near the skin surface. Material or vertex-group names only settle what geometry leaves in
between; a head without telling names is classified the same."""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from .meshgeom import MeshIndex

SKIN, ON_SKIN, RIGID, JAW = "SKIN", "ON_SKIN", "RIGID", "JAW"  # RIGID: still with the head; JAW: rides on it
MOVES_RIGIDLY = (RIGID, JAW)
# Share of an island's vertices on an open edge: at most CLOSED a volume (ICT-FaceKit: teeth, irises and
# scleras 0, gums and tongue 0.05), at least OPEN a sheet (lashes 0.40, occlusion 0.30, tear 0.40).
CLOSED, OPEN = 0.1, 0.2
# A sheet further than this from the skin (90th percentile, fraction of the face size) is not on it.
NEAR = 0.04
# An island holding at least this share of the feature points is skin (a stray point on a lash is not).
SKIN_SHARE = 0.1
_ON_SKIN_NAMES = re.compile(r"lash|brow|lacrimal|tear|occlu|caruncle|meniscus", re.IGNORECASE)
_GENERIC = re.compile(r"part \d+")
_RIGID_NAMES = re.compile(r"teeth|tooth|tongue|gum|sclera|iris|cornea|pupil|eyeball|eye(?!lash|brow|lid)", re.I)


@dataclass
class Part:
    """One mesh island: kind SKIN / ON_SKIN / RIGID, name (its most common material or group name, else
    'part N'), vertices (indices), open (share of them on an open edge), why it got its kind, and found:
    the kind its geometry gave ('' until a user's choice was weighed against it)."""

    name: str
    kind: str
    vertices: np.ndarray
    open: float
    why: str
    found: str = ""


def islands(n_verts, edges) -> np.ndarray:
    """(n_verts,) the island of each vertex (connected over the edges; a loose vertex is its own)."""
    e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    graph = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n_verts, n_verts))
    return connected_components(graph, directed=False)[1]


def open_vertices(n_verts, tris) -> np.ndarray:
    """(n_verts,) bool: on an edge that only one triangle has (a mesh's open border)."""
    t = np.asarray(tris, dtype=np.int64).reshape(-1, 3)
    e = np.sort(np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]), axis=1)
    keys, counts = np.unique(e[:, 0] * n_verts + e[:, 1], return_counts=True)
    lone = keys[counts == 1]
    out = np.zeros(n_verts, bool)
    out[lone // n_verts] = out[lone % n_verts] = True
    return out


def name_hint(name) -> str:
    """ON_SKIN or RIGID if a material or group name says so (lash, brow, tear ...; teeth, tongue, eye ...), else ''."""
    if _ON_SKIN_NAMES.search(name):
        return ON_SKIN
    return RIGID if _RIGID_NAMES.search(name) else ""


def classify_parts(verts, edges, tris, feature_vertices, names=None) -> list:
    """The head's islands as Parts: skin, then on the skin, then rigid, each by size. tris: the surface
    (quads split, so a quad's diagonal is no open edge); names: (n_verts,) a material or group name per
    vertex (hints only), or None."""
    verts = np.asarray(verts, dtype=np.float64)
    n = len(verts)
    tris = np.asarray(tris, dtype=np.int64).reshape(-1, 3)
    label = islands(n, np.concatenate([np.asarray(edges, dtype=np.int64).reshape(-1, 2), tris[:, :2], tris[:, 1:]]))
    fv = np.asarray(feature_vertices, dtype=np.int64)
    if label.max() == 0:  # one island: all skin, nothing more to read
        return [Part(_island_name(names, np.arange(n)) or "part 1", SKIN, np.arange(n), 0.0, "the only island")]
    counts = np.bincount(label[fv], minlength=label.max() + 1)
    skin = counts >= max(1.0, SKIN_SHARE * len(fv))
    if not skin.any():  # no feature points: the largest island
        skin = np.bincount(label) == np.bincount(label).max()
    border = open_vertices(n, tris)
    size = float(np.linalg.norm(np.ptp(verts, axis=0))) or 1.0
    index = None
    parts = []
    for i in np.unique(label):
        vi = np.flatnonzero(label == i)
        name = _island_name(names, vi) or f"part {len(parts) + 1}"
        share = float(border[vi].mean())
        if skin[i]:
            parts.append(Part(name, SKIN, vi, share, f"{int(counts[i])} feature points"))
            continue
        hint = name_hint(name) if names is not None else ""
        if share <= CLOSED:
            kind, why = RIGID, f"a closed volume ({100 * share:.0f} % open)"
        elif share < OPEN and hint:
            kind, why = hint, f"{100 * share:.0f} % open; named {name!r}"
        else:
            if index is None:
                index = MeshIndex(verts, tris[skin[label[tris[:, 0]]]])
            far = float(np.percentile(index.closest_points(verts[vi])[2], 90)) / size
            kind = ON_SKIN if far <= NEAR else RIGID
            why = f"an open sheet ({100 * share:.0f} % open), {100 * far:.1f} % of the face size from the skin"
        parts.append(Part(name, kind, vi, share, why))
    order = {SKIN: 0, ON_SKIN: 1, RIGID: 2, JAW: 3}
    parts.sort(key=lambda p: (order[p.kind], -len(p.vertices)))
    return parts


def _island_name(names, vi) -> str:
    if names is None:
        return ""
    values, n = np.unique(np.asarray(names, dtype=object)[vi].astype(str), return_counts=True)
    return str(values[np.argmax(n)])


def parts_report(parts) -> str:
    """'skin 14,062 v; on skin: M_EyeLashes x12, ...; rigid: M_Teeth x16, ...; rigid on the jaw: ...': the
    parts by kind and name
    (the ones without a name counted as 'unnamed')."""
    out = [f"skin {sum(len(p.vertices) for p in parts if p.kind == SKIN):,} v"]
    for kind, label in ((ON_SKIN, "on skin"), (RIGID, "rigid"), (JAW, "rigid on the jaw")):
        names = [p.name if not _GENERIC.fullmatch(p.name) else "unnamed" for p in parts if p.kind == kind]
        if names:
            counted = {n: names.count(n) for n in dict.fromkeys(names)}
            out.append(f"{label}: " + ", ".join(n if c == 1 else f"{n} x{c}" for n, c in counted.items()))
    return "; ".join(out)


def barycentric(p, a, b, c) -> np.ndarray:
    """(K, 3) barycentric coordinates of points p (K, 3) on triangles (a, b, c) (K, 3 each), clipped to the
    triangle (a degenerate one gives its first corner)."""
    v0, v1, v2 = b - a, c - a, p - a
    d00, d01, d11 = (v0 * v0).sum(1), (v0 * v1).sum(1), (v1 * v1).sum(1)
    d20, d21 = (v2 * v0).sum(1), (v2 * v1).sum(1)
    den = d00 * d11 - d01 * d01
    ok = np.abs(den) > 1e-30
    v = np.where(ok, (d11 * d20 - d01 * d21) / np.where(ok, den, 1.0), 0.0)
    w = np.where(ok, (d00 * d21 - d01 * d20) / np.where(ok, den, 1.0), 0.0)
    out = np.clip(np.stack([1.0 - v - w, v, w], axis=1), 0.0, 1.0)
    return out / out.sum(axis=1, keepdims=True)


def clustered(n_verts, parts, mask=None, bound=False) -> np.ndarray | None:
    """(n_verts,) bool: the vertices the clusters are built over, the mask (None: all) less the rigid parts
    and, when they are bound to the skin, the parts on it; None when that is every vertex."""
    out = np.ones(n_verts, bool) if mask is None else np.array(mask, dtype=bool)
    for p in parts:
        if p.kind in MOVES_RIGIDLY or (bound and p.kind == ON_SKIN):
            out[p.vertices] = False
    return None if mask is None and out.all() else out


@dataclass
class Binding:
    """Where each vertex of the parts on the skin sits on it: vertices (K,), the corners of its closest skin
    triangle (K, 3) and its barycentric coordinates there (K, 3)."""

    vertices: np.ndarray
    corners: np.ndarray
    bary: np.ndarray

    def weights(self, w) -> np.ndarray:
        """(K, ...) the skin's weights w (N, ...) at the closest points."""
        return np.einsum("kc,kc...->k...", self.bary, np.asarray(w)[self.corners])


def bind(verts, tris, parts) -> Binding | None:
    """The Binding of the parts on the skin to the skin's triangles (None: no part on the skin, or no skin)."""
    on = [p for p in parts if p.kind == ON_SKIN]
    if not on:
        return None
    verts = np.asarray(verts, dtype=np.float64)
    tris = np.asarray(tris, dtype=np.int64).reshape(-1, 3)
    skin = np.zeros(len(verts), bool)
    for p in parts:
        if p.kind == SKIN:
            skin[p.vertices] = True
    skin_tris = tris[skin[tris].all(axis=1)]
    if not len(skin_tris):
        return None
    vi = np.concatenate([p.vertices for p in on])
    closest, tri, _d = MeshIndex(verts, skin_tris).closest_points(verts[vi])
    corners = skin_tris[tri]
    return Binding(vi, corners, barycentric(closest, *(verts[corners[:, k]] for k in range(3))))


def bind_to_skin(weights, verts, tris, parts, binding=None) -> np.ndarray:
    """Weights (n, m) with every vertex of the parts on the skin taking the skin's weights at its closest
    skin point (barycentric over that triangle): it follows the skin there and keeps its offset from it,
    like Blender's Surface Deform, to first order. The skin's own rows are unchanged. binding: bind's, if
    made already."""
    binding = bind(verts, tris, parts) if binding is None else binding
    if binding is None:
        return weights
    out = np.array(weights, dtype=np.float64, copy=True)
    out[binding.vertices] = binding.weights(out)
    return out


def bind_hard(labels, weights, verts, tris, parts) -> tuple:
    """(labels, weights) of hard clusters (one cluster a vertex: PAPER_AXIS, LINEAR) with every vertex of
    the parts on the skin taking the cluster and weights of the corner of its closest skin triangle
    nearest to it; the skin's own rows unchanged."""
    binding = bind(verts, tris, parts)
    if binding is None:
        return labels, weights
    src = binding.corners[np.arange(len(binding.vertices)), np.argmax(binding.bary, axis=1)]
    labels, weights = np.array(labels, copy=True), np.array(weights, copy=True)
    labels[binding.vertices], weights[binding.vertices] = labels[src], weights[src]
    return labels, weights
