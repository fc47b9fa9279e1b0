"""Triangle-mesh geometry in numpy/scipy: closest surface points, ray casting, OBJ reading.

Pure numpy + scipy (imported lazily), never bpy. Build a ``MeshIndex(verts, tris)``
once per mesh and query it many times; the module-level ``closest_points`` and
``ray_cast`` build one for a single call (or take ``index=``).

Closest points are exact: candidate triangles come from the one-rings of the
nearest vertices (plus the nearest triangle centroids), which almost always
contain the answer; then every triangle that could still be closer (its centroid
within the best distance found plus its own radius) is tested as well, so a big
triangle next to finely meshed parts is never missed. Ray casting walks a
bounding-sphere tree (8 triangles per leaf in Morton order, 8 children per node),
front to back, skipping nodes behind a ray's nearest hit so far; 256 or more
rays along one direction (a view axis) go through a grid over the mesh's shadow
instead (50,000 such rays on the 52k-triangle ICT head: about 0.4 s; as many
rays from one camera point: about 3 s).
"""

from __future__ import annotations

import itertools
import os

import numpy as np

from ..errors import FaceLBSError

_BRANCH = 8  # ray casting: triangles per leaf and children per node of the sphere tree
_TOP = 64  # ... nodes at its top level (every ray is tested against all of them)
_RAY_PAIRS = 1 << 17  # (ray, node) pairs handled at once (x _BRANCH after expanding)
_PAIR_CHUNK = 1 << 20  # (point, triangle) pairs handled at once
_PARALLEL_MIN = 256  # this many rays along one direction are cast through a 2D grid
_RADIUS_QUANTILES = (0.5, 0.8, 0.95, 0.99)  # triangle-radius buckets for the exactness pass


# --------------------------------------------------------------------------- helpers


def _as_points(a, what) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise FaceLBSError(f"{what} must be an (n, 3) array, got shape {a.shape}")
    return a


def _as_tris(tris, n_verts) -> np.ndarray:
    if tris is None:
        return np.zeros((0, 3), dtype=np.int64)
    t = np.asarray(tris)
    if t.size == 0:
        return np.zeros((0, 3), dtype=np.int64)
    if t.ndim != 2 or t.shape[1] != 3:
        raise FaceLBSError(f"triangles must be a (t, 3) array of vertex indices, got shape {t.shape}")
    if not np.issubdtype(t.dtype, np.integer):
        if not np.all(np.isfinite(t)) or np.any(t != np.round(t)):
            raise FaceLBSError("triangle vertex indices must be whole numbers")
    t = t.astype(np.int64)
    bad = (t < 0) | (t >= n_verts)
    if bad.any():
        i = int(np.flatnonzero(bad.any(axis=1))[0])
        raise FaceLBSError(f"triangle {i} refers to vertex {t[i].tolist()}; the mesh has {n_verts} vertices")
    return t


def _dot(a, b):
    return np.einsum("...i,...i->...", a, b)


def group_argmin(group, values, n_groups) -> tuple:
    """Per group: the smallest value (inf if the group is empty) and the index of it in ``values`` (-1)."""
    best = np.full(n_groups, np.inf)
    arg = np.full(n_groups, -1, dtype=np.int64)
    if len(values) == 0:
        return best, arg
    order = np.lexsort((values, group))
    g = group[order]
    first = np.ones(len(g), dtype=bool)
    first[1:] = g[1:] != g[:-1]
    sel = order[first]
    best[group[sel]] = values[sel]
    arg[group[sel]] = sel
    return best, arg


def _contiguous_argmin(group, values, n_groups):
    """Index into ``values`` of each group's minimum; ``group`` is sorted and every group is non-empty."""
    counts = np.bincount(group, minlength=n_groups)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    col = np.arange(len(group)) - np.repeat(starts, counts)
    table = np.full((n_groups, int(counts.max())), np.inf)
    table[group, col] = values
    return starts + np.argmin(table, axis=1)


def _closest_on_segments(p, a, b):
    ab = b - a
    den = _dot(ab, ab)
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.where(den > 0, _dot(p - a, ab) / den, 0.0)
    return a + np.clip(u, 0.0, 1.0)[:, None] * ab


def closest_on_triangles(p, a, b, c) -> tuple:
    """Closest point on triangle (a, b, c) to p, row by row (Ericson, Real-Time Collision Detection 5.1.5).

    All arguments are (n, 3). Degenerate (zero-area) triangles fall back to
    their three edges as segments.
    """
    ab, ac = b - a, c - a
    return _closest_on_triangles(p, a, ab, ac, _dot(ab, ab), _dot(ab, ac), _dot(ac, ac))


def _closest_on_triangles(p, a, ab, ac, abab, abac, acac):
    # Ericson's six dot products from two per row: with bp = ap - ab and cp = ap - ac,
    # d3 = d1 - ab.ab, d4 = d2 - ab.ac, d5 = d1 - ab.ac, d6 = d2 - ac.ac.
    ap = p - a
    d1, d2 = _dot(ab, ap), _dot(ac, ap)
    d3, d4 = d1 - abab, d2 - abac
    d5, d6 = d1 - abac, d2 - acac
    vc = d1 * d4 - d3 * d2
    vb = d5 * d2 - d1 * d6
    va = d3 * d6 - d5 * d4
    with np.errstate(divide="ignore", invalid="ignore"):
        v_ab = d1 / (d1 - d3)
        w_ac = d2 / (d2 - d6)
        w_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        den = va + vb + vc
        v_in = vb / den
        w_in = vc / den
    # Barycentric (v, w) of the answer in each Voronoi region, tested in Ericson's order
    # (a region's division is only used where its own test holds, and is then well defined).
    conds = [
        (d1 <= 0) & (d2 <= 0),  # vertex a
        (d3 >= 0) & (d4 <= d3),  # vertex b
        (vc <= 0) & (d1 >= 0) & (d3 <= 0),  # edge ab
        (d6 >= 0) & (d5 <= d6),  # vertex c
        (vb <= 0) & (d2 >= 0) & (d6 <= 0),  # edge ac
        (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0),  # edge bc
    ]
    zero, one = 0.0, 1.0
    v = np.select(conds, [zero, one, v_ab, zero, zero, 1.0 - w_bc], v_in)
    w = np.select(conds, [zero, zero, zero, one, w_ac, w_bc], w_in)
    out = a + v[:, None] * ab + w[:, None] * ac
    bad = ~(np.isfinite(v) & np.isfinite(w))
    area2 = abab * acac - abac * abac
    bad |= area2 <= 1e-24 * np.maximum(abab, acac) ** 2
    if bad.any():
        # Degenerate triangles (and 0/0 left by them): the closest point on the three edges.
        i = np.flatnonzero(bad)
        pa, pb, pc = a[i], a[i] + ab[i], a[i] + ac[i]
        cands = np.stack(
            [_closest_on_segments(p[i], pa, pb), _closest_on_segments(p[i], pb, pc), _closest_on_segments(p[i], pc, pa)]
        )
        d = ((cands - p[i][None]) ** 2).sum(axis=2)
        out[i] = cands[np.argmin(d, axis=0), np.arange(len(i))]
    return out


def _morton(points):
    """30-bit Morton code of each point inside the points' bounding box."""
    lo = points.min(axis=0)
    ext = float(np.ptp(points, axis=0).max()) or 1.0
    q = np.clip(((points - lo) / ext * 1023.0).astype(np.uint64), 0, 1023)

    def spread(x):
        x = (x | (x << np.uint64(16))) & np.uint64(0x030000FF)
        x = (x | (x << np.uint64(8))) & np.uint64(0x0300F00F)
        x = (x | (x << np.uint64(4))) & np.uint64(0x030C30C3)
        x = (x | (x << np.uint64(2))) & np.uint64(0x09249249)
        return x

    return (spread(q[:, 0]) << np.uint64(2)) | (spread(q[:, 1]) << np.uint64(1)) | spread(q[:, 2])


# --------------------------------------------------------------------------- index


class MeshIndex:
    """Search structures of one triangle mesh, built once and reused.

    verts (N, 3) float, tris (T, 3) int. With no triangles the mesh is a point
    cloud: closest_points returns the nearest vertices (tri -1) and rays hit nothing.
    Attributes: verts, tris, normals (T, 3) unit face normals (zero if degenerate,
    direction from the winding), centroids, size (bounding-box diagonal).
    """

    def __init__(self, verts, tris=None):
        from scipy.spatial import cKDTree

        self.verts = _as_points(verts, "mesh vertices")
        if len(self.verts) == 0:
            raise FaceLBSError("the mesh has no vertices")
        if not np.all(np.isfinite(self.verts)):
            raise FaceLBSError("the mesh has non-finite vertex coordinates")
        self.tris = _as_tris(tris, len(self.verts))
        self.size = float(np.linalg.norm(np.ptp(self.verts, axis=0)))
        t = self.tris
        n = len(t)
        if n:
            a, b, c = self.verts[t[:, 0]], self.verts[t[:, 1]], self.verts[t[:, 2]]
            self.centroids = (a + b + c) / 3.0
            cr = np.cross(b - a, c - a)
            ln = np.linalg.norm(cr, axis=1)
            with np.errstate(divide="ignore", invalid="ignore"):
                self.normals = np.where(ln[:, None] > 0, cr / ln[:, None], 0.0)
            self._a, self._ab, self._ac = a, b - a, c - a
            self._abab, self._abac = _dot(b - a, b - a), _dot(b - a, c - a)
            self._acac = _dot(c - a, c - a)
            self.radius = np.sqrt(
                np.max(
                    np.stack(
                        [
                            _dot(a - self.centroids, a - self.centroids),
                            _dot(b - self.centroids, b - self.centroids),
                            _dot(c - self.centroids, c - self.centroids),
                        ]
                    ),
                    axis=0,
                )
            )
            # Vertex -> incident triangles (CSR). Only vertices used by a triangle go in the tree,
            # so every nearest vertex has a non-empty one-ring.
            flat = t.ravel()
            order = np.argsort(flat, kind="stable")
            self._ring_tri = order // 3
            self._ring_ptr = np.concatenate([[0], np.cumsum(np.bincount(flat, minlength=len(self.verts)))])
            self._tree_ids = np.flatnonzero(np.diff(self._ring_ptr) > 0)
            self._centroid_tree = cKDTree(self.centroids)
        else:
            self.centroids = np.zeros((0, 3))
            self.normals = np.zeros((0, 3))
            self.radius = np.zeros(0)
            self._tree_ids = np.arange(len(self.verts))
        self._vert_tree = cKDTree(self.verts[self._tree_ids])
        self._buckets = None
        self._bvh = None
        self._grids = {}

    @property
    def n_tris(self) -> int:
        return len(self.tris)

    # ------------------------------------------------------------ closest points

    def _test_pairs(self, points, pi, ti):
        pp = points[pi]
        q = _closest_on_triangles(
            pp, self._a[ti], self._ab[ti], self._ac[ti], self._abab[ti], self._abac[ti], self._acac[ti]
        )
        e = q - pp
        return q, _dot(e, e)

    def _ring_pairs(self, vidx):
        """(point, triangle) pairs: every triangle around each point's candidate vertices."""
        k = vidx.shape[1]
        v = vidx.ravel()
        start = self._ring_ptr[v]
        cnt = self._ring_ptr[v + 1] - start
        total = int(cnt.sum())
        pi = np.repeat(np.repeat(np.arange(vidx.shape[0]), k), cnt)
        offs = np.repeat(start - np.cumsum(cnt) + cnt, cnt) + np.arange(total)
        return pi, self._ring_tri[offs]

    def _radius_buckets(self):
        from scipy.spatial import cKDTree

        if self._buckets is None:
            r = self.radius
            edges = sorted(set(np.quantile(r, _RADIUS_QUANTILES).tolist()))
            lab = np.searchsorted(np.asarray(edges), r, side="left")
            self._buckets = []
            for b in np.unique(lab):
                ids = np.flatnonzero(lab == b)
                self._buckets.append((cKDTree(self.centroids[ids]), ids, float(r[ids].max())))
        return self._buckets

    def closest_points(self, points, exact=True, k=None):
        """Closest surface point of each point: (closest (K, 3), tri (K,), dist (K,)).

        exact=False skips the pass that proves no other triangle is closer (what
        ICP iterations use): the answer is then the closest point on the
        triangles around the ``k`` nearest vertices (4; exact: 6 and the 3
        nearest triangle centroids before that pass).
        """
        p = _as_points(points, "points")
        K = len(p)
        if K == 0:
            return np.zeros((0, 3)), np.zeros(0, dtype=np.int64), np.zeros(0)
        if not np.all(np.isfinite(p)):
            raise FaceLBSError("points must be finite (no NaN gaps)")
        k = (6 if exact else 3) if k is None else int(k)
        kv = int(max(1, min(k, len(self._tree_ids))))
        dv, iv = self._vert_tree.query(p, k=kv)
        iv = np.asarray(iv).reshape(K, kv)
        if self.n_tris == 0:
            j = self._tree_ids[iv[:, 0]]
            return self.verts[j].copy(), np.full(K, -1, dtype=np.int64), np.asarray(dv).reshape(K, kv)[:, 0].copy()
        pi, ti = self._ring_pairs(self._tree_ids[iv])
        if exact:
            kc = int(min(3, self.n_tris))
            _, ic = self._centroid_tree.query(p, k=kc)
            pi = np.concatenate([pi, np.repeat(np.arange(K), kc)])
            ti = np.concatenate([ti, np.asarray(ic).reshape(K, kc).ravel()])
            order = np.argsort(pi, kind="stable")
            pi, ti = pi[order], ti[order]
        q, d2 = self._test_pairs(p, pi, ti)
        arg = _contiguous_argmin(pi, d2, K)
        closest, tri, best = q[arg], ti[arg], d2[arg]
        if exact:
            closest, tri, best = self._exact_pass(p, closest, tri, best)
        return closest, tri, np.sqrt(best)

    def _exact_pass(self, p, closest, tri, best2):
        K = len(p)
        best = np.sqrt(best2)
        tol = 1e-9 * max(self.size, 1e-300)
        for tree, ids, rmax in self._radius_buckets():
            lists = tree.query_ball_point(p, best + rmax + tol, return_sorted=False)
            lens = np.fromiter((len(x) for x in lists), dtype=np.int64, count=K)
            total = int(lens.sum())
            if total == 0:
                continue
            flat = np.fromiter(itertools.chain.from_iterable(lists), dtype=np.int64, count=total)
            pi = np.repeat(np.arange(K), lens)
            ti = ids[flat]
            gap = np.linalg.norm(p[pi] - self.centroids[ti], axis=1)
            keep = gap <= best[pi] + self.radius[ti] + tol
            pi, ti = pi[keep], ti[keep]
            for s in range(0, len(pi), _PAIR_CHUNK):
                q, d2 = self._test_pairs(p, pi[s : s + _PAIR_CHUNK], ti[s : s + _PAIR_CHUNK])
                b2, arg = group_argmin(pi[s : s + _PAIR_CHUNK], d2, K)
                better = b2 < best2
                closest[better] = q[arg[better]]
                tri[better] = ti[s : s + _PAIR_CHUNK][arg[better]]
                best2 = np.where(better, b2, best2)
            best = np.sqrt(best2)
        return closest, tri, best2

    # ------------------------------------------------------------ rays

    def _ray_tree(self):
        """Bounding-sphere hierarchy: triangles in Morton order, _BRANCH per leaf, _BRANCH children per node."""
        if self._bvh is None:
            order = np.argsort(_morton(self.centroids), kind="stable")
            n = -(-len(order) // _BRANCH)
            leaves = np.concatenate([order, np.full(n * _BRANCH - len(order), -1)]).reshape(n, _BRANCH)
            filled = np.where(leaves >= 0, leaves, leaves[:, :1])  # pads repeat the leaf's first triangle
            pts = self.verts[self.tris[filled]].reshape(n, -1, 3)
            centre = 0.5 * (pts.min(axis=1) + pts.max(axis=1))
            rad = np.sqrt(((pts - centre[:, None]) ** 2).sum(axis=2).max(axis=1))
            levels = [(leaves, centre, rad)]
            while len(centre) > _TOP:
                m = -(-len(centre) // _BRANCH)
                kids = np.concatenate([np.arange(len(centre)), np.full(m * _BRANCH - len(centre), -1)])
                kids = kids.reshape(m, _BRANCH)
                k = np.where(kids >= 0, kids, kids[:, :1])
                lo = (centre[k] - rad[k][..., None]).min(axis=1)
                hi = (centre[k] + rad[k][..., None]).max(axis=1)
                c2 = 0.5 * (lo + hi)
                r2 = (np.linalg.norm(centre[k] - c2[:, None], axis=2) + rad[k]).max(axis=1)
                centre, rad = c2, r2
                levels.append((kids, centre, rad))
            pad = 1e-9 * max(self.size, 1e-300)  # rounding must not cull a touching ray
            self._bvh = [(kids, c, r * (1 + 1e-9) + pad) for kids, c, r in levels]
            a = self.verts[self.tris[:, 0]]
            e1, e2 = self.verts[self.tris[:, 1]] - a, self.verts[self.tris[:, 2]] - a
            self._mt = (a, e1, e2, np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1))
        return self._bvh, self._mt

    def _parallel_grid(self, direction):
        """Triangles binned by their shadow on a plane across ``direction``: for many parallel rays.

        Returns (basis (3, 2), origin (2,), cell size, shape (nu, nv), CSR pointers, triangle ids).
        Each triangle goes into every cell its projected bounding box touches.
        """
        key = tuple(np.round(direction, 12))
        hit = self._grids.get(key)
        if hit is not None:
            return hit
        dvec = np.asarray(direction, dtype=np.float64)
        helper = np.eye(3)[int(np.argmin(np.abs(dvec)))]
        u = np.cross(dvec, helper)
        u /= np.linalg.norm(u)
        basis = np.stack([u, np.cross(dvec, u)], axis=1)
        uv = self.verts @ basis
        tuv = uv[self.tris]  # (T, 3, 2)
        lo, hi = tuv.min(axis=1), tuv.max(axis=1)
        origin = uv.min(axis=0)
        ext = np.maximum(uv.max(axis=0) - origin, 1e-300)
        ext_t = (hi - lo).max(axis=1)
        h = float(np.median(ext_t[ext_t > 0])) if np.any(ext_t > 0) else float(ext.max())
        h = max(h, float(ext.max()) / 4096.0)
        while True:
            shape = np.maximum(1, np.ceil(ext / h).astype(np.int64) + 1)
            i0 = np.clip(((lo - origin) / h).astype(np.int64), 0, shape - 1)
            i1 = np.clip(((hi - origin) / h).astype(np.int64), 0, shape - 1)
            span = i1 - i0 + 1
            counts = span[:, 0] * span[:, 1]
            if counts.sum() <= 16 * len(self.tris) + 1024:
                break
            h *= 2.0  # a few huge triangles would fill too many cells: coarser cells
        total = int(counts.sum())
        tid = np.repeat(np.arange(len(self.tris)), counts)
        k = np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)
        w = np.repeat(span[:, 1], counts)
        ci = np.repeat(i0[:, 0], counts) + k // w
        cj = np.repeat(i0[:, 1], counts) + k % w
        cell = ci * shape[1] + cj
        order = np.argsort(cell, kind="stable")
        ptr = np.concatenate([[0], np.cumsum(np.bincount(cell, minlength=int(shape[0] * shape[1])))])
        grid = (basis, origin, h, shape, ptr, tid[order])
        if len(self._grids) >= 8:
            self._grids.clear()
        self._grids[key] = grid
        return grid

    def _cast_parallel(self, o, d, best, tri, two_sided):
        basis, origin, h, shape, ptr, tids = self._parallel_grid(d[0])
        _, (a, e1, e2, scale) = self._ray_tree()
        ij = np.floor((o @ basis - origin) / h).astype(np.int64)
        inside = np.all((ij >= 0) & (ij < shape), axis=1)
        ri = np.flatnonzero(inside)
        cell = ij[ri, 0] * shape[1] + ij[ri, 1]
        start, cnt = ptr[cell], ptr[cell + 1] - ptr[cell]
        step = max(1, _PAIR_CHUNK // max(1, int(cnt.max(initial=1))))
        for s in range(0, len(ri), step):
            r_, st, ct = ri[s : s + step], start[s : s + step], cnt[s : s + step]
            total = int(ct.sum())
            if total == 0:
                continue
            rr = np.repeat(r_, ct)
            ch = tids[np.repeat(st - np.cumsum(ct) + ct, ct) + np.arange(total)]
            dist = _moller_trumbore(o[rr], d[rr], a[ch], e1[ch], e2[ch], scale[ch], two_sided)
            b, arg = group_argmin(rr, dist, len(o))
            better = b < best
            best[better] = b[better]
            tri[better] = ch[arg[better]]

    def ray_cast(self, origins, directions, max_dist=np.inf, two_sided=True):
        """First hit of each ray: (points (K, 3), hit (K,), tri (K,), dist (K,)).

        Directions need not be unit length; dist is the Euclidean distance from the
        origin; only hits closer than max_dist count. Misses give NaN points, tri -1,
        dist inf. two_sided=False ignores
        triangles seen from behind (their normal, from the winding, facing away
        from the ray's origin).
        """
        o = _as_points(origins, "ray origins")
        d = _as_points(directions, "ray directions")
        if len(o) != len(d):
            raise FaceLBSError(f"{len(o)} ray origins but {len(d)} directions")
        if not (np.all(np.isfinite(o)) and np.all(np.isfinite(d))):
            raise FaceLBSError("ray origins and directions must be finite")
        ln = np.linalg.norm(d, axis=1)
        if np.any(ln == 0):
            raise FaceLBSError(f"ray {int(np.flatnonzero(ln == 0)[0])} has a zero direction")
        d = d / ln[:, None]
        K = len(o)
        best = np.full(K, float(max_dist) if max_dist is not None else np.inf)
        tri = np.full(K, -1, dtype=np.int64)
        if self.n_tris and K >= _PARALLEL_MIN and np.abs(d - d[0]).max() <= 1e-12:
            # Many rays along one direction (a view axis): a grid over the mesh's shadow.
            self._cast_parallel(o, d, best, tri, two_sided)
        elif self.n_tris and K:
            levels, (a, e1, e2, scale) = self._ray_tree()
            top = len(levels) - 1
            n_top = len(levels[top][1])
            # Depth-first over (ray, node) pairs; a node farther along the ray than the ray's best
            # hit so far is skipped, so a ray stops looking behind the surface it has already hit.
            step = max(1, _RAY_PAIRS // n_top)
            stack = [
                (np.repeat(np.arange(s, min(K, s + step)), n_top), np.tile(np.arange(n_top), min(K, s + step) - s), top)
                for s in range(0, K, step)
            ][::-1]
            while stack:
                ri, ni, lvl = stack.pop()
                if len(ri) > _RAY_PAIRS:
                    h = len(ri) // 2
                    stack.append((ri[h:], ni[h:], lvl))
                    stack.append((ri[:h], ni[:h], lvl))
                    continue
                kids, centre, rad = levels[lvl]
                oc = centre[ni] - o[ri]
                tp = _dot(oc, d[ri])
                dist2 = _dot(oc, oc) - np.where(tp > 0, tp * tp, 0.0)
                r = rad[ni]
                keep = (dist2 <= r * r) & (tp + r >= 0) & (tp - r <= best[ri])
                ri, ni, r = ri[keep], ni[keep], r[keep]
                if len(ri) == 0:
                    continue
                # Front to back: nodes well behind each ray's nearest node wait (re-tested later,
                # when the hits found in front usually rule them out).
                entry = tp[keep] - r
                first = np.full(K, np.inf)
                np.minimum.at(first, ri, entry)
                far = entry > first[ri] + 2.0 * r
                if far.any():
                    stack.append((ri[far], ni[far], lvl))
                    ri, ni = ri[~far], ni[~far]
                ch = kids[ni].ravel()
                rr = np.repeat(ri, _BRANCH)
                valid = ch >= 0
                ch, rr = ch[valid], rr[valid]
                if lvl > 0:
                    stack.append((rr, ch, lvl - 1))
                    continue
                dist = _moller_trumbore(o[rr], d[rr], a[ch], e1[ch], e2[ch], scale[ch], two_sided)
                b, arg = group_argmin(rr, dist, K)
                better = b < best
                best[better] = b[better]
                tri[better] = ch[arg[better]]
        best[tri < 0] = np.inf
        hit = tri >= 0
        pts = np.full((K, 3), np.nan)
        pts[hit] = o[hit] + best[hit, None] * d[hit]
        return pts, hit, tri, best


def _moller_trumbore(o, d, a, e1, e2, scale, two_sided):
    """Ray parameter of each (ray, triangle) row's hit, inf where it misses (t >= 0 only)."""
    pvec = np.cross(d, e2)
    det = _dot(e1, pvec)
    ok = np.abs(det) > 1e-12 * scale
    if not two_sided:
        ok &= det > 0  # front side: the ray runs against the winding normal e1 x e2
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.where(ok, 1.0 / det, 0.0)
    tvec = o - a
    u = _dot(tvec, pvec) * inv
    qvec = np.cross(tvec, e1)
    v = _dot(d, qvec) * inv
    t = _dot(e2, qvec) * inv
    eps = 1e-12  # edges shared by two triangles must hit one of them
    ok &= (u >= -eps) & (v >= -eps) & (u + v <= 1 + eps) & (t >= 0)
    return np.where(ok, t, np.inf)


# --------------------------------------------------------------------------- module API


def closest_points(points, verts, tris, *, index=None, exact=True) -> tuple:
    """(closest (K, 3), tri (K,), dist (K,)): exact closest point on the mesh to each point.

    Pass ``index=MeshIndex(verts, tris)`` to reuse the search structures across calls.
    A mesh without triangles is a point cloud: nearest vertices, tri -1.
    """
    idx = index if index is not None else MeshIndex(verts, tris)
    return idx.closest_points(points, exact=exact)


def ray_cast(origins, directions, verts, tris, *, index=None, max_dist=np.inf, two_sided=True) -> tuple:
    """(hit points (K, 3), hit mask (K,), tri index (K,), distance (K,)) of the first hit of each ray.

    Misses: NaN point, tri -1, distance inf. See MeshIndex.ray_cast.
    """
    idx = index if index is not None else MeshIndex(verts, tris)
    return idx.ray_cast(origins, directions, max_dist=max_dist, two_sided=two_sided)


def vertex_normals(verts, tris) -> np.ndarray:
    """(N, 3) unit area-weighted vertex normals (zero for vertices in no triangle)."""
    v = _as_points(verts, "mesh vertices")
    t = _as_tris(tris, len(v))
    out = np.zeros_like(v)
    if len(t):
        cr = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
        for k in range(3):
            np.add.at(out, t[:, k], cr)
    ln = np.linalg.norm(out, axis=1)
    return np.where(ln[:, None] > 0, out / np.where(ln > 0, ln, 1.0)[:, None], 0.0)


def load_obj(path) -> tuple:
    """(verts (N, 3) float64, tris (T, 3) int64) of a Wavefront OBJ; polygons are fan-triangulated.

    Reads ``v`` and ``f`` lines (``f`` corners as v, v/vt, v//vn or v/vt/vn,
    negative indices relative to the vertices so far); everything else is ignored.
    """
    path = os.fspath(path)
    verts, tris = [], []
    try:
        fh = open(path, encoding="utf-8", errors="replace")
    except OSError as exc:
        raise FaceLBSError(f"cannot open the mesh file: {exc.strerror}", path=path) from None
    with fh:
        for lineno, line in enumerate(fh, 1):
            if line.startswith("v "):
                parts = line.split()
                try:
                    verts.append((float(parts[1]), float(parts[2]), float(parts[3])))
                except (ValueError, IndexError):
                    raise FaceLBSError("a vertex needs three numbers", path=path, line=lineno) from None
            elif line.startswith("f "):
                corners = line.split()[1:]
                if len(corners) < 3:
                    raise FaceLBSError("a face needs at least three corners", path=path, line=lineno)
                idx = []
                for col, cnr in enumerate(corners, 2):
                    try:
                        i = int(cnr.split("/", 1)[0])
                    except ValueError:
                        raise FaceLBSError(
                            f"{cnr!r} is not a vertex index", path=path, line=lineno, column=col
                        ) from None
                    i = i - 1 if i > 0 else len(verts) + i
                    if not 0 <= i < len(verts):
                        raise FaceLBSError(
                            f"vertex index {cnr.split('/', 1)[0]} is out of range ({len(verts)} vertices so far)",
                            path=path,
                            line=lineno,
                            column=col,
                        )
                    idx.append(i)
                tris.extend((idx[0], idx[j], idx[j + 1]) for j in range(1, len(idx) - 1))
    if not verts:
        raise FaceLBSError("the file has no vertices ('v' lines)", path=path)
    return np.asarray(verts, dtype=np.float64), np.asarray(tris, dtype=np.int64).reshape(-1, 3)
