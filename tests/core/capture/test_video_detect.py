"""Dots as a camera sees them (addon.core.capture.video.detect): foreshortened to ellipses, smeared
by motion, of a dull paint, two touching, in front of a cluttered room; the paint and face learned
from the first frame; the search in windows; the per-detection elongation and score."""

from __future__ import annotations

import math

import numpy as np
import pytest

cv2 = pytest.importorskip("cv2")

from test_video import FACE_PTS, SKINS, dots, face, nearest_errors, up  # noqa: E402

from addon.core.capture import video  # noqa: E402
from addon.core.capture.video.detect import Detector, DetectSettings  # noqa: E402

DULL = (72, 139, 57)  # BGR of sRGB (57, 139, 72): real face paint, darker than the skin
GREEN = (60, 220, 60)


def ellipse(img, centre, a, b, angle, colour):
    """An anti-aliased filled ellipse at a sub-pixel centre (OpenCV pixels)."""
    c = tuple(int(round(v * 256)) for v in centre)
    cv2.ellipse(img, c, (int(round(a * 256)), int(round(b * 256))), angle, 0, 360, colour, -1, cv2.LINE_AA, 8)
    return img


def smear(img, centres, length, angles, colour, radius=3.8, steps=24):
    """Dots moving `length` px along `angles` during the exposure (the mean of `steps` sub-frames),
    centred on `centres`: their streaks' centroids are the centres."""
    acc = np.zeros(img.shape, np.float64)
    for t in np.linspace(-0.5, 0.5, steps):
        pts = [(x + t * length * math.cos(a), y + t * length * math.sin(a)) for (x, y), a in zip(centres, angles)]
        acc += dots(img.copy(), pts, colour, radius)
    return np.clip(acc / steps + 0.5, 0, 255).astype(np.uint8)


@pytest.mark.parametrize("aspect", [0.25, 0.35, 0.5])
@pytest.mark.parametrize("colour", [DULL, GREEN])
def test_foreshortened_dots_of_dull_paint(aspect, colour):
    """Dots seen at a grazing angle (minor / major down to 0.25, any orientation), with the eyes, brows,
    nostrils and lips of the face around them: each found to a tenth of a pixel, nothing else."""
    rng = np.random.default_rng(int(aspect * 100) + colour[0])
    pts = FACE_PTS + rng.uniform(-0.5, 0.5, FACE_PTS.shape)
    img = face(rng=rng)
    for k, p in enumerate(pts):
        ellipse(img, p, 3.8, 3.8 * aspect, 23 * k, colour)
    det = Detector(DetectSettings.make(), img.shape[1], img.shape[0]).detect(img)
    miss, extra = nearest_errors(up(det.xy), up(pts))
    assert len(det) == len(pts) and extra.max() < 0.15 and miss.max() < 0.15, (len(det), miss.max())
    assert (det.elongation > 1.0).all() and ((det.score > 0) & (det.score <= 1)).all()


def test_dull_paint_and_a_sample_colour():
    rng = np.random.default_rng(11)
    pts = FACE_PTS + rng.uniform(-0.5, 0.5, FACE_PTS.shape)
    for skin in SKINS.values():
        img = dots(face(skin, rng=rng), pts, DULL, 3.8)
        assert len(video.detect_markers(img)) == len(pts)
        for sample in ("#398b48", (57, 139, 72)):
            found = video.detect_markers(img, color=sample)
            assert len(found) == len(pts) and nearest_errors(found, up(pts))[0].max() < 0.15, sample


def test_touching_dots_are_never_one_dot_between():
    """Two dots side by side (0.8 to 1.4 diameters apart) are two dots or none: never their midpoint."""
    rng = np.random.default_rng(12)
    img = face(rng=rng, features=False)
    truth = []
    for k, (x, y) in enumerate(FACE_PTS[:12]):
        sep = 7.6 * (0.8, 1.0, 1.2, 1.4)[k % 4]
        pair = [(x - sep / 2, y), (x + sep / 2, y)]
        dots(img, pair, GREEN, 3.8)
        truth += pair
    found = video.detect_markers(img)
    assert len(found) >= 4
    _miss, extra = nearest_errors(found, up(np.array(truth)))
    assert extra.max() < 0.5, extra.max()


def test_motion_blur_gives_the_streaks_centroid_or_nothing():
    """After a still neutral frame (the dots' size and paint learned), dots smeared over 1-6 of their
    diameters: each streak found is at its centroid to a fraction of a pixel and says it is elongated."""
    rng = np.random.default_rng(13)
    base = face(rng=rng)
    pts = FACE_PTS + rng.uniform(-0.5, 0.5, FACE_PTS.shape)
    d = Detector(DetectSettings.make(), base.shape[1], base.shape[0])
    assert len(d.detect(dots(base.copy(), pts, GREEN, 3.8))) == len(pts)
    angles = rng.uniform(0, math.pi, len(pts))
    last = 1.0
    for length in (8.0, 15.0, 25.0):
        det = d.detect(smear(base, pts, length, angles, GREEN))
        miss, extra = nearest_errors(up(det.xy), up(pts))
        assert len(det) >= len(pts) - 1 and extra.max() < 1.0, (length, len(det), extra.max())
        assert np.median(miss[np.isfinite(miss)]) < 0.3, length
        assert np.median(det.elongation) > last + 0.15, (length, np.median(det.elongation))
        last = np.median(det.elongation)


def _room_with_a_face(rng):
    """A 640 x 480 room (a window with bars, a poster with green circles, red balls, a chair with
    bright studs) and the test face with 13 green dots in the middle. Returns (image, dots)."""
    img = np.full((480, 640, 3), (90, 110, 120), np.uint8)
    cv2.rectangle(img, (20, 20), (180, 200), (250, 250, 245), -1)
    for x in range(20, 180, 20):
        cv2.line(img, (x, 20), (x, 200), (60, 60, 60), 2)
    cv2.rectangle(img, (470, 40), (620, 220), (200, 220, 230), -1)
    for k in range(8):
        cv2.circle(img, (490 + 18 * (k % 4), 70 + 40 * (k // 4)), 4, GREEN, -1, cv2.LINE_AA)
    for c in ((560, 330), (590, 360), (80, 300)):
        cv2.circle(img, c, 6, (40, 40, 220), -1, cv2.LINE_AA)
    cv2.rectangle(img, (20, 330), (140, 470), (40, 60, 90), -1)
    for y in range(340, 470, 12):
        cv2.circle(img, (30 + (y % 5) * 20, y), 3, (200, 210, 220), -1, cv2.LINE_AA)
    head = face(SKINS["medium"], (0, 0, 0), rng=rng, size=(320, 240))
    yy, xx = np.mgrid[0:240, 0:320]
    inside = ((xx - 160) / 112) ** 2 + ((yy - 120) / 114) ** 2 <= 1
    img[120:360, 160:480][inside] = head[inside]
    pts = FACE_PTS + (160, 120) + rng.uniform(-0.5, 0.5, FACE_PTS.shape)
    dots(img, pts, GREEN)
    return np.clip(img + rng.normal(0, 3, img.shape), 0, 255).astype(np.uint8), pts


def test_only_the_face_and_the_drops_are_named():
    rng = np.random.default_rng(14)
    img, pts = _room_with_a_face(rng)
    d = Detector(DetectSettings.make(), img.shape[1], img.shape[0])
    det = d.detect(img)
    miss, extra = nearest_errors(det.xy, pts)
    assert len(det) == len(pts) and extra.max() < 0.2 and miss.max() < 0.2
    assert len(d.notes) >= 8 and all("not a marker" in n for n in d.notes)
    assert any("(560, 149) px" in n for n in d.notes)  # a red ball, by its place (y up)
    # Later frames: the same room, the face moved; still nothing off the face.
    moved = np.roll(img, (6, -9), axis=(0, 1))
    det2 = d.detect(moved)
    assert len(det2) == len(pts) and nearest_errors(det2.xy, pts + (-9, 6))[1].max() < 0.3


def test_windows_search_only_there():
    rng = np.random.default_rng(15)
    pts = FACE_PTS + rng.uniform(-0.5, 0.5, FACE_PTS.shape)
    img = dots(face(rng=rng), pts, GREEN)
    d = Detector(DetectSettings.make(), img.shape[1], img.shape[0])
    d.detect(img)  # the neutral frame: the paint learned
    full = d.detect(img)
    wins = [(x - 10, y - 10, x + 10, y + 10) for x, y in pts[:5]]
    part = d.detect(img, windows=wins)
    assert len(part) == 5
    np.testing.assert_allclose(np.sort(part.xy, 0), np.sort(full.xy[nearest_errors(full.xy, pts[:5])[1] < 1], 0))
    assert len(d.detect(img, windows=[])) == 0


def test_highlights_are_not_the_paint():
    """Two white specular highlights among 25 green dots: of a colour few candidates have, not markers."""
    rng = np.random.default_rng(16)
    grid = np.stack(np.meshgrid(np.arange(5) * 30 + 100, np.arange(5) * 30 + 60), -1).reshape(-1, 2)
    pts = grid + rng.uniform(-0.5, 0.5, grid.shape)
    img = dots(face(rng=rng, features=False), pts, GREEN)
    dots(img, [(145.3, 105.2), (175.6, 165.4)], (250, 250, 250), 2.5)
    d = Detector(DetectSettings.make(), img.shape[1], img.shape[0])
    det = d.detect(img)
    assert len(det) == len(pts) and nearest_errors(det.xy, pts)[1].max() < 0.2
    assert sum("colour few other dots have" in n for n in d.notes) == 2


def test_paint_in_shade_is_found_by_its_colour_once_learned():
    """Dots of a learned green paint inside a deep shadow across the chin (skin and paint at a quarter
    of their light, no brighter than the skin around and only a few levels from it in any channel):
    found on the neutral frame as well, at their centres, and nothing else in the shadow."""
    rng = np.random.default_rng(21)
    pts = FACE_PTS + rng.uniform(-0.5, 0.5, FACE_PTS.shape)
    img = dots(face(SKINS["medium"], rng=rng), pts, DULL, 3.8).astype(np.float32)
    shade = pts[:, 1] > 185  # the three lowest dots, and the skin around them
    rows = np.arange(img.shape[0])[:, None]
    img[(rows > 185) & np.ones((1, img.shape[1]), bool)] *= 0.25
    img = np.clip(img, 0, 255).astype(np.uint8)
    found = video.detect_markers(img)
    miss, extra = nearest_errors(found, up(pts))
    assert shade.sum() == 3 and miss[shade].max() < 0.3, miss[shade]
    assert len(found) == len(pts) and extra.max() < 0.3, (len(found), extra.max())


def test_lit_skin_is_no_dot_once_a_coloured_paint_is_learned():
    """Skin lit brighter than the coarse background around it (a cheekbone beside the eye's shadow),
    a dot of the learned green inside it: once the paint is known, the lit skin has no markerness and
    the dot is found at its centre, not merged with the light into one big blob."""
    rng = np.random.default_rng(23)
    pts = FACE_PTS + rng.uniform(-0.5, 0.5, FACE_PTS.shape)
    img = dots(face(SKINS["medium"], rng=rng), pts, GREEN)
    d = Detector(DetectSettings.make(), img.shape[1], img.shape[0])
    assert len(d.detect(img)) == len(pts) and d.cover is not None  # the neutral frame: green learned
    lit = img.astype(np.float32)
    yy, xx = np.mgrid[: img.shape[0], : img.shape[1]]
    x, y = pts[4]
    patch = (xx - x) ** 2 + (yy - y) ** 2 < 14**2
    lit[patch] *= 1.25  # (no channel clipped: the same chroma)
    lit = np.clip(lit, 0, 255).astype(np.uint8)
    dots(lit, pts[4:5], GREEN)
    m = d.markerness(d._search_image(lit))
    ring = patch & ((xx - x) ** 2 + (yy - y) ** 2 > 7**2)
    assert np.median(m[ring]) < 5, np.median(m[ring])
    det = d.detect(lit)
    miss, extra = nearest_errors(det.xy, pts)
    assert miss.max() < 0.3 and len(det) == len(pts), (miss.max(), len(det))


def test_the_eyes_white_is_no_dot_once_a_coloured_paint_is_learned():
    """The eye's white differs from the skin as much as a dot does, and a dot beside it merges with
    it into a blob too big to be one: once a coloured paint is learned, pixels greyer than their
    skin (no mix of that paint and that skin is) have no markerness; the dots keep theirs."""
    rng = np.random.default_rng(24)
    pts = FACE_PTS + rng.uniform(-0.5, 0.5, FACE_PTS.shape)
    img = dots(face(SKINS["medium"], rng=rng), pts, DULL, 3.8)
    d = Detector(DetectSettings.make(), img.shape[1], img.shape[0])
    assert len(d.detect(img)) == len(pts) and d.cover is not None
    m = d.markerness(d._search_image(img))
    yy, xx = np.mgrid[: img.shape[0], : img.shape[1]]
    white = ((xx - 120) / 12.0) ** 2 + ((yy - 95) / 5.0) ** 2 < 1
    white &= (xx - 120) ** 2 + (yy - 95) ** 2 > 7**2  # the white, not the pupil
    assert white.sum() > 20 and np.median(m[white]) < 5, np.median(m[white])
    at = [m[int(round(y)), int(round(x))] for x, y in pts]
    assert min(at) >= d.threshold, (min(at), d.threshold)
