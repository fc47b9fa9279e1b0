"""Face markers from video: dots found in every frame, tracked, named. numpy + OpenCV (cv2), no bpy.

    track = extract_track("take.mp4", progress=callback)     # or load_track("take.mp4")

Input: any video OpenCV's FFmpeg backend decodes (MP4, MOV, AVI, MKV, ...), or
an image sequence given by one of its files (``frames/0001.png``: the numbered
files next to it with the same prefix, digit count and extension, from that
number on, without a hole).

Detection (``detect_markers`` on one image). A dot is a small round blob that
differs from the skin around it. The skin is the local background: a 5 x 5
median over coarse cells (each at least a dot radius wide, so a dot never
reaches the median), so shading and any skin tone drop out. Markerness, per
pixel: ``color='auto'`` (the default) takes the larger of how much BRIGHTER
than the skin a pixel is (white, retro-reflective) and how far its colour is
from the skin's colour at the pixel's own brightness (green, blue, yellow face
paint; shading scales all channels alike, so shaded skin is still skin), less
how much darker it is (pupils, nostrils, brows, freckles are ignored).
``'bright'``, ``'dark'`` or a colour (a name in COLORS or an (r, g, b) tuple)
narrow it down. The search runs at 1/``scale`` resolution for speed: pixels
above the threshold and above half the strongest markerness within a dot
radius (a dot's core, cut off any fainter fringe it touches) form the blobs.
Each blob is then measured on the full-resolution frame: the centroid of its
pixels (the core grown by the anti-aliased rim) weighted by their colour
difference from the background ring around it, projected on the dot's own
colour difference. That weight is linear in a pixel's dot coverage, so the
centre is exact to a small fraction of a pixel for anti-aliased or blurred dots.
A blob is a dot if its effective radius (mass / peak) is within min_radius ..
max_radius, it is round (minor / major axis from the same moments), the
background ring around it is even (not the inside of the lips or an eye), and it
differs from every background cell next to it (not the fringe of an edge such as
the face's outline against a backdrop). Limits: a dot of the backdrop's own
colour within about a cell of the face's outline is taken for such a fringe,
and dots touching each other merge and are dropped.

Tracking. Identities come from the neutral frame (``neutral_frame``, index
from 0): every dot found there is a marker. From there the take is followed
forwards and backwards: each marker's position is predicted (constant
velocity), then detections are assigned to markers by an optimal assignment
(Hungarian) with a gate of half the marker's distance to its nearest neighbour,
so two markers never trade identity. A marker without a detection inside its
gate (a blink, an occlusion) is a gap (NaN). Each frame the match of every
marker is checked against where its neighbours' rigid motion (a 2D
similarity since the marker was last seen) puts it; a lost marker is looked for
there, with a wider gate, so it gets its identity back when it reappears.

Names. The neutral frame's markers in reading order (top to bottom, left to
right, rows half a marker spacing tall): M01, M02, ... With ``layout`` (a list
of names with neutral 2D positions, a preset name, see ``layout_points``) the
neutral markers are matched to the layout's points by the best similarity fit
and take their names.

Coordinates: pixels with y UP, as Blender's movie-clip tracks (clip.py): the
bottom-left corner of the frame is (0, 0), pixel (col, row) spans
[col, col + 1), so the centre of the top-left pixel is (0.5, height - 0.5).
``units='px'``, ``up_axis='Y'``; the rate is the video's (an image sequence
has none: the caller's default_rate, 24 fps without one). ``first_frame`` is 1
for a video (Blender numbers a clip's frames from 1), the first file's number
for an image sequence.

For a modal operator: ``MarkerExtraction`` does the same in steps
(``step()`` until it returns False, then ``result()``); ``extract_track`` is a
loop over it with a progress callback that can cancel.
"""

from __future__ import annotations

import math
import os
import queue
import re
import threading
import time
from dataclasses import dataclass

import numpy as np

from ..errors import FaceLBSError, TrackFormatError
from .media import IMAGE_EXTENSIONS, VIDEO_EXTENSIONS, image_magic, video_magic
from .readers.common import OptionError, describe_head, fallback_rate, read_bytes, snap_rate
from .track import Track

__all__ = [
    "FORMAT",
    "COLORS",
    "ExtractionCancelled",
    "DetectSettings",
    "Detections",
    "detect_markers",
    "MarkerExtraction",
    "extract_track",
    "track_detections",
    "reading_order",
    "layout_points",
    "match_layout",
    "image_sequence",
    "IMAGE_EXTENSIONS",
    "VIDEO_EXTENSIONS",
]

FORMAT = "video"

# Named dot colours (r, g, b) as face paint and marker stickers look on camera; only the
# hue and saturation count (chroma = each channel over the brightest), not the brightness.
COLORS = {
    "white": (255, 255, 255),
    "red": (220, 40, 40),
    "green": (50, 200, 60),
    "blue": (40, 100, 230),
    "yellow": (240, 220, 40),
    "cyan": (40, 210, 230),
    "magenta": (220, 50, 200),
    "orange": (250, 140, 30),
}
_MODES = ("auto", "bright", "dark")

# Markerness (0-255 units: how far a pixel's colour is from the skin around it)
# below which nothing is a dot, whatever the noise estimate says.
_MIN_THRESHOLD = 20.0
# The auto threshold: this many robust standard deviations of the frame's markerness above its median.
_NOISE_SIGMAS = 10.0
# Blobs per frame measured at full resolution at most (a frame full of noise must not stall).
_MAX_CANDIDATES = 1000
# The background right around a dot varies by at most this fraction of the dot's contrast
# (robust standard deviation: 1.4826 x the median absolute value).
_MAX_UNEVEN = 0.35
# Effective radius accepted, relative to min_radius / max_radius (anti-aliasing and blur).
_RADIUS_SLACK = (0.75, 1.3)


class ExtractionCancelled(FaceLBSError):
    """The progress callback returned False."""


def _cv2():
    try:
        import cv2
    except ImportError as e:  # the extension bundles OpenCV; a bare checkout may lack it
        raise FaceLBSError(f"reading markers from video needs OpenCV (cv2), which cannot be imported: {e}") from None
    return cv2


# ---------------------------------------------------------------- settings


@dataclass(frozen=True)
class DetectSettings:
    """How dots are told from skin. Make one with ``DetectSettings.make(**options)``.

    mode: 'auto', 'bright', 'dark' or 'color' (then ``target`` is the dot's
    colour as b, g, r fractions of its brightest channel). Radii are in pixels of
    the full frame; threshold in markerness units (0-255; None = auto);
    roi: (x, y, width, height) in image pixels from the top-left corner, or None;
    scale: the frame is searched at 1/scale resolution (centres are always measured at full);
    min_roundness: minor/major axis ratio of a dot (0.45 lets a dot seen at 60 degrees pass).
    """

    mode: str = "auto"
    target: tuple | None = None
    min_radius: float = 2.0
    max_radius: float | None = None
    threshold: float | None = None
    roi: tuple | None = None
    scale: int | str = "auto"
    min_roundness: float = 0.45

    @staticmethod
    def make(
        color="auto", min_radius=2.0, max_radius=None, threshold=None, roi=None, scale="auto", min_roundness=0.45
    ) -> DetectSettings:
        mode, target = _parse_color(color)
        min_radius = _positive(min_radius, "min_radius")
        if max_radius is not None:
            max_radius = _positive(max_radius, "max_radius")
            if max_radius < min_radius:
                raise OptionError(f"max_radius ({max_radius:g}) is smaller than min_radius ({min_radius:g})")
        if threshold is not None:
            threshold = _positive(threshold, "threshold")
        if roi is not None:
            roi = _parse_roi(roi)
        if scale != "auto":
            if isinstance(scale, bool) or not isinstance(scale, (int, np.integer)) or int(scale) not in (1, 2, 4):
                raise OptionError(f"scale must be 'auto', 1, 2 or 4, got {scale!r}")
            scale = int(scale)
        r = _number(min_roundness, "min_roundness")
        if not 0.0 <= r <= 1.0:
            raise OptionError(f"min_roundness must be between 0 and 1, got {min_roundness!r}")
        return DetectSettings(mode, target, min_radius, max_radius, threshold, roi, scale, r)


def _number(v, what) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not math.isfinite(v):
        raise OptionError(f"{what} must be a finite number, got {v!r}")
    return float(v)


def _positive(v, what) -> float:
    v = _number(v, what)
    if v <= 0:
        raise OptionError(f"{what} must be positive, got {v!r}")
    return v


def _parse_color(color):
    if isinstance(color, str):
        c = color.strip().lower()
        if c in _MODES:
            return c, None
        if c in COLORS:
            rgb = COLORS[c]
        else:
            raise OptionError(
                f"color must be one of {', '.join(_MODES + tuple(COLORS))} or an (r, g, b) tuple, got {color!r}"
            )
    else:
        try:
            rgb = tuple(float(x) for x in color)
        except TypeError:
            raise OptionError(f"color must be a name or an (r, g, b) tuple, got {color!r}") from None
        if len(rgb) != 3 or not all(math.isfinite(x) and 0 <= x <= 255 for x in rgb) or max(rgb) <= 0:
            raise OptionError(f"an (r, g, b) color has three values from 0 to 255, not all 0; got {color!r}")
    r, g, b = rgb
    top = max(rgb)
    return "color", (b / top, g / top, r / top)


def _parse_roi(roi):
    try:
        x, y, w, h = (int(round(float(v))) for v in roi)
    except (TypeError, ValueError):
        raise OptionError(f"roi must be (x, y, width, height) in pixels, got {roi!r}") from None
    if x < 0 or y < 0 or w <= 0 or h <= 0:
        raise OptionError(f"roi must be (x, y, width, height) with x, y >= 0 and a positive size, got {roi!r}")
    return (x, y, w, h)


def default_max_radius(width, height) -> float:
    """The default largest dot radius: 2% of the frame's shorter side, at least 6 px."""
    return max(6.0, 0.02 * min(width, height))


# ---------------------------------------------------------------- detection


@dataclass
class Detections:
    """The dots of one frame: centres (K, 2) in OpenCV pixels (x right, y down, pixel centres at
    whole numbers), effective radius (K,), roundness (K,) and contrast (K,)."""

    xy: np.ndarray
    radius: np.ndarray
    roundness: np.ndarray
    contrast: np.ndarray

    def __len__(self):
        return int(len(self.xy))


def _empty_detections() -> Detections:
    z = np.zeros(0)
    return Detections(np.zeros((0, 2)), z, z.copy(), z.copy())


class _Detector:
    """Dot finder for frames of one size (see the module notes)."""

    def __init__(self, settings: DetectSettings, width: int, height: int, path=None):
        cv2 = _cv2()
        self.cv2 = cv2
        self.st = settings
        self.W, self.H = int(width), int(height)
        self.max_r = settings.max_radius or default_max_radius(self.W, self.H)
        self.min_r = min(settings.min_radius, self.max_r)
        if settings.scale == "auto":
            s = 1
            # Halve while the smallest dot keeps a pixel of radius and the image 360 rows.
            while s < 4 and self.min_r / (2 * s) >= 1.0 and min(self.W, self.H) / (2 * s) >= 360:
                s *= 2
        else:
            s = settings.scale
        self.s = s
        x0, y0, x1, y1 = 0, 0, self.W, self.H
        if settings.roi is not None:
            rx, ry, rw, rh = settings.roi
            if rx >= self.W or ry >= self.H:
                raise FaceLBSError(
                    f"the region of interest {settings.roi} starts outside the {self.W}x{self.H} frame", path=path
                )
            x0, y0, x1, y1 = rx, ry, min(self.W, rx + rw), min(self.H, ry + rh)
        # Whole search pixels only, so a search pixel is exactly s x s frame pixels.
        self.det_w, self.det_h = max(1, (x1 - x0) // s), max(1, (y1 - y0) // s)
        self.x0, self.y0 = x0, y0
        self.x1, self.y1 = x0 + self.det_w * s, y0 + self.det_h * s
        if self.x1 > self.W or self.y1 > self.H or self.det_w < 4 or self.det_h < 4:
            raise FaceLBSError(
                f"the region of interest {settings.roi} leaves too little of the {self.W}x{self.H} frame to search",
                path=path,
            )
        r_det = self.max_r / s
        cell = 4
        while cell < r_det and cell < 64:
            cell *= 2
        self.halvings = int(round(math.log2(cell)))
        kr = int(math.ceil(r_det))
        self.peak_kernel = np.ones((2 * kr + 1, 2 * kr + 1), np.uint8)
        self.max_area = math.pi * (_RADIUS_SLACK[1] * r_det + 1.0) ** 2
        self.min_area = max(1.0, 0.3 * math.pi * (self.min_r / s) ** 2)
        self.max_side = int(math.ceil(2 * _RADIUS_SLACK[1] * r_det)) + 3
        self.threshold = settings.threshold
        self._scratch = threading.local()
        if settings.mode == "color":
            self.target = np.array(settings.target, dtype=np.float64)

    # -- markerness at search resolution

    def _buf(self, name, shape, dtype=np.uint8):
        """A scratch array of this thread's, reused frame after frame: a new frame-sized array per
        step of the search costs more (fresh memory, page faults) than the step itself."""
        ws = self._scratch.__dict__
        a = ws.get(name)
        if a is None or a.shape != shape or a.dtype != dtype:
            a = ws[name] = np.empty(shape, dtype=dtype)
        return a

    def _search_image(self, frame):
        cv2 = self.cv2
        crop = frame[self.y0 : self.y1, self.x0 : self.x1]
        if self.s == 1:
            return crop if crop.flags["C_CONTIGUOUS"] else np.ascontiguousarray(crop)
        return cv2.resize(
            crop,
            (self.det_w, self.det_h),
            dst=self._buf("small", (self.det_h, self.det_w, 3)),
            interpolation=cv2.INTER_AREA,
        )

    def _background(self, small):
        """The skin around every search pixel, from a median over coarse cells (a dot is at
        most two cells across, so a 5 x 5 median never sees it): (chroma as uint8 with the
        brightest channel 255, brightness uint8, both per search pixel; the coarse median BGR)."""
        cv2 = self.cv2
        c = small
        for k in range(self.halvings):
            h, w = c.shape[:2]
            if h < 10 or w < 10:
                break
            c = cv2.resize(
                c, (w // 2, h // 2), dst=self._buf(f"half{k}", (h // 2, w // 2, 3)), interpolation=cv2.INTER_AREA
            )
        bg = cv2.medianBlur(c, 5)  # small; handed on with the markerness (the edge check)
        b, g, r = cv2.split(bg)
        bv = cv2.max(cv2.max(b, g), r)
        chroma = cv2.divide(bg, cv2.merge([bv, bv, bv]), scale=255.0)
        size = (self.det_w, self.det_h)
        hw = (self.det_h, self.det_w)
        return (
            cv2.resize(chroma, size, dst=self._buf("chroma", hw + (3,)), interpolation=cv2.INTER_LINEAR),
            cv2.resize(bv, size, dst=self._buf("bv", hw), interpolation=cv2.INTER_LINEAR),
            bg,
        )

    def markerness(self, small):
        """uint8 image: how much each search pixel looks like a dot (0 = skin).

        Brightness: V (the brightest channel) above the skin's. Colour: the largest channel
        difference from the skin's colour at the pixel's own brightness (shading scales all
        channels alike, so skin in shadow is still skin; a green, blue or yellow dot is not),
        less how much darker than the skin the pixel is (pupils, nostrils, brows: dark, and
        their little colour is noise). 'color' weighs that by the pixel's nearness to the
        wanted colour.
        """
        chroma, bv, _coarse = self._background(small)
        return self._markerness(small, chroma, bv)

    def prepare(self, frame):
        """(markerness, coarse background) of a frame: the per-pixel work of detect(). It keeps
        no state but this thread's scratch arrays, so another thread may do it ahead (the
        decoding thread, see _Prefetch)."""
        small = self._search_image(frame)
        chroma, bv, coarse = self._background(small)
        return self._markerness(small, chroma, bv), coarse

    def _markerness(self, small, chroma, bv):
        """The markerness image (a new array: it outlives the scratch, queued for the main thread)."""
        cv2 = self.cv2
        hw = small.shape[:2]
        buf = self._buf
        b, g, r = cv2.split(small, [buf("b", hw), buf("g", hw), buf("r", hw)])
        v = cv2.max(cv2.max(b, g, dst=buf("v", hw)), r, dst=buf("v", hw))
        mode = self.st.mode
        if mode == "bright":
            return cv2.subtract(v, bv)
        if mode == "dark":
            return cv2.subtract(bv, v)
        v3 = cv2.merge([v, v, v], dst=buf("v3", hw + (3,)))
        skin = cv2.multiply(chroma, v3, dst=buf("skin", hw + (3,)), scale=1.0 / 255.0)
        diff = cv2.absdiff(small, skin, dst=buf("diff", hw + (3,)))
        db, dg, dr = cv2.split(diff, [b, g, r])
        e = cv2.max(cv2.max(db, dg, dst=db), dr, dst=db)
        darker = cv2.subtract(bv, v, dst=buf("darker", hw))
        if mode == "color":
            # Weighed by nearness to the wanted colour: 1 at its chroma, 0 from 40% of the
            # brightness away (green paint is not blue paint, however far both are from skin).
            tb, tg, tr = (float(x) for x in self.target)
            want = cv2.multiply(v3, (tb, tg, tr, 0.0), dst=skin)
            ab, ag, ar = cv2.split(cv2.absdiff(small, want, dst=diff), [dg, dr, buf("a", hw)])
            a = cv2.divide(cv2.max(cv2.max(ab, ag, dst=ab), ar, dst=ab), v, dst=ab, scale=255.0)
            near = cv2.subtract(255, cv2.multiply(a, 2.5, dst=a), dst=a)
            return cv2.multiply(cv2.subtract(e, darker, dst=e), near, scale=1.0 / 255.0)
        bright = cv2.subtract(v, bv, dst=buf("bright", hw))
        return cv2.max(bright, cv2.subtract(e, darker, dst=e))

    def _markerness_of(self, colour, skin):
        """markerness() of given colours against given skin colours (float BGR, ..., 3)."""
        x = np.asarray(colour, dtype=np.float64)
        bg = np.asarray(skin, dtype=np.float64)
        v = x.max(-1)
        bv = bg.max(-1)
        mode = self.st.mode
        if mode == "bright":
            return v - bv
        if mode == "dark":
            return bv - v
        chroma = bg / np.maximum(bv, 1.0)[..., None]
        e = np.abs(x - chroma * v[..., None]).max(-1)
        darker = np.maximum(bv - v, 0.0)
        if mode == "color":
            a = np.abs(x - self.target * v[..., None]).max(-1) / np.maximum(v, 1.0)
            return np.maximum(e - darker, 0.0) * np.clip(1.0 - 2.5 * a, 0.0, 1.0)
        return np.maximum(v - bv, e - darker)

    def _edge_veto(self, xy, colour, bg):
        """True for blobs that look like some background cell near them: an edge's fringe, not a dot.

        A dot differs from all the skin around it; the fringe along an edge (the face's outline
        against the backdrop, where the smooth background mixes both sides) matches the
        background of its own side a cell away.
        """
        ch, cw = bg.shape[:2]
        s = self.s
        xd = (xy[:, 0] - self.x0 + 0.5) / s
        yd = (xy[:, 1] - self.y0 + 0.5) / s
        ci = np.floor(yd * ch / self.det_h).astype(np.int64)
        cj = np.floor(xd * cw / self.det_w).astype(np.int64)
        off = np.arange(-1, 2)
        ii = np.clip(ci[:, None, None] + off[None, :, None], 0, ch - 1)
        jj = np.clip(cj[:, None, None] + off[None, None, :], 0, cw - 1)
        cells = bg[ii, jj].reshape(len(xy), -1, 3)
        return self._markerness_of(colour[:, None, :], cells).min(1) < self.threshold

    def calibrate(self, frame, prepared=None):
        """The auto threshold from one frame: far above the markerness of its skin and texture."""
        if self.st.threshold is not None:
            self.threshold = float(self.st.threshold)
            return self.threshold
        m = (prepared or self.prepare(frame))[0]
        sub = m[::3, ::3].ravel().astype(np.float64)
        med = float(np.median(sub))
        mad = float(np.median(np.abs(sub - med))) * 1.4826
        self.threshold = max(_MIN_THRESHOLD, med + _NOISE_SIGMAS * mad)
        return self.threshold

    # -- blobs

    def detect(self, frame, *, prepared=None, diagnose=False):
        """Detections in one BGR uint8 frame of this detector's size (prepared: prepare(frame), if done)."""
        cv2 = self.cv2
        prepared = prepared or self.prepare(frame)
        if self.threshold is None:
            self.calibrate(frame, prepared)
        m, coarse = prepared
        thr = int(min(254, math.floor(self.threshold)))
        hw = m.shape[:2]
        _t, above = cv2.threshold(m, thr, 1, cv2.THRESH_BINARY, dst=self._buf("above", hw))
        # Each pixel also has to exceed half the strongest markerness within a dot radius of it:
        # a dot's mask is its core whatever its contrast, and a dot that touches a fainter
        # fringe (an edge's halo, uneven shading) comes off it.
        half = cv2.dilate(m, self.peak_kernel, dst=self._buf("half", hw), borderType=cv2.BORDER_REPLICATE)
        np.right_shift(half, 1, out=half)
        mask = cv2.min(above, cv2.compare(m, half, cv2.CMP_GT, dst=half), dst=above)
        info = {
            "peak": int(m.max()) if m.size else 0,
            "threshold": self.threshold,
            "blobs": 0,
            "size_ok": 0,
            "round_ok": 0,
            "not_edge": 0,
        }
        empty = _empty_detections()
        x0, y0, bw, bh = self._boxes(mask)
        info["blobs"] = len(x0)
        idx = np.flatnonzero((bw <= self.max_side) & (bh <= self.max_side) & (bw * bh >= self.min_area))
        if idx.size > _MAX_CANDIDATES:
            # A frame of noise: the largest blobs (dots are the biggest small things).
            idx = idx[np.argsort(-(bw * bh)[idx], kind="stable")[:_MAX_CANDIDATES]]
        if idx.size == 0:
            return (empty, info) if diagnose else empty
        boxes = np.stack([x0[idx], y0[idx], bw[idx], bh[idx]], axis=1).astype(np.int64)
        det, area, colour, uneven = self._measure(frame, mask, boxes)
        size_ok = (area >= self.min_area) & (area <= self.max_area) & (area >= 0.3 * boxes[:, 2] * boxes[:, 3])
        info["size_ok"] = int(size_ok.sum())
        ok = (
            size_ok
            & (det.radius >= _RADIUS_SLACK[0] * self.min_r)
            & (det.radius <= _RADIUS_SLACK[1] * self.max_r)
            & (det.roundness >= self.st.min_roundness)
            & (det.contrast >= 0.5 * self.threshold)
        )
        info["round_ok"] = int(ok.sum())
        ok &= ~uneven
        if ok.any():
            ok[ok] = ~self._edge_veto(det.xy[ok], colour[ok], coarse)
        info["not_edge"] = int(ok.sum())
        out = Detections(det.xy[ok], det.radius[ok], det.roundness[ok], det.contrast[ok])
        return (out, info) if diagnose else out

    def _boxes(self, mask):
        """(x, y, width, height) int arrays of the blobs of a binary mask, from their outer contours.

        Contours are the quickest way to the boxes of a mostly empty mask; RETR_CCOMP keeps every
        outer contour (a dot can sit in the hole of a ring, e.g. a halo around the face).
        """
        cv2 = self.cv2
        contours, hier = cv2.findContours(mask, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
        if not contours:
            z = np.zeros(0, dtype=np.int64)
            return z, z, z, z
        contours = [c for c, h in zip(contours, hier[0]) if h[3] < 0]
        lengths = np.fromiter((len(c) for c in contours), dtype=np.int64, count=len(contours))
        pts = np.concatenate(contours).reshape(-1, 2).astype(np.int64)
        starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
        x0 = np.minimum.reduceat(pts[:, 0], starts)
        y0 = np.minimum.reduceat(pts[:, 1], starts)
        return (
            x0,
            y0,
            np.maximum.reduceat(pts[:, 0], starts) - x0 + 1,
            np.maximum.reduceat(pts[:, 1], starts) - y0 + 1,
        )

    def _measure(self, frame, mask, boxes):
        """Full-resolution centroids of blobs (intensity-weighted moments) and their search-pixel areas.

        boxes: (K, 4) x, y, width, height in search pixels. Each blob gets a square patch of
        the frame; its own mask pixels (the thresholded blob, grown by the anti-aliased rim)
        weigh each pixel by its colour difference from the patch's background, projected on
        the blob's own colour difference (signed, so noise averages out).
        """
        s = self.s
        K = len(boxes)
        bx, by, bw, bh = boxes.T
        pad = s + 1  # the rim below the threshold, and a pixel more
        ring = 2  # background pixels around that
        margin = -(-(pad + ring) // s)  # search pixels around the box: rim plus background
        Sd = int(max(bw.max(), bh.max()) + 2 * margin)
        Sd = min(Sd, self.det_w, self.det_h)
        S = Sd * s
        # Patches inside the searched area (shifted inward at its edges, so every slice is whole).
        px = np.clip(bx + bw // 2 - Sd // 2, 0, self.det_w - Sd)
        py = np.clip(by + bh // 2 - Sd // 2, 0, self.det_h - Sd)
        ox, oy = self.x0 + px * s, self.y0 + py * s
        pix = np.stack([frame[y : y + S, x : x + S] for y, x in zip(oy.tolist(), ox.tolist())])
        mk = np.stack([mask[y : y + Sd, x : x + Sd] for y, x in zip(py.tolist(), px.tolist())]).astype(bool)
        ar_d = np.arange(Sd)
        in_c = (ar_d[None, :] >= (bx - px)[:, None]) & (ar_d[None, :] < (bx - px + bw)[:, None])
        in_r = (ar_d[None, :] >= (by - py)[:, None]) & (ar_d[None, :] < (by - py + bh)[:, None])
        own_d = mk & in_r[:, :, None] & in_c[:, None, :]
        area = own_d.sum(axis=(1, 2)).astype(np.float64)
        other_d = mk & ~own_d
        if s > 1:
            own = np.repeat(np.repeat(own_d, s, axis=1), s, axis=2)
            other = np.repeat(np.repeat(other_d, s, axis=1), s, axis=2)
        else:
            own, other = own_d, other_d
        grown = self._dilate(own, pad) & ~other
        # The background: a band of `ring` pixels around the grown blob (patches are as large as
        # the frame's largest blob; farther pixels may be another feature).
        ar_f = np.arange(S)
        lo_c, hi_c = (bx - px) * s - pad - ring, (bx - px + bw) * s + pad + ring
        lo_r, hi_r = (by - py) * s - pad - ring, (by - py + bh) * s + pad + ring
        band = ((ar_f[None, :] >= lo_r[:, None]) & (ar_f[None, :] < hi_r[:, None]))[:, :, None] & (
            (ar_f[None, :] >= lo_c[:, None]) & (ar_f[None, :] < hi_c[:, None])
        )[:, None, :]
        bgm = band & ~grown & ~other
        f = pix.reshape(K, S * S, 3).astype(np.float32)
        nb = bgm.reshape(K, 1, S * S).sum(-1)
        bg = (bgm.reshape(K, 1, S * S).astype(np.float32) @ f)[:, 0] / np.maximum(nb, 1)
        no = np.maximum(own.reshape(K, -1).sum(-1), 1)
        core = (own.reshape(K, 1, S * S).astype(np.float32) @ f)[:, 0] / no[:, None] - bg
        norm = np.sqrt((core * core).sum(-1))
        u = core / np.maximum(norm, 1e-6)[:, None]
        wfull = (f @ u[:, :, None])[:, :, 0] - (bg * u).sum(-1)[:, None]  # (K, S*S)
        in_own = np.where(own.reshape(K, -1), wfull, -np.inf)
        peak = in_own.argmax(-1)
        contrast = np.maximum(in_own[np.arange(K), peak], 0.0)
        colour = f[np.arange(K), peak].astype(np.float64)  # the blob's strongest pixel (BGR)
        w = (wfull * grown.reshape(K, -1)).reshape(K, S, S)
        m0 = w.sum(axis=(1, 2), dtype=np.float64)
        safe = np.where(m0 > 0, m0, 1.0)
        wx = w.sum(axis=1, dtype=np.float64)  # per column
        wy = w.sum(axis=2, dtype=np.float64)  # per row
        ar = np.arange(S, dtype=np.float64)
        mx = wx @ ar / safe
        my = wy @ ar / safe
        dx = ar[None, :] - mx[:, None]
        dy = ar[None, :] - my[:, None]
        mxx = (wx * dx * dx).sum(1) / safe
        myy = (wy * dy * dy).sum(1) / safe
        mxy = np.einsum("kij,ki,kj->k", w, dy.astype(np.float32), dx.astype(np.float32)) / safe
        half_tr = 0.5 * (mxx + myy)
        disc = np.sqrt(np.maximum((0.5 * (mxx - myy)) ** 2 + mxy * mxy, 0.0))
        l1, l2 = half_tr + disc, half_tr - disc
        roundness = np.sqrt(np.clip(l2, 0.0, None) / np.where(l1 > 0, l1, 1.0))
        radius = np.sqrt(np.maximum(m0, 0.0) / (math.pi * np.maximum(contrast, 1e-9)))
        xy = np.stack([ox + mx, oy + my], axis=1)
        # How uneven the background right around the blob is, for its contrast: skin is even, the
        # inside of a larger feature (lips, an eye) the blob is a bit of is not.
        # Robust (median): a sliver of a neighbouring feature at the patch's edge does not count.
        # The median of |w| over the band is above u * contrast exactly when more than half the
        # band is: a count, no sort.
        above = (np.abs(wfull) > (_MAX_UNEVEN / 1.4826) * contrast[:, None]) & bgm.reshape(K, -1)
        uneven = above.sum(-1) * 2 > nb[:, 0]
        bad = ~(m0 > 0) | ~(nb[:, 0] > 0) | ~np.isfinite(xy).all(axis=1)
        contrast = np.where(bad, 0.0, contrast)
        return Detections(xy, radius, roundness, contrast), area, colour, uneven

    def _dilate(self, mask, r):
        """Square dilation of each (S, S) patch of a (K, S, S) stack by r pixels."""
        if r <= 0:
            return mask
        cv2 = self.cv2
        K, S, _ = mask.shape
        # The patches one under another with r empty rows between, so none grows into the next.
        tall = np.zeros((K, S + r, S), dtype=np.uint8)
        tall[:, :S] = mask
        out = cv2.dilate(tall.reshape(K * (S + r), S), np.ones((2 * r + 1, 2 * r + 1), np.uint8))
        return out.reshape(K, S + r, S)[:, :S].astype(bool)


def detect_markers(image, **options) -> np.ndarray:
    """The dot centres of one image (BGR uint8 as OpenCV reads it, or grey), as (K, 2) pixels y up.

    options: color, min_radius, max_radius, threshold, roi, scale, min_roundness
    (see extract_track). Order: reading order (top to bottom, left to right).
    """
    img = _as_bgr(image)
    h, w = img.shape[:2]
    det = _Detector(DetectSettings.make(**options), w, h).detect(img)
    return _to_track_xy(det.xy[reading_order(det.xy)], h)


def _as_bgr(image):
    a = np.asarray(image)
    if a.ndim == 2:
        a = np.repeat(a[:, :, None], 3, axis=2)
    if a.ndim != 3 or a.shape[2] not in (3, 4):
        raise OptionError(f"an image is (height, width[, 3]) BGR, got shape {a.shape}")
    if a.dtype != np.uint8:
        raise OptionError(f"an image is uint8 (as OpenCV reads it), got {a.dtype}")
    return np.ascontiguousarray(a[:, :, :3])


def _to_track_xy(xy, height):
    """OpenCV pixels (centres at whole numbers, y down) -> Track pixels (y up, pixel spans [i, i+1))."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    return np.stack([xy[:, 0] + 0.5, height - (xy[:, 1] + 0.5)], axis=1)


# ---------------------------------------------------------------- frames

_SEQ_RE = re.compile(r"^(.*?)(\d+)$")


def image_sequence(path) -> list:
    """The files of the image sequence that ``path`` (one of its numbered files) starts:
    same prefix, digit count and extension, consecutive numbers from path's on. [path] if unnumbered."""
    path = os.fspath(path)
    folder, base = os.path.split(path)
    stem, ext = os.path.splitext(base)
    m = _SEQ_RE.match(stem)
    if m is None:
        return [path]
    prefix, digits = m.group(1), m.group(2)
    start, width = int(digits), len(digits)
    try:
        names = os.listdir(folder or ".")
    except OSError:
        return [path]
    numbers = set()
    pat = re.compile(re.escape(prefix) + rf"(\d{{{width}}})" + re.escape(ext) + "$")
    for n in names:
        mm = pat.match(n)
        if mm:
            numbers.add(int(mm.group(1)))
    out = []
    k = start
    while k in numbers:
        out.append(os.path.join(folder, f"{prefix}{k:0{width}d}{ext}"))
        k += 1
    return out or [path]


class _EndOfFrames:
    pass


class _Failure:
    def __init__(self, exc):
        self.exc = exc


def _gray_to_bgr(frame):
    return np.ascontiguousarray(np.repeat(frame[:, :, None], 3, axis=2))


class _Prefetch:
    """Frames decoded on a background thread (OpenCV releases the GIL while it works), with
    ``work`` (the per-pixel half of the dot search) done there too: decoding and searching the
    next frames overlaps measuring and tracking the dots of this one."""

    def __init__(self, read, close, depth=4):
        self._read, self._close = read, close
        # Applied to each frame on the thread once set: (frame) -> anything, handed out with it.
        self.work = None
        self._q = queue.Queue(depth)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="facelbs-video-decode", daemon=True)
        self._thread.start()

    def _put(self, item):
        while not self._stop.is_set():
            try:
                self._q.put(item, timeout=0.05)
                return True
            except queue.Full:
                continue
        return False

    def _run(self):
        try:
            while not self._stop.is_set():
                frame = self._read()
                if frame is None:
                    self._put(_EndOfFrames)
                    return
                if frame.ndim == 2:
                    frame = _gray_to_bgr(frame)
                work = self.work
                if not self._put((frame, work(frame) if work is not None else None)):
                    return
        except BaseException as e:  # noqa: BLE001 - handed to the reading thread
            self._put(_Failure(e))

    def get(self):
        """(frame, work(frame) or None), or None at the end."""
        item = self._q.get()
        if item is _EndOfFrames:
            self._q.put(_EndOfFrames)  # later calls see the end too
            return None
        if isinstance(item, _Failure):
            raise item.exc
        return item

    def close(self):
        self._stop.set()
        try:
            while True:
                self._q.get_nowait()
        except queue.Empty:
            pass
        self._thread.join(timeout=5.0)
        if not self._thread.is_alive():  # never release a capture a stuck decode still uses
            self._close()


class _CapturedStderr:
    """Collect what native code (OpenCV, FFmpeg) prints on stderr meanwhile, so a failed open
    can say why without its log lines in the user's console. A no-op where fd 2 cannot be swapped."""

    def __enter__(self):
        self.text = ""
        self._saved = None
        try:
            import tempfile

            self._tmp = tempfile.TemporaryFile()
            self._saved = os.dup(2)
            os.dup2(self._tmp.fileno(), 2)
        except (OSError, ValueError):
            self._saved = None
        return self

    def __exit__(self, *exc):
        if self._saved is not None:
            try:
                os.dup2(self._saved, 2)
                os.close(self._saved)
                self._tmp.seek(0)
                self.text = self._tmp.read(65536).decode("utf-8", "replace")
            except OSError:
                pass
            finally:
                self._tmp.close()
        return False


def _container_codec(path) -> str:
    """The video codec's four-character code as the container states it (AVI 'strh', MP4/MOV 'stsd'),
    from the file's first and last MiB; '' if not found."""
    try:
        size = os.path.getsize(path)
        with open(path, "rb") as fh:
            data = fh.read(1 << 20)
            if size > 2 << 20:
                fh.seek(size - (1 << 20))
                data += fh.read()
    except OSError:
        return ""
    at = data.find(b"strh")
    if at >= 0 and data[at + 8 : at + 12] == b"vids":
        code = data[at + 12 : at + 16]  # chunk id, size, stream type, handler
    else:
        at = data.find(b"stsd")
        if at < 0:
            return ""
        code = data[at + 16 : at + 20]  # box header, version/flags, entry count, entry size, format
    text = code.decode("latin-1")
    return text.strip("\x00 ") if all(32 <= b < 127 for b in code) else ""


class _Source:
    """Frames of a video or an image sequence: size, rate, frame count (an estimate for videos)."""

    def __init__(self, path, default_rate=None):
        cv2 = _cv2()
        self.path = os.fspath(path)
        read_bytes(self.path, 1)  # missing file, folder, no permission: FaceLBSError
        self.warnings = []
        self.first_number = 1
        ext = os.path.splitext(self.path)[1].lower()
        head = read_bytes(self.path, 64)
        if ext in IMAGE_EXTENSIONS or image_magic(head):
            self._open_sequence(cv2, default_rate)
        else:
            self._open_video(cv2, default_rate)

    # image sequences

    def _open_sequence(self, cv2, default_rate):
        self.kind = "image sequence"
        self.files = image_sequence(self.path)
        first = self._imread(cv2, self.files[0])
        self.height, self.width = first.shape[:2]
        self.n_frames = len(self.files)
        m = _SEQ_RE.match(os.path.splitext(os.path.basename(self.files[0]))[0])
        self.first_number = int(m.group(2)) if m else 1
        self.rate, w = fallback_rate(default_rate, "an image sequence has no frame rate")
        self.rate_from_file = False
        self.warnings.append(w)
        self._pending = first
        self._k = 0

        def read():
            if self._pending is not None:
                f, self._pending = self._pending, None
                self._k = 1
                return f
            if self._k >= len(self.files):
                return None
            f = self._imread(cv2, self.files[self._k])
            if f.shape[:2] != (self.height, self.width):
                raise TrackFormatError(
                    f"image {os.path.basename(self.files[self._k])} is "
                    f"{f.shape[1]}x{f.shape[0]}, the sequence's first "
                    f"{self.width}x{self.height}",
                    path=self.path,
                    frame=self._k,
                )
            self._k += 1
            return f

        self._frames = _Prefetch(read, lambda: None)

    def _imread(self, cv2, file):
        try:
            data = np.fromfile(file, dtype=np.uint8)  # np.fromfile: non-ASCII paths work on every OS
        except OSError as e:
            raise FaceLBSError(f"cannot read {file}: {e.strerror or e}", path=file) from None
        img = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
        if img is None:
            what = describe_head(data[:64].tobytes()) if data.size else "an empty file"
            raise TrackFormatError(f"{what} that OpenCV cannot decode (damaged, or a kind it does not read)", path=file)
        return img

    # videos

    def _open_video(self, cv2, default_rate):
        self.kind = "video"
        with _CapturedStderr() as log:
            # One FFmpeg thread: the prefetch thread (decoding, then the per-pixel search) and the
            # main thread (blobs, tracking) already keep two cores busy.
            cap = cv2.VideoCapture(self.path, cv2.CAP_FFMPEG, [cv2.CAP_PROP_N_THREADS, 1])
            opened = cap.isOpened()
            ok, first = cap.read() if opened else (False, None)
        codec = _container_codec(self.path)
        if opened and not codec:
            fourcc = int(cap.get(cv2.CAP_PROP_FOURCC) or 0)
            codec = bytes((fourcc >> (8 * i)) & 0xFF for i in range(4)).decode("latin-1").strip("\x00 ")
        named = f" ({codec!r})" if codec and codec.isprintable() else ""
        fix = "convert it to H.264 MP4 or to an image sequence"
        said = log.text.lower()
        if not opened or not ok or first is None:
            cap.release()
            head = read_bytes(self.path, 512)
            if "could not find decoder" in said or "unsupported codec" in said:
                why = f"its codec{named} is not one OpenCV's FFmpeg can decode ({fix})"
            elif video_magic(head):
                why = (
                    f"the file is damaged or incomplete (a recording cut off?), or its codec{named} is not one "
                    f"OpenCV's FFmpeg can decode ({fix} if it plays elsewhere)"
                )
            else:
                why = f"it is not a video file OpenCV's FFmpeg knows; it looks like {describe_head(head)}"
            raise TrackFormatError(f"OpenCV cannot read this video: {why}", path=self.path)
        self.codec = codec
        self.height, self.width = first.shape[:2]
        n = cap.get(cv2.CAP_PROP_FRAME_COUNT)
        self.n_frames = int(n) if n and math.isfinite(n) and n > 0 else None
        fps = cap.get(cv2.CAP_PROP_FPS)
        if fps and math.isfinite(fps) and 0 < fps <= 10000:
            self.rate, self.rate_from_file = snap_rate(float(fps)), True
        else:
            self.rate, w = fallback_rate(default_rate, "the video does not say its frame rate")
            self.rate_from_file = False
            self.warnings.append(w)
        pending = [first]

        def read():
            if pending:
                return pending.pop()
            ok, f = cap.read()
            return f if ok else None

        self._frames = _Prefetch(read, cap.release)

    def next_frame(self):
        """(the next BGR uint8 frame, what the decoding thread's work made of it or None), or None at the end."""
        return self._frames.get()

    def set_work(self, work):
        """work(frame) is done on the decoding thread for the frames it decodes from now on."""
        self._frames.work = work

    def close(self):
        self._frames.close()


# ---------------------------------------------------------------- tracking

BIG = 1e18


def _assign(pred, det, gate):
    """Detection index per predicted point (-1: none within its gate), by optimal assignment.

    A dummy 'no detection' per point, at the cost of its gate squared, means no point takes a
    detection farther than its gate, and the total squared distance is the least possible.
    """
    from scipy.optimize import linear_sum_assignment

    A, K = len(pred), len(det)
    out = np.full(A, -1, dtype=np.int64)
    if A == 0 or K == 0:
        return out
    d2 = ((pred[:, None, :] - det[None, :, :]) ** 2).sum(-1)
    g2 = gate * gate
    far = ~(d2 <= g2[:, None])
    cost = np.full((A, K + A), BIG)
    cost[:, :K] = np.where(far, BIG, d2)
    cost[np.arange(A), K + np.arange(A)] = g2
    r, c = linear_sum_assignment(cost)
    real = c < K
    real[real] &= ~far[r[real], c[real]]
    out[r[real]] = c[real]
    return out


def _global_shift(pred, det, gate, lost):
    """A translation of all predictions that brings more of them within their gate of a detection
    than the predictions themselves, or None.

    For a jump of the whole face (the first frames of a fast move, a camera bump): matched to the
    nearest dots, a near-regular layout then trades identities with its neighbours as a block, and
    only the markers at its edge find nothing. Each detection minus the prediction of such a
    marker is a candidate shift.
    """
    cand = (det[None, :, :] - pred[lost][:, None, :]).reshape(-1, 2)
    g2 = (gate * gate)[None, :]
    best, best_n = None, 0
    for i in range(0, len(cand), 64):
        c = cand[i : i + 64]
        moved = pred[None, :, :] + c[:, None, :]  # (C, A, 2)
        d2 = ((moved[:, :, None, :] - det[None, None, :, :]) ** 2).sum(-1).min(-1)  # (C, A)
        n = (d2 <= g2).sum(1)
        j = int(np.argmax(n))
        if n[j] > best_n:
            best_n, best = int(n[j]), c[j]
    return best, best_n


def _neighbour_prediction(last, seen_pos, cur, nbrs):
    """Where each marker's neighbours' rigid motion puts it.

    last (N, 2): each marker's last known position; seen_pos (N, k, 2): its neighbours'
    positions on the frame it was last seen; cur (N, 2): every marker's position now (NaN: not
    matched). A similarity per marker from its neighbours then to now (translation if only one
    neighbour is usable). NaN where none is.
    """
    from ..transforms import fit_similarity_2d_batch

    dst = cur[nbrs]  # (N, k, 2)
    w = (np.isfinite(seen_pos).all(-1) & np.isfinite(dst).all(-1)).astype(np.float64)
    src0 = np.where(w[..., None] > 0, seen_pos, 0.0)
    dst0 = np.where(w[..., None] > 0, dst, 0.0)
    n = w.sum(-1)
    out = np.full_like(last, np.nan)
    if not n.any():
        return out
    s, R, t, ok = fit_similarity_2d_batch(src0, dst0, w)
    sim = s[:, None] * np.einsum("nab,nb->na", R, last) + t
    # A scale far from 1 between consecutive frames is a bad fit (two neighbours close together).
    good = (n >= 2) & ok & (s > 0.5) & (s < 2.0)
    out[good] = sim[good]
    one = (n >= 1) & ~good
    if one.any():
        shift = ((dst0 - src0) * w[..., None]).sum(1) / np.maximum(n, 1)[:, None]
        out[one] = last[one] + shift[one]
    return out


def track_detections(frames, neutral=0, *, gate=None, gate_fraction=0.5, reacquire_fraction=1.0, neighbours=6):
    """Follow the markers of frame ``neutral`` through a take of per-frame detections.

    frames: a list of (K_t, 2) arrays of dot centres (any pixel convention). Returns (F, N, 2)
    with N = len(frames[neutral]), column j the marker found at frames[neutral][j]; NaN where a
    marker was not found. gate: the farthest a marker may be from its prediction (pixels; default
    ``gate_fraction`` of its distance to its nearest neighbour on the neutral frame);
    reacquire_fraction: the same for a marker lost and found again by its neighbours' motion.
    """
    F = len(frames)
    ref = np.asarray(frames[neutral], dtype=np.float64).reshape(-1, 2)
    N = len(ref)
    pos = np.full((F, N, 2), np.nan)
    if N == 0:
        return pos
    pos[neutral] = ref
    if N > 1:
        d = np.sqrt(((ref[:, None] - ref[None]) ** 2).sum(-1))
        np.fill_diagonal(d, np.inf)
        nn = d.min(1)
        k = min(neighbours, N - 1)
        nbrs = np.argsort(d, axis=1, kind="stable")[:, :k]
    else:
        nn = np.full(1, np.inf)
        nbrs = np.zeros((1, 0), dtype=np.int64)
    if gate is not None:
        g = np.full(N, float(gate))
        g2 = np.full(N, 2.0 * float(gate))
    else:
        spread = float(np.ptp(ref, axis=0).max()) if N > 1 else 100.0
        nn = np.where(np.isfinite(nn), nn, max(spread, 20.0))
        g = np.maximum(gate_fraction * nn, 1.5)
        g2 = np.maximum(reacquire_fraction * nn, g)
    for order in (range(neutral + 1, F), range(neutral - 1, -1, -1)):
        _track_run(frames, pos, order, neutral, g, g2, nbrs)
    return pos


def _track_run(frames, pos, order, neutral, g, g2, nbrs):
    N = pos.shape[1]
    last = pos[neutral].copy()
    seen_at = np.full(N, neutral, dtype=np.int64)
    vel = np.zeros((N, 2))
    prev = neutral
    idx = np.arange(N)
    for t in order:
        det = np.asarray(frames[t], dtype=np.float64).reshape(-1, 2)
        K = len(det)
        match = np.full(N, -1, dtype=np.int64)
        active = seen_at == prev
        if K:
            a = np.flatnonzero(active)
            if a.size:
                pred = last[a] + vel[a]
                m = _assign(pred, det, g[a])
                if a.size >= 3 and (m < 0).any():
                    shift, n = _global_shift(pred, det, g[a], m < 0)
                    if n > (m >= 0).sum():
                        m2 = _assign(pred + shift, det, g[a])
                        if (m2 >= 0).sum() > (m >= 0).sum():
                            m = m2
                match[a] = m
            cur = np.where((match >= 0)[:, None], det[np.maximum(match, 0)], np.nan)
            # Every marker found, each well inside its gate: nothing to check (most frames).
            sure = bool(
                active.all() and (match >= 0).all() and (np.linalg.norm(cur - (last + vel), axis=1) < 0.25 * g).all()
            )
            if sure:
                npred = cur
            elif nbrs.shape[1]:
                seen_pos = pos[seen_at[:, None], nbrs]  # (N, k, 2)
                npred = _neighbour_prediction(last, seen_pos, cur, nbrs)
                # Rigid-motion check: a match far from where the neighbours put the marker is
                # another dot (the marker's own is hidden and something else showed up).
                off = np.linalg.norm(cur - npred, axis=1)
                bad = (match >= 0) & np.isfinite(off) & (off > g2)
                match[bad] = -1
            else:
                npred = np.full((N, 2), np.nan)
            lost = np.flatnonzero(match < 0)
            if lost.size and not sure:
                free = np.setdiff1d(np.arange(K), match[match >= 0], assume_unique=False)
                if free.size:
                    p2 = np.where(np.isfinite(npred[lost]), npred[lost], last[lost])
                    m2 = _assign(p2, det[free], g2[lost])
                    hit = m2 >= 0
                    match[lost[hit]] = free[m2[hit]]
        found = np.flatnonzero(match >= 0)
        if found.size:
            new = det[match[found]]
            steady = seen_at[found] == prev
            v = np.zeros((found.size, 2))
            v[steady] = new[steady] - last[found[steady]]
            if (~steady).any() and steady.any():
                # Found again: move on with the face's mean motion, not from a standstill.
                v[~steady] = v[steady].mean(0)
            vel[found] = v
            last[found] = new
            seen_at[found] = t
            pos[t, found] = new
        gone = np.setdiff1d(idx, found)
        vel[gone] = 0.0
        prev = t


# ---------------------------------------------------------------- names


def reading_order(xy) -> np.ndarray:
    """Indices of points (x right, y DOWN) in reading order: rows top to bottom, each left to right.

    A row is the points within half the median nearest-neighbour distance below its first point.
    """
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    n = len(xy)
    if n < 2:
        return np.arange(n)
    d = np.sqrt(((xy[:, None] - xy[None]) ** 2).sum(-1))
    np.fill_diagonal(d, np.inf)
    tol = 0.5 * float(np.median(d.min(1)))
    by_y = np.argsort(xy[:, 1], kind="stable")
    rows, row, top = [], [], None
    for i in by_y:
        if row and xy[i, 1] - top > tol:
            rows.append(row)
            row = []
        if not row:
            top = xy[i, 1]
        row.append(i)
    rows.append(row)
    return np.array([i for r in rows for i in sorted(r, key=lambda i: (xy[i, 0], xy[i, 1]))], dtype=np.int64)


def layout_points(layout) -> tuple:
    """(names, (M, 2) positions, x right and y UP) of a layout.

    layout: a dict {name: (x, y)}, a list of (name, (x, y)) or (name, x, y), the name of one of
    sample.LAYOUTS ('HUMAN', 'SUZANNE': the 33-marker face), or of a mapping preset whose
    feature points are those 33 (e.g. 'optitrack_face_33': the preset's marker names, at the
    HUMAN positions). Positions are the neutral face as the camera sees it, in any scale
    and offset: x to the image's right (the actor's left), y up.
    """
    from . import sample

    if isinstance(layout, str):
        key = layout.strip()
        if key.upper() in sample.LAYOUTS:
            pts = sample.LAYOUTS[key.upper()]
            return list(pts), np.array([pts[n] for n in pts], dtype=np.float64)
        from . import mapping

        doc = mapping.load_preset(key)
        human = sample.LAYOUTS["HUMAN"]
        m = mapping.mapping_of(doc)
        missing = [t for t in m.values() if t not in human]
        if missing:
            raise FaceLBSError(
                f"mapping preset {key!r} has no 2D positions for {missing[0]!r} (only the "
                f"33-marker face's are known): give layout as (name, (x, y)) pairs"
            )
        names = list(m)
        return names, np.array([human[m[n]] for n in names], dtype=np.float64)
    items = list(layout.items()) if isinstance(layout, dict) else list(layout)
    names, pts = [], []
    for it in items:
        try:
            if len(it) == 2:
                name, (x, y) = it
            else:
                name, x, y = it
            x, y = float(x), float(y)
        except (TypeError, ValueError):
            raise OptionError(f"a layout entry is (name, (x, y)) or (name, x, y), got {it!r}") from None
        if not isinstance(name, str) or not name.strip() or not (math.isfinite(x) and math.isfinite(y)):
            raise OptionError(f"a layout entry needs a non-empty name and finite x, y, got {it!r}")
        names.append(name)
        pts.append((x, y))
    if len(set(names)) != len(names):
        dup = next(n for i, n in enumerate(names) if n in names[:i])
        raise OptionError(f"the layout names {dup!r} twice")
    if len(names) < 2:
        raise OptionError("a layout needs at least 2 points")
    return names, np.array(pts, dtype=np.float64)


def match_layout(xy_up, layout_xy, *, iterations=30):
    """Layout index for each point (-1: none), points (K, 2) and layout (M, 2) both y up.

    Both sets are centred on their medians and scaled by their median radius (a stray point or
    a missing one barely moves them); then, repeatedly, an optimal assignment in which a layout
    point may also stay unpaired (at the cost of half its spacing to its nearest neighbour,
    squared, so a missing dot does not push its neighbours along), and the similarity fitted to
    the pairs, until the assignment stays.
    """
    from scipy.optimize import linear_sum_assignment

    from ..transforms import fit_similarity_2d

    P = np.asarray(xy_up, dtype=np.float64)
    L = np.asarray(layout_xy, dtype=np.float64)
    K, M = len(P), len(L)

    def norm(a):
        c = a - np.median(a, axis=0)
        return c / max(float(np.median(np.sqrt((c * c).sum(1)))), 1e-12)

    Pn = norm(P)
    T = norm(L)
    pairs = None
    for it in range(iterations):
        dl = np.sqrt(((T[:, None] - T[None]) ** 2).sum(-1))
        np.fill_diagonal(dl, np.inf)
        tol = (1.0 if it < 3 else 0.5) * dl.min(1)  # looser while the fit is rough
        d2 = ((T[:, None] - Pn[None]) ** 2).sum(-1)
        cost = np.full((M, K + M), 1e18)
        cost[:, :K] = np.where(d2 <= (tol * tol)[:, None], d2, 1e18)
        cost[np.arange(M), K + np.arange(M)] = tol * tol
        r, c = linear_sum_assignment(cost)
        real = c < K
        r, c = r[real], c[real]
        new = (tuple(r.tolist()), tuple(c.tolist()))
        if new == pairs and it >= 3:
            break
        pairs = new
        if len(r) >= 2:
            T = fit_similarity_2d(L[r], Pn[c]).apply(L)
    out = np.full(K, -1, dtype=np.int64)
    r, c = np.array(pairs[0], dtype=np.int64), np.array(pairs[1], dtype=np.int64)
    out[c] = r
    return out


def _names_for(neutral_up, neutral_cv, layout):
    """(order of the neutral markers, their names, warnings)."""
    n = len(neutral_cv)
    width = max(2, len(str(n)))
    auto = [f"M{i + 1:0{width}d}" for i in range(n)]
    order = reading_order(neutral_cv)
    if layout is None:
        return order, auto, []
    names, pts = layout_points(layout)
    which = match_layout(neutral_up, pts)
    warnings = []
    named = [(which[j], j) for j in range(n) if which[j] >= 0]
    named.sort()
    rest = [j for j in order if which[j] < 0]
    taken = {names[i] for i, _ in named}
    spare = iter(m for m in auto if m not in taken)
    out_order = [j for _, j in named] + rest
    out_names = [names[i] for i, _ in named] + [next(spare) for _ in rest]
    if rest:
        warnings.append(
            f"{len(rest)} marker(s) on the neutral frame match no layout point: named "
            f"{', '.join(out_names[len(named) :])}"
        )
    unused = [names[i] for i in range(len(names)) if i not in {i for i, _ in named}]
    if unused:
        shown = ", ".join(unused[:8]) + (", ..." if len(unused) > 8 else "")
        warnings.append(f"{len(unused)} layout point(s) have no marker on the neutral frame: {shown}")
    return np.array(out_order, dtype=np.int64), out_names, warnings


# ---------------------------------------------------------------- extraction


@dataclass
class _Options:
    neutral_frame: int
    layout: object
    gate: float | None
    settings: DetectSettings


def _extract_options(neutral_frame=0, layout=None, gate=None, **detect) -> _Options:
    if isinstance(neutral_frame, bool) or not isinstance(neutral_frame, (int, np.integer)) or neutral_frame < 0:
        raise OptionError(f"neutral_frame must be a whole number >= 0, got {neutral_frame!r}")
    if gate is not None:
        gate = _positive(gate, "gate")
    if layout is not None:
        layout_points(layout)  # checked now, not after the whole video
    try:
        settings = DetectSettings.make(**detect)
    except TypeError as e:
        raise OptionError(f"unknown video option: {e}") from None
    return _Options(int(neutral_frame), layout, gate, settings)


class MarkerExtraction:
    """extract_track in steps, for a caller that must stay responsive (a modal operator).

        ex = MarkerExtraction("take.mp4", color="green")
        while ex.step():              # a few frames per call
            ui.progress(ex.fraction)
        track = ex.result()           # tracking and naming; FaceLBSError if no markers
        ex.close()                    # (also on cancel; or use it as a context manager)

    Options as extract_track. Opening it reads the first frame (FaceLBSError for a file
    that is not a readable video or image sequence).
    """

    def __init__(self, path, *, default_rate=None, **options):
        self.path = os.fspath(path)
        self.options = _extract_options(**options)
        self._source = None
        self._cv2 = _cv2()
        try:
            self._source = _Source(self.path, default_rate)
            src = self._source
            self.width, self.height = src.width, src.height
            self._detector = _Detector(self.options.settings, src.width, src.height, path=self.path)
            size = (src.height, src.width)
            prepare = self._detector.prepare
            # The per-pixel half of the search runs on the decoding thread, beside this one.
            src.set_work(lambda f: prepare(f) if f.shape[:2] == size else None)
        except Exception:
            self.close()
            raise
        self._dets = []
        self._info = None
        self._done = False
        self._result = None

    # -- properties

    @property
    def rate(self) -> float:
        return self._source.rate

    @property
    def frames_read(self) -> int:
        return len(self._dets)

    @property
    def n_frames(self):
        """Frames in the take: exact for image sequences and once done, the header's estimate before."""
        return len(self._dets) if self._done else self._source.n_frames

    @property
    def fraction(self) -> float:
        """Progress 0..1 (detection is nearly all the work)."""
        if self._result is not None:
            return 1.0
        if self._done:
            return 0.99
        n = self._source.n_frames
        return 0.0 if not n else min(0.98, len(self._dets) / n)

    @property
    def done(self) -> bool:
        return self._done

    # -- work

    def step(self, max_frames=16, max_seconds=None) -> bool:
        """Read and search up to max_frames frames (or for about max_seconds); False when all are read."""
        if self._done:
            return False
        cv2 = self._cv2
        t0 = time.perf_counter()
        threads = cv2.getNumThreads()
        # One core decodes (the prefetch thread); OpenCV's own pool would fight it for the other.
        cv2.setNumThreads(1)
        try:
            for _ in range(max(1, int(max_frames))):
                item = self._source.next_frame()
                if item is None:
                    self._done = True
                    break
                frame, prepared = item
                if frame.shape[:2] != (self.height, self.width):
                    raise TrackFormatError(
                        f"frame is {frame.shape[1]}x{frame.shape[0]}, the first {self.width}x{self.height}",
                        path=self.path,
                        frame=len(self._dets),
                    )
                k = len(self._dets)
                det, info = self._detector.detect(frame, prepared=prepared, diagnose=True)
                if k == self.options.neutral_frame:
                    self._info = info
                self._dets.append(det)
                if max_seconds is not None and time.perf_counter() - t0 >= max_seconds:
                    break
        except cv2.error as e:
            raise TrackFormatError(
                f"OpenCV failed on the frame: {str(e).strip().splitlines()[-1]}", path=self.path, frame=len(self._dets)
            ) from None
        finally:
            cv2.setNumThreads(threads)
        return not self._done

    def result(self) -> Track:
        """The Track (after step() returned False). Raises FaceLBSError when the neutral frame has no markers."""
        while self.step(256):
            pass
        if self._result is not None:
            return self._result
        opt = self.options
        dets = self._dets
        F = len(dets)
        src = self._source
        if opt.neutral_frame >= F:
            raise FaceLBSError(
                f"the neutral frame index {opt.neutral_frame} is past the end of the take ({F} frames)", path=self.path
            )
        ref = dets[opt.neutral_frame]
        if len(ref) == 0:
            raise FaceLBSError(self._no_markers_message(), path=self.path, frame=opt.neutral_frame)
        xy_cv = track_detections([d.xy for d in dets], opt.neutral_frame, gate=opt.gate)
        order, names, warnings = _names_for(_to_track_xy(ref.xy, self.height), ref.xy, opt.layout)
        xy_cv = xy_cv[:, order]
        pos = np.stack([xy_cv[..., 0] + 0.5, self.height - (xy_cv[..., 1] + 0.5)], axis=-1)
        notes = [
            f"markers found in the video: positions are pixels of the {self.width}x{self.height} frame, "
            f"y up from the bottom edge (Blender's movie-clip convention)",
            f"{len(names)} markers on the neutral frame (index {opt.neutral_frame}); dot threshold "
            f"{self._detector.threshold:.0f}",
        ]
        notes += src.warnings + warnings
        gaps = np.isnan(pos[..., 0])
        if gaps.any():
            per = gaps.sum(0)
            worst = np.argsort(-per, kind="stable")[:5]
            notes.append(
                f"{100 * gaps.mean():.1f}% gaps (blinks, occlusions, dots not found); most in "
                + ", ".join(f"{names[j]} ({int(per[j])} frame{'s' if per[j] != 1 else ''})" for j in worst if per[j])
            )
        if src.kind == "video" and src.n_frames and abs(src.n_frames - F) > 1:
            notes.append(f"the video holds {F} frames, its header said {src.n_frames}")
        self._result = Track(
            names=list(names),
            positions=pos,
            rate=float(src.rate),
            first_frame=int(src.first_number),
            units="px",
            up_axis="Y",
            source=self.path,
            rate_from_file=bool(src.rate_from_file),
            warnings=notes,
            format=FORMAT,
        )
        return self._result

    def _no_markers_message(self) -> str:
        info = self._info or {}
        st = self.options.settings
        d = self._detector
        what = {"auto": "bright or coloured", "bright": "bright", "dark": "dark", "color": "coloured"}[st.mode]
        msg = (
            f"no marker dots found on the neutral frame ({what} dots of radius "
            f"{d.min_r:g}-{d.max_r:g} px, threshold {d.threshold:.0f}"
        )
        peak = info.get("peak")
        if peak is not None:
            msg += f"; the strongest spot reaches {peak}"
        msg += ")"
        blobs, size_ok, round_ok = info.get("blobs", 0), info.get("size_ok", 0), info.get("round_ok", 0)
        if blobs and not size_ok:
            msg += f": {blobs} spot(s) stand out but none is dot-sized (set min_radius / max_radius)"
        elif size_ok and not round_ok:
            msg += f": {size_ok} dot-sized spot(s) but none round enough or of the right size once measured"
        hints = []
        if peak is not None and peak < d.threshold:
            hints.append(f"a lower threshold (e.g. threshold={max(1, int(peak * 0.6))})")
        hints.append("the dots' colour (color='white', 'green', 'blue', 'yellow', 'dark' or an (r, g, b))")
        hints.append("a region of interest around the face (roi=(x, y, width, height))")
        return msg + ". Try " + ", ".join(hints)

    def close(self):
        if self._source is not None:
            self._source.close()
            self._source_closed = True

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


def extract_track(
    path,
    *,
    progress=None,
    default_rate=None,
    neutral_frame=0,
    layout=None,
    gate=None,
    color="auto",
    min_radius=2.0,
    max_radius=None,
    threshold=None,
    roi=None,
    scale="auto",
    min_roundness=0.45,
) -> Track:
    """The face markers of a video or image sequence as a 2D Track (pixels, y up; see the module notes).

    progress: called with the fraction done (0..1) every few frames; returning False cancels
    (ExtractionCancelled, a FaceLBSError). default_rate: fps for an image sequence (and a video
    that does not say), 24 if None.
    neutral_frame: index (from 0) of the frame whose dots are the markers; layout: names them
    (see layout_points), else M01, M02, ... in reading order. gate: how far (px) a marker may move
    from its predicted position between frames (default: half its distance to its nearest
    neighbour on the neutral frame; a marker lost and found again by its neighbours' motion may be
    up to that whole distance, or 2 * gate, away).
    Detection: color 'auto' (bright or coloured dots), 'bright', 'dark', a name in COLORS or
    (r, g, b); min_radius / max_radius: dot radius in px (max default: 2% of the frame's
    shorter side, at least 6); threshold: markerness (0-255) a dot must exceed (default:
    from the first frame's noise, at least 20); roi: (x, y, width, height) pixels from the
    top-left corner; scale: search at 1/1, 1/2 or 1/4 resolution ('auto': the coarsest that
    keeps min_radius a pixel and 360 rows); min_roundness: minor/major axis ratio (0..1).
    Raises FaceLBSError (TrackFormatError) for a file that cannot be read or decoded and
    for a neutral frame without dots (saying what to adjust).
    """
    with MarkerExtraction(
        path,
        default_rate=default_rate,
        neutral_frame=neutral_frame,
        layout=layout,
        gate=gate,
        color=color,
        min_radius=min_radius,
        max_radius=max_radius,
        threshold=threshold,
        roi=roi,
        scale=scale,
        min_roundness=min_roundness,
    ) as ex:
        while ex.step(16):
            if progress is not None and progress(ex.fraction) is False:
                raise ExtractionCancelled("cancelled", path=path)
        track = ex.result()
    if progress is not None:
        progress(1.0)
    return track
