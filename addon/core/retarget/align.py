"""Automatic alignment of a capture's neutral markers onto a face mesh (similarity ICP).

Pure numpy + scipy, never bpy. ``auto_align(neutral, verts, tris, names=...)``
finds the similarity (scale, rotation, translation) that puts the markers on
the mesh surface, the right way round:

1. Known units and axes are used first: ``units``/``mesh_units`` give the scale
   (metres in between), ``up_axis``/``mesh_up`` a preferred orientation. Unknown
   scale starts from the ratio of the markers' spread to the spread of the front
   half of the mesh and is fitted within x2.5 of that.
2. Initial guesses: the 24 axis-aligned rotations (the cube's rotation group)
   plus 8 that line up the principal axes of the markers and of the mesh front
   (depth with depth), each with the marker centroid at the front of the mesh.
3. Ten point-to-point ICP iterations with scale for every guess (weighted
   Umeyama on the closest surface points, worst 10 % trimmed); the best four go
   on with Levenberg-Marquardt on the marker-to-surface distances (linearised
   along each distance's gradient: point-to-plane inside a triangle,
   point-to-point past the mesh border), markers farther than 5 % of the face
   size ignored, until converged. The misfit is measured in the markers' own
   units (divided by the scale): in mesh units, shrinking the markers onto a
   small patch always pays when performer and mesh faces differ.
4. Restarts from copies of the best fit shifted by 6 % of the face size along
   each mesh axis and rescaled by 8 % escape local minima (a slightly shrunk fit
   slid along the face is a common one), while that improves the score.
5. Candidates are scored by the truncated RMS residual relative to the face size
   plus penalties: marker names (left/right tokens on the character's
   left/right, brow/forehead/eye above mouth/lip/chin/jaw, nose in front of the
   markers' centroid), a small one for contradicting the capture's stated up
   axis or straying far from the expected scale, and a tie-break for landing on
   the back of the mesh or on faces turned away from the front.

Conventions: the mesh's face looks along ``mesh_front`` with ``mesh_up`` up;
the character's left is ``up x front`` (+X for Blender's -Y front / +Z up and
for a Y-up mesh looking along +Z). Limits: without names, left/right comes only
from the rotation being proper (markers are never mirrored); upside-down or
backwards fits are rejected by shape (a face is not up/down symmetric), the up
prior and the front tie-break; a capture from a left-handed system (mirrored
coordinates) cannot be fitted without mirroring and is reported by the name
checks failing (AlignResult.warnings). A face mesh that is itself symmetric top
to bottom needs names. The mesh should be the head or face (a full body makes the
scale guess and the front region wrong: pass units and/or an orientation then);
inner geometry (eyeballs, teeth) can catch markers, pass only the skin's
triangles to avoid that. Performer and mesh faces differ, so residuals of a few
percent of the face size are normal, larger at markers past the mesh border.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..deform.meshgeom import MeshIndex
from ..errors import FaceLBSError
from .fitting import OUTLIER, FitProblem, rodrigues, trim_weights, umeyama
from .orient import (
    NameConstraints,
    axis_frame,
    axis_rotations,
    front_region,
    marker_region,
    marker_side,
    orientation_name,
    parse_orientation,
    pca_frame,
)

__all__ = [
    "AlignResult",
    "Similarity",
    "auto_align",
    "axis_frame",
    "axis_rotations",
    "marker_region",
    "marker_side",
    "orientation_name",
    "parse_orientation",
    "unit_scale",
]

# Tests reach the rotation-vector helper here.
_rodrigues = rodrigues

_UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001, "in": 0.0254, "ft": 0.3048}
_NO_UNITS = ("", "unknown", "px", "none")

# Score weights (the residual term is RMS distance / face size, ~0.001-0.05 for a good fit).
_W_NAMES = 1.0  # a violated name constraint outweighs any residual difference
_W_UP_PRIOR = 0.03  # contradicting the capture's stated up axis
_W_FRONT = 0.01  # tie-break: markers on the back of the mesh
_W_SCALE = 0.05  # per unit of |log(scale / expected scale)| beyond the tolerance below
_SCALE_TOL, _SCALE_BOUND = 1.6, 2.5  # unknown units: spread-ratio guess, rough
_SCALE_TOL_KNOWN, _SCALE_BOUND_KNOWN = 1.25, 2.0  # known units: performer and character faces differ
_TRIM = 0.1  # fraction of worst markers ignored by the first, coarse iterations
_STAGE_A = 10  # point-to-point iterations for every candidate
_KEEP = 4  # candidates refined to convergence
_HOP_SHIFT = 0.06  # restarts: shift by this x face size along each mesh axis ...
_HOP_SCALES = (1.0, 0.92, 1.08)  # ... and rescale by these
_HOP_ROUNDS = 3
_HOP_MARGIN = 0.02  # ... also from the best differently turned fit if it scores within this of the best
_HOP_ITERS = 10  # iterations every restart gets before the best few go on


# --------------------------------------------------------------------------- similarity


@dataclass
class Similarity:
    """x -> s * R @ x + t (s > 0, R a proper rotation)."""

    s: float
    R: np.ndarray
    t: np.ndarray

    def __post_init__(self):
        self.s = float(self.s)
        self.R = np.asarray(self.R, dtype=np.float64).reshape(3, 3)
        self.t = np.asarray(self.t, dtype=np.float64).reshape(3)

    @classmethod
    def identity(cls) -> Similarity:
        return cls(1.0, np.eye(3), np.zeros(3))

    @classmethod
    def from_matrix(cls, m) -> Similarity:
        """From a 4x4 (or 3x4) matrix of a uniform scale, rotation and translation."""
        m = np.asarray(m, dtype=np.float64)
        if m.shape not in ((4, 4), (3, 4)):
            raise FaceLBSError(f"a similarity matrix must be 4x4, got shape {m.shape}")
        a = m[:3, :3]
        s = float(np.cbrt(np.linalg.det(a)))
        if not s > 0:
            raise FaceLBSError("the matrix mirrors or collapses space; not a similarity")
        r = a / s
        if not np.allclose(r @ r.T, np.eye(3), atol=1e-6):
            raise FaceLBSError("the matrix has non-uniform scale or shear; not a similarity")
        return cls(s, r, m[:3, 3])

    def apply(self, points) -> np.ndarray:
        p = np.asarray(points, dtype=np.float64)
        return self.s * p @ self.R.T + self.t

    def matrix(self) -> np.ndarray:
        out = np.eye(4)
        out[:3, :3] = self.s * self.R
        out[:3, 3] = self.t
        return out

    def inverse(self) -> Similarity:
        return Similarity(1.0 / self.s, self.R.T, -(self.R.T @ self.t) / self.s)

    def compose(self, other: Similarity) -> Similarity:
        """self after other: x -> self.apply(other.apply(x)) (matrix self @ other)."""
        return Similarity(self.s * other.s, self.R @ other.R, self.s * self.R @ other.t + self.t)


def unit_scale(units) -> float | None:
    """Metres per unit of 'm', 'cm', 'mm' (also 'in', 'ft'); None when unknown ('unknown', 'px', None)."""
    if units is None:
        return None
    u = str(units).strip().lower()
    if u in _NO_UNITS:
        return None
    if u not in _UNITS:
        raise FaceLBSError(f"unknown units {units!r}; expected one of m, cm, mm, in, ft or unknown")
    return _UNITS[u]


# --------------------------------------------------------------------------- result


@dataclass
class AlignResult:
    """What auto_align found.

    sim maps the neutral markers as given (capture units and axes) onto the mesh.
    residuals (M,): distance of each fitted marker to the surface (mesh units,
    NaN for markers with gaps); closest (M, 3): the surface points (the feature
    points), tri (M,) their triangles; aligned (M, 3): sim applied to the
    markers. face_size: the fitted markers' largest extent (mesh units); rms:
    RMS residual (mesh units). score: the winning candidate's score (truncated
    RMS residual / face size plus penalties); candidates: initial guesses tried.
    penalties: the winner's name-constraint violations (0 = all held).
    """

    sim: Similarity
    residuals: np.ndarray
    closest: np.ndarray
    tri: np.ndarray
    aligned: np.ndarray
    orientation_used: str
    score: float
    candidates: int
    face_size: float
    rms: float
    names: list | None = None
    penalties: dict = field(default_factory=dict)
    warnings: list = field(default_factory=list)
    iterations: int = 0

    @property
    def relative_residuals(self) -> np.ndarray:
        return self.residuals / self.face_size

    def per_marker(self) -> dict:
        names = self.names or [str(i) for i in range(len(self.residuals))]
        return {n: float(r) for n, r in zip(names, self.residuals)}

    def summary(self) -> str:
        r = self.relative_residuals[np.isfinite(self.residuals)] * 100.0
        worst = ""
        if len(r):
            i = int(np.nanargmax(self.residuals))
            name = self.names[i] if self.names else f"#{i}"
            worst = f", worst {name} {100 * self.relative_residuals[i]:.2f}%"
        return (
            f"aligned {len(r)} markers ({self.orientation_used}, scale {self.sim.s:.6g}): residual median "
            f"{np.median(r) if len(r) else float('nan'):.2f}% of the face size{worst}"
        )


# --------------------------------------------------------------------------- scoring


@dataclass
class _Scorer:
    """Scores candidate fits, lower is better: truncated RMS residual / face size plus penalties."""

    frame: np.ndarray  # the mesh's (left, up, front)
    centre: np.ndarray  # the middle of the mesh's bounding box
    s0: float  # the expected scale ...
    s_tol: float  # ... and the factor off it that costs nothing
    index: MeshIndex
    names: NameConstraints | None  # None: no name checks
    up_prior: np.ndarray | None  # the capture's stated up axis

    def __call__(self, q, c, tri, d, R, s):
        """(score, rms, face size, name penalties (C, 3)) per candidate."""
        frame = self.frame
        fs = np.ptp(q, axis=1).max(axis=1)
        # Truncated least squares: an outlier costs at most OUTLIER, but no marker is ignored
        # (trimming the worst ones lets a shrunk, slid fit drop exactly the telling markers, e.g. the nose tip).
        dt = np.minimum(d, OUTLIER * fs[:, None])
        rms = np.sqrt((dt**2).mean(axis=1))
        sc = rms / fs + _W_SCALE * np.maximum(0.0, np.abs(np.log(s / self.s0)) - math.log(self.s_tol))
        pen = np.zeros((len(q), 3))
        if self.names is not None:
            pen = self.names.penalties(q, frame)
            sc = sc + _W_NAMES * pen.sum(axis=1)
        if self.up_prior is not None:
            cosang = np.einsum("cij,j->ci", R, self.up_prior) @ frame[:, 1]
            sc = sc + _W_UP_PRIOR * 0.5 * (1.0 - cosang)
        # Tie-break: the markers belong on the front of the face, on outward-facing triangles.
        off = ((c - self.centre) @ frame[:, 2]).mean(axis=1)
        sc = sc + _W_FRONT * (off < 0)
        if self.index.n_tris:
            facing = (self.index.normals[tri] @ frame[:, 2]) < 0
            sc = sc + 0.5 * _W_FRONT * facing.mean(axis=1)
        return sc, rms, fs, pen

    def of(self, prob: FitProblem, s, R, t):
        """The scores alone of the candidates (s, R, t)."""
        q, c, tri, d = prob.closest(s, R, t)
        return self(q, c, tri, d, R, s)[0]


# --------------------------------------------------------------------------- the steps of auto_align


def _markers(neutral, names):
    """The markers (M, 3) as floats, the names as strings, and the mask of markers with positions."""
    p_all = np.asarray(neutral, dtype=np.float64)
    if p_all.ndim != 2 or p_all.shape[1] != 3:
        raise FaceLBSError(f"neutral markers must be an (m, 3) array, got shape {p_all.shape}")
    if names is not None:
        names = [str(n) for n in names]
        if len(names) != len(p_all):
            raise FaceLBSError(f"{len(names)} marker names for {len(p_all)} markers")
    valid = np.all(np.isfinite(p_all), axis=1)
    if valid.sum() < 4:
        raise FaceLBSError(f"at least 4 markers with positions are needed to align; {int(valid.sum())} have one")
    p = p_all[valid]
    sv = np.linalg.svd(p - p.mean(axis=0), compute_uv=False)
    if sv[1] <= 1e-9 * sv[0]:
        raise FaceLBSError("the neutral markers lie on one line; their orientation cannot be found")
    return p_all, names, valid


def _known_scale(units, mesh_units, fit_scale):
    """Mesh units per capture unit when both units are known (through metres), else None."""
    cap_m, mesh_m = unit_scale(units), unit_scale(mesh_units)
    s_known = cap_m / mesh_m if (cap_m is not None and mesh_m is not None) else None
    if not fit_scale and s_known is None:
        raise FaceLBSError("fit_scale=False needs the units of both the markers and the mesh")
    return s_known


def _scale_range(s_known, fit_scale, spread_ratio):
    """(expected scale, tolerance, lower bound, upper bound) of the capture -> mesh scale.

    Free scale lets ICP shrink the markers onto a small, well-fitting patch; bounding it around the
    expected scale (and penalising straying from it) keeps the markers covering the face.
    """
    if s_known is not None:
        s0, s_tol = s_known, _SCALE_TOL_KNOWN
        s_lo, s_hi = (s0, s0) if not fit_scale else (s0 / _SCALE_BOUND_KNOWN, s0 * _SCALE_BOUND_KNOWN)
    else:
        s0, s_tol = spread_ratio, _SCALE_TOL
        s_lo, s_hi = s0 / _SCALE_BOUND, s0 * _SCALE_BOUND
    return s0, s_tol, s_lo, s_hi


def _start_rotations(p, region, frame, orientation, up_axis):
    """Initial rotations (C, 3, 3) and the capture's up axis as a prior (None when given or unknown)."""
    if orientation is not None:
        return parse_orientation(orientation, frame)[None], None
    rots = list(axis_rotations())
    if len(region) >= 3:
        e, fr = pca_frame(p), pca_frame(region)
        for g in axis_rotations():
            if abs(g[2, 2]) == 1.0:  # depth (least spread) onto depth
                rots.append(fr @ g @ e.T)
    up_prior = axis_frame(up_axis, None, "capture ")[:, 1] if up_axis is not None else None
    return np.array(rots), up_prior


def _coarse_icp(prob: FitProblem, s, R, t, iters):
    """Point-to-point ICP with scale for every candidate, the worst markers trimmed."""
    M = len(prob.p)
    keep = M - int(_TRIM * M) if M >= 10 else M
    for _ in range(iters):
        _q, c, _tri, d = prob.closest(s, R, t)
        s, R, t = umeyama(prob.p, c, trim_weights(d, keep), prob.s_lo, prob.s_hi)
    return s, R, t


def _hop_starts(s, R, t, q, sc, frame):
    """Shifted and rescaled copies of the best fit and of the best differently turned one."""
    offsets = np.concatenate([np.zeros((1, 3)), _HOP_SHIFT * np.concatenate([frame.T, -frame.T])])
    factors = np.array(_HOP_SCALES)
    order = np.argsort(sc)
    cosang = (np.einsum("cij,ij->c", R[order], R[order[0]]) - 1.0) / 2.0
    # (a differently turned fit that names or priors already rule out is not worth restarting)
    other = order[(cosang < math.cos(math.radians(30.0))) & (sc[order] < sc[order[0]] + _HOP_MARGIN)]
    top = np.concatenate([order[:1], other[:1]])
    fs = np.ptp(q[top], axis=1).max(axis=1)
    g = q[top].mean(axis=1)
    f = np.repeat(factors, len(offsets))[1:]  # [1:]: not the unshifted, unscaled fit itself
    off = np.tile(offsets, (len(factors), 1))[1:]
    s2 = (s[top][:, None] * f[None]).ravel()
    R2 = np.repeat(R[top], len(f), axis=0)
    t2 = (f[None, :, None] * (t[top][:, None] - g[:, None]) + g[:, None] + fs[:, None, None] * off[None]).reshape(-1, 3)
    return s2, R2, t2


def _restarts(prob: FitProblem, score: _Scorer, s, R, t, max_iter):
    """Hop out of local minima (a fit shrunk and slid along the face is one) while that improves the score.

    Returns every fit tried, (s, R, t, scores), and the iterations spent.
    """
    q, c, tri, d = prob.closest(s, R, t)
    sc = score(q, c, tri, d, R, s)[0]
    n_iter = 0
    for _ in range(_HOP_ROUNDS):
        s2, R2, t2 = _hop_starts(s, R, t, q, sc, score.frame)
        s2 = np.clip(s2, prob.s_lo, prob.s_hi)
        s2, R2, t2, k = prob.refine(s2, R2, t2, min(_HOP_ITERS, max_iter))
        n_iter += k
        sel = np.argsort(score.of(prob, s2, R2, t2))[:_KEEP]
        s2, R2, t2, k = prob.refine(s2[sel], R2[sel], t2[sel], max_iter)
        n_iter += k
        q2, c2, tri2, d2 = prob.closest(s2, R2, t2)
        sc2 = score(q2, c2, tri2, d2, R2, s2)[0]
        improved = sc2.min() < sc.min() - 1e-5
        s, R, t = np.concatenate([s, s2]), np.concatenate([R, R2]), np.concatenate([t, t2])
        q, sc = np.concatenate([q, q2]), np.concatenate([sc, sc2])
        if not improved:
            break
    return s, R, t, sc, n_iter


def _checks(pen, use_names, rel):
    """The winner's name penalties (dict) and the warnings about it (list)."""
    penalties = {}
    warnings = []
    if use_names:
        penalties = {"left_right": float(pen[0]), "up_down": float(pen[1]), "nose_front": float(pen[2])}
        broken = [k for k, v in penalties.items() if v > 0]
        if broken:
            warnings.append(
                "the best fit still breaks the marker-name checks ("
                + ", ".join(broken)
                + "): is the capture mirrored (left-handed axes) or are the names not L/R of the "
                "performer? Set the orientation by hand"
            )
    if np.median(rel) > 0.05:
        warnings.append(
            f"the markers sit {100 * np.median(rel):.1f}% of the face size off the surface (median): "
            "the fit is poor; check the mesh, the units or set the orientation by hand"
        )
    return penalties, warnings


def _result(prob: FitProblem, score: _Scorer, fits, p_all, valid, names, candidates, n_iter) -> AlignResult:
    """Measure the best few fits exactly, pick the winner and check it."""
    s, R, t, sc = fits
    top = np.argsort(sc)[:_KEEP]
    s, R, t = s[top], R[top], t[top]
    q, c, tri, d = prob.closest(s, R, t, exact=True)
    sc, _rms, fs, pen = score(q, c, tri, d, R, s)
    b = int(np.argmin(sc))
    sim = Similarity(s[b], R[b], t[b])
    residuals = np.full(len(p_all), np.nan)
    closest_pts = np.full((len(p_all), 3), np.nan)
    tri_all = np.full(len(p_all), -1, dtype=np.int64)
    residuals[valid], closest_pts[valid], tri_all[valid] = d[b], c[b], tri[b]
    penalties, warnings = _checks(pen[b], score.names is not None, d[b] / fs[b])
    return AlignResult(
        sim=sim,
        residuals=residuals,
        closest=closest_pts,
        tri=tri_all,
        aligned=sim.apply(p_all),
        orientation_used=orientation_name(sim.R, score.frame),
        score=float(sc[b]),
        candidates=candidates,
        face_size=float(fs[b]),
        rms=float(np.sqrt(np.mean(d[b] ** 2))),
        names=names,
        penalties=penalties,
        warnings=warnings,
        iterations=n_iter,
    )


# --------------------------------------------------------------------------- auto_align


def auto_align(
    neutral,
    verts,
    tris,
    *,
    names=None,
    units=None,
    up_axis=None,
    mesh_units=None,
    mesh_up="Z",
    mesh_front=None,
    orientation=None,
    max_iter=50,
    fit_scale=True,
    index=None,
) -> AlignResult:
    """Fit the neutral markers (M, 3) onto the mesh surface with a similarity; see the module docstring.

    names: marker names (enable the left/right, up/down and nose checks).
    units / mesh_units: 'm', 'cm', 'mm' or None/'unknown'; both known gives the
    scale (still refined within x0.5..x2 unless fit_scale=False, which keeps it).
    up_axis: the capture's up ('Y', 'Z', ...; its face is taken to look along +Z
    for Y up, -Y for Z up), a soft preference. mesh_up / mesh_front: the mesh's
    conventions (front defaults from up as for the capture). orientation: a 3x3
    rotation (capture -> mesh) or 'Y_UP_Z_FORWARD' (the capture's axes) to use
    instead of searching (it is still refined). max_iter: iterations per
    refinement stage. tris None or empty: the mesh is a point cloud (markers go
    to the nearest vertices). index: a MeshIndex of (verts, tris) to reuse.
    NaN markers (gaps) are left out of the fit and get NaN residuals.
    Returns an AlignResult; bad input raises FaceLBSError.
    """
    p_all = np.asarray(neutral, dtype=np.float64)
    p_all, names, valid = _markers(neutral, names)
    p = p_all[valid]
    max_iter = max(1, int(max_iter))
    idx = index if index is not None else MeshIndex(verts, tris)
    mverts = idx.verts if idx.n_tris == 0 else idx.verts[np.unique(idx.tris)]
    frame = axis_frame(mesh_up, mesh_front, "mesh ")
    cons = NameConstraints.from_names([names[i] for i in np.flatnonzero(valid)]) if names else None
    use_names = cons is not None and cons.any

    # Scale: known units -> metres -> mesh units; else the ratio of the markers' spread to the mesh front's.
    s_known = _known_scale(units, mesh_units, fit_scale)
    centre = 0.5 * (mverts.min(axis=0) + mverts.max(axis=0))
    region = front_region(mverts, frame)
    if len(region) < 3:
        region = mverts
    gp, gr = p.mean(axis=0), region.mean(axis=0)
    rp = math.sqrt(((p - gp) ** 2).sum(axis=1).mean())
    rr = math.sqrt(((region - gr) ** 2).sum(axis=1).mean()) or idx.size or 1.0
    s0, s_tol, s_lo, s_hi = _scale_range(s_known, fit_scale, rr / rp)
    prob = FitProblem(p, idx, s_lo, s_hi, rp)

    rots, up_prior = _start_rotations(p, region, frame, orientation, up_axis)
    score = _Scorer(frame, centre, s0, s_tol, idx, cons if use_names else None, up_prior)
    s = np.full(len(rots), s0)
    R = rots.copy()
    t = gr[None] - s[:, None] * np.einsum("cij,j->ci", R, gp)

    # Every start pose gets a few robust point-to-point iterations, the best few are refined to convergence.
    n_iter = min(_STAGE_A, max_iter)
    s, R, t = _coarse_icp(prob, s, R, t, n_iter)
    best = np.argsort(score.of(prob, s, R, t))[:_KEEP]
    s, R, t, k = prob.refine(s[best], R[best], t[best], max_iter)
    s, R, t, sc, hops = _restarts(prob, score, s, R, t, max_iter)
    return _result(prob, score, (s, R, t, sc), p_all, valid, names, len(rots), n_iter + k + hops)
