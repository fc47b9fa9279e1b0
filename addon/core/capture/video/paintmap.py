"""How much of each pixel is the learned paint: its chromaticity (each channel over the sum, which
shading does not change) placed on the line from the skin's chromaticity around it to the paint's,
0 on the skin and 1 on the paint. A dot in shade, a sliver of a dot at a grazing angle or a dull paint
darker than the skin is seen by it as well as a bright one; a pixel of another colour is not (it
lies off the line). numpy + OpenCV.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Pixels darker than this (the sum of the channels, 0-765) have no colour to tell.
_MIN_SUM = 40.0
# Coverage that counts as much as the markerness threshold, and the farthest off the skin-paint
# line a dot's chromaticity may be (in lengths of the line).
COVER_LEVEL = 0.22
_COVER_OFF = 0.35
# The room around the learned dots the paint is looked for in (in lengths of their span).
COVER_ROOM = 0.6
# The least spread of a paint's chromaticity (largest - smallest channel share) for it to count.
_COVER_HUE = 0.15
# A paint this bright over its skin (or brighter) is not seen at under _DARKER of that (a dot in shade
# has its skin in the shade too).
_LIGHT_PAINT = 0.9
_DARKER = 0.3
# The learned dots that must sit at this coverage at least for them to be one paint: this fraction of them.
_ONE_PAINT = (0.4, 0.65)


@dataclass(frozen=True)
class Cover:
    """The learned paint's coverage: chroma (3,) its BGR chromaticity; box (x0, y0, x1, y1) the search
    pixels it is looked for in; scale: markerness per unit of coverage."""

    chroma: np.ndarray
    box: tuple
    scale: float
    lightness: float = 0.0  # the dots' median brightest channel over their skin's

    def of_paint(self, colour, skin):
        """(K,) bool: colours (K, 3 BGR) on the line from their skin (K, 3 BGR) to the paint, far enough
        (and, for a paint as bright as the skin, not far darker than that skin: a pupil, a nostril)."""
        a, off = line_position(colour, skin, self.chroma)
        ok = (a >= COVER_LEVEL) & (off <= _COVER_OFF)
        if self.lightness >= _LIGHT_PAINT:
            ok &= _lightness(colour, skin) >= _DARKER * self.lightness
        return ok

    def on_all(self, colour, cells, skin):
        """(K,) bool: colours (K, 3) paint against each skin cell (cells (K, C, 3) BGR, skin (K, C) bool)
        around them, and some cell is skin (a fringe of the face's outline lies between skin and backdrop)."""
        a, _off = line_position(colour[:, None, :], cells, self.chroma)
        return skin.any(1) & (np.where(skin, a, np.inf).min(1) >= COVER_LEVEL)


def learn_cover(colour, skin, contrast, box, threshold):
    """The Cover of the learned dots (their strongest pixels' colours (K, 3), their skin (K, 3) BGR,
    contrast (K,)): the chromaticity of the stronger half's paint; None for a grey paint (white, black:
    the eyes' and the teeth's chromaticity) or dots of several paints (fewer than 65% of them on the
    line from their skin to it, at 40% of the way or more)."""
    strong = contrast >= np.median(contrast)
    chroma = np.median(chromaticity(colour[strong]), axis=0)
    if np.ptp(chroma) < _COVER_HUE:
        return None
    a, _off = line_position(colour, skin, chroma)
    if (a >= _ONE_PAINT[0]).mean() < _ONE_PAINT[1]:
        return None  # dots of several paints: each is found by the direction of its colour only
    light = float(np.median(_lightness(colour, skin)))
    return Cover(chroma, tuple(int(v) for v in box), float(threshold) / COVER_LEVEL, light)


def _lightness(colour, skin):
    """(K,) the brightest channel of colours (K, 3) over their skin's (K, 3)."""
    return np.asarray(colour, np.float64).max(-1) / np.maximum(np.asarray(skin, np.float64).max(-1), 1.0)


def chromaticity(bgr):
    """(..., 3) BGR -> (..., 3) each channel over their sum."""
    c = np.asarray(bgr, dtype=np.float64)
    return c / np.maximum(c.sum(-1, keepdims=True), 1.0)


def coefficients(coarse, paint):
    """Per coarse background cell (h, w, 3 BGR), the coverage's linear form (h, w, 4) float32: a pixel
    of channels x has coverage (x . c[:3]) / sum(x) - c[3]."""
    skin = chromaticity(coarse)
    d, n2 = _towards(skin, paint)
    w = d / n2[..., None]
    b = (skin * w).sum(-1, keepdims=True)
    return np.concatenate([w, b], axis=-1).astype(np.float32)


def coverage(cv2, small, coef, scale):
    """uint8 image: coverage times scale (clipped to 0-255) of the pixels of small (h, w, 3 BGR uint8)
    with coef (h, w, 4) sampled at them."""
    x = small.astype(np.float32)
    total = cv2.transform(x, np.ones((1, 3), np.float32))
    num = cv2.transform(cv2.multiply(x, np.ascontiguousarray(coef[..., :3])), np.ones((1, 3), np.float32))
    a = cv2.divide(num, cv2.max(total, _MIN_SUM))
    a = cv2.subtract(a, np.ascontiguousarray(coef[..., 3]))
    a *= float(scale)
    a[total < _MIN_SUM] = 0.0
    return np.clip(a, 0.0, 255.0, out=a).astype(np.uint8)


def _towards(skin, paint):
    """The skin-paint line from skin chromaticities (..., 3) to the paint's (3,): (direction (..., 3),
    its squared length (...,), kept off zero)."""
    d = np.asarray(paint, dtype=np.float64) - skin
    return d, np.maximum((d * d).sum(-1), 1e-4)


def line_position(colour, skin, paint):
    """(coverage, distance off the skin-paint line in lengths of it) of colours (..., 3 BGR) against
    skin colours (..., 3 BGR); 0 and inf for colours too dark to tell."""
    c, s = chromaticity(colour), chromaticity(skin)
    d, n2 = _towards(s, paint)
    a = ((c - s) * d).sum(-1) / n2
    off = np.linalg.norm(c - s - a[..., None] * d, axis=-1) / np.sqrt(n2)
    dark = np.asarray(colour, dtype=np.float64).sum(-1) < _MIN_SUM
    return np.where(dark, 0.0, a), np.where(dark, np.inf, off)
