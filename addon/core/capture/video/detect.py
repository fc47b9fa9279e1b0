"""Dots in one image. A dot is a small blob that differs from the skin around it: the skin is a
coarse median of the frame (shading and any skin tone drop out), blobs are found at reduced
resolution, and each is measured on the full frame (sub-pixel centre, an ellipse fit, contrast).
``color='auto'`` takes dots brighter than the skin or of another colour (grey darker spots: pupils,
nostrils, brows are ignored); 'bright', 'dark', a colour name, (r, g, b) or '#rrggbb' narrow it
down. A dot may be an ellipse down to a quarter as wide as long (a grazing angle) or a straight
streak (motion blur: its centroid is the dot's centre in mid-exposure) if it is even, symmetric and
without a waist (shape.py); blobs of the wrong size, shape or surroundings (an edge's fringe, the
inside of the lips, two dots touching) are not dots. The first frame detected teaches the paint,
the skin and the layout (paint.py): candidates off the face's skin, far from the others or of a
colour few others have are dropped and said in ``notes``; from then on the paint's own
chromaticity (paintmap.py) finds it in shade, dull or foreshortened, and later frames keep only
blobs of that paint on that skin. Limits: dots that touch are dropped; grey paint (white, black)
is found by brightness alone; a dot of the backdrop's colour at the face's outline passes for its fringe.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import numpy as np

from ...errors import FaceLBSError
from . import paintmap
from .blobs import blob_patches, cell_indices, find_boxes
from .markerness import markerness_image, markerness_of
from .naming import reading_order
from .opencv import load_cv2
from .paint import cell_chroma, crowded, face_region, learn_paint, near_any
from .settings import COLORS, DetectSettings, as_bgr, default_max_radius, positive_number
from .shape import blob_shape, dot_weights, plane_fit

__all__ = [
    "COLORS",
    "DetectSettings",
    "Detections",
    "Detector",
    "default_max_radius",
    "detect_markers",
    "positive_number",
    "to_track_xy",
]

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
# Below this roundness (minor / major axis) a blob has to prove itself a dot: an ellipse fit's
# fill at least _MIN_FILL (1 = evenly filled, a Gaussian bump of texture 0.5), its weights along
# the major axis symmetric (|skew| at most _MAX_SKEW: a lopsided smear would shift the centre) and
# without a dip in the middle (kurtosis at least _MIN_KURTOSIS: 1.8 for an even streak, 2 for a
# disc, about 1.7 for two dots side by side).
_ROUND = 0.45
_MIN_FILL = 0.6
_MAX_SKEW = 0.25
_MIN_KURTOSIS = 1.72
# A motion-blurred streak is at most this many dot radii long (half length over the largest radius).
_STREAK = 4.0
# Two dots that touch make one blob with a waist: a blob less round than _NO_DIP whose weight
# across its centre falls short of its widest slice by more than _MAX_DIP is no dot (its centre
# would be between the two).
_NO_DIP = 0.8
# A blob touching another with less than this fraction of the dots' contrast is a piece of something.
_PIECE = 0.6
_MAX_DIP = 0.1
# A dot on the later frames is at most this many learned dots' half lengths long (or a smear).
_GROWN = 1.6
# A dot's long axis is not foreshortened: a blob shorter than this many learned radii is a piece.
_SHRUNK = 0.7
# How far (in learned dot radii) the half-peak rule of the mask looks for a stronger peak.
_PEAK_REACH = 1.5


@dataclass
class Detections:
    """The dots of one frame: centres (K, 2) in OpenCV pixels (x right, y down, pixel centres at
    whole numbers), effective radius (K,), roundness (K,: minor / major axis of the ellipse fit),
    contrast (K,), elongation (K,: major / minor axis; above about 2.2 a foreshortened or a
    motion-blurred dot, whose centre is the streak's centroid), score (K,: confidence 0..1, from the
    contrast over the threshold, the fill of the ellipse, 0.9 for an ellipse and 0.6 for a streak), direction
    (K, 3: the unit BGR colour difference from the skin), major (K,: half length, px), cells
    (K, 9, 3: the coarse skin around it, BGR, its own cell first) and colour (K, 3: BGR of its
    strongest pixel)."""

    xy: np.ndarray
    radius: np.ndarray
    roundness: np.ndarray
    contrast: np.ndarray
    elongation: np.ndarray | None = None
    score: np.ndarray | None = None
    direction: np.ndarray | None = None
    major: np.ndarray | None = None
    cells: np.ndarray | None = None
    colour: np.ndarray | None = None

    def __post_init__(self):
        K = len(self.xy)
        if self.elongation is None:
            self.elongation = 1.0 / np.maximum(self.roundness, 1e-6)
        if self.score is None:
            self.score = np.ones(K)
        if self.direction is None:
            self.direction = np.zeros((K, 3))
        if self.major is None:
            self.major = np.asarray(self.radius, dtype=np.float64).copy()
        if self.cells is None:
            self.cells = np.zeros((K, 9, 3))
        if self.colour is None:
            self.colour = np.zeros((K, 3))

    def __len__(self):
        return int(len(self.xy))

    def take(self, which) -> Detections:
        """The detections picked by a bool mask or an index array."""
        return Detections(*(getattr(self, f)[which] for f in _FIELDS))


_FIELDS = ("xy", "radius", "roundness", "contrast", "elongation", "score", "direction", "major", "cells", "colour")


def _concat(parts) -> Detections:
    if len(parts) == 1:
        return parts[0]
    return Detections(*(np.concatenate([getattr(p, f) for p in parts]) for f in _FIELDS))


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
        self._learned_kernel = (None, None)  # (the paint it was made for, the kernel): _peak_kernel
        self.max_area = math.pi * (_RADIUS_SLACK[1] * r_det + 1.0) ** 2
        self.min_area = max(1.0, 0.3 * math.pi * (self.min_r / s) ** 2)
        self.max_side = int(math.ceil(2 * _RADIUS_SLACK[1] * r_det)) + 3
        self.max_streak_side = int(math.ceil(2 * _STREAK * _RADIUS_SLACK[1] * r_det)) + 3
        # A streak: a dot's disc swept along its length.
        self.max_streak_area = self.max_area * (1.0 + 4.0 * _STREAK / math.pi)
        self.paint = None  # the dots' paint and skin, learned from the first frame detected
        self.cover = None  # and the paint's coverage (paintmap.Cover)
        self.learning = True
        self.notes = []
        self.threshold = settings.threshold
        self._scratch = threading.local()
        self.target = np.array(settings.target, dtype=np.float64) if settings.mode == "color" else None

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
        bg = self._coarse(small)  # small; handed on with the markerness (the edge check)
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

    def _coarse(self, small):
        """The coarse median background (BGR uint8) of a search image."""
        cv2 = self.cv2
        c = small
        for k in range(self.halvings):
            h, w = c.shape[:2]
            if h < 10 or w < 10:
                break
            c = cv2.resize(
                c, (w // 2, h // 2), dst=self._buf(f"half{k}", (h // 2, w // 2, 3)), interpolation=cv2.INTER_AREA
            )
        return cv2.medianBlur(c, 5)

    def markerness(self, small):
        """uint8 image: how much each search pixel looks like a dot (0 = skin; see markerness.py)."""
        chroma, bv, _coarse = self._background(small)
        return self._markerness(small, chroma, bv, self.cover)

    def prepare(self, frame):
        """(markerness, coarse background, the paint coverage used) of a frame: the per-pixel work
        of detect(). It keeps no state but this thread's scratch arrays, so another thread may do
        it ahead (the decoding thread, see frames.Prefetch); detect() redoes a frame prepared before
        the paint was learned."""
        cover = self.cover  # one look: the main thread may learn the paint meanwhile
        small = self._search_image(frame)
        chroma, bv, coarse = self._background(small)
        m = self._markerness(small, chroma, bv, cover)
        if cover is not None:
            self._add_cover(m, small, coarse, cover, cover.box)
        return m, coarse, cover

    def _add_cover(self, m, small, coarse, cover, box):
        """m = max(m, the paint coverage's markerness) inside box (search pixels x0, y0, x1, y1)."""
        x0, y0 = max(box[0], 0), max(box[1], 0)
        x1, y1 = min(box[2], self.det_w), min(box[3], self.det_h)
        if x1 - x0 < 2 or y1 - y0 < 2:
            return
        coef = self._coarse_at(paintmap.coefficients(coarse, cover.chroma), (x0, y0, x1, y1))
        cov = paintmap.coverage(self.cv2, small[y0:y1, x0:x1], coef, cover.scale)
        self.cv2.max(m[y0:y1, x0:x1], cov, dst=m[y0:y1, x0:x1])

    def _coarse_at(self, cmap, box):
        """A coarse map sampled at the search pixels of box, as resize(INTER_LINEAR) of all of it would."""
        cv2 = self.cv2
        x0, y0, x1, y1 = box
        sx, sy = cmap.shape[1] / self.det_w, cmap.shape[0] / self.det_h
        M = np.array([[sx, 0.0, sx * (x0 + 0.5) - 0.5], [0.0, sy, sy * (y0 + 0.5) - 0.5]])
        flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
        return cv2.warpAffine(cmap, M, (x1 - x0, y1 - y0), flags=flags, borderMode=cv2.BORDER_REPLICATE)

    def _markerness(self, small, chroma, bv, cover=None):
        """The markerness image (a new array: it outlives the scratch, queued for the main thread).
        With a coloured paint learned (cover), brightness alone is no dot's: skin lit brighter than
        the coarse background around it (a cheekbone beside the eye's shadow) is not one."""
        return markerness_image(self.cv2, small, chroma, bv, self.st.mode, self.target, self._buf, bright=cover is None)

    def _prepare_windows(self, frame, windows):
        """prepare() only inside the box around all windows (frame pixels x0, y0, x1, y1), or the
        whole prepare() when that box is most of the frame: the markerness is 0 outside it."""
        cv2 = self.cv2
        wins = self._search_windows(windows)
        if not wins:
            return np.zeros((self.det_h, self.det_w), np.uint8), self._coarse(self._search_image(frame)), self.cover
        x0, y0 = min(w[0] for w in wins), min(w[1] for w in wins)
        x1, y1 = max(w[2] for w in wins), max(w[3] for w in wins)
        if (x1 - x0) * (y1 - y0) > 0.6 * self.det_w * self.det_h:
            return self.prepare(frame)
        small = self._search_image(frame)
        coarse = self._coarse(small)
        b, g, r = cv2.split(coarse)
        bv_c = cv2.max(cv2.max(b, g), r)
        chroma_c = cv2.divide(coarse, cv2.merge([bv_c, bv_c, bv_c]), scale=255.0)
        box = (x0, y0, x1, y1)
        ch, bv = self._coarse_at(chroma_c, box), self._coarse_at(bv_c, box)
        m = np.zeros((self.det_h, self.det_w), np.uint8)
        cover = self.cover
        m[y0:y1, x0:x1] = self._markerness(np.ascontiguousarray(small[y0:y1, x0:x1]), ch, bv, cover)
        if cover is not None:
            b = cover.box
            self._add_cover(m, small, coarse, cover, (max(x0, b[0]), max(y0, b[1]), min(x1, b[2]), min(y1, b[3])))
        return m, coarse, cover

    def _search_windows(self, windows):
        """Frame-pixel windows -> search-pixel (x0, y0, x1, y1), clipped, a dot's size wider, empty ones left out."""
        s, pad = self.s, int(math.ceil(self.max_r / self.s)) + 1
        out = []
        for w in windows:
            x0, y0, x1, y1 = (float(v) for v in w)
            a = max(0, int((x0 - self.x0) // s) - pad)
            b = max(0, int((y0 - self.y0) // s) - pad)
            c = min(self.det_w, int(-(-(x1 - self.x0) // s)) + pad)
            d = min(self.det_h, int(-(-(y1 - self.y0) // s)) + pad)
            if c - a >= 2 and d - b >= 2:
                out.append((a, b, c, d))
        return out

    def _mask(self, m, windows=None, smooth=None):
        """The dot mask (0/1 uint8) of a markerness image: above the threshold and above half the
        strongest markerness within a dot radius (a dot's mask is its core whatever its contrast,
        and a dot that touches a fainter fringe, an edge's halo or uneven shading, comes off it).
        smooth: the half-peak rule on the 3 x 3 mean (default: once the paint is learned)."""
        cv2 = self.cv2
        thr = int(min(254, math.floor(self.threshold)))
        hw = m.shape[:2]
        _t, above = cv2.threshold(m, thr, 1, cv2.THRESH_BINARY, dst=self._buf("above", hw))
        # Judged on the markerness averaged over 3 x 3 once the dots are known: a faint dot's 2 x 2
        # chroma blocks (H.264's 4:2:0) are no peaks of their own to cut it apart.
        smooth = self.paint is not None if smooth is None else smooth
        mb = cv2.blur(m, (3, 3), dst=self._buf("mb", hw)) if smooth else m
        half = cv2.dilate(mb, self._peak_kernel(), dst=self._buf("half", hw), borderType=cv2.BORDER_REPLICATE)
        np.right_shift(half, 1, out=half)
        mask = cv2.min(above, cv2.compare(mb, half, cv2.CMP_GT, dst=half), dst=above)
        if windows is not None:
            keep = np.zeros(hw, np.uint8)
            for x0, y0, x1, y1 in self._search_windows(windows):
                keep[y0:y1, x0:x1] = 1
            mask = cv2.min(mask, keep, dst=mask)
        return mask

    def _peak_kernel(self):
        """The reach of _mask's half-peak rule: the largest dot's radius, or the learned dots' once known
        (a strong neighbour a few radii away, the outline's fringe, does not cut a faint dot apart)."""
        paint = self.paint
        if paint is None:
            return self.peak_kernel
        if self._learned_kernel[0] is not paint:  # made once per paint learned, not per frame
            kr = min(self.peak_kernel.shape[0] // 2, int(math.ceil(_PEAK_REACH * paint.radius / self.s)))
            self._learned_kernel = (paint, np.ones((2 * kr + 1, 2 * kr + 1), np.uint8))
        return self._learned_kernel[1]

    def _cell_ij(self, xy, bg):
        """(K, 9, 2) row and column of the coarse cells of bg around each centre, its own cell first."""
        return cell_indices(xy, bg.shape[:2], self.s, (self.x0, self.y0), (self.det_w, self.det_h))

    def _cells(self, xy, bg):
        """The coarse background cells (K, 9, 3) BGR around each centre, its own cell first."""
        ij = self._cell_ij(xy, bg)
        return bg[ij[..., 0], ij[..., 1]].astype(np.float64)

    def _edge_veto(self, colour, cells):
        """True for blobs that look like some background cell near them: an edge's fringe, not a dot.

        A dot differs from all the skin around it; the fringe along an edge (the face's outline
        against the backdrop, where the smooth background mixes both sides) matches the
        background of its own side a cell away.
        """
        veto = markerness_of(colour[:, None, :], cells, self.st.mode, self.target).min(1) < self.threshold
        if self.cover is not None and veto.any():
            # Paint in shade or dull is no brighter nor more colourful than the skin; it is paint
            # against each skin cell around it (a fringe is not: it lies between skin and backdrop).
            veto &= ~self.cover.on_all(colour, cells, self.paint.skin_cells(cell_chroma(cells)))
        return veto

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

    def detect(self, frame, *, prepared=None, diagnose=False, windows=None):
        """Detections in one BGR uint8 frame of this detector's size (prepared: prepare(frame), if done).

        windows: [(x0, y0, x1, y1), ...] frame pixels (OpenCV: x right, y down) to search in, e.g.
        around each predicted dot; None = the whole frame (or roi). The first frame detected (with no
        paint learned yet: see learn) teaches the paint and the skin, and the layout check drops the
        candidates that do not fit (said in ``notes``).
        """
        if prepared is not None and prepared[2] is not self.cover:
            prepared = None  # prepared ahead, before the paint was learned
        if windows is not None and prepared is None:
            prepared = self._prepare_windows(frame, windows)
        prepared = prepared or self.prepare(frame)
        if self.threshold is None:
            self.calibrate(frame, prepared)
        m, coarse = prepared[:2]
        mask = self._mask(m, windows)
        info = {
            "peak": int(m.max()) if m.size else 0,
            "threshold": self.threshold,
            "blobs": 0,
            "size_ok": 0,
            "round_ok": 0,
            "not_edge": 0,
        }
        boxes = find_boxes(self.cv2, mask)
        info["blobs"] = len(boxes[0])
        out = self._candidates(frame, mask, boxes, coarse, info)
        if self.paint is not None and self._split_by_paint(frame, mask, coarse, boxes):
            # Only whole round dots from a cut blob: a streak's piece is off its centre.
            more = self._new_dots(self._candidates(frame, mask, find_boxes(self.cv2, mask), coarse, info), out)
            out = _concat([out, more.take(self.paint.whole_dots(more.roundness >= _ROUND, more.major, more.contrast))])
        if self.paint is None and self.learning:
            first, n = out, len(self.notes)
            out = self.learn(first, coarse)
            if self.paint is not None and self._split_by_paint(frame, mask, coarse, boxes):
                # Big blobs cut to the paint just learned: learnt again with the dots found in them.
                more = self._new_dots(self._candidates(frame, mask, find_boxes(self.cv2, mask), coarse, info), first)
                if len(more):
                    del self.notes[n:]
                    self.paint = None
                    first = _concat([first, more])
                    out = self.learn(first, coarse)
            if self.cover is not None:
                # Dots the paint's coverage shows and the first look did not (in shade, at grazing
                # angles, dull): learnt again with them.
                m2 = self.prepare(frame)[0]  # this frame's markerness as the paint now known sees it
                mask2 = self._mask(m2, smooth=False)
                more = self._new_dots(self._candidates(frame, mask2, find_boxes(self.cv2, mask2), coarse, info), out)
                if len(more):
                    del self.notes[n:]
                    self.paint = self.cover = None
                    out = self.learn(_concat([first, more]), coarse)
        elif self.paint is not None and len(out):
            keep = self.of_paint(out)
            out = out.take(keep & ~crowded(out.xy, 2.0 * self.paint.radius))
        info["not_edge"] = len(out)
        return (out, info) if diagnose else out

    def _candidates(self, frame, mask, boxes, coarse, info):
        """The dots among a mask's blobs (boxes: _boxes(mask)), dot-sized ones and streak-sized ones."""
        x0, y0, bw, bh = boxes
        parts = []
        for lo, hi in ((0, self.max_side), (self.max_side, self.max_streak_side)):
            big = np.maximum(bw, bh)
            idx = np.flatnonzero((big > lo) & (big <= hi) & (bw * bh >= self.min_area))
            if idx.size > _MAX_CANDIDATES:
                # A frame of noise: the largest blobs (dots are the biggest small things).
                idx = idx[np.argsort(-(bw * bh)[idx], kind="stable")[:_MAX_CANDIDATES]]
            if idx.size:
                b = np.stack([x0[idx], y0[idx], bw[idx], bh[idx]], axis=1).astype(np.int64)
                parts.append(self._classify(frame, mask, b, coarse, info))
        return _concat(parts) if parts else _empty_detections()

    def _split_by_paint(self, frame, mask, coarse, boxes):
        """Blobs too big for a dot (a dot touching the eye's white) cut down, in the mask, to the
        pixels of the learned paint (Paint.pixels). True if there was any."""
        x0, y0, bw, bh = boxes
        big = np.flatnonzero(np.maximum(bw, bh) > self.max_side)
        if not big.size:
            return False
        (ch, cw), s = coarse.shape[:2], self.s
        for i in big:
            a, b, w, h = int(x0[i]), int(y0[i]), int(bw[i]), int(bh[i])
            rows, cols = np.arange(b, b + h), np.arange(a, a + w)
            px = frame[(self.y0 + rows * s)[:, None], (self.x0 + cols * s)[None, :]].astype(np.float32)
            bg = coarse[(rows * ch // self.det_h)[:, None], (cols * cw // self.det_w)[None, :]]
            mask[b : b + h, a : a + w] &= self.paint.pixels(px, bg).astype(np.uint8)
        return True

    def _new_dots(self, more, out):
        """Detections of more of the learned paint and skin farther than a dot from all of out."""
        keep = self.of_paint(more)
        return more.take(keep & ~near_any(more.xy, out.xy, 2.0 * self.paint.radius))

    def learn(self, det, coarse=None):
        """Learn the paint, the skin and the layout from one frame's detections (the neutral frame's;
        coarse: its coarse background, prepare(frame)[1], for the face region); returns the
        detections that are dots. Candidates dropped are said in ``self.notes``."""
        chroma = cell_chroma(det.cells)
        on_face = None
        if coarse is not None and len(det):
            skin = np.median(chroma[:, 0], axis=0)
            on_face = face_region(
                cell_chroma(coarse), self._cell_ij(det.xy, coarse), skin, self.cv2.connectedComponents
            )
        paint, keep, reasons = learn_paint(det.xy, det.direction, det.major, chroma, on_face, det.contrast)
        self.paint = paint
        self.cover = self._learn_cover(det.take(keep)) if paint is not None else None
        if self.cover is not None:
            skin = keep & ~self.cover.of_paint(det.colour, det.cells[:, 0])
            reasons.update({int(k): "of the skin's colour, not the paint's" for k in np.flatnonzero(skin)})
            keep &= ~skin
        for k, why in sorted(reasons.items()):
            x, y = det.xy[k]
            self.notes.append(
                f"a dot-like spot at ({x + 0.5:.0f}, {self.H - (y + 0.5):.0f}) px (y up) is {why}: not a marker"
            )
        return det.take(keep)

    def _learn_cover(self, dots):
        """The paint coverage of the learned dots (paintmap.learn_cover), looked for in a box of
        search pixels around them, or None where colour does not count."""
        if self.st.mode not in ("auto", "color") or len(dots) < 3:
            return None
        lo, hi = dots.xy.min(0), dots.xy.max(0)
        pad = paintmap.COVER_ROOM * float((hi - lo).max()) + 2.0 * self.max_r
        (x0, y0), (x1, y1) = (lo - pad - (self.x0, self.y0)) / self.s, (hi + pad - (self.x0, self.y0)) / self.s
        box = (
            max(int(x0), 0),
            max(int(y0), 0),
            min(int(math.ceil(x1)), self.det_w),
            min(int(math.ceil(y1)), self.det_h),
        )
        return paintmap.learn_cover(dots.colour, dots.cells[:, 0], dots.contrast, box, self.threshold)

    def of_paint(self, det):
        """(K,) bool: detections of the learned paint (by the direction of their colour difference or
        by their chromaticity between the skin's and the paint's) on the learned skin."""
        ok = self.paint.is_paint(det.direction)
        if self.cover is not None and len(det):
            ok |= self.cover.of_paint(det.colour, det.cells[:, 0])
        return ok & self.paint.on_skin(cell_chroma(det.cells))

    def _classify(self, frame, mask, boxes, coarse, info):
        """The blobs in boxes that are dots: even ellipses of a dot's size, or straight even smears of one."""
        xy, sh, contrast, area, colour, u, uneven, touch = self._measure(frame, mask, boxes)
        box_fill = (area >= 0.3 * boxes[:, 2] * boxes[:, 3]) & (np.maximum(boxes[:, 2], boxes[:, 3]) <= self.max_side)
        size_ok = (area >= self.min_area) & (area <= self.max_streak_area)
        info["size_ok"] += int(size_ok.sum())
        round_ = sh.roundness
        radius = np.sqrt(np.maximum(sh.m0, 0.0) / (math.pi * np.maximum(contrast, 1e-9)))
        lo, hi = _RADIUS_SLACK[0] * self.min_r, _RADIUS_SLACK[1] * self.max_r
        # Round enough: a dot as ever (its effective radius of the right size, filling its box).
        dot = (round_ >= max(_ROUND, self.st.min_roundness)) & (radius >= lo) & (radius <= hi)
        dot &= box_fill & (area <= self.max_area) & ((round_ >= _NO_DIP) | (sh.dip <= _MAX_DIP))
        # Longer: a dot at a grazing angle (its half length a dot's radius) or smeared by motion (its
        # half width a dot's radius), and either way even, symmetric and without a dip: not a
        # texture's streak, an eye's corner or two dots touching.
        even = (sh.fill >= _MIN_FILL) & (np.abs(sh.skew) <= _MAX_SKEW) & (sh.kurtosis >= _MIN_KURTOSIS)
        even &= sh.dip <= _MAX_DIP
        # (touching another blob: a streak or an ellipse cut short by a stronger neighbour is off centre)
        slim = even & (round_ < _ROUND) & ~touch
        ellipse = slim & (round_ >= self.st.min_roundness) & (sh.major >= lo) & (sh.major <= hi)
        # Streaks only once the dots' size is known (not on the neutral frame, which is still).
        wlo, whi = (np.inf, 0.0) if self.paint is None else (0.6 * self.paint.radius, 1.4 * self.paint.radius)
        streak = slim & (sh.minor >= wlo) & (sh.minor <= whi) & (sh.major <= _STREAK * hi)
        if self.paint is not None:  # a blob longer than the dots learned is a dot merged with something
            whole = (sh.major <= _GROWN * self.paint.radius) | (sh.minor <= whi)  # (or a short smear)
            whole &= sh.major >= _SHRUNK * self.paint.radius  # and shorter: a piece of one, off its centre
            dot, ellipse = dot & whole, ellipse & whole
        cells = self._cells(xy, coarse)
        ok = size_ok & (dot | ellipse | streak) & (contrast >= 0.5 * self.threshold)
        if self.paint is not None:
            # A faint piece against another blob: a streak's end cut off by a stronger neighbour.
            ok &= ~(touch & (contrast < _PIECE * self.paint.contrast))
        info["round_ok"] += int(ok.sum())
        ok &= ~uneven
        if ok.any():
            ok[ok] = ~self._edge_veto(colour[ok], cells[ok])
        score = np.clip(contrast / (1.5 * self.threshold), 0.0, 1.0) * np.clip(sh.fill / 0.8, 0.0, 1.0)
        # A dot at a grazing angle is as good a dot; a streak's centre is a guess across the exposure.
        score = np.where(round_ >= _ROUND, score, np.where(ellipse & ~streak, 0.9, 0.6) * score)
        elong = sh.major / np.maximum(sh.minor, 1e-6)
        return Detections(xy, radius, round_, contrast, elong, score, u, sh.major, cells, colour).take(ok)

    def _uneven_on_skin(self, f, w, band, thr, S):
        """(Q,) bool: the background band (Q, S*S) of patches (pixels f, weights w) uneven beyond thr
        (Q, 1) about a plane fit over its skin pixels, without the pixels farthest from the fit
        (a strip of another surface at the band's edge, the neck under the chin)."""
        if self.paint is not None:
            k, n = np.nonzero(band)
            skin = np.zeros_like(band)
            skin[k, n] = self.paint.skin_cells(cell_chroma(f[k, n])[:, None])[:, 0]
            band = np.where((skin.sum(-1) * 2 >= band.sum(-1))[:, None], skin, band)
        resid = w - plane_fit(w, band, S)
        far = np.abs(resid) > 2.0 * np.sqrt((resid**2 * band).sum(-1) / np.maximum(band.sum(-1), 1))[:, None]
        resid = w - plane_fit(w, band & ~far, S)
        return ((np.abs(resid) > thr) & band).sum(-1) * 2 > band.sum(-1)

    def _measure(self, frame, mask, boxes):
        """Full-resolution centroids of blobs (intensity-weighted moments), their shapes and search-pixel areas.

        boxes: (K, 4) x, y, width, height in search pixels. Each blob gets a square patch of
        the frame; its own mask pixels (the thresholded blob, grown by the anti-aliased rim)
        weigh each pixel by its colour difference from the patch's background, projected on
        the blob's own colour difference (signed, so noise averages out). Returns (xy (K, 2),
        BlobShape, contrast, area, colour (BGR of the strongest pixel), unit colour difference
        from the skin (K, 3), uneven (K,) bool, touching another blob (K,) bool).
        """
        K = len(boxes)
        pix, own, grown, bgm, ox, oy, area, touch = blob_patches(
            self.cv2, frame, mask, boxes, self.s, (self.x0, self.y0), (self.det_w, self.det_h)
        )
        S = pix.shape[1]
        f = pix.reshape(K, S * S, 3).astype(np.float32)
        nb = bgm.reshape(K, 1, S * S).sum(-1)
        wfull, contrast, colour, u = dot_weights(f, own, bgm, nb)
        w = (wfull * grown.reshape(K, -1)).reshape(K, S, S)
        sh = blob_shape(w, contrast, profile_below=_NO_DIP)
        xy = np.stack([ox + sh.cx, oy + sh.cy], axis=1)
        # How uneven the background right around the blob is, for its contrast: skin is even, the
        # inside of a larger feature (lips, an eye) the blob is a bit of is not.
        # Robust (median): a sliver of a neighbouring feature at the patch's edge does not count.
        # The median of |w| over the band is above u * contrast exactly when more than half the
        # band is: a count, no sort.
        band = bgm.reshape(K, -1)
        thr = (_MAX_UNEVEN / 1.4826) * contrast[:, None]
        uneven = ((np.abs(wfull) > thr) & band).sum(-1) * 2 > nb[:, 0]
        if uneven.any():
            # Looked at again: a shading gradient across the skin is even, and a dot near the face's
            # outline has the backdrop beside it (only the skin's part of the band counts).
            q = np.flatnonzero(uneven)
            uneven[q] = self._uneven_on_skin(f[q], wfull[q], band[q], thr[q], S)
        bad = ~(sh.m0 > 0) | ~(nb[:, 0] > 0) | ~np.isfinite(xy).all(axis=1)
        contrast = np.where(bad, 0.0, contrast)
        return xy, sh, contrast, area, colour, u, uneven, touch


def detect_markers(image, **options) -> np.ndarray:
    """The dot centres of one image (BGR uint8 as OpenCV reads it, or grey), as (K, 2) pixels y up.

    options: color, min_radius, max_radius, threshold, roi, scale, min_roundness
    (see extract_track). Order: reading order (top to bottom, left to right).
    """
    img = as_bgr(image)
    h, w = img.shape[:2]
    det = Detector(DetectSettings.make(**options), w, h).detect(img)
    return to_track_xy(det.xy[reading_order(det.xy)], h)


def to_track_xy(xy, height):
    """OpenCV pixels (centres at whole numbers, y down) -> Track pixels (y up, pixel spans [i, i+1))."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    return np.stack([xy[:, 0] + 0.5, height - (xy[:, 1] + 0.5)], axis=1)
