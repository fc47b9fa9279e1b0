"""Dots in one image. A dot is a small round blob that differs from the skin around it: the skin is
a coarse median of the frame (shading and any skin tone drop out), blobs are found at reduced
resolution, and each is measured on the full frame (sub-pixel centre, radius, roundness, contrast).
``color='auto'`` takes dots brighter than the skin or of another colour (darker spots: pupils,
nostrils, brows are ignored); 'bright', 'dark' or a colour narrow it down. Blobs of the wrong size,
shape or surroundings (an edge's fringe, the inside of the lips) are not dots. Limits: dots that
touch merge and are dropped; a dot of the backdrop's colour at the face's outline passes for its fringe.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import numpy as np

from ...errors import FaceLBSError
from ..readers.common import OptionError
from .naming import reading_order
from .opencv import load_cv2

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
        min_radius = positive_number(min_radius, "min_radius")
        if max_radius is not None:
            max_radius = positive_number(max_radius, "max_radius")
            if max_radius < min_radius:
                raise OptionError(f"max_radius ({max_radius:g}) is smaller than min_radius ({min_radius:g})")
        if threshold is not None:
            threshold = positive_number(threshold, "threshold")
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


def positive_number(v, what) -> float:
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


class Detector:
    """Dot finder for frames of one size: prepare() is the per-pixel half (any thread), detect() the rest."""

    def __init__(self, settings: DetectSettings, width: int, height: int, path=None):
        cv2 = load_cv2()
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
        decoding thread, see frames.Prefetch)."""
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
        K = len(boxes)
        pix, own, grown, bgm, ox, oy, area = self._patches(frame, mask, boxes)
        S = pix.shape[1]
        f = pix.reshape(K, S * S, 3).astype(np.float32)
        nb = bgm.reshape(K, 1, S * S).sum(-1)
        wfull, contrast, colour = _dot_weights(f, own, bgm, nb)
        w = (wfull * grown.reshape(K, -1)).reshape(K, S, S)
        m0, mx, my, roundness = _moments(w)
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

    def _patches(self, frame, mask, boxes):
        """A square frame patch per blob, all of one size S, and its masks.

        Returns (pixels (K, S, S, 3), the blob's own mask pixels, those grown by the anti-aliased
        rim, the background band around them (all (K, S, S) bool), the patches' frame x and y,
        the blobs' areas in search pixels).
        """
        s = self.s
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
        return pix, own, grown, bgm, ox, oy, area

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


def _dot_weights(f, own, bgm, nb):
    """Each patch pixel's weight: its colour difference from the patch's background, projected on the
    blob's own (signed). f: (K, S*S, 3) float32 pixels; own, bgm: the blob's and the background's
    masks; nb: (K, 1) background pixel counts. Returns (weights (K, S*S), the blob's contrast (its
    strongest weight), its colour there (BGR))."""
    K, n = f.shape[:2]
    bg = (bgm.reshape(K, 1, n).astype(np.float32) @ f)[:, 0] / np.maximum(nb, 1)
    no = np.maximum(own.reshape(K, -1).sum(-1), 1)
    core = (own.reshape(K, 1, n).astype(np.float32) @ f)[:, 0] / no[:, None] - bg
    norm = np.sqrt((core * core).sum(-1))
    u = core / np.maximum(norm, 1e-6)[:, None]
    wfull = (f @ u[:, :, None])[:, :, 0] - (bg * u).sum(-1)[:, None]  # (K, S*S)
    in_own = np.where(own.reshape(K, -1), wfull, -np.inf)
    peak = in_own.argmax(-1)
    contrast = np.maximum(in_own[np.arange(K), peak], 0.0)
    colour = f[np.arange(K), peak].astype(np.float64)  # the blob's strongest pixel (BGR)
    return wfull, contrast, colour


def _moments(w):
    """(mass, centre x, centre y, roundness: minor / major axis) of each patch of a (K, S, S) weight stack."""
    S = w.shape[1]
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
    return m0, mx, my, roundness


def detect_markers(image, **options) -> np.ndarray:
    """The dot centres of one image (BGR uint8 as OpenCV reads it, or grey), as (K, 2) pixels y up.

    options: color, min_radius, max_radius, threshold, roi, scale, min_roundness
    (see extract_track). Order: reading order (top to bottom, left to right).
    """
    img = _as_bgr(image)
    h, w = img.shape[:2]
    det = Detector(DetectSettings.make(**options), w, h).detect(img)
    return to_track_xy(det.xy[reading_order(det.xy)], h)


def _as_bgr(image):
    a = np.asarray(image)
    if a.ndim == 2:
        a = np.repeat(a[:, :, None], 3, axis=2)
    if a.ndim != 3 or a.shape[2] not in (3, 4):
        raise OptionError(f"an image is (height, width[, 3]) BGR, got shape {a.shape}")
    if a.dtype != np.uint8:
        raise OptionError(f"an image is uint8 (as OpenCV reads it), got {a.dtype}")
    return np.ascontiguousarray(a[:, :, :3])


def to_track_xy(xy, height):
    """OpenCV pixels (centres at whole numbers, y down) -> Track pixels (y up, pixel spans [i, i+1))."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    return np.stack([xy[:, 0] + 0.5, height - (xy[:, 1] + 0.5)], axis=1)
