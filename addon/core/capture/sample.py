"""A built-in sample performance: 33 face markers, placed on any head mesh, acting out a short take.

Used by the demo (scripts/demo.py), the benchmark and tests, so the whole
pipeline can run without a capture file. Pure numpy.

Coordinates are the mesh's own: ``front_axis`` is the direction the face looks
along and ``up_axis`` points to the top of the head. The character's left is
``up x front`` (+X for Blender's front view, face looking along -Y, up +Z; also
+X for a Y-up mesh looking along +Z), so ``_L`` markers sit on that side.
"""

from __future__ import annotations

import math
import os

import numpy as np

from ..errors import FaceLBSError
from .track import Track

FACE_MARKERS_33 = (
    "ForeHead_L",
    "ForeHead_M",
    "ForeHead_R",
    "Brow_M",
    "Brow_L_In",
    "Brow_L_Mid",
    "Brow_L_Out",
    "Brow_R_In",
    "Brow_R_Mid",
    "Brow_R_Out",
    "Eye_L_Lower",
    "Eye_R_Lower",
    "Nose_Bridge",
    "Nose_Tip",
    "Nose_L",
    "Nose_R",
    "Cheek_L_Upper",
    "Cheek_L_Lower",
    "Cheek_R_Upper",
    "Cheek_R_Lower",
    "Mouth_Corner_L",
    "Mouth_Corner_R",
    "Lip_Upper_M",
    "Lip_Upper_L",
    "Lip_Upper_R",
    "Lip_Lower_M",
    "Lip_Lower_L",
    "Lip_Lower_R",
    "Jaw_L",
    "Jaw_R",
    "Chin_M",
    "Chin_L",
    "Chin_R",
)


def side(name: str) -> int:
    """+1 for the character's left (_L), -1 for the right (_R), 0 on the midline."""
    parts = name.split("_")
    return 1 if "L" in parts else (-1 if "R" in parts else 0)


def _mirror(name: str) -> str:
    return "_".join({"L": "R", "R": "L"}.get(p, p) for p in name.split("_"))


# Where each marker goes in the face frame: (lateral, vertical), lateral in
# [-1, 1] of the face's half width (+ = the character's left), vertical in
# [0, 1] from the chin to the top of the forehead. Only the left and midline
# markers are listed; the right side mirrors them.
_HALF_LAYOUTS = {
    # Human proportions: eyes a little above half height, mouth at a quarter
    # (checked on the MediaPipe canonical face and the ICT-FaceKit head).
    "HUMAN": {
        "ForeHead_L": (0.42, 0.86),
        "ForeHead_M": (0.00, 0.88),
        "Brow_M": (0.00, 0.74),
        "Brow_L_In": (0.16, 0.73),
        "Brow_L_Mid": (0.36, 0.76),
        "Brow_L_Out": (0.56, 0.73),
        "Eye_L_Lower": (0.36, 0.51),
        "Nose_Bridge": (0.00, 0.63),
        "Nose_Tip": (0.00, 0.44),
        "Nose_L": (0.13, 0.40),
        "Cheek_L_Upper": (0.52, 0.46),
        "Cheek_L_Lower": (0.48, 0.31),
        "Mouth_Corner_L": (0.26, 0.25),
        "Lip_Upper_M": (0.00, 0.29),
        "Lip_Upper_L": (0.13, 0.285),
        "Lip_Lower_M": (0.00, 0.20),
        "Lip_Lower_L": (0.13, 0.21),
        "Jaw_L": (0.50, 0.13),
        "Chin_M": (0.00, 0.05),
        "Chin_L": (0.20, 0.08),
    },
    # Blender's Suzanne: big eyes high up, the mouth slot at the bottom of the muzzle.
    "SUZANNE": {
        "ForeHead_L": (0.44, 1.000),
        "ForeHead_M": (0.00, 1.020),
        "Brow_M": (0.00, 0.840),
        "Brow_L_In": (0.22, 0.860),
        "Brow_L_Mid": (0.47, 0.894),
        "Brow_L_Out": (0.77, 0.849),
        "Eye_L_Lower": (0.42, 0.550),
        "Nose_Bridge": (0.00, 0.653),
        "Nose_Tip": (0.00, 0.452),
        "Nose_L": (0.15, 0.401),
        "Cheek_L_Upper": (0.68, 0.539),
        "Cheek_L_Lower": (0.45, 0.332),
        "Mouth_Corner_L": (0.16, 0.097),
        "Lip_Upper_M": (0.00, 0.148),
        "Lip_Upper_L": (0.12, 0.143),
        "Lip_Lower_M": (0.00, 0.045),
        "Lip_Lower_L": (0.11, 0.051),
        "Jaw_L": (0.37, 0.137),
        "Chin_M": (0.00, 0.005),
        "Chin_L": (0.24, 0.022),
    },
}


def _full_layout(half: dict) -> dict:
    out = dict(half)
    for name, (lat, ver) in half.items():
        if side(name) == 1:
            out[_mirror(name)] = (-lat, ver)
    return {n: out[n] for n in FACE_MARKERS_33}


LAYOUTS = {k: _full_layout(v) for k, v in _HALF_LAYOUTS.items()}

AXES = {"X": 0, "Y": 1, "Z": 2}

# Shape of the take as fractions of its length: (time, pose) keys, eased between.
_EXPRESSIONS = ("smile", "surprise", "jaw_open")
_KEYS = (
    (0.000, None),
    (0.125, None),  # neutral hold
    (0.200, "smile"),
    (0.325, "smile"),
    (0.400, "surprise"),
    (0.525, "surprise"),
    (0.600, "jaw_open"),
    (0.725, "jaw_open"),
    (0.825, None),
    (1.000, None),  # back to neutral
)


def _axis_vector(spec: str, what: str) -> np.ndarray:
    s = str(spec).upper().strip()
    sign = -1.0 if s.startswith("-") else 1.0
    s = s.lstrip("+-")
    if s not in AXES:
        raise FaceLBSError(f"{what} must be one of X, Y, Z, -X, -Y, -Z, got {spec!r}")
    v = np.zeros(3)
    v[AXES[s]] = sign
    return v


def face_frame(front_axis="-Y", up_axis="Z") -> tuple:
    """(left, up, front) unit vectors; left = up x front (the character's left)."""
    f = _axis_vector(front_axis, "front axis")
    u = _axis_vector(up_axis, "up axis")
    if abs(float(f @ u)) > 0.5:
        raise FaceLBSError(f"front axis {front_axis!r} and up axis {up_axis!r} must differ")
    return np.cross(u, f), u, f


def visible_from_front(local: np.ndarray, cells: int = 48) -> np.ndarray:
    """Vertices on the surface seen from the front: a coarse depth buffer.

    local columns: lateral, vertical, depth (larger = more to the front). A
    vertex is visible if it lies within two cells' depth of the front-most
    vertex in its cell and the 8 around it; the neighbourhood matters because
    on a coarse front surface a cell may hold only back-of-head vertices.
    """
    lo = local[:, :2].min(axis=0)
    ext = float(np.ptp(local[:, :2], axis=0).max()) or 1.0
    h = ext / cells
    ij = np.floor((local[:, :2] - lo) / h).astype(np.int64).clip(0, cells) + 1
    front = np.full((cells + 3, cells + 3), -np.inf)
    np.maximum.at(front, (ij[:, 0], ij[:, 1]), local[:, 2])
    near = front.copy()
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            near[1:-1, 1:-1] = np.maximum(near[1:-1, 1:-1], front[1 + di : cells + 2 + di, 1 + dj : cells + 2 + dj])
    return local[:, 2] >= near[ij[:, 0], ij[:, 1]] - 2.0 * h


def place_markers(verts, front_axis="-Y", up_axis="Z", layout="HUMAN") -> np.ndarray:
    """(33, 3) positions of FACE_MARKERS_33 on the front of a head mesh.

    The face frame comes from the bounding box of the front part of the mesh
    (vertices facing the viewer and in the front 40% of the depth, so ears and
    the back of the head do not widen it); each marker's layout point is then
    snapped to the nearest front-facing vertex in the front view. Every marker
    gets its own vertex. ``layout``: one of LAYOUTS ('HUMAN', 'SUZANNE').
    """
    if layout not in LAYOUTS:
        raise FaceLBSError(f"unknown marker layout {layout!r}; expected one of {', '.join(LAYOUTS)}")
    v = np.asarray(verts, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise FaceLBSError(f"vertices must be an (n, 3) array, got shape {v.shape}")
    if len(v) < len(FACE_MARKERS_33):
        raise FaceLBSError(f"the mesh has {len(v)} vertices; {len(FACE_MARKERS_33)} markers need at least that many")
    left, up, front = face_frame(front_axis, up_axis)
    local = v @ np.stack([left, up, front], axis=1)
    vis = visible_from_front(local)
    d = local[:, 2]
    dmin, dmax = d[vis].min(), d[vis].max()
    face = vis & (d >= dmax - 0.4 * (dmax - dmin))
    lo, hi = local[face, :2].min(axis=0), local[face, :2].max(axis=0)
    centre_lat = 0.5 * (lo[0] + hi[0])
    half_w = 0.5 * (hi[0] - lo[0]) or 1.0
    height = (hi[1] - lo[1]) or 1.0

    cand = np.flatnonzero(vis)
    cpts = local[cand, :2]
    taken = np.zeros(len(cand), dtype=bool)
    out = np.empty((len(FACE_MARKERS_33), 3))
    for k, name in enumerate(FACE_MARKERS_33):
        lat, ver = LAYOUTS[layout][name]
        target = np.array([centre_lat + lat * half_w, lo[1] + ver * height])
        dist = np.einsum("ij,ij->i", cpts - target, cpts - target)
        dist[taken] = np.inf
        i = int(np.argmin(dist))
        taken[i] = True
        out[k] = v[cand[i]]
    return out


def _smooth(x):
    """Smootherstep: zero velocity and acceleration at both ends (no visible snap)."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * x * (x * (6.0 * x - 15.0) + 10.0)


def _expression_fields(left, up, front, size) -> dict:
    """(33, 3) marker displacement of each expression at full strength, in mesh axes."""
    idx = {n: i for i, n in enumerate(FACE_MARKERS_33)}

    def field(moves):
        d = np.zeros((len(FACE_MARKERS_33), 3))
        for name, (lat, vert, dep) in moves.items():
            # lat is toward the marker's own side (outward), so L and R mirror.
            d[idx[name]] = size * (side(name) * lat * left + vert * up + dep * front)
        return d

    smile = field(
        {
            "Mouth_Corner_L": (0.050, 0.060, -0.020),
            "Mouth_Corner_R": (0.050, 0.060, -0.020),
            "Lip_Upper_L": (0.020, 0.020, 0.0),
            "Lip_Upper_R": (0.020, 0.020, 0.0),
            "Lip_Upper_M": (0.0, 0.008, 0.0),
            "Lip_Lower_L": (0.018, 0.010, 0.0),
            "Lip_Lower_R": (0.018, 0.010, 0.0),
            "Cheek_L_Lower": (0.012, 0.040, 0.010),
            "Cheek_R_Lower": (0.012, 0.040, 0.010),
            "Cheek_L_Upper": (0.006, 0.025, 0.008),
            "Cheek_R_Upper": (0.006, 0.025, 0.008),
            "Eye_L_Lower": (0.0, 0.010, 0.0),
            "Eye_R_Lower": (0.0, 0.010, 0.0),
            "Nose_L": (0.008, 0.006, 0.0),
            "Nose_R": (0.008, 0.006, 0.0),
        }
    )
    surprise = field(
        {
            "Brow_L_In": (0.0, 0.050, 0.004),
            "Brow_R_In": (0.0, 0.050, 0.004),
            "Brow_L_Mid": (0.0, 0.062, 0.004),
            "Brow_R_Mid": (0.0, 0.062, 0.004),
            "Brow_L_Out": (0.0, 0.050, 0.0),
            "Brow_R_Out": (0.0, 0.050, 0.0),
            "Brow_M": (0.0, 0.035, 0.0),
            # The forehead markers stay: with the nose bridge they are this layout's stabilization set
            # (presets/optitrack_face_33.json), rigid with the skull in every expression.
            "Jaw_L": (0.0, -0.030, -0.008),
            "Jaw_R": (0.0, -0.030, -0.008),
            "Chin_M": (0.0, -0.040, -0.010),
            "Chin_L": (0.0, -0.038, -0.010),
            "Chin_R": (0.0, -0.038, -0.010),
            "Lip_Lower_M": (0.0, -0.035, 0.0),
            "Lip_Lower_L": (0.0, -0.032, 0.0),
            "Lip_Lower_R": (0.0, -0.032, 0.0),
            "Mouth_Corner_L": (-0.010, -0.012, 0.0),
            "Mouth_Corner_R": (-0.010, -0.012, 0.0),
        }
    )
    jaw_open = field(
        {
            "Chin_M": (0.0, -0.100, -0.025),
            "Chin_L": (0.0, -0.094, -0.024),
            "Chin_R": (0.0, -0.094, -0.024),
            "Jaw_L": (0.0, -0.072, -0.018),
            "Jaw_R": (0.0, -0.072, -0.018),
            "Lip_Lower_M": (0.0, -0.092, -0.012),
            "Lip_Lower_L": (0.0, -0.085, -0.012),
            "Lip_Lower_R": (0.0, -0.085, -0.012),
            "Mouth_Corner_L": (-0.012, -0.042, -0.006),
            "Mouth_Corner_R": (-0.012, -0.042, -0.006),
            "Cheek_L_Lower": (0.0, -0.025, 0.0),
            "Cheek_R_Lower": (0.0, -0.025, 0.0),
            "Lip_Upper_M": (0.0, 0.010, 0.0),
            "Lip_Upper_L": (0.0, 0.008, 0.0),
            "Lip_Upper_R": (0.0, 0.008, 0.0),
        }
    )
    return {"smile": smile, "surprise": surprise, "jaw_open": jaw_open}


def _strengths(n_frames: int) -> np.ndarray:
    """(frames, 3) strength of smile / surprise / jaw_open over the take, eased between keys."""
    t = np.linspace(0.0, 1.0, n_frames) if n_frames > 1 else np.zeros(n_frames)
    times = np.array([k[0] for k in _KEYS])
    poses = np.array([[1.0 if p == e else 0.0 for e in _EXPRESSIONS] for _t, p in _KEYS])
    seg = np.clip(np.searchsorted(times, t, side="right") - 1, 0, len(times) - 2)
    a = _smooth((t - times[seg]) / (times[seg + 1] - times[seg]))[:, None]
    return poses[seg] * (1.0 - a) + poses[seg + 1] * a


def key_frames(rate=24.0, seconds=8.0) -> dict:
    """Track index (0-based) of the middle of each expression's hold, and of the neutral hold."""
    n = max(1, int(round(rate * seconds)))
    out = {"neutral": 0}
    for e in _EXPRESSIONS:
        t0, t1 = [k[0] for k in _KEYS if k[1] == e]
        out[e] = int(round(0.5 * (t0 + t1) * (n - 1)))
    return out


def face_size(neutral) -> float:
    """Largest extent of the neutral markers: the unit of every displacement here."""
    p = np.asarray(neutral, dtype=np.float64)
    s = float(np.ptp(p, axis=0).max()) if len(p) else 0.0
    if not np.isfinite(s) or s <= 0:
        raise FaceLBSError("the neutral markers all sit on one point; cannot size the performance")
    return s


def _rotations(axis: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """(n, 3, 3) rotations by ``angles`` about the unit ``axis`` (Rodrigues)."""
    x, y, z = axis
    K = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]], dtype=np.float64)
    c, s = np.cos(angles)[:, None, None], np.sin(angles)[:, None, None]
    return np.eye(3) + s * K + (1 - c) * (K @ K)


def sample_performance(
    neutral,
    rate=24.0,
    seconds=8.0,
    seed=0,
    jitter=0.0005,
    gap=None,
    head_motion=False,
    front_axis="-Y",
    up_axis="Z",
    first_frame=0,
    head_turn=4.0,
    head_nod=2.5,
) -> Track:
    """The sample take on FACE_MARKERS_33 placed at ``neutral`` (33, 3).

    Neutral hold, smile, surprise, jaw open, back to neutral, eased between;
    see key_frames() for where each pose peaks. Displacements scale with the
    face size; ``jitter`` is the marker noise's standard deviation relative to
    it. ``gap=(marker name or index, start, length)`` blanks one marker for
    those frames (NaN). ``head_motion`` adds a rigid turn and nod of the
    whole head: ``head_turn`` degrees about the up axis (one sine over the
    take: toward the character's left, then right) and ``head_nod`` degrees
    about the left axis (two sines). Deterministic for a given seed.
    """
    p0 = np.asarray(neutral, dtype=np.float64)
    m = len(FACE_MARKERS_33)
    if p0.shape != (m, 3):
        raise FaceLBSError(f"neutral markers must be ({m}, 3), got shape {p0.shape}")
    if not (rate > 0 and np.isfinite(rate)):
        raise FaceLBSError(f"rate must be a positive number, got {rate!r}")
    n = int(round(rate * seconds))
    if n < 2:
        raise FaceLBSError(f"{seconds} s at {rate} Hz is fewer than 2 frames")
    left, up, front = face_frame(front_axis, up_axis)
    size = face_size(p0)
    fields = _expression_fields(left, up, front, size)
    s = _strengths(n)
    disp = np.einsum("fe,ema->fma", s, np.stack([fields[e] for e in _EXPRESSIONS]))
    pos = p0[None] + disp
    if head_motion:
        # Turn (about up) and nod (about left) around a pivot behind the face, where a neck would be.
        t = np.arange(n) / rate
        pivot = p0.mean(axis=0) - 0.6 * size * front - 0.4 * size * up
        yaw = math.radians(float(head_turn)) * np.sin(2 * math.pi * t / max(seconds, 1e-9))
        pitch = math.radians(float(head_nod)) * np.sin(4 * math.pi * t / max(seconds, 1e-9))
        R = _rotations(left, pitch) @ _rotations(up, yaw)
        pos = np.einsum("fab,fmb->fma", R, pos - pivot) + pivot
    rng = np.random.default_rng(seed)
    if jitter:
        pos = pos + rng.normal(0.0, float(jitter) * size, size=pos.shape)
    if gap is not None:
        marker, start, length = gap
        if isinstance(marker, str):
            j = FACE_MARKERS_33.index(marker) if marker in FACE_MARKERS_33 else -1
        else:
            j = int(marker)
        if not 0 <= j < m:
            raise FaceLBSError(f"gap marker {marker!r} is not one of the {m} sample markers")
        pos[max(0, int(start)) : max(0, int(start) + int(length)), j] = np.nan
    return Track(
        names=list(FACE_MARKERS_33),
        positions=pos,
        rate=float(rate),
        first_frame=int(first_frame),
        units="unknown",
        up_axis=str(up_axis).lstrip("+-").upper(),
        source="FaceLBS sample performance",
    )


def _cell(x: float) -> str:
    # repr is the shortest text that reads back to the same float64.
    return "" if x != x else repr(float(x))


def write_csv(track: Track, path) -> str:
    """Write ``track`` in the wide format: Frame,Time (Seconds),NAME_X,NAME_Y,NAME_Z,...

    Frame counts from track.first_frame; Time is (frame - first_frame) / rate,
    so the reader recovers the rate. Gaps (NaN) are blank cells.
    """
    if track.dims != 3:
        raise FaceLBSError(f"the wide CSV format holds 3D markers; this track is {track.dims}D")
    path = os.fspath(path)
    cols = ["Frame", "Time (Seconds)"] + [f"{n}_{a}" for n in track.names for a in "XYZ"]
    flat = track.positions.reshape(track.n_frames, -1)
    with open(path, "w", encoding="utf-8", newline="") as fh:
        fh.write(",".join(cols) + "\n")
        for i in range(track.n_frames):
            row = [str(track.first_frame + i), repr(i / track.rate)]
            row.extend(map(_cell, flat[i].tolist()))
            fh.write(",".join(row) + "\n")
    return path
