"""Realistic rendered face footage for measuring the dot extractor (addon.core.capture.video).

    from footage import VARIANTS, footage, measure
    fx = footage("noisy_h264")   # Footage: path (mp4), names, truth (F, M, 2), visible, blurred, ...
    row = measure("noisy_h264")  # what extract_track (default options) gets right and wrong

A Workbench render (640x480, 24 fps, 50 mm camera, Studio light with shadows and specular) of a
procedural head (an ellipsoid shaped with nose, brow ridge, cheekbones, lips, jaw and chin; blotchy
textured skin, eyebrows, hair, eyes with iris and pupil) turning +-25 degrees, nodding and acting a
smile, a jaw opening and a brow raise. 30 green dots (about 3.8 px radius) are painted into the
skin texture, so they are flat on the surface, foreshorten near the outline and move with the
expressions (shape keys). Seven sit 5-7 px inside the jaw/chin outline, six 6-8 px from an eye.

Variants: 'clean'; 'noisy_h264' (sensor noise, H.264 at 2 Mbit/s); 'blur' (a fast turn, 5
sub-frames averaged over a 180-degree shutter where a dot moves over 3 px in the exposure);
'blink_close' (a finger hides 2 dots for some frames, the lips press 2 dots to 1.4 diameters);
'dull_paint' (dots painted sRGB (57, 139, 72) where lit); 'cluttered' (a room behind the head:
windows, a red ball, a chair, a poster with green circles, a plant).

Truth is in the extractor's Track convention (addon.core.capture.video.detect.to_track_xy):
pixels, x right from the left edge, y up from the bottom edge. ``visible``: the dot's centre is not
hidden (a ray from the camera reaches it first) and its surface faces the camera (the cosine of
the viewing angle is over FACING_COS, so the dot is not an edge-on sliver).

Renders are cached in <repo>/.cache/footage/<variant>-<hash>/ (hash of this file's source; one render
serves every Blender version). footage() resets Blender's scene (read_factory_settings) when it renders.
"""

from __future__ import annotations

import fcntl
import functools
import hashlib
import json
import math
import os
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

VARIANTS = ("clean", "noisy_h264", "blur", "blink_close", "dull_paint", "cluttered")
W, H = 640, 480
RATE = 24.0
N_FRAMES = 72
ROOT = Path(__file__).resolve().parents[2]
CACHE = ROOT / ".cache" / "footage"

LENS = 50.0  # mm on a 36 mm sensor
CAM_Y = -0.62  # camera distance in front of the head's pivot (m)
HEAD_C = np.array([0.0, 0.0, 0.09])  # head centre above the pivot (the top of the neck)
AXES = (0.074, 0.094, 0.114)  # head ellipsoid semi-axes: lateral, depth, height (m)
N_LON, N_LAT = 128, 80  # head mesh resolution (smooth-shaded)
TEX_W, TEX_H = 2048, 1024  # skin texture (equirectangular in longitude, latitude)
DOT_R = 0.00235  # dot radius on the skin (m): about 3.8 px at the face's depth
FACING_COS = 0.2
GREEN = (40, 215, 70)  # sRGB paint of the dots
DULL = (62, 150, 78)  # sRGB paint that renders about (57, 139, 72) where lit
SHUTTER = 0.5  # exposure as a fraction of the frame time (180 degrees)
SUBFRAMES = 5
BLUR_MIN_PX = 3.0  # 'blur' renders sub-frames where a dot moves more than this in the exposure
PSF_SIGMA = 0.5  # px: the lens and sensor's blur on every frame
NOISE_SIGMA = 4.0  # sensor noise (8-bit levels) in 'noisy_h264'

# Dots: name -> (longitude, latitude) in degrees on the head (0, 0 = the front; + longitude = the
# actor's left = the image's right), and an optional placement: ("outline", d_lon, d_lat, px)
# slides the dot along (d_lon, d_lat) until it is px inside the head's outline; ("eye", ...) until
# it is px from the eye.
DOTS = {
    "Fore_L": ((20, 42), None),
    "Fore_R": ((-20, 42), None),
    "BrowIn_L": ((11, 24), None),
    "BrowIn_R": ((-11, 24), None),
    "BrowOut_L": ((34, 21), None),
    "BrowOut_R": ((-34, 21), None),
    "EyeUp_L": ((21, 9), ("eye", 0, 1, 7.0)),
    "EyeUp_R": ((-21, 9), ("eye", 0, 1, 7.0)),
    "EyeLow_L": ((21, 7), ("eye", 0, -1, 6.5)),
    "EyeLow_R": ((-21, 7), ("eye", 0, -1, 6.5)),
    "EyeOut_L": ((22, 8), ("eye", 1, -0.2, 7.5)),
    "EyeOut_R": ((-22, 8), ("eye", -1, -0.2, 7.5)),
    "Nose": ((0, -4), None),
    "Nostril_L": ((9, -9), None),
    "Nostril_R": ((-9, -9), None),
    "Cheek_L": ((34, -6), None),
    "Cheek_R": ((-34, -6), None),
    "CheekLow_L": ((27, -17), None),
    "CheekLow_R": ((-27, -17), None),
    "Mouth_L": ((19, -24), None),
    "Mouth_R": ((-19, -24), None),
    "Lip_Up": ((0, -19.5), None),
    "Lip_Low": ((0, -27.0), None),
    "Chin": ((0, -40), ("outline", 0, -1, 6.0)),
    "Chin_L": ((15, -40), ("outline", 0.3, -1, 6.0)),
    "Chin_R": ((-15, -40), ("outline", -0.3, -1, 6.0)),
    "Jaw_L": ((45, -20), ("outline", 1, 0, 5.5)),
    "Jaw_R": ((-45, -20), ("outline", -1, 0, 5.5)),
    "JawLow_L": ((38, -34), ("outline", 1, -0.4, 6.5)),
    "JawLow_R": ((-38, -34), ("outline", -1, -0.4, 6.5)),
}
OCCLUDED = ("Fore_R", "BrowOut_R")  # the finger's in 'blink_close'
PRESSED = ("Lip_Up", "Lip_Low")  # the lips' in 'blink_close'
PRESS_DIAMETERS = 1.4


@dataclass
class Footage:
    path: Path
    names: list
    truth: np.ndarray  # (F, M, 2) px, y up (Track convention)
    visible: np.ndarray  # (F, M) bool
    blurred: np.ndarray  # (F, M) bool: moved more than its diameter in the exposure
    radius_px: np.ndarray  # (M,) projected radius (major semi-axis) at neutral
    radius_minor_px: np.ndarray  # (M,) minor semi-axis at neutral (foreshortening)
    yaw_deg: np.ndarray  # (F,) head turn
    pitch_deg: np.ndarray  # (F,) nod
    face_mask: np.ndarray  # (H, W) bool: the head on the neutral frame (OpenCV rows, y down)
    variant: str = "clean"
    neutral_frame: int = 0
    rate: float = RATE
    size: tuple = (W, H)
    render_seconds: float = 0.0


# ---------------------------------------------------------------- the take's motion


def _ease(t, a, b):
    """0 before a, 1 after b, smoothstep between."""
    x = np.clip((np.asarray(t, dtype=np.float64) - a) / (b - a), 0.0, 1.0)
    return x * x * (3 - 2 * x)


def _pulse(t, a, b, c, d):
    return _ease(t, a, b) * (1.0 - _ease(t, c, d))


def motion(variant, t):
    """Head yaw, pitch (degrees), location (m) and shape-key values at frame time t (float)."""
    t = float(t)
    if variant == "blur":  # a slow look to the right, then a whip to the left in 4 frames
        yaw = 25 * _ease(t, 6, 24) - 50 * _ease(t, 34, 38) + 25 * _ease(t, 50, 62)
    else:
        yaw = 25 * _ease(t, 6, 20) - 50 * _ease(t, 22, 40) + 25 * _ease(t, 42, 54)
    pitch = 10 * _pulse(t, 50, 56, 57, 63) - 6 * _pulse(t, 60, 64, 65, 69)
    loc = (0.003 * math.sin(t / 9.0), 0.0, 0.002 * math.sin(t / 13.0))
    keys = {
        "smile": float(_pulse(t, 8, 16, 24, 32)),
        "jaw": float(_pulse(t, 28, 34, 40, 46)),
        "brow": float(_pulse(t, 44, 50, 56, 62)),
        "press": float(_pulse(t, 12, 18, 24, 28)) if variant == "blink_close" else 0.0,
    }
    return float(yaw), float(pitch), loc, keys


# ---------------------------------------------------------------- the head's shape


def _gauss(lo, la, lo0, la0, slo, sla):
    return np.exp(-0.5 * (((lo - lo0) / slo) ** 2 + ((la - la0) / sla) ** 2))


def head_surface(lon_deg, lat_deg):
    """Neutral head points (..., 3) in the head object's space at longitude/latitude (degrees)."""
    lo, la = np.radians(lon_deg), np.radians(lat_deg)
    a, b, c = AXES
    front = np.clip(np.cos(lo), 0, 1)
    jaw = _ease(-np.asarray(lat_deg), 5, 60)  # the lower head narrows into the jaw
    ax = a * (1 - 0.22 * jaw) * (1 + 0.05 * _ease(np.asarray(lat_deg), 0, 30))
    p = np.stack([ax * np.cos(la) * np.sin(lo), -b * np.cos(la) * np.cos(lo), c * np.sin(la)], -1)
    n = p / np.stack([ax * ax, np.full_like(ax, b * b), np.full_like(ax, c * c)], -1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    L, A = np.asarray(lon_deg, dtype=np.float64), np.asarray(lat_deg, dtype=np.float64)
    bump = (
        0.011 * _gauss(L, A, 0, 6, 5.5, 8)  # nose bridge
        + 0.017 * _gauss(L, A, 0, -5, 7, 5)  # nose tip
        + 0.004 * (_gauss(L, A, 8, -8, 4, 3) + _gauss(L, A, -8, -8, 4, 3))  # nostrils
        + 0.006 * np.exp(-0.5 * ((A - 17) / 4.5) ** 2) * np.exp(-0.5 * (L / 30) ** 2)  # brow ridge
        - 0.009 * (_gauss(L, A, 21, 8, 7, 5) + _gauss(L, A, -21, 8, 7, 5))  # eye sockets
        + 0.004 * (_gauss(L, A, 36, -4, 10, 7) + _gauss(L, A, -36, -4, 10, 7))  # cheekbones
        + 0.005 * _gauss(L, A, 0, -20, 13, 3.5)  # upper lip
        + 0.004 * _gauss(L, A, 0, -27, 12, 3.5)  # lower lip
        + 0.010 * _gauss(L, A, 0, -44, 16, 9)  # chin
    ) * front
    return p + n * bump[..., None] + HEAD_C


def head_grid():
    """(lon, lat) degrees of the mesh vertices: (N_LAT + 1, N_LON + 1), the seam at the back."""
    lon = np.linspace(-180.0, 180.0, N_LON + 1)
    lat = np.linspace(-90.0, 90.0, N_LAT + 1)
    return np.meshgrid(lon, lat, indexing="xy")


def grid_triangles(n_lon, n_lat):
    """Triangles (T, 3) of an (n_lat + 1, n_lon + 1) vertex grid, two per cell, one fixed diagonal."""
    i, j = np.meshgrid(np.arange(n_lon), np.arange(n_lat), indexing="xy")
    v00 = (j * (n_lon + 1) + i).ravel()
    v10, v01 = v00 + 1, v00 + n_lon + 1
    v11 = v01 + 1
    return np.concatenate([np.stack([v00, v10, v11], 1), np.stack([v00, v11, v01], 1)])


def _cell_barycentric(lon, lat):
    """Triangle index and barycentric weights of a (lon, lat) point in head_grid's triangulation."""
    fu = (lon + 180.0) / 360.0 * N_LON
    fv = (lat + 90.0) / 180.0 * N_LAT
    i, j = int(fu), int(fv)
    s, t = fu - i, fv - j
    cell = j * N_LON + i
    if s >= t:  # (v00, v10, v11): p = v00 + s (v10 - v00) + t (v11 - v10)
        return cell, np.array([1 - s, s - t, t])
    return N_LON * N_LAT + cell, np.array([1 - t, s, t - s])  # (v00, v11, v01)


# ---------------------------------------------------------------- expressions (shape keys)


def expression_deltas(lon, lat, base):
    """Shape-key offsets (N, 3) in head space for each expression, per vertex at (lon, lat) degrees."""
    front = _ease(np.cos(np.radians(lon)), 0.2, 0.6)[:, None]
    rel = base - HEAD_C
    out = {}
    g = _gauss(np.abs(lon), lat, 20, -24, 9, 6) + 0.5 * _gauss(np.abs(lon), lat, 30, -12, 12, 8)
    out["smile"] = front * g[:, None] * np.stack([0.004 * np.sign(lon), 0.003 + 0 * lon, 0.007 + 0 * lon], 1)
    # Jaw: the part below the lips turns about a hinge behind the cheeks, by 9 degrees.
    # The lips part in a narrow seam; beside the mouth the skin stretches over a wide band.
    half = 0.7 + 12.0 * _ease(np.abs(lon), 15, 45)
    below = (_ease(-lat, 23 - half, 23 + half) * _ease(np.cos(np.radians(lon)), -0.2, 0.4))[:, None]
    ang = math.radians(-9.0)  # the chin drops
    hinge = np.array([0.0, 0.03, 0.02])
    q = rel - hinge
    rot = np.stack(
        [
            q[:, 0],
            q[:, 1] * math.cos(ang) + q[:, 2] * math.sin(ang),
            -q[:, 1] * math.sin(ang) + q[:, 2] * math.cos(ang),
        ],
        1,
    )
    out["jaw"] = below * (rot - q)
    gb = np.exp(-0.5 * ((lat - 25) / 11) ** 2) * np.exp(-0.5 * (lon / 32) ** 2) * (lat > -5)
    out["brow"] = gb[:, None] * np.array([0.0, 0.0, 0.0055])
    up = _gauss(lon, lat, 0, -17, 9, 6)
    low = _gauss(lon, lat, 0, -29, 9, 7)
    out["press"] = (low - up)[:, None] * np.array([0.0, -0.0005, 1.0])  # scaled in _build_head
    return out


# ---------------------------------------------------------------- textures


def _noise(rng, shape, cells):
    small = rng.standard_normal((cells, 2 * cells)).astype(np.float32)
    import cv2

    return cv2.resize(small, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC)


def skin_texture(dots_lonlat, paint, seed=7):
    """(TEX_H, TEX_W, 3) sRGB floats, row 0 at the bottom (latitude -90): blotchy skin, lips,
    eyebrows, hair and the dots painted as discs of radius DOT_R on the surface."""
    rng = np.random.default_rng(seed)
    lon = (np.arange(TEX_W) + 0.5) / TEX_W * 360.0 - 180.0
    lat = (np.arange(TEX_H) + 0.5) / TEX_H * 180.0 - 90.0
    L, A = np.meshgrid(lon, lat, indexing="xy")
    skin = np.array([0.80, 0.60, 0.50], dtype=np.float32)
    blotch = 0.05 * _noise(rng, L.shape, 12) + 0.035 * _noise(rng, L.shape, 40) + 0.015 * _noise(rng, L.shape, 120)
    red = 0.05 * np.clip(_noise(rng, L.shape, 16) + 0.5, 0, None) + 0.05 * _gauss(np.abs(L), A, 32, -8, 12, 10)
    tex = np.empty(L.shape + (3,), dtype=np.float32)
    tex[..., 0] = skin[0] * (1 + blotch) + 0.5 * red
    tex[..., 1] = skin[1] * (1 + blotch) - 0.3 * red
    tex[..., 2] = skin[2] * (1 + blotch) - 0.2 * red
    lips = np.clip(1.8 * (_gauss(L, A, 0, -20, 12, 2.4) + _gauss(L, A, 0, -26.5, 11, 2.6)), 0, 1)
    tex = tex * (1 - lips[..., None]) + lips[..., None] * np.array([0.62, 0.30, 0.30], dtype=np.float32)
    seam = np.exp(-0.5 * ((A + 23.0) / 0.45) ** 2) * np.exp(-0.5 * (L / 12) ** 6)
    tex = tex * (1 - seam[..., None]) + seam[..., None] * np.array([0.25, 0.08, 0.08], dtype=np.float32)
    hair_fiber = 0.5 + 0.5 * _noise(rng, L.shape, 200)
    brows = np.clip(2.5 * (_gauss(np.abs(L), A - 0.15 * np.abs(L), 20, 14.5, 10, 1.6)), 0, 1) * (np.abs(L) > 5)
    brows = brows * (0.6 + 0.4 * hair_fiber)
    tex = tex * (1 - brows[..., None]) + brows[..., None] * np.array([0.28, 0.18, 0.12], dtype=np.float32)
    hairline = 48 + 25 * (1 - np.cos(np.radians(L))) + 3 * _noise(rng, L.shape, 30)
    hair = _ease(A, hairline, hairline + 3) + _ease(np.abs(L), 110, 125) * _ease(A, -10, 0)
    hair = np.clip(hair, 0, 1) * (0.85 + 0.15 * hair_fiber)
    tex = tex * (1 - hair[..., None]) + hair[..., None] * np.array([0.20, 0.13, 0.09], dtype=np.float32)
    _paint_dots(tex, L, A, dots_lonlat, np.array(paint, dtype=np.float32) / 255.0)
    return np.clip(tex, 0, 1)


def _paint_dots(tex, L, A, dots_lonlat, colour):
    texel = 2 * math.pi * 0.08 / TEX_W
    for lon0, lat0 in dots_lonlat:
        c = head_surface(lon0, lat0)
        win = 5.0 / max(math.cos(math.radians(lat0)), 0.2)
        sel_lo = np.abs(L[0] - lon0) < win
        sel_la = np.abs(A[:, 0] - lat0) < 5.0
        sub_l, sub_a = np.meshgrid(L[0][sel_lo], A[:, 0][sel_la], indexing="xy")
        d = np.linalg.norm(head_surface(sub_l, sub_a) - c, axis=-1)
        cover = np.clip((DOT_R - d) / texel + 0.5, 0, 1)[..., None]
        rows, cols = np.nonzero(sel_la)[0], np.nonzero(sel_lo)[0]
        block = tex[rows[0] : rows[-1] + 1, cols[0] : cols[-1] + 1]
        block[:] = block * (1 - cover) + cover * colour


def eye_texture(seed=3):
    """(256, 512, 3) sRGB floats for the eyeball (its front at longitude 0, latitude 0)."""
    rng = np.random.default_rng(seed)
    lon = (np.arange(512) + 0.5) / 512 * 360.0 - 180.0
    lat = (np.arange(256) + 0.5) / 256 * 180.0 - 90.0
    L, A = np.meshgrid(np.radians(lon), np.radians(lat), indexing="xy")
    theta = np.degrees(np.arccos(np.clip(np.cos(A) * np.cos(L), -1, 1)))
    tex = np.empty(L.shape + (3,), dtype=np.float32)
    tex[:] = (0.88, 0.84, 0.80)
    streak = 0.15 * (0.5 + 0.5 * _noise(rng, L.shape, 64))
    iris = _ease(-theta, -34, -32)
    col = np.stack([0.30 + streak, 0.22 + streak, 0.14 + 0.5 * streak], -1)
    tex = tex * (1 - iris[..., None]) + iris[..., None] * col
    pupil = _ease(-theta, -13, -12)
    return tex * (1 - pupil[..., None]) + pupil[..., None] * 0.03


def poster_texture(seed=11):
    """A coloured poster: blocks, rings and small green and white circles (dot-like distractors)."""
    import cv2

    rng = np.random.default_rng(seed)
    img = np.zeros((512, 384, 3), np.uint8)
    img[:] = (40, 160, 230)  # BGR: orange
    cv2.rectangle(img, (30, 40), (350, 200), (120, 40, 20), -1)
    cv2.circle(img, (190, 330), 90, (30, 200, 240), -1)
    cv2.circle(img, (190, 330), 55, (200, 60, 160), -1)
    for _ in range(14):
        x, y = int(rng.integers(20, 364)), int(rng.integers(20, 492))
        r = int(rng.integers(5, 12))
        colour = (70, 220, 60) if rng.random() < 0.6 else (250, 250, 250)
        cv2.circle(img, (x, y), r, colour, -1, lineType=cv2.LINE_AA)
    cv2.putText(img, "FACE", (60, 150), cv2.FONT_HERSHEY_SIMPLEX, 3.0, (240, 240, 240), 8)
    return img[::-1, :, ::-1].astype(np.float32) / 255.0  # bottom row first, RGB


# ---------------------------------------------------------------- camera (a pinhole, as Blender's)

F_PX = LENS / 36.0 * W  # sensor fit AUTO: the 36 mm sensor spans the 640 px width
CAM = np.array([0.0, CAM_Y, HEAD_C[2]])


def project(p):
    """World points (..., 3) -> Track pixels (..., 2): x right, y up (bottom-left corner = (0, 0))."""
    p = np.asarray(p, dtype=np.float64)
    d = p[..., 1] - CAM[1]
    return np.stack([W / 2 + F_PX * (p[..., 0] - CAM[0]) / d, H / 2 + F_PX * (p[..., 2] - CAM[2]) / d], -1)


def head_matrix(yaw, pitch, loc):
    """(3, 3) rotation and (3,) offset of the head object (Euler XYZ = (pitch, 0, yaw))."""
    cy, sy = math.cos(math.radians(yaw)), math.sin(math.radians(yaw))
    cp, sp = math.cos(math.radians(pitch)), math.sin(math.radians(pitch))
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    rx = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
    return rz @ rx, np.asarray(loc, dtype=np.float64)


# ---------------------------------------------------------------- the model: mesh, dots, keys


class Model:
    """The head in numbers (no Blender): vertices, triangles, expression deltas, the dots' triangles."""

    def __init__(self):
        lon, lat = head_grid()
        self.lon, self.lat = lon.ravel(), lat.ravel()
        self.base = head_surface(self.lon, self.lat)
        self.tris = grid_triangles(N_LON, N_LAT)
        self.deltas = expression_deltas(self.lon, self.lat, self.base)
        self.names = list(DOTS)
        self.dot_lonlat = np.array([DOTS[n][0] for n in self.names], dtype=np.float64)
        self.set_dots(self.dot_lonlat)

    def set_dots(self, lonlat):
        self.dot_lonlat = np.asarray(lonlat, dtype=np.float64)
        tb = [_cell_barycentric(lo, la) for lo, la in self.dot_lonlat]
        self.dot_tri = self.tris[[t for t, _ in tb]]  # (M, 3) vertex indices
        self.dot_bary = np.array([b for _, b in tb])  # (M, 3)

    def local(self, keys, idx=None):
        """(M, 3, 3) triangle corners of the dots in head space for shape-key values ``keys``."""
        idx = self.dot_tri if idx is None else idx
        v = self.base[idx].copy()
        for k, w in keys.items():
            if w:
                v += w * self.deltas[k][idx]
        return v

    def dots_world(self, variant, t):
        """(M, 3) dot centres and (M, 3) unit outward normals in world space at frame time t."""
        yaw, pitch, loc, keys = motion(variant, t)
        rot, off = head_matrix(yaw, pitch, loc)
        tri = self.local(keys) @ rot.T + off
        c = np.einsum("mk,mkj->mj", self.dot_bary, tri)
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        out = c - (rot @ HEAD_C + off)
        n *= np.sign(np.einsum("mj,mj->m", n, out))[:, None]
        return c, n

    def facing(self, c, n):
        v = CAM - c
        return np.einsum("mj,mj->m", n, v / np.linalg.norm(v, axis=1, keepdims=True))

    def radii_px(self, variant="clean"):
        """Major and minor projected semi-axes (px) of each dot disc at the neutral frame."""
        c, n = self.dots_world(variant, 0.0)
        e1 = np.cross(n, [0.0, 0.0, 1.0])
        e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
        e2 = np.cross(n, e1)
        phi = np.linspace(0, 2 * np.pi, 64, endpoint=False)
        ring = c[:, None] + DOT_R * (
            np.cos(phi)[None, :, None] * e1[:, None] + np.sin(phi)[None, :, None] * e2[:, None]
        )
        q = project(ring)
        q -= q.mean(1, keepdims=True)
        lam = np.linalg.eigvalsh(np.einsum("mpi,mpj->mij", q, q) / q.shape[1])
        return np.sqrt(2 * lam[:, 1]), np.sqrt(2 * np.clip(lam[:, 0], 0, None))


# ---------------------------------------------------------------- Blender scene


def _image(name, rgb):
    """A Blender image from (h, w, 3) sRGB floats (row 0 at the bottom)."""
    import bpy

    h, w = rgb.shape[:2]
    img = bpy.data.images.new(name, w, h, alpha=False)
    px = np.ones((h, w, 4), dtype=np.float32)
    px[..., :3] = rgb
    img.pixels.foreach_set(px.ravel())
    img.pack()
    return img


def _material(name, image):
    """A material Workbench draws with ``image`` (colour type TEXTURE shows the active texture node)."""
    import bpy

    if not isinstance(image, bpy.types.Image):
        image = _image(f"{name}Tex", np.broadcast_to(np.asarray(image, dtype=np.float32), (4, 4, 3)).copy())
    mat = bpy.data.materials.new(name)
    if bpy.app.version < (5, 0):  # always node-based from 5.0 (the property goes in 6.0)
        mat.use_nodes = True
    nt = mat.node_tree
    tex = nt.nodes.new("ShaderNodeTexImage")
    tex.image = image
    bsdf = next(n for n in nt.nodes if n.type == "BSDF_PRINCIPLED")
    nt.links.new(tex.outputs["Color"], bsdf.inputs["Base Color"])
    nt.nodes.active = tex
    mat.roughness = 0.45
    mat.metallic = 0.0
    return mat


def _mesh_object(name, verts, tris, uv=None, material=None, parent=None, smooth=True):
    import bpy

    me = bpy.data.meshes.new(name)
    me.vertices.add(len(verts))
    me.vertices.foreach_set("co", np.asarray(verts, dtype=np.float32).ravel())
    n = len(tris)
    me.loops.add(3 * n)
    me.loops.foreach_set("vertex_index", np.asarray(tris, dtype=np.int32).ravel())
    me.polygons.add(n)
    me.polygons.foreach_set("loop_start", np.arange(0, 3 * n, 3, dtype=np.int32))
    me.update()
    if uv is not None:
        layer = me.uv_layers.new(name="UV")
        layer.data.foreach_set("uv", np.asarray(uv, dtype=np.float32)[np.asarray(tris).ravel()].ravel())
    me.polygons.foreach_set("use_smooth", np.full(n, smooth))
    if material is not None:
        me.materials.append(material)
    ob = bpy.data.objects.new(name, me)
    ob.parent = parent
    bpy.context.scene.collection.objects.link(ob)
    return ob


def _sphere(name, radius, scale=(1, 1, 1), n=(48, 24), material=None, parent=None, uv=True):
    lon, lat = np.meshgrid(np.linspace(-180, 180, n[0] + 1), np.linspace(-90, 90, n[1] + 1), indexing="xy")
    lo, la = np.radians(lon.ravel()), np.radians(lat.ravel())
    v = radius * np.stack([np.cos(la) * np.sin(lo), -np.cos(la) * np.cos(lo), np.sin(la)], 1) * np.asarray(scale)
    st = np.stack([(lon.ravel() + 180) / 360, (lat.ravel() + 90) / 180], 1) if uv else None
    return _mesh_object(name, v, grid_triangles(*n), st, material, parent)


def _box(name, size, location, colour, parent=None):
    sx, sy, sz = (s / 2 for s in size)
    v = np.array([[x, y, z] for z in (-sz, sz) for y in (-sy, sy) for x in (-sx, sx)])
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    tris = [(a, b, c) for a, b, c, d in quads] + [(a, c, d) for a, b, c, d in quads]
    ob = _mesh_object(name, v, tris, np.zeros((8, 2)), _material(name, colour), parent, smooth=False)
    ob.location = location
    return ob


def _setup_scene(background):
    import bpy

    bpy.ops.wm.read_factory_settings(use_empty=True)
    sc = bpy.context.scene
    sc.render.engine = "BLENDER_WORKBENCH"
    sc.render.resolution_x, sc.render.resolution_y, sc.render.resolution_percentage = W, H, 100
    sc.render.fps, sc.render.fps_base = int(RATE), 1.0
    sc.view_settings.view_transform = "Standard"
    sc.view_settings.exposure = 0.35
    sc.display.render_aa = "OFF"  # the dots are in a filtered texture; PSF_SIGMA softens the rest
    sc.render.image_settings.file_format = "PNG"
    sc.render.image_settings.compression = 0
    sc.world = bpy.data.worlds.new("Backdrop")
    sc.world.color = background
    cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
    cam.data.lens, cam.data.sensor_width, cam.data.sensor_fit = LENS, 36.0, "AUTO"
    cam.data.clip_start, cam.data.clip_end = 0.05, 20.0
    cam.location = tuple(CAM)
    cam.rotation_euler = (math.pi / 2, 0.0, 0.0)
    sc.collection.objects.link(cam)
    sc.camera = cam
    return sc


def _studio(sc):
    sh = sc.display.shading
    sh.light = "STUDIO"
    sh.studio_light = "Default"
    sh.color_type = "TEXTURE"
    sh.show_shadows = True
    sh.shadow_intensity = 0.45
    sh.show_specular_highlight = True
    sh.show_cavity = False
    sc.display.light_direction = (0.45, -0.6, 0.66)  # key light from the upper left of the camera
    sc.display.shadow_shift = 0.05
    sc.display.shadow_focus = 0.3


def _render(sc, path):
    import bpy

    sc.render.filepath = str(path)
    bpy.ops.render.render(write_still=True)


def _build_head(model, sc):
    """The head (shape keys smile, jaw, brow, press), eyes and neck; returns the objects by role."""
    uv = np.stack([(model.lon + 180) / 360, (model.lat + 90) / 180], 1)
    head = _mesh_object("Head", model.base, model.tris, uv)
    head.shape_key_add(name="Basis")
    for k, d in model.deltas.items():
        kb = head.shape_key_add(name=k, from_mix=False)
        kb.data.foreach_set("co", (model.base + d).astype(np.float32).ravel())
        kb.slider_min, kb.slider_max, kb.value = 0.0, 1.0, 0.0
    eye_mat = _material("Eye", _image("EyeTex", eye_texture()))
    eyes = []
    for side in (1, -1):
        p = head_surface(21.0 * side, 8.0)
        eye = _sphere(f"Eye{side:+d}", 0.0125, material=eye_mat, parent=head)
        eye.location = tuple(p + np.array([0.0, 0.0125 - 0.0045, 0.0]))
        eyes.append(eye)
    neck_mat = _material("Neck", (0.74, 0.54, 0.45))
    neck = _sphere("Neck", 1.0, (0.047, 0.05, 0.16), (32, 8), neck_mat)
    neck.location = (0.0, 0.018, -0.1)
    return {"head": head, "eyes": eyes, "neck": neck}


def _place_dots(model, sc, objs, tmp):
    """Slide the placed dots ('outline', 'eye') to their pixel distances on a neutral mask render."""
    import cv2

    sh = sc.display.shading
    sh.light, sh.color_type = "FLAT", "OBJECT"
    objs["neck"].hide_render = True
    objs["head"].color = (1.0, 0.0, 0.0, 1.0)
    for e in objs["eyes"]:
        e.color = (0.0, 1.0, 0.0, 1.0)
    world, exposure = tuple(sc.world.color), sc.view_settings.exposure
    sc.world.color, sc.view_settings.exposure = (0.0, 0.0, 0.0), 0.0
    _render(sc, tmp / "mask.png")
    sc.world.color, sc.view_settings.exposure = world, exposure
    objs["neck"].hide_render = False
    img = cv2.imread(str(tmp / "mask.png"))
    eye = img[..., 1] > 128
    face = (img[..., 2] > 128) | eye
    inside = cv2.distanceTransform(face.astype(np.uint8), cv2.DIST_L2, 5)
    to_eye = cv2.distanceTransform((~eye).astype(np.uint8), cv2.DIST_L2, 5)
    lonlat = model.dot_lonlat.copy()
    rot, off = head_matrix(*motion("clean", 0.0)[:3])
    for m, name in enumerate(model.names):
        rule = DOTS[name][1]
        if rule is None:
            continue
        kind, dlo, dla, px = rule
        s = np.arange(0, 30, 0.02)
        d = np.array([dlo, dla]) / math.hypot(dlo, dla)
        ll = lonlat[m] + s[:, None] * d
        q = project(head_surface(ll[:, 0], ll[:, 1]) @ rot.T + off)
        col, row = q[:, 0] - 0.5, H - q[:, 1] - 0.5
        dist = inside if kind == "outline" else to_eye
        val = cv2.remap(dist, col.astype(np.float32)[None], row.astype(np.float32)[None], cv2.INTER_LINEAR)[0]
        # outline: first sample at most px inside; eye: first sample at least px away.
        hit = np.nonzero(val <= px if kind == "outline" else val >= px)[0]
        if not len(hit) or hit[0] == 0:
            raise RuntimeError(f"cannot place {name} {px} px from the {kind}")
        k = hit[0]
        f = (px - val[k - 1]) / (val[k] - val[k - 1])
        lonlat[m] += (s[k - 1] + f * (s[k] - s[k - 1])) * d
    model.set_dots(lonlat)
    return face


def _finger_line(model):
    """The finger's axis (head space) 1 cm over the skin through OCCLUDED: (tip, unit direction up)."""
    i, j = (model.names.index(n) for n in OCCLUDED)
    c, n = model.dots_world("clean", 0.0)
    rot, off = head_matrix(*motion("clean", 0.0)[:3])
    # 1 cm towards the camera from each dot, so the finger covers them as the camera sees them.
    toward = (CAM - c) / np.linalg.norm(CAM - c, axis=1, keepdims=True)
    a, b = ((c[k] + 0.01 * toward[k] - off) @ rot for k in (i, j))
    low, high = (a, b) if a[2] < b[2] else (b, a)
    u = (high - low) / np.linalg.norm(high - low)
    return low - 0.015 * u, u


def _build_finger(model, parent):
    from mathutils import Vector

    tip, u = _finger_line(model)
    half = 0.04
    ob = _sphere("Finger", 1.0, (0.0085, 0.0085, half), (24, 12), _material("Finger", (0.76, 0.55, 0.46)), parent)
    ob.rotation_euler = Vector((0.0, 0.0, 1.0)).rotation_difference(Vector(u)).to_euler()
    return ob, (tip, u, half)


def finger_location(line, t):
    """The finger's centre in head space at frame time t: it slides in along its axis and out."""
    tip, u, half = line
    s = float(_pulse(t, 54, 58, 64, 68))
    return tuple(tip + (half + (1 - s) * 0.075) * u)


def _build_room(sc):
    """The cluttered room behind the head: windows, a red ball, a chair, a poster, a plant."""
    wall_y = 0.75
    _box("Wall", (2.4, 0.02, 1.6), (0.0, wall_y, 0.1), (0.55, 0.52, 0.46))
    for k, (x, z) in enumerate([(-0.36, 0.27), (-0.24, 0.27), (-0.36, 0.12), (-0.24, 0.12)]):
        _box(f"Pane{k}", (0.11, 0.01, 0.14), (x, wall_y - 0.02, z), (1.0, 1.0, 1.0))
    _box("Frame", (0.26, 0.005, 0.32), (-0.30, wall_y - 0.012, 0.195), (0.25, 0.22, 0.2))
    poster = _mesh_object(
        "Poster",
        np.array([[-0.09, 0, -0.12], [0.09, 0, -0.12], [-0.09, 0, 0.12], [0.09, 0, 0.12]]),
        [(0, 1, 3), (0, 3, 2)],
        np.array([[0, 0], [1, 0], [0, 1], [1, 1]]),
        _material("Poster", _image("PosterTex", poster_texture())),
        smooth=False,
    )
    poster.location = (0.31, wall_y - 0.015, 0.2)
    ball = _sphere("Ball", 0.03, material=_material("Red", (0.85, 0.04, 0.03)))
    ball.location = (0.26, 0.35, -0.08)
    _box("Shelf", (0.25, 0.12, 0.015), (0.28, 0.37, -0.118), (0.35, 0.22, 0.12))
    wood, cushion = (0.3, 0.18, 0.1), (0.15, 0.45, 0.2)
    cx, cy, cz = -0.3, 0.42, -0.22
    _box("Seat", (0.22, 0.2, 0.03), (cx, cy, cz), cushion)
    _box("Back", (0.22, 0.025, 0.26), (cx, cy + 0.1, cz + 0.14), wood)
    for k, (dx, dy) in enumerate([(-0.1, -0.09), (0.1, -0.09), (-0.1, 0.09), (0.1, 0.09)]):
        _box(f"Leg{k}", (0.02, 0.02, 0.2), (cx + dx, cy + dy, cz - 0.11), wood)
    leaf = _material("Leaf", (0.12, 0.55, 0.12))
    rng = np.random.default_rng(5)
    for k in range(9):
        ob = _sphere(f"Leaf{k}", 0.018, (1.0, 0.6, 0.35), (16, 8), leaf)
        ob.location = (0.16 + 0.06 * rng.random(), 0.5, 0.0 + 0.08 * rng.random())
        ob.rotation_euler = tuple(rng.uniform(-1, 1, 3))
    return {"wall": wall_y}


# ---------------------------------------------------------------- rendering a take


def _press_scale(model):
    """Scale of the 'press' key that brings PRESSED to PRESS_DIAMETERS diameters apart at the fullest press."""
    i, j = (model.names.index(n) for n in PRESSED)
    r = model.radii_px()[0]
    want = PRESS_DIAMETERS * (r[i] + r[j])
    yaw, pitch, loc, keys = motion("blink_close", 21.0)  # the press at its fullest
    rot, off = head_matrix(yaw, pitch, loc)
    keys["press"] = 0.0

    def dist(scale):
        v = model.local(keys) + scale * model.deltas["press"][model.dot_tri]
        c = np.einsum("mk,mkj->mj", model.dot_bary, v) @ rot.T + off
        q = project(c)
        return np.linalg.norm(q[i] - q[j]) * np.sign(q[i, 1] - q[j, 1])  # < 0 once they cross

    lo, hi = 0.0, 0.03
    for _ in range(50):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if dist(mid) > want else (lo, mid)
    return (lo + hi) / 2


def _pose(sc, objs, variant, t):
    import bpy

    yaw, pitch, loc, keys = motion(variant, t)
    head = objs["head"]
    head.rotation_euler = (math.radians(pitch), 0.0, math.radians(yaw))
    head.location = loc
    for k, w in keys.items():
        head.data.shape_keys.key_blocks[k].value = w
    if "finger" in objs:
        objs["finger"].location = finger_location(objs["finger_line"], t)
    bpy.context.view_layer.update()


def _occluded(sc, objs, c):
    """(M,) bool: something else is hit first on the ray from the camera to each dot centre."""
    import bpy
    from mathutils import Vector

    dg = bpy.context.evaluated_depsgraph_get()
    out = np.zeros(len(c), dtype=bool)
    for m, p in enumerate(c):
        d = p - CAM
        dist = float(np.linalg.norm(d))
        hit, loc, _n, _i, ob, _mx = sc.ray_cast(dg, Vector(CAM), Vector(d / dist), distance=dist + 0.01)
        out[m] = hit and (ob.name != objs["head"].name or (np.linalg.norm(np.array(loc) - p) > 5e-4))
    return out


def _subtimes(variant, model, t, r):
    """The frame's exposure samples: SUBFRAMES where a dot moves over BLUR_MIN_PX in it (blur only)."""
    if variant != "blur":
        return [t]
    a = project(model.dots_world(variant, t - SHUTTER / 2)[0])
    b = project(model.dots_world(variant, t + SHUTTER / 2)[0])
    if np.linalg.norm(b - a, axis=1).max() <= BLUR_MIN_PX:
        return [t]
    return [t + SHUTTER * ((k + 0.5) / SUBFRAMES - 0.5) for k in range(SUBFRAMES)]


def _render_take(variant, out):
    """Render ``variant`` into ``out`` (PNG frames, float sums averaged) and return its truth."""
    import cv2

    sc = _setup_scene((0.20, 0.21, 0.23) if variant != "cluttered" else (0.3, 0.3, 0.3))
    model = Model()
    objs = _build_head(model, sc)
    face = _place_dots(model, sc, objs, out)
    if variant == "blink_close":
        sc_press = _press_scale(model)
        model.deltas["press"] = model.deltas["press"] * sc_press
        kb = objs["head"].data.shape_keys.key_blocks["press"]
        kb.data.foreach_set("co", (model.base + model.deltas["press"]).astype(np.float32).ravel())
        objs["finger"], objs["finger_line"] = _build_finger(model, objs["head"])
    if variant == "cluttered":
        _build_room(sc)
    paint = DULL if variant == "dull_paint" else GREEN
    skin = _material("Skin", _image("SkinTex", skin_texture(model.dot_lonlat, paint)))
    objs["head"].data.materials.append(skin)
    _studio(sc)
    radius, minor = model.radii_px(variant)
    F, M = N_FRAMES, len(model.names)
    truth = np.empty((F, M, 2))
    visible = np.zeros((F, M), dtype=bool)
    blurred = np.zeros((F, M), dtype=bool)
    yaw, pitch = np.empty(F), np.empty(F)
    for i in range(F):
        t = float(i)
        yaw[i], pitch[i] = motion(variant, t)[:2]
        c, n = model.dots_world(variant, t)
        truth[i] = project(c)
        if variant == "blur":
            a = project(model.dots_world(variant, t - SHUTTER / 2)[0])
            b = project(model.dots_world(variant, t + SHUTTER / 2)[0])
            blurred[i] = np.linalg.norm(b - a, axis=1) > 2 * radius
        _pose(sc, objs, variant, t)
        visible[i] = (model.facing(c, n) > FACING_COS) & ~_occluded(sc, objs, c)
        times = _subtimes(variant, model, t, radius)
        acc = 0.0
        for ts in times:
            _pose(sc, objs, variant, ts)
            _render(sc, out / "sub.png")
            acc = acc + cv2.imread(str(out / "sub.png")).astype(np.float32)
        np.save(out / f"raw_{i:04d}.npy", (acc / len(times)).astype(np.float32))
    (out / "sub.png").unlink()
    return {
        "names": model.names,
        "truth": truth,
        "visible": visible,
        "blurred": blurred,
        "radius_px": radius,
        "radius_minor_px": minor,
        "yaw_deg": yaw,
        "pitch_deg": pitch,
        "face_mask": face,
    }


def _finish_frames(raw_dir, frames_dir, noisy, seed=1):
    """The camera: PSF blur (and sensor noise) on the rendered frames, written as 8-bit PNGs."""
    import cv2

    rng = np.random.default_rng(seed)
    frames_dir.mkdir(parents=True, exist_ok=True)
    for i in range(N_FRAMES):
        img = np.load(raw_dir / f"raw_{i:04d}.npy")
        img = cv2.GaussianBlur(img, (0, 0), PSF_SIGMA)
        if noisy:
            img = img + rng.normal(0.0, NOISE_SIGMA, img.shape).astype(np.float32)
            img = img + rng.normal(0.0, NOISE_SIGMA * 0.5, img.shape[:2] + (1,)).astype(np.float32)
        cv2.imwrite(
            str(frames_dir / f"f_{i:04d}.png"),
            np.clip(np.rint(img), 0, 255).astype(np.uint8),
            [cv2.IMWRITE_PNG_COMPRESSION, 1],
        )


def encode_h264(frames_dir, mp4, bitrate_kbps=None):
    """PNG frames f_0000.png... -> an H.264 MP4 through Blender's sequencer (OpenCV here has no H.264
    encoder). bitrate_kbps None: near-lossless quality (CRF 'PERC_LOSSLESS')."""
    import bpy

    sc = bpy.data.scenes.new("Encode")
    sc.render.resolution_x, sc.render.resolution_y, sc.render.resolution_percentage = W, H, 100
    sc.render.fps, sc.render.fps_base = int(RATE), 1.0
    sc.view_settings.view_transform = "Standard"
    se = sc.sequence_editor_create()
    strips = se.strips if hasattr(se, "strips") else se.sequences
    strip = strips.new_image("Frames", str(frames_dir / "f_0000.png"), 1, 1)
    for i in range(1, N_FRAMES):
        strip.elements.append(f"f_{i:04d}.png")
    sc.frame_start, sc.frame_end = 1, N_FRAMES
    r = sc.render
    if hasattr(r.image_settings, "media_type"):  # Blender 5
        r.image_settings.media_type = "VIDEO"
    r.image_settings.file_format = "FFMPEG"
    r.ffmpeg.format, r.ffmpeg.codec, r.ffmpeg.gopsize = "MPEG4", "H264", 12
    if bitrate_kbps is None:
        r.ffmpeg.constant_rate_factor = "PERC_LOSSLESS"
    else:
        r.ffmpeg.constant_rate_factor = "NONE"
        r.ffmpeg.video_bitrate = r.ffmpeg.minrate = r.ffmpeg.maxrate = int(bitrate_kbps)
    r.use_sequencer = True
    r.use_file_extension = False
    r.filepath = str(mp4)
    bpy.ops.render.render(animation=True, scene=sc.name)
    bpy.data.scenes.remove(sc)


# ---------------------------------------------------------------- the cache


def cache_key() -> str:
    """This file's source. Not Blender's version: the footage is the extractor's input, and one render
    serves the suite's runs on every version (the second reads the first's, a few minutes less)."""
    return hashlib.sha1(Path(__file__).read_bytes()).hexdigest()[:12]


def cache_dir(variant) -> Path:
    return CACHE / f"{variant}-{cache_key()}"


# Variants rendered from the same frames: the camera (noise, codec) differs.
_SHARED = {"clean": ("clean", "noisy_h264"), "noisy_h264": ("clean", "noisy_h264")}
_ENCODING = {"noisy_h264": 2000}


def _load(variant) -> Footage | None:
    d = cache_dir(variant)
    if not (d / "truth.npz").is_file() or not (d / "footage.mp4").is_file():
        return None
    z = np.load(d / "truth.npz")
    meta = json.loads((d / "meta.json").read_text())
    return Footage(
        path=d / "footage.mp4",
        names=list(meta["names"]),
        truth=z["truth"],
        visible=z["visible"],
        blurred=z["blurred"],
        radius_px=z["radius_px"],
        radius_minor_px=z["radius_minor_px"],
        yaw_deg=z["yaw_deg"],
        pitch_deg=z["pitch_deg"],
        face_mask=z["face_mask"],
        variant=variant,
        render_seconds=float(meta["render_seconds"]),
    )


def _make(variant):
    """Render the take behind ``variant`` and write every variant that shares its frames."""
    t0 = time.perf_counter()
    CACHE.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=f"{variant}-", dir=CACHE))
    try:
        info = _render_take(_SHARED.get(variant, (variant,))[0], work)
        render_s = time.perf_counter() - t0
        for v in _SHARED.get(variant, (variant,)):
            t1 = time.perf_counter()
            d = work / v
            _finish_frames(work, d / "frames", noisy=(v == "noisy_h264"))
            encode_h264(d / "frames", d / "footage.mp4", _ENCODING.get(v))
            shutil.rmtree(d / "frames")
            arrays = {k: np.asarray(a) for k, a in info.items() if k != "names"}
            np.savez_compressed(d / "truth.npz", **arrays)
            seconds = render_s / len(_SHARED.get(variant, (variant,))) + time.perf_counter() - t1
            meta = {"names": info["names"], "render_seconds": seconds, "variant": v}
            (d / "meta.json").write_text(json.dumps(meta, indent=1))
            final = cache_dir(v)
            if final.exists():
                shutil.rmtree(final)
            os.replace(d, final)
    finally:
        shutil.rmtree(work, ignore_errors=True)


def footage(variant) -> Footage:
    """The rendered footage of ``variant`` (one of VARIANTS), from the cache or rendered now."""
    if variant not in VARIANTS:
        raise ValueError(f"variant must be one of {VARIANTS}, got {variant!r}")
    CACHE.mkdir(parents=True, exist_ok=True)
    # Both Blender versions' suites may run at once (scripts/test.sh): one renders, the other waits.
    with open(CACHE / ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        got = _load(variant)
        if got is None:
            _make(variant)
            got = _load(variant)
    return got


# ---------------------------------------------------------------- the measurement

MATCH_RADII = 1.5  # a marker is a dot's on the neutral frame within this many dot radii
WRONG_PX = 3.0  # a sample farther than this from its dot's truth is on the wrong dot


def compare(fx: Footage, positions) -> dict:
    """What a track (F, K, 2 px, y up) gets right and wrong against the footage's truth."""
    from scipy.optimize import linear_sum_assignment

    p = np.asarray(positions, dtype=np.float64)
    n0 = fx.neutral_frame
    vis0 = fx.visible[n0]
    t0 = fx.truth[n0]
    p0 = p[n0]
    ok0 = np.isfinite(p0[:, 0])
    d = np.linalg.norm(p0[:, None] - t0[None], axis=-1)
    gate = MATCH_RADII * fx.radius_px[None, :]
    cost = np.where(ok0[:, None] & vis0[None] & (d <= gate), d, 1e6)
    rows, cols = linear_sum_assignment(cost) if len(p0) else (np.zeros(0, int), np.zeros(0, int))
    good = cost[rows, cols] < 1e6
    track_of = {int(c): int(r) for r, c in zip(rows[good], cols[good])}
    false = [k for k in range(p.shape[1]) if k not in track_of.values()]
    mask = fx.face_mask
    off_face = 0
    for k in false:
        q = p[:, k][np.isfinite(p[:, k, 0])]
        if not len(q):
            continue
        col, row = int(round(q[0, 0] - 0.5)), int(round(H - q[0, 1] - 0.5))
        inside = 0 <= row < H and 0 <= col < W and mask[row, col]
        off_face += not inside
    F, M = fx.visible.shape
    err = np.full((F, M), np.nan)
    for m, k in track_of.items():
        err[:, m] = np.linalg.norm(p[:, k] - fx.truth[:, m], axis=-1)
    vis = fx.visible
    wrong = vis & (err > WRONG_PX)
    counted = vis & ~fx.blurred
    missed = counted & ~np.isfinite(err)
    right = vis & (err <= WRONG_PX)
    e = err[right]
    return {
        "variant": fx.variant,
        "dots": M,
        "markers": int(p.shape[1]),
        "neutral_visible": int(vis0.sum()),
        "neutral_found": len(track_of),
        "false_markers": len(false),
        "false_off_face": int(off_face),
        "wrong_samples": int(wrong.sum()),
        "wrong_tracks": int(wrong.any(0).sum()),
        "visible_samples": int(counted.sum()),
        "missed_samples": int(missed.sum()),
        "missed_pct": float(100.0 * missed.sum() / max(counted.sum(), 1)),
        "median_px": float(np.median(e)) if len(e) else float("nan"),
        "p95_px": float(np.percentile(e, 95)) if len(e) else float("nan"),
    }


@functools.cache
def _measure(variant):
    from addon.core.capture import video

    fx = footage(variant)
    t0 = time.perf_counter()
    try:
        tr = video.extract_track(fx.path)
    except Exception as e:  # a FaceLBSError: no markers at all is a measurement too
        out = compare(fx, np.full((fx.truth.shape[0], 0, 2), np.nan))
        out["error"] = str(e)
        return out
    out = compare(fx, tr.positions)
    out["extract_seconds"] = time.perf_counter() - t0
    out["warnings"] = list(tr.warnings)
    return out


def measure(variant) -> dict:
    """extract_track (default options) on the footage of ``variant`` against its truth (see compare)."""
    return dict(_measure(variant))


def table_row(r) -> str:
    return (
        f"{r['variant']:<12} {r['neutral_found']:>2}/{r['neutral_visible']:<2}  "
        f"{r['false_markers']:>3} ({r['false_off_face']:>2} off)  "
        f"{r['wrong_samples']:>5} in {r['wrong_tracks']:>2}  "
        f"{r['missed_samples']:>5} ({r['missed_pct']:5.1f}%)  "
        f"{r['median_px']:6.3f} {r['p95_px']:6.3f}"
    )


TABLE_HEAD = "variant      found  false(off face)  wrong(tracks)  missed (%)     median p95 px"
