"""How dots are told from skin: the detection options, checked once (DetectSettings.make)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..readers.common import OptionError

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


@dataclass(frozen=True)
class DetectSettings:
    """How dots are told from skin. Make one with ``DetectSettings.make(**options)``.

    mode: 'auto', 'bright', 'dark' or 'color' (then ``target`` is the dot's
    colour as b, g, r fractions of its brightest channel). Radii are in pixels of
    the full frame; threshold in markerness units (0-255; None = auto);
    roi: (x, y, width, height) in image pixels from the top-left corner, or None;
    scale: the frame is searched at 1/scale resolution (centres are always measured at full);
    min_roundness: minor/major axis ratio of a dot (0.25 lets a dot seen at 75 degrees pass; below
    0.45 it has to be an even ellipse, see _ROUND).
    """

    mode: str = "auto"
    target: tuple | None = None
    min_radius: float = 2.0
    max_radius: float | None = None
    threshold: float | None = None
    roi: tuple | None = None
    scale: int | str = "auto"
    min_roundness: float = 0.25

    @staticmethod
    def make(
        color="auto", min_radius=2.0, max_radius=None, threshold=None, roi=None, scale="auto", min_roundness=0.25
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
        elif len(c) == 7 and c[0] == "#" and all(ch in "0123456789abcdef" for ch in c[1:]):
            rgb = tuple(int(c[i : i + 2], 16) for i in (1, 3, 5))  # a sample colour, '#398b48'
        else:
            raise OptionError(
                f"color must be one of {', '.join(_MODES + tuple(COLORS))}, an (r, g, b) tuple or '#rrggbb', "
                f"got {color!r}"
            )
    else:
        try:
            rgb = tuple(float(x) for x in color)
        except TypeError:
            raise OptionError(f"color must be a name or an (r, g, b) tuple or '#rrggbb', got {color!r}") from None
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


def as_bgr(image):
    """A BGR uint8 (h, w, 3) array of an image (BGR or BGRA uint8, or grey); OptionError otherwise."""
    a = np.asarray(image)
    if a.ndim == 2:
        a = np.repeat(a[:, :, None], 3, axis=2)
    if a.ndim != 3 or a.shape[2] not in (3, 4):
        raise OptionError(f"an image is (height, width[, 3]) BGR, got shape {a.shape}")
    if a.dtype != np.uint8:
        raise OptionError(f"an image is uint8 (as OpenCV reads it), got {a.dtype}")
    return np.ascontiguousarray(a[:, :, :3])
