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

import itertools
import math
import re
from dataclasses import dataclass, field

import numpy as np

from ..deform.meshgeom import MeshIndex
from ..errors import FaceLBSError
from ..transforms import weighted_umeyama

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
_OUTLIER = 0.05  # later a marker farther than this x face size off the surface is an outlier
_STAGE_A = 10  # point-to-point iterations for every candidate
_KEEP = 4  # candidates refined to convergence
_HOP_SHIFT = 0.06  # restarts: shift by this x face size along each mesh axis ...
_HOP_SCALES = (1.0, 0.92, 1.08)  # ... and rescale by these
_HOP_ROUNDS = 3
_HOP_MARGIN = 0.02  # ... also from the best differently turned fit if it scores within this of the best
_HOP_ITERS = 10  # iterations every restart gets before the best few go on
_CONVERGED = 1e-8  # largest parameter step (radians, log-scale, face sizes) that counts as converged

_AXIS = {"X": 0, "Y": 1, "Z": 2}
_DEFAULT_FRONT = {"Z": "-Y", "-Z": "Y", "Y": "Z", "-Y": "-Z", "X": "-Y", "-X": "-Y"}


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


# --------------------------------------------------------------------------- axes and orientation


def _axis_vector(spec, what) -> np.ndarray:
    s = str(spec).strip().upper().replace("NEG_", "-").replace("MINUS_", "-").replace("POS_", "")
    sign = -1.0 if s.startswith("-") else 1.0
    s = s.lstrip("+-")
    if s not in _AXIS:
        raise FaceLBSError(f"{what} must be one of X, Y, Z, -X, -Y, -Z, got {spec!r}")
    v = np.zeros(3)
    v[_AXIS[s]] = sign
    return v


def _axis_name(v) -> str:
    i = int(np.argmax(np.abs(v)))
    return ("-" if v[i] < 0 else "") + "XYZ"[i]


def axis_frame(up, front=None, what="") -> np.ndarray:
    """3x3 matrix whose columns are (left, up, front) of a face; left = up x front."""
    u = _axis_vector(up, f"{what}up axis")
    if front is None:
        front = _DEFAULT_FRONT[_axis_name(u)]
    f = _axis_vector(front, f"{what}front axis")
    if abs(float(u @ f)) > 0.5:
        raise FaceLBSError(f"{what}up axis {up!r} and front axis {front!r} must differ")
    return np.stack([np.cross(u, f), u, f], axis=1)


def axis_rotations() -> np.ndarray:
    """(24, 3, 3): every proper rotation that maps coordinate axes onto coordinate axes."""
    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            m = np.zeros((3, 3))
            m[np.arange(3), perm] = signs
            if np.linalg.det(m) > 0:
                out.append(m)
    return np.array(out)


_ORIENT_RE = re.compile(r"((?:NEG_|MINUS_|POS_|[+-])?[XYZ])_(UP|FORWARD|FRONT)")


def parse_orientation(spec, mesh_frame) -> np.ndarray:
    """Rotation (capture -> mesh) from a 3x3 matrix or a string like 'Y_UP_Z_FORWARD' / 'Z_UP_-Y_FORWARD'.

    The string names the capture's up axis and the axis its face looks along;
    they are mapped onto the mesh's up and front (``mesh_frame`` from axis_frame).
    """
    if isinstance(spec, str):
        s = spec.strip().upper().replace(" ", "")
        found = _ORIENT_RE.findall(s)
        roles = {("UP" if r == "UP" else "FORWARD"): a for a, r in found}
        if len(found) != 2 or set(roles) != {"UP", "FORWARD"} or _ORIENT_RE.sub("", s).strip("_"):
            raise FaceLBSError(
                f"orientation {spec!r} is not like 'Y_UP_Z_FORWARD' "
                "(the capture's up axis and the axis its face looks along)"
            )
        cap = axis_frame(roles["UP"], roles["FORWARD"], "orientation ")
        return mesh_frame @ cap.T
    r = np.asarray(spec, dtype=np.float64)
    if r.shape != (3, 3) or not np.all(np.isfinite(r)):
        raise FaceLBSError(f"orientation must be a 3x3 rotation matrix or a string, got shape {r.shape}")
    if not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
        raise FaceLBSError("orientation must be a proper rotation matrix (orthonormal, determinant +1)")
    return r


def orientation_name(R, mesh_frame) -> str:
    """The capture axes that R (capture -> mesh) turns into the mesh's up and front, e.g. 'Y_UP_Z_FORWARD'."""
    up_c = R.T @ mesh_frame[:, 1]
    fr_c = R.T @ mesh_frame[:, 2]
    ui = int(np.argmax(np.abs(up_c)))
    fr = fr_c.copy()
    fr[ui] = 0.0  # forward must differ from up even when the fit sits between axes
    return f"{_axis_name(up_c)}_UP_{_axis_name(fr)}_FORWARD"


# --------------------------------------------------------------------------- marker names

# A leading L/R glued to one of these reads as a side: Leyebrow, Rcheek, Mouth_Lend.
_FACE_WORDS = {
    "eye",
    "eyes",
    "eyebrow",
    "eyebrows",
    "eyelid",
    "brow",
    "brows",
    "lid",
    "lash",
    "cheek",
    "cheeks",
    "mouth",
    "lip",
    "lips",
    "nose",
    "nostril",
    "jaw",
    "chin",
    "forehead",
    "temple",
    "ear",
    "end",
    "corner",
    "side",
    "smile",
    "in",
    "out",
    "inner",
    "outer",
    "inside",
    "outside",
    "upper",
    "lower",
    "up",
    "down",
    "mid",
    "top",
    "bottom",
}
_SIDE_TOKENS = {"l": 1, "left": 1, "lt": 1, "lft": 1, "r": -1, "right": -1, "rt": -1, "rgt": -1}
_NOT_SIDES = {"rear"}
_TOKEN_RE = re.compile(r"[A-Z]+(?![a-z])|[A-Z]?[a-z]+|\d+")
_UPPER = ("forehead", "brow", "eye", "lid", "temple")
_LOWER = ("mouth", "lip", "chin", "jaw")


def _tokens(name: str) -> list:
    base = str(name).rsplit(":", 1)[-1]  # "Subject:Marker" labels
    return _TOKEN_RE.findall(base)


def marker_side(name: str) -> int:
    """+1 if the name says the character's left (L, Left, Leyebrow, Mouth_UpL1), -1 for right, 0 otherwise."""
    sides = set()
    for tok in _tokens(name):
        low = tok.lower()
        if low in _SIDE_TOKENS:
            sides.add(_SIDE_TOKENS[low])
        elif low not in _NOT_SIDES and len(low) > 1 and low[0] in "lr" and low[1:] in _FACE_WORDS:
            sides.add(1 if low[0] == "l" else -1)
        elif low.startswith("left") or low.endswith("left"):
            sides.add(1)
        elif low.startswith("right") or low.endswith("right"):
            sides.add(-1)
    return sides.pop() if len(sides) == 1 else 0


def marker_region(name: str) -> str:
    """'upper' (forehead, brow, eye), 'lower' (mouth, lip, chin, jaw), 'nose', or '' from the name."""
    low = str(name).rsplit(":", 1)[-1].lower()
    if "nose" in low or "nostril" in low:
        return "nose"
    if any(w in low for w in _UPPER):
        return "upper"
    if any(w in low for w in _LOWER):
        return "lower"
    return ""


@dataclass
class _NameConstraints:
    side: np.ndarray  # (M,) +1 / -1 / 0
    upper: np.ndarray  # (M,) bool
    lower: np.ndarray
    nose: np.ndarray

    @classmethod
    def from_names(cls, names):
        side = np.array([marker_side(n) for n in names], dtype=np.int64)
        reg = [marker_region(n) for n in names]
        return cls(
            side,
            np.array([r == "upper" for r in reg]),
            np.array([r == "lower" for r in reg]),
            np.array([r == "nose" for r in reg]),
        )

    @property
    def any(self) -> bool:
        return bool((self.side != 0).any() or (self.upper.any() and self.lower.any()) or self.nose.any())

    def penalties(self, q, frame):
        """(C, 3) violations in [0, 1] of left/right, up/down and nose-in-front for points q (C, M, 3)."""
        C = q.shape[0]
        out = np.zeros((C, 3))
        lat, ver, dep = (q @ frame[:, k] for k in range(3))
        L, R = self.side > 0, self.side < 0
        if L.any() or R.any():
            if L.any() and R.any():
                mid = 0.5 * (lat[:, L].mean(axis=1) + lat[:, R].mean(axis=1))
                order = (lat[:, L].mean(axis=1) <= lat[:, R].mean(axis=1)).astype(float)
            else:
                m0 = self.side == 0
                mid = lat[:, m0].mean(axis=1) if m0.any() else lat.mean(axis=1)
                order = None
            sided = self.side != 0
            wrong = (self.side[sided][None] * (lat[:, sided] - mid[:, None]) <= 0).mean(axis=1)
            out[:, 0] = wrong if order is None else 0.5 * (wrong + order)
        if self.upper.any() and self.lower.any():
            hu, hl = ver[:, self.upper].mean(axis=1), ver[:, self.lower].mean(axis=1)
            frac = 0.5 * (
                (ver[:, self.upper] <= hl[:, None]).mean(axis=1) + (ver[:, self.lower] >= hu[:, None]).mean(axis=1)
            )
            out[:, 1] = 0.5 * ((hu <= hl).astype(float) + frac)
        if self.nose.any():
            out[:, 2] = (dep[:, self.nose].mean(axis=1) <= dep.mean(axis=1)).astype(float)
        return out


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


# --------------------------------------------------------------------------- fitting


def _rodrigues(w):
    """(C, 3, 3) rotations by the rotation vectors w (C, 3)."""
    th = np.linalg.norm(w, axis=1)
    k = np.where(th[:, None] > 1e-300, w / np.where(th > 0, th, 1.0)[:, None], 0.0)
    K = np.zeros((len(w), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
    s, c = np.sin(th)[:, None, None], np.cos(th)[:, None, None]
    return np.eye(3)[None] + s * K + (1 - c) * (K @ K)


def _transform(p, s, R, t):
    return s[:, None, None] * np.einsum("cij,mj->cmi", R, p) + t[:, None, :]


def _trim_weights(d, keep):
    """(C, M) weight 1 for each candidate's ``keep`` closest markers, 0 for the rest."""
    w = np.zeros_like(d)
    idx = np.argsort(d, axis=1)[:, :keep]
    np.put_along_axis(w, idx, 1.0, axis=1)
    return w


def _umeyama(p, c, w, s_lo, s_hi):
    """Weighted similarity (s, R, t) per candidate taking p (M, 3) onto c (C, M, 3).

    Minimises sum w |s R p + t - c|^2 / s^2, the misfit in the markers' own units
    (Umeyama's rotation; the scale of the inverse fit). Plain Umeyama measures it in
    mesh units, where shrinking the markers always pays when the shapes differ.
    """
    wn = w / w.sum(axis=1, keepdims=True)
    R, mp, mc, tr, _, var = weighted_umeyama(p, c, wn)
    s = np.clip(var / np.maximum(tr, 1e-300), s_lo, s_hi)
    t = mc - s[:, None] * np.einsum("cij,cj->ci", R, mp)
    return s, R, t


def _plane_step(p, s, R, t, c, n, w, s_lo, s_hi, lam=1e-3, mu=1e-9):
    """One Gauss-Newton step of point-to-plane (plus lam x point-to-point) ICP with scale, per candidate.

    Residuals are divided by the markers' current spread (scale included in the
    linearisation), so the misfit is measured in the markers' units, as in _umeyama.
    """
    q = _transform(p, s, R, t)
    wn = w / w.sum(axis=1, keepdims=True)
    g = np.einsum("cm,cmi->ci", wn, q)
    L = np.sqrt(np.einsum("cm,cmi,cmi->c", wn, q - g[:, None], q - g[:, None]))
    L = np.where(L > 0, L, 1.0)
    a = (q - g[:, None]) / L[:, None, None]
    e = (q - c) / L[:, None, None]
    C, M = w.shape
    rn = np.sum(n * e, axis=2)
    # r / e^sigma: d/dsigma of the residual is (its direction . arm) - r.
    Jn = np.concatenate([(np.sum(n * a, axis=2) - rn)[..., None], np.cross(a, n), n], axis=2)  # (C, M, 7)
    Jp = np.zeros((C, M, 3, 7))
    Jp[..., :, 0] = a - e
    Jp[..., 0, 2], Jp[..., 0, 3] = a[..., 2], -a[..., 1]  # d(w x a)/dw = -[a]x
    Jp[..., 1, 1], Jp[..., 1, 3] = -a[..., 2], a[..., 0]
    Jp[..., 2, 1], Jp[..., 2, 2] = a[..., 1], -a[..., 0]
    Jp[..., :, 4:] = np.eye(3)
    H = np.einsum("cm,cmi,cmj->cij", wn, Jn, Jn) + lam * np.einsum("cm,cmki,cmkj->cij", wn, Jp, Jp)
    H += np.asarray(mu, dtype=np.float64).reshape(-1, 1, 1) * np.eye(7)[None]
    gr = np.einsum("cm,cmi,cm->ci", wn, Jn, rn) + lam * np.einsum("cm,cmki,cmk->ci", wn, Jp, e)
    x = -np.linalg.solve(H, gr[..., None])[..., 0]
    sig, om, tau = x[:, 0], x[:, 1:4], x[:, 4:] * L[:, None]
    Rw = _rodrigues(om)
    es = np.exp(sig)
    s_new = np.clip(es * s, s_lo, s_hi)
    es = s_new / s
    R_new = Rw @ R
    t_new = es[:, None] * np.einsum("cij,cj->ci", Rw, t - g) + g + tau
    return s_new, R_new, t_new, np.abs(x).max(axis=1)


def _front_region(verts, frame):
    """Vertices in the front half of the mesh's depth along its front axis."""
    d = verts @ frame[:, 2]
    lo, hi = d.min(), d.max()
    return verts[d >= hi - 0.5 * (hi - lo)]


def _pca_frame(x):
    """Principal axes (columns, largest variance first) as a proper rotation."""
    _, _, vt = np.linalg.svd(x - x.mean(axis=0), full_matrices=False)
    e = vt.T.copy()
    if np.linalg.det(e) < 0:
        e[:, 2] = -e[:, 2]
    return e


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
    if p_all.ndim != 2 or p_all.shape[1] != 3:
        raise FaceLBSError(f"neutral markers must be an (m, 3) array, got shape {p_all.shape}")
    M_all = len(p_all)
    if names is not None:
        names = [str(n) for n in names]
        if len(names) != M_all:
            raise FaceLBSError(f"{len(names)} marker names for {M_all} markers")
    valid = np.all(np.isfinite(p_all), axis=1)
    if valid.sum() < 4:
        raise FaceLBSError(f"at least 4 markers with positions are needed to align; {int(valid.sum())} have one")
    p = p_all[valid]
    sv = np.linalg.svd(p - p.mean(axis=0), compute_uv=False)
    if sv[1] <= 1e-9 * sv[0]:
        raise FaceLBSError("the neutral markers lie on one line; their orientation cannot be found")
    max_iter = max(1, int(max_iter))
    idx = index if index is not None else MeshIndex(verts, tris)
    mverts = idx.verts if idx.n_tris == 0 else idx.verts[np.unique(idx.tris)]
    frame = axis_frame(mesh_up, mesh_front, "mesh ")
    cons = _NameConstraints.from_names([names[i] for i in np.flatnonzero(valid)]) if names else None
    use_names = cons is not None and cons.any

    # Scale: known units -> metres -> mesh units; else the spread ratio (fitted by ICP).
    cap_m, mesh_m = unit_scale(units), unit_scale(mesh_units)
    s_known = cap_m / mesh_m if (cap_m is not None and mesh_m is not None) else None
    if not fit_scale and s_known is None:
        raise FaceLBSError("fit_scale=False needs the units of both the markers and the mesh")
    centre = 0.5 * (mverts.min(axis=0) + mverts.max(axis=0))
    region = _front_region(mverts, frame)
    if len(region) < 3:
        region = mverts
    gp, gr = p.mean(axis=0), region.mean(axis=0)
    rp = math.sqrt(((p - gp) ** 2).sum(axis=1).mean())
    rr = math.sqrt(((region - gr) ** 2).sum(axis=1).mean()) or idx.size or 1.0
    # Free scale lets ICP shrink the markers onto a small, well-fitting patch; bound it around the
    # expected scale (and penalise straying from it, below) so the markers keep covering the face.
    if s_known is not None:
        s0, s_tol = s_known, _SCALE_TOL_KNOWN
        s_lo, s_hi = (s0, s0) if not fit_scale else (s0 / _SCALE_BOUND_KNOWN, s0 * _SCALE_BOUND_KNOWN)
    else:
        s0, s_tol = rr / rp, _SCALE_TOL
        s_lo, s_hi = s0 / _SCALE_BOUND, s0 * _SCALE_BOUND

    # Orientation candidates.
    up_prior = None
    if orientation is not None:
        rots = parse_orientation(orientation, frame)[None]
    else:
        rots = list(axis_rotations())
        if len(region) >= 3:
            e, fr = _pca_frame(p), _pca_frame(region)
            for g in axis_rotations():
                if abs(g[2, 2]) == 1.0:  # depth (least spread) onto depth
                    rots.append(fr @ g @ e.T)
        rots = np.array(rots)
        if up_axis is not None:
            cap = axis_frame(up_axis, None, "capture ")
            up_prior = cap[:, 1]
    C = len(rots)
    s = np.full(C, s0)
    R = rots.copy()
    t = gr[None] - s[:, None] * np.einsum("cij,j->ci", R, gp)
    M = len(p)
    keep = M - int(_TRIM * M) if M >= 10 else M

    def closest(s, R, t, exact=False):
        q = _transform(p, s, R, t)
        c, tri, d = idx.closest_points(q.reshape(-1, 3), exact=exact)
        return q, c.reshape(q.shape), tri.reshape(q.shape[:2]), d.reshape(q.shape[:2])

    def score(q, c, tri, d, R, s):
        fs = np.ptp(q, axis=1).max(axis=1)
        # Truncated least squares: an outlier costs at most _OUTLIER, but no marker is ignored
        # (trimming the worst ones lets a shrunk, slid fit drop exactly the telling markers, e.g. the nose tip).
        dt = np.minimum(d, _OUTLIER * fs[:, None])
        rms = np.sqrt((dt**2).mean(axis=1))
        sc = rms / fs + _W_SCALE * np.maximum(0.0, np.abs(np.log(s / s0)) - math.log(s_tol))
        pen = np.zeros((len(q), 3))
        if use_names:
            pen = cons.penalties(q, frame)
            sc = sc + _W_NAMES * pen.sum(axis=1)
        if up_prior is not None:
            cosang = np.einsum("cij,j->ci", R, up_prior) @ frame[:, 1]
            sc = sc + _W_UP_PRIOR * 0.5 * (1.0 - cosang)
        # Tie-break: the markers belong on the front of the face, on outward-facing triangles.
        off = ((c - centre) @ frame[:, 2]).mean(axis=1)
        sc = sc + _W_FRONT * (off < 0)
        if idx.n_tris:
            facing = (idx.normals[tri] @ frame[:, 2]) < 0
            sc = sc + 0.5 * _W_FRONT * facing.mean(axis=1)
        return sc, rms, fs, pen

    def refine(s, R, t, iters):
        """Truncated least squares ICP to convergence, per candidate.

        With faces: Levenberg-Marquardt on the markers' distances to the surface (linearised along
        each distance's gradient; a step that raises the misfit is undone and damped harder).
        Without faces (a point cloud): point-to-point iterations.
        """
        s, R, t = s.copy(), R.copy(), t.copy()
        n_c = len(s)
        prev = np.full(n_c, np.inf)
        damp = np.full(n_c, 1e-6)
        saved = (s.copy(), R.copy(), t.copy())
        active = np.arange(n_c)
        done = 0
        for done in range(1, iters + 1):  # noqa: B007 (the count is returned)
            a = active
            q, c, tri, d = closest(s[a], R[a], t[a])
            fs = np.ptp(q, axis=1).max(axis=1)
            thr = _OUTLIER * fs[:, None]
            w = (d <= thr).astype(float)
            w[w.sum(axis=1) < 4] = 1.0
            if idx.n_tris == 0:
                s1, R1, t1 = _umeyama(p, c, w, s_lo, s_hi)
                step = (
                    np.abs(s1 / s[a] - 1)
                    + np.abs(R1 - R[a]).max(axis=(1, 2))
                    + np.abs(t1 - t[a]).max(axis=1) / (s[a] * rp)
                )
                s[a], R[a], t[a] = s1, R1, t1
                active = a[step >= _CONVERGED]
            else:
                obj = (np.minimum(d, thr) ** 2).mean(axis=1) / (s[a] * rp) ** 2
                worse = obj > prev[a] * (1.0 + 1e-12)
                if worse.any():
                    # Undo those steps and retry them shorter (from the saved state, next iteration).
                    wa = a[worse]
                    s[wa], R[wa], t[wa] = saved[0][wa], saved[1][wa], saved[2][wa]
                    damp[wa] *= 8.0
                ok = a[~worse]
                stalled = ok[prev[ok] - obj[~worse] <= 1e-9 * obj[~worse]]
                prev[ok] = obj[~worse]
                damp[ok] = np.maximum(damp[ok] * 0.25, 1e-9)
                conv = np.zeros(n_c, dtype=bool)
                conv[stalled] = True
                if len(ok):
                    k = ~worse
                    # The distance's gradient: towards the closest point, which off an edge or corner of the
                    # surface (a marker beyond the mesh border) is not the face normal.
                    n = np.where(
                        (d[k] > 1e-9 * fs[k, None])[..., None],
                        (q[k] - c[k]) / np.maximum(d[k], 1e-300)[..., None],
                        idx.normals[tri[k]],
                    )
                    saved[0][ok], saved[1][ok], saved[2][ok] = s[ok], R[ok], t[ok]
                    s1, R1, t1, step = _plane_step(p, s[ok], R[ok], t[ok], c[k], n, w[k], s_lo, s_hi, mu=damp[ok])
                    s[ok], R[ok], t[ok] = s1, R1, t1
                    conv[ok[step < _CONVERGED]] = True
                conv[a[worse & (damp[a] > 1e4)]] = True  # no step lowers the misfit: at the minimum (restored)
                active = a[~conv[a]]
            if len(active) == 0:
                break
        return s, R, t, done

    # Stage A: a few robust point-to-point iterations for every candidate, the best few survive.
    n_iter = 0
    for _ in range(min(_STAGE_A, max_iter)):
        q, c, tri, d = closest(s, R, t)
        s, R, t = _umeyama(p, c, _trim_weights(d, keep), s_lo, s_hi)
        n_iter += 1
    q, c, tri, d = closest(s, R, t)
    sc, *_ = score(q, c, tri, d, R, s)
    best = np.argsort(sc)[:_KEEP]
    s, R, t = s[best], R[best], t[best]

    # Stage B: refine the survivors to convergence.
    s, R, t, k = refine(s, R, t, max_iter)
    n_iter += k
    q, c, tri, d = closest(s, R, t)
    sc, *_ = score(q, c, tri, d, R, s)

    # Stage C: hop out of local minima (a fit shrunk and slid along the face is one): restart the best
    # fit and the best differently turned one from shifted and rescaled copies, while that improves the score.
    offsets = np.concatenate([np.zeros((1, 3)), _HOP_SHIFT * np.concatenate([frame.T, -frame.T])])
    factors = np.array(_HOP_SCALES)
    for _ in range(_HOP_ROUNDS):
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
        t2 = (f[None, :, None] * (t[top][:, None] - g[:, None]) + g[:, None] + fs[:, None, None] * off[None]).reshape(
            -1, 3
        )
        s2 = np.clip(s2, s_lo, s_hi)
        s2, R2, t2, k = refine(s2, R2, t2, min(_HOP_ITERS, max_iter))
        n_iter += k
        q2, c2, tri2, d2 = closest(s2, R2, t2)
        sc2, *_ = score(q2, c2, tri2, d2, R2, s2)
        sel = np.argsort(sc2)[:_KEEP]
        s2, R2, t2, k = refine(s2[sel], R2[sel], t2[sel], max_iter)
        n_iter += k
        q2, c2, tri2, d2 = closest(s2, R2, t2)
        sc2, *_ = score(q2, c2, tri2, d2, R2, s2)
        improved = sc2.min() < sc.min() - 1e-5
        s, R, t = np.concatenate([s, s2]), np.concatenate([R, R2]), np.concatenate([t, t2])
        q, c, tri, d, sc = (
            np.concatenate([q, q2]),
            np.concatenate([c, c2]),
            np.concatenate([tri, tri2]),
            np.concatenate([d, d2]),
            np.concatenate([sc, sc2]),
        )
        if not improved:
            break
    top = np.argsort(sc)[:_KEEP]
    s, R, t = s[top], R[top], t[top]
    q, c, tri, d = closest(s, R, t, exact=True)
    sc, rms, fs, pen = score(q, c, tri, d, R, s)
    b = int(np.argmin(sc))
    sim = Similarity(s[b], R[b], t[b])

    residuals = np.full(M_all, np.nan)
    closest_pts = np.full((M_all, 3), np.nan)
    tri_all = np.full(M_all, -1, dtype=np.int64)
    residuals[valid], closest_pts[valid], tri_all[valid] = d[b], c[b], tri[b]
    penalties = {}
    warnings = []
    if use_names:
        penalties = {"left_right": float(pen[b, 0]), "up_down": float(pen[b, 1]), "nose_front": float(pen[b, 2])}
        broken = [k for k, v in penalties.items() if v > 0]
        if broken:
            warnings.append(
                "the best fit still breaks the marker-name checks ("
                + ", ".join(broken)
                + "): is the capture mirrored (left-handed axes) or are the names not L/R of the "
                "performer? Set the orientation by hand"
            )
    rel = d[b] / fs[b]
    if np.median(rel) > 0.05:
        warnings.append(
            f"the markers sit {100 * np.median(rel):.1f}% of the face size off the surface (median): "
            "the fit is poor; check the mesh, the units or set the orientation by hand"
        )
    return AlignResult(
        sim=sim,
        residuals=residuals,
        closest=closest_pts,
        tri=tri_all,
        aligned=sim.apply(p_all),
        orientation_used=orientation_name(sim.R, frame),
        score=float(sc[b]),
        candidates=C,
        face_size=float(fs[b]),
        rms=float(np.sqrt(np.mean(d[b] ** 2))),
        names=names,
        penalties=penalties,
        warnings=warnings,
        iterations=n_iter,
    )
