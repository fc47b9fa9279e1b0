"""FaceLBS deformation quality: how well the marker weights reproduce a known expression.

    .venv/bin/python scripts/quality.py NEUTRAL.obj TARGET.obj [--region 0-9408]
        (--markers 4841,12,... | --fps 33 [--fps-range 0-9408] [--front +Z --front-cos 0.5])
    .venv/bin/python scripts/quality.py head [--data ../shared/data] [--method M --falloff F] [--no-takes]

`head`: the product end to end on a production head (needs bpy; see quality_head.py): ICT-FaceKit's head,
the real AnimFace 41-marker layout where the default AUTO align puts it, each of the 47 expression targets
as a held pose baked with the defaults (rel, bend), and the real takes' moving frames against the
nearest blend of expressions. The README's "Production heads" table comes from it.

The rest of this page is the first form's:

NEUTRAL and TARGET are meshes of the same topology (TARGET: a ground-truth
expression). Markers sit on neutral vertices; their displacement to TARGET is
the marker motion dF. For every method/falloff pair of weights.build_clusters
the neutral mesh is deformed by v + sum_j w_j(v) dF_j and compared with TARGET
over --region (index ranges; default all vertices):

  rms   relative RMS error: sqrt(mean |offset - true|^2 / mean |true|^2);
        1.0 is doing nothing, 0 is perfect.
  seam  99.9th percentile over the region's edges (u, v) of |offset(u) - offset(v)|,
        divided by the same percentile of the true offsets: about 1 for a
        field as smooth as the real one, large where weights jump (seams).

Markers: --markers lists vertex indices; --fps N picks N by farthest-point
sampling (over the surface; --fps-metric euclidean for straight-line) among
--fps-range (default: --region), optionally only vertices whose normal is
within acos(--front-cos) of --front, starting at the candidate farthest along
--front (else the first candidate). Exits 0 after printing the table.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
for _p in (ROOT, ROOT / "scripts"):
    if str(_p) not in sys.path:
        sys.path.insert(0, str(_p))

from addon.core.deform import lbs, surface_weights, weights  # noqa: E402
from addon.core.errors import FaceLBSError  # noqa: E402

AXIS = {"X": 0, "Y": 1, "Z": 2}


def load_obj(path):
    """(verts (N, 3), tris (T, 3)) of an OBJ: ``v`` lines are the vertices, polygons fan-triangulated."""
    try:
        from addon.core.deform.meshgeom import load_obj as _load
    except ImportError:
        _load = None
    if _load is not None:
        return _load(path)
    verts, tris = [], []
    with open(path, encoding="utf-8", errors="replace") as fh:
        for lineno, line in enumerate(fh, 1):
            if line.startswith("v "):
                try:
                    verts.append([float(x) for x in line.split()[1:4]])
                except ValueError:
                    raise FaceLBSError("a vertex needs three numbers", path=str(path), line=lineno) from None
            elif line.startswith("f "):
                idx = [int(c.split("/", 1)[0]) for c in line.split()[1:]]
                idx = [i - 1 if i > 0 else len(verts) + i for i in idx]
                tris.extend((idx[0], idx[k], idx[k + 1]) for k in range(1, len(idx) - 1))
    return np.asarray(verts, dtype=np.float64), np.asarray(tris, dtype=np.int64).reshape(-1, 3)


def parse_ranges(text, n):
    """Vertex indices from "0-9408,12000,12005-12010" (inclusive ranges), checked against n vertices."""
    out = []
    for part in filter(None, (p.strip() for p in str(text).split(","))):
        lo, _, hi = part.partition("-")
        try:
            a, b = int(lo), int(hi) if hi else int(lo)
        except ValueError:
            raise FaceLBSError(f"{part!r} is not an index or an index range like 0-9408") from None
        if not 0 <= a <= b < n:
            raise FaceLBSError(f"index range {part!r} is outside the mesh's vertices 0-{n - 1}")
        out.append(np.arange(a, b + 1))
    if not out:
        raise FaceLBSError(f"no vertex indices in {text!r}")
    return np.unique(np.concatenate(out))


def vertex_normals(verts, tris):
    cr = np.cross(verts[tris[:, 1]] - verts[tris[:, 0]], verts[tris[:, 2]] - verts[tris[:, 0]])
    nrm = np.zeros_like(verts)
    for k in range(3):
        np.add.at(nrm, tris[:, k], cr)
    ln = np.linalg.norm(nrm, axis=1, keepdims=True)
    return np.divide(nrm, ln, out=np.zeros_like(nrm), where=ln > 0)


def front_candidates(verts, tris, candidates, front="+Z", front_cos=0.5):
    """The candidates whose vertex normal is within acos(front_cos) of the axis ``front`` ("+Z", "-Y", ...)."""
    sign, axis = _axis(front)
    nrm = vertex_normals(verts, tris)
    return candidates[sign * nrm[candidates, axis] > front_cos]


def _axis(front):
    f = str(front).strip().upper()
    sign = -1.0 if f.startswith("-") else 1.0
    name = f.lstrip("+-")
    if name not in AXIS:
        raise FaceLBSError(f"front axis {front!r} must be one of +X -X +Y -Y +Z -Z")
    return sign, AXIS[name]


def farthest_point_sampling(verts, candidates, n, *, tris=None, seed=None, metric="geodesic"):
    """n vertex indices among ``candidates``: each the candidate farthest from those already chosen.

    metric "geodesic": distance over the surface (needs tris); "euclidean": straight-line.
    seed: the first index (default: the first candidate). Deterministic.
    """
    from scipy.sparse import csgraph

    candidates = np.asarray(candidates, dtype=np.int64)
    if not 0 < n <= len(candidates):
        raise FaceLBSError(f"cannot sample {n} markers from {len(candidates)} candidate vertices")
    first = int(candidates[0] if seed is None else seed)
    if metric == "geodesic":
        graph = surface_weights.mesh_graph(verts, tris=tris)

        def dist(i):
            return csgraph.dijkstra(graph, directed=False, indices=i)[candidates]
    elif metric == "euclidean":

        def dist(i):
            return np.linalg.norm(verts[candidates] - verts[i], axis=1)
    else:
        raise FaceLBSError(f"unknown sampling metric {metric!r}; expected geodesic or euclidean")
    chosen = [first]
    d = dist(first)
    for _ in range(n - 1):
        # Unreachable candidates (other parts) are never picked while a reachable one is left.
        d_pick = np.where(np.isfinite(d), d, -1.0)
        i = int(candidates[np.argmax(d_pick)])
        chosen.append(i)
        d = np.minimum(d, dist(i))
    return np.asarray(chosen, dtype=np.int64)


def region_edges(tris, region, n):
    inside = np.zeros(n, dtype=bool)
    inside[region] = True
    e = surface_weights.mesh_edges(n, tris=tris)
    return e[inside[e[:, 0]] & inside[e[:, 1]]]


def relative_rms(offset, true_offset, region):
    err = ((offset[region] - true_offset[region]) ** 2).sum(axis=1).mean()
    ref = (true_offset[region] ** 2).sum(axis=1).mean()
    if ref == 0:
        raise FaceLBSError("the target does not move inside the region: nothing to measure")
    return float(np.sqrt(err / ref))


def seam_metric(offset, true_offset, edges, q=99.9):
    jump = np.percentile(np.linalg.norm(offset[edges[:, 0]] - offset[edges[:, 1]], axis=1), q)
    ref = np.percentile(np.linalg.norm(true_offset[edges[:, 0]] - true_offset[edges[:, 1]], axis=1), q)
    return float(jump / ref) if ref > 0 else float("inf")


def evaluate(neutral, target, tris, markers, region=None, pairs=None):
    """[{method, falloff, rms, seam, seconds}] for each (method, falloff) pair (default: all)."""
    neutral = np.asarray(neutral, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    if neutral.shape != target.shape:
        raise FaceLBSError(
            f"the target has {len(target)} vertices, the neutral mesh {len(neutral)}: they must share one topology"
        )
    n = len(neutral)
    region = np.arange(n) if region is None else np.asarray(region, dtype=np.int64)
    markers = np.asarray(markers, dtype=np.int64)
    true = target - neutral
    dF = true[markers]
    edges = region_edges(tris, region, n)
    pairs = pairs or [(m, f) for m in weights.METHODS for f in weights.FALLOFFS]
    rows = []
    for method, falloff in pairs:
        t0 = time.perf_counter()
        cw = weights.build_clusters(neutral, neutral[markers], falloff=falloff, method=method, tris=tris)
        dt = time.perf_counter() - t0
        off = lbs.offsets(cw.dense(), dF) if cw.full is None else cw.full @ dF
        rows.append(
            {
                "method": method,
                "falloff": falloff,
                "rms": relative_rms(off, true, region),
                "seam": seam_metric(off, true, edges),
                "seconds": dt,
            }
        )
    return rows


def format_rows(rows):
    out = [f"{'method':<10} {'falloff':<11} {'rel. RMS':>9} {'seam':>7} {'time (s)':>9}"]
    for r in rows:
        out.append(f"{r['method']:<10} {r['falloff']:<11} {r['rms']:>9.3f} {r['seam']:>7.2f} {r['seconds']:>9.2f}")
    return "\n".join(out)


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["head"]:
        import quality_head  # bpy: only for the production head

        return quality_head.main(argv[1:])
    ap = argparse.ArgumentParser(description="FaceLBS deformation quality against a ground-truth expression")
    ap.add_argument("neutral")
    ap.add_argument("target")
    ap.add_argument("--region", help="vertex index ranges to measure over, e.g. 0-9408 (default: all)")
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--markers", help="comma-separated marker vertex indices")
    g.add_argument("--fps", type=int, help="farthest-point sample this many markers")
    ap.add_argument("--fps-range", help="index ranges to sample in (default: --region)")
    ap.add_argument("--front", help="sample only vertices facing this axis, e.g. +Z; start at the most forward")
    ap.add_argument("--front-cos", type=float, default=0.5, help="minimum normal . front (default 0.5)")
    ap.add_argument("--fps-metric", choices=("geodesic", "euclidean"), default="geodesic")
    args = ap.parse_args(argv)
    try:
        neutral, tris = load_obj(args.neutral)
        target, tris_t = load_obj(args.target)
        n = len(neutral)
        if target.shape != neutral.shape or tris_t.shape != tris.shape or not np.array_equal(tris, tris_t):
            raise FaceLBSError(f"{args.target} does not have the topology of {args.neutral}")
        region = parse_ranges(args.region, n) if args.region else np.arange(n)
        if args.markers:
            try:
                markers = np.array([int(x) for x in args.markers.split(",") if x.strip()], dtype=np.int64)
            except ValueError:
                raise FaceLBSError(f"--markers {args.markers!r}: expected comma-separated vertex indices") from None
            if len(markers) == 0 or markers.min() < 0 or markers.max() >= n:
                raise FaceLBSError(f"marker indices must lie in 0-{n - 1}")
        else:
            cands = parse_ranges(args.fps_range, n) if args.fps_range else region
            seed = None
            if args.front:
                cands = front_candidates(neutral, tris, cands, args.front, args.front_cos)
                sign, axis = _axis(args.front)
                seed = int(cands[np.argmax(sign * neutral[cands, axis])]) if len(cands) else None
            markers = farthest_point_sampling(neutral, cands, args.fps, tris=tris, seed=seed, metric=args.fps_metric)
        rows = evaluate(neutral, target, tris, markers, region)
    except FaceLBSError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(
        f"{Path(args.neutral).name} -> {Path(args.target).name}: {n:,} vertices, {len(region):,} measured, "
        f"{len(markers)} markers"
    )
    print(f"markers: {','.join(str(int(i)) for i in markers)}")
    print(format_rows(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
