"""Axes, orientations and marker names for auto_align: pure numpy.

A face frame is a 3x3 matrix whose columns are (left, up, front), left = up x front.
Orientations are rotations capture -> mesh, or strings like 'Y_UP_Z_FORWARD'.
Marker names give soft constraints (L/R sides, upper/lower regions, the nose) that
NameConstraints turns into penalties for candidate fits.
"""

from __future__ import annotations

import itertools
import re
from dataclasses import dataclass

import numpy as np

from ..errors import FaceLBSError

__all__ = [
    "NameConstraints",
    "axis_frame",
    "axis_rotations",
    "front_region",
    "marker_region",
    "marker_side",
    "orientation_name",
    "parse_orientation",
    "pca_frame",
]

_AXIS = {"X": 0, "Y": 1, "Z": 2}
_DEFAULT_FRONT = {"Z": "-Y", "-Z": "Y", "Y": "Z", "-Y": "-Z", "X": "-Y", "-X": "-Y"}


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
class NameConstraints:
    """What the marker names say about each marker: its side and its region of the face."""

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


# --------------------------------------------------------------------------- start-pose frames


def front_region(verts, frame) -> tuple:
    """Vertices in the front half of the mesh's depth along its front axis."""
    d = verts @ frame[:, 2]
    lo, hi = d.min(), d.max()
    return verts[d >= hi - 0.5 * (hi - lo)]


def pca_frame(x) -> np.ndarray:
    """Principal axes (columns, largest variance first) as a proper rotation."""
    _, _, vt = np.linalg.svd(x - x.mean(axis=0), full_matrices=False)
    e = vt.T.copy()
    if np.linalg.det(e) < 0:
        e[:, 2] = -e[:, 2]
    return e
