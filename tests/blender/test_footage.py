"""The rendered footage fixture (footage.py) is what it claims, and what the dot extractor makes of it.

The fixture tests check the footage; the measurement tests record today's figures (printed, and
in .cache/footage/measure-<variant>.json) and the issue's targets, xfail while the detector and
tracker are improved."""

from __future__ import annotations

import json

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")
cv2 = pytest.importorskip("cv2")

import footage as fxm  # noqa: E402

VARIANTS = fxm.VARIANTS


@pytest.fixture(scope="module", params=VARIANTS)
def fx(request):
    return fxm.footage(request.param)


def _frames(path):
    cap = cv2.VideoCapture(str(path))
    out = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        out.append(f)
    cap.release()
    return out


# ---------------------------------------------------------------- the fixture


def test_footage_shape_and_convention(fx):
    F, M = fx.visible.shape
    assert M == 30 and len(fx.names) == 30 and len(set(fx.names)) == 30
    assert fx.truth.shape == (F, M, 2) and 72 <= F <= 96
    assert fx.size == (640, 480) and fx.rate == 24.0 and fx.neutral_frame == 0
    assert fx.path.suffix == ".mp4" and fx.path.is_file()
    cap = cv2.VideoCapture(str(fx.path))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == F
    assert cap.get(cv2.CAP_PROP_FPS) == pytest.approx(24.0)
    assert (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))) == (640, 480)
    fourcc = int(cap.get(cv2.CAP_PROP_FOURCC)).to_bytes(4, "little").decode().lower()
    assert fourcc in ("avc1", "h264")
    cap.release()
    assert fx.visible[0].all()  # every dot is seen on the neutral frame
    np.testing.assert_allclose(fx.radius_px, 3.8, atol=1.0)
    if fx.variant != "blur":
        assert not fx.blurred.any()


def test_truth_is_where_the_paint_is(fx):
    """Track convention: x right, y up from the bottom; a visible dot's centre pixel is dot-coloured
    (greener than the skin around it) on the neutral frame."""
    img = _frames(fx.path)[0].astype(np.float64)
    g = img[..., 1] - 0.5 * (img[..., 0] + img[..., 2])
    for m in range(len(fx.names)):
        x, y = fx.truth[0, m]
        col, row = int(x), int(480 - y)  # Track pixel [i, i + 1) is OpenCV column i; y up -> row
        centre = g[row - 1 : row + 2, col - 1 : col + 2].max()
        ring = np.median(g[row - 12 : row + 13, col - 12 : col + 13])
        assert centre > ring + (6 if fx.variant == "dull_paint" else 15), (fx.names[m], centre, ring)


def test_pinhole_matches_blender():
    from bpy_extras.object_utils import world_to_camera_view
    from mathutils import Vector

    fxm._setup_scene((0.2, 0.2, 0.2))
    sc = bpy.context.scene
    bpy.context.view_layer.update()
    pts = np.array([[0.03, -0.05, 0.12], [-0.1, 0.1, -0.02], [0.0, 0.0, fxm.HEAD_C[2]]])
    want = [world_to_camera_view(sc, sc.camera, Vector(p)) for p in pts]
    want = np.array([(u * 640, v * 480) for u, v, _ in want])
    np.testing.assert_allclose(fxm.project(pts), want, atol=1e-3)


def test_dots_near_jaw_outline_and_eyes():
    fx = fxm.footage("clean")
    inside = cv2.distanceTransform(fx.face_mask.astype(np.uint8), cv2.DIST_L2, 5)
    jaw = [n for n in fx.names if n.startswith(("Chin", "Jaw"))]
    assert len(jaw) == 7
    for n in jaw:
        x, y = fx.truth[0, fx.names.index(n)]
        assert 4.5 <= inside[int(480 - y), int(x)] <= 7.5, n
    assert len([n for n in fx.names if n.startswith("Eye")]) == 6
    assert fx.radius_minor_px.min() < 0.6 * fx.radius_px.max()  # foreshortened near the outline


def test_turn_and_nod():
    fx = fxm.footage("clean")
    assert fx.yaw_deg.max() == pytest.approx(25, abs=0.5) and fx.yaw_deg.min() == pytest.approx(-25, abs=0.5)
    assert np.ptp(fx.pitch_deg) >= 10
    # The turn shows: the nose's dot sweeps across the face.
    nose = fx.truth[:, fx.names.index("Nose"), 0]
    assert np.ptp(nose) > 60
    # The expressions move dots relative to the nose (smile, jaw, brow).
    rel = fx.truth - fx.truth[:, [fx.names.index("Nose")]]
    assert np.nanmax(np.linalg.norm(rel - rel[0], axis=-1)[fx.yaw_deg == 0]) > 6


def test_blur_smears_fast_frames():
    fx = fxm.footage("blur")
    speed = np.linalg.norm(np.diff(fx.truth, axis=0), axis=-1)
    assert speed.max() >= 20
    assert fx.blurred.any(1).sum() >= 2 and fx.blurred.sum() >= 30
    i = int(np.argmax(fx.blurred.sum(1)))
    m = int(np.argmax(np.where(fx.visible[i] & fx.blurred[i], speed[min(i, len(speed) - 1)], 0)))
    img = _frames(fx.path)[i].astype(np.float64)
    g = img[..., 1] - 0.5 * (img[..., 0] + img[..., 2])
    x, y = fx.truth[i, m]
    row = int(480 - y)
    line = g[row - 2 : row + 3, max(int(x) - 30, 0) : int(x) + 30].max(0)
    assert (line > line.min() + 0.5 * (line.max() - line.min())).sum() > 2 * 2 * fx.radius_px[m]  # a streak


def test_blink_hides_two_dots_and_lips_press():
    clean, fx = fxm.footage("clean"), fxm.footage("blink_close")
    np.testing.assert_array_equal(clean.yaw_deg, fx.yaw_deg)
    hidden = (clean.visible & ~fx.visible).any(0)
    assert sorted(np.array(fx.names)[hidden]) == sorted(fxm.OCCLUDED)
    assert ((clean.visible & ~fx.visible).sum(0)[hidden] >= 4).all()  # for some frames
    i, j = (fx.names.index(n) for n in fxm.PRESSED)
    d = np.linalg.norm(fx.truth[:, i] - fx.truth[:, j], axis=-1) / (fx.radius_px[i] + fx.radius_px[j])
    assert d.min() == pytest.approx(1.4, abs=0.15)
    assert d[0] > 2.5


def test_cluttered_background_has_distractors():
    fx, plain = fxm.footage("cluttered"), fxm.footage("clean")
    img = _frames(fx.path)[0]
    off = ~cv2.dilate(fx.face_mask.astype(np.uint8), np.ones((25, 25), np.uint8)).astype(bool)
    off[400:] &= False  # not the neck
    b, g, r = (img[..., k].astype(int) for k in range(3))
    bright = (img.min(-1) > 200) & off
    green = (g > r + 40) & (g > b + 40) & off
    red = (r > g + 80) & (r > b + 80) & off
    assert bright.sum() > 500 and green.sum() > 50 and red.sum() > 200
    n_green, _ = cv2.connectedComponents(green.astype(np.uint8))
    assert n_green - 1 >= 4  # several separate green blobs, some dot-sized
    plain0 = _frames(plain.path)[0]
    assert (plain0.min(-1) > 200)[off].sum() == 0


def test_dull_paint_colour():
    fx = fxm.footage("dull_paint")
    img = _frames(fx.path)[0]
    lit = []
    for m in range(len(fx.names)):
        x, y = fx.truth[0, m]
        lit.append(img[int(480 - y), int(x)][::-1])
    rgb = np.array(lit)[np.argsort(np.array(lit)[:, 1])[-10:]].mean(0)  # the best-lit dots
    np.testing.assert_allclose(rgb, (57, 139, 72), atol=25)


# ---------------------------------------------------------------- the measurement

# (dots found on the neutral frame, visible samples missed %) with the default options, Blender 5.0.
TODAY = {
    "clean": (30, 4.6),
    "noisy_h264": (30, 9.2),
    "blur": (30, 6.3),
    "blink_close": (29, 5.5),
    "dull_paint": (28, 13.6),
    "cluttered": (30, 4.8),
}


@pytest.mark.parametrize("variant", VARIANTS)
def test_measure_records_todays_figures(variant):
    r = fxm.measure(variant)
    (fxm.CACHE / f"measure-{variant}.json").write_text(json.dumps(r, indent=1))
    print(fxm.table_row(r))
    assert r["dots"] == 30 and r["neutral_visible"] == 30
    assert 0 <= r["neutral_found"] <= r["neutral_visible"]
    assert r["markers"] == r["neutral_found"] + r["false_markers"]
    assert 0 <= r["missed_samples"] <= r["visible_samples"]
    # Not worse than the figures measured when the fixture landed (margins for a new render's encode).
    found, missed = TODAY[variant]
    assert r["neutral_found"] >= found - 2, r
    assert r["missed_pct"] <= missed + 5.0, r


_XFAIL = pytest.mark.xfail(
    strict=False, reason="not met yet: chin and jaw dots under 1 px wide in shade, dull paint's dots beside the eye"
)


@_XFAIL
@pytest.mark.parametrize("variant", VARIANTS)
def test_target_every_dot_and_nothing_else(variant):
    r = fxm.measure(variant)
    assert r["neutral_found"] == r["neutral_visible"] and r["false_markers"] == 0, r


# The 2 Mbit/s encode is not the same from one render to the next (rate control): 0 to 2 wrong
# samples have been seen on it (faint dots in the noise, a chin sliver or a brow dot at the outline,
# centred 3.3-4.6 px off); the other variants are encoded near-lossless and render the same.
_ALLOWED_WRONG = {"noisy_h264": 4}


@pytest.mark.parametrize("variant", VARIANTS)
def test_no_sample_on_the_wrong_dot(variant):
    r = fxm.measure(variant)
    assert r["wrong_samples"] <= _ALLOWED_WRONG.get(variant, 0), r


@pytest.mark.parametrize(
    "variant",
    [pytest.param(v, marks=_XFAIL) if v in _ALLOWED_WRONG else v for v in VARIANTS],
)
def test_target_no_sample_on_the_wrong_dot(variant):
    r = fxm.measure(variant)
    assert r["wrong_samples"] == 0, r


@_XFAIL
@pytest.mark.parametrize("variant", VARIANTS)
def test_target_few_visible_samples_missed(variant):
    r = fxm.measure(variant)
    assert r["missed_pct"] <= 2.0, r


# With dull paint the faint dots found by the paint's chromaticity (in shade, slivers at the outline)
# are less sharp: median 0.293 px, p95 1.10 px today, on the target's edge.
_SOFT = {"dull_paint": (0.32, 1.2)}


@pytest.mark.parametrize(
    "variant",
    [
        pytest.param(v, marks=pytest.mark.xfail(strict=False, reason="on the edge: faint dull dots"))
        if v in _SOFT
        else v
        for v in VARIANTS
    ],
)
def test_target_subpixel_accuracy(variant):
    r = fxm.measure(variant)
    assert r["median_px"] <= 0.25 and r["p95_px"] <= 1.0, r


@pytest.mark.parametrize("variant", sorted(_SOFT))
def test_accuracy_not_worse_than_today(variant):
    r = fxm.measure(variant)
    median, p95 = _SOFT[variant]
    assert r["median_px"] <= median and r["p95_px"] <= p95, r
