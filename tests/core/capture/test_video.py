"""Face markers from video (addon.core.video): dots drawn with cv2.circle (anti-aliased, 1/256 px
centres) on synthetic faces, written as MJPG/MP4 videos and PNG sequences, then found, tracked
and named; plus the file errors and the reader registration."""

from __future__ import annotations

import math

import numpy as np
import pytest

cv2 = pytest.importorskip("cv2")

from addon.core.capture import mapping, readers, sample, video  # noqa: E402
from addon.core.capture.readers import OptionError  # noqa: E402
from addon.core.errors import FaceLBSError, TrackFormatError  # noqa: E402
from addon.core.track import load_track  # noqa: E402

W, H = 320, 240
SKINS = {"pale": (190, 210, 240), "medium": (110, 150, 200), "dark": (50, 70, 100)}  # BGR
BACKDROPS = {"black": (0, 0, 0), "white": (255, 255, 255), "green screen": (40, 200, 40), "blue": (200, 100, 20)}
DOTS = {"white": (255, 255, 255), "green": (60, 220, 60), "blue": (220, 120, 30), "yellow": (40, 230, 240)}
SUB = 8  # cv2 drawing: coordinates in 1/256 px


def face(
    skin=SKINS["medium"],
    backdrop=(0, 0, 0),
    *,
    rng=None,
    texture=5.0,
    features=True,
    centre=(W / 2, H / 2),
    angle=0.0,
    size=(W, H),
):
    """A face: a skin ellipse (with eyes, brows, nostrils, lips) on a backdrop, plus skin texture."""
    w, h = size
    img = np.full((h, w, 3), backdrop, np.uint8)
    cx, cy = centre
    cv2.ellipse(img, (int(cx), int(cy)), (110, 112), angle, 0, 360, skin, -1, cv2.LINE_AA)
    if features:
        c, s = math.cos(math.radians(angle)), math.sin(math.radians(angle))

        def at(dx, dy):
            return int(round(cx + c * dx - s * dy)), int(round(cy + s * dx + c * dy))

        for side in (-1, 1):
            cv2.ellipse(img, at(40 * side, -25), (14, 7), angle, 0, 360, (235, 235, 235), -1, cv2.LINE_AA)
            cv2.circle(img, at(40 * side, -25), 5, (30, 40, 60), -1, cv2.LINE_AA)
            cv2.line(img, at(40 * side - 16, -42), at(40 * side + 16, -45), (30, 40, 50), 4, cv2.LINE_AA)
            cv2.ellipse(img, at(7 * side, 30), (4, 3), angle, 0, 360, (20, 25, 40), -1, cv2.LINE_AA)
        cv2.ellipse(img, at(0, 65), (28, 9), angle, 0, 360, (70, 60, 170), -1, cv2.LINE_AA)
    if texture:
        rng = rng if rng is not None else np.random.default_rng(0)
        n = cv2.GaussianBlur(rng.normal(0.0, 1.0, (h, w)).astype(np.float32), (0, 0), 1.5) * texture
        img = np.clip(img + n[..., None], 0, 255).astype(np.uint8)
    return img


def dots(img, pts, colour=(255, 255, 255), radius=4.0):
    """Anti-aliased filled discs at sub-pixel centres (OpenCV pixels: centre of pixel i at i)."""
    for (x, y), c in zip(pts, colour if isinstance(colour, list) else [colour] * len(pts)):
        cv2.circle(img, (int(round(x * 256)), int(round(y * 256))), int(round(radius * 256)), c, -1, cv2.LINE_AA, SUB)
    return img


def up(pts, h=H):
    """OpenCV pixel coordinates -> Track pixels (y up, pixel i spans [i, i + 1))."""
    p = np.asarray(pts, dtype=np.float64)
    return np.stack([p[..., 0] + 0.5, h - (p[..., 1] + 0.5)], axis=-1)


# Thirteen dot places on the face (away from its outline, eyes and lips).
FACE_PTS = np.array(
    [
        [110, 60],
        [160, 55],
        [210, 60],
        [95, 125],
        [225, 125],
        [130, 135],
        [190, 135],
        [160, 120],
        [115, 170],
        [205, 170],
        [160, 205],
        [135, 205],
        [185, 205],
    ],
    dtype=np.float64,
)


def write_video(path, frames, fps=25.0, fourcc="MJPG"):
    h, w = frames[0].shape[:2]
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, (w, h))
    assert vw.isOpened()
    for f in frames:
        vw.write(f)
    vw.release()
    return path


def write_sequence(folder, frames, start=1, prefix="frame_", digits=4):
    folder.mkdir(parents=True, exist_ok=True)
    for k, f in enumerate(frames):
        cv2.imwrite(str(folder / f"{prefix}{start + k:0{digits}d}.png"), f)
    return folder / f"{prefix}{start:0{digits}d}.png"


def nearest_errors(found, expected):
    """Per expected point: distance to the nearest found one; per found: to the nearest expected."""
    if len(found) == 0:
        return np.full(len(expected), np.inf), np.zeros(0)
    d = np.linalg.norm(np.asarray(found)[:, None] - np.asarray(expected)[None], axis=-1)
    return d.min(0), d.min(1)


# ---------------------------------------------------------------- detection


@pytest.mark.parametrize("skin", SKINS)
@pytest.mark.parametrize("backdrop", BACKDROPS)
def test_defaults_find_every_dot_colour_on_every_skin_and_backdrop(skin, backdrop):
    """White, green, blue and yellow dots, sub-pixel centres, on textured skin with eyes, brows,
    nostrils and lips: every dot found to a few hundredths of a pixel (white on pale skin: the least
    contrast, 15 levels in its brightest channel), nothing else."""
    rng = np.random.default_rng([list(SKINS).index(skin), list(BACKDROPS).index(backdrop)])
    for name, colour in DOTS.items():
        pts = FACE_PTS + rng.uniform(-0.5, 0.5, FACE_PTS.shape)
        img = dots(face(SKINS[skin], BACKDROPS[backdrop], rng=rng), pts, colour)
        found = video.detect_markers(img)
        miss, extra = nearest_errors(found, up(pts))
        assert len(found) == len(pts) and (extra < 0.5).all(), (name, len(found))
        assert np.median(miss) < 0.08 and miss.max() < 0.2, (name, np.median(miss), miss.max())


def test_a_face_without_dots_has_none():
    rng = np.random.default_rng(2)
    for skin in SKINS.values():
        for backdrop in BACKDROPS.values():
            assert len(video.detect_markers(face(skin, backdrop, rng=rng))) == 0, (skin, backdrop)


def test_pixel_centre_convention():
    """A dot centred on OpenCV pixel (40, 30) is at (40.5, H - 30.5) in the Track: pixel i spans [i, i+1), y up."""
    skin = np.full((H, W, 3), SKINS["medium"], np.uint8)
    centres = [(40.0, 30.0), (200.25, 171.75), (100.5, 100.5), (60.125, 80.875)]
    img = dots(skin.copy(), centres, radius=5.0)
    found = video.detect_markers(img)
    order = video.reading_order(np.array(centres))
    # cv2's anti-aliased disc itself sits up to ~0.03 px off its nominal centre ...
    np.testing.assert_allclose(found, up(np.array(centres)[order]), atol=0.04)
    # ... and the detector finds the intensity centroid of what was drawn to a thousandth of a pixel.
    for (x, y), got in zip(np.array(centres)[order], found):
        one = dots(skin.copy(), [(x, y)], radius=5.0)
        w = (one.astype(np.float64) - skin).sum(-1)
        rows, cols = np.mgrid[0:H, 0:W]
        drawn = [(w * cols).sum() / w.sum(), (w * rows).sum() / w.sum()]
        np.testing.assert_allclose(got, up(np.array(drawn)), atol=1e-3)


@pytest.mark.parametrize("radius", [2.0, 3.0, 6.0])
def test_centroids_across_dot_sizes(radius):
    rng = np.random.default_rng(int(radius * 10))
    grid = np.stack(np.meshgrid(np.arange(6) * 30 + 85, np.arange(4) * 30 + 75), -1).reshape(-1, 2)
    pts = grid + rng.uniform(-0.5, 0.5, grid.shape)
    img = dots(face(rng=rng, features=False, texture=3), pts, radius=radius)
    found = video.detect_markers(img)
    miss, _ = nearest_errors(found, up(pts))
    assert len(found) == len(pts)
    assert miss.max() < 0.12, miss.max()


def test_colour_option_picks_one_paint():
    rng = np.random.default_rng(5)
    pts = FACE_PTS + rng.uniform(-0.5, 0.5, FACE_PTS.shape)
    cols = [list(DOTS.values())[i % 4] for i in range(len(pts))]
    img = dots(face(rng=rng), pts, cols)
    assert len(video.detect_markers(img)) == len(pts)
    for k, name in enumerate(DOTS):
        want = up(pts[k::4])
        found = video.detect_markers(img, color=name)
        miss, extra = nearest_errors(found, want)
        assert len(found) == len(want) and miss.max() < 0.15 and extra.max() < 0.15, name
    # An (r, g, b) colour works like a name.
    g = DOTS["green"]
    assert len(video.detect_markers(img, color=(g[2], g[1], g[0]))) == len(pts[1::4])


def test_bright_and_dark_modes():
    rng = np.random.default_rng(6)
    pts = FACE_PTS + rng.uniform(-0.5, 0.5, FACE_PTS.shape)
    img = face(rng=rng, features=False)
    dots(img, pts[:6], (255, 255, 255))
    dots(img, pts[6:], (20, 20, 30))  # black eyeliner dots
    assert len(video.detect_markers(img)) == 6  # the default ignores dark spots
    bright = video.detect_markers(img, color="bright")
    dark = video.detect_markers(img, color="dark")
    assert nearest_errors(bright, up(pts[:6]))[0].max() < 0.15 and len(bright) == 6
    assert nearest_errors(dark, up(pts[6:]))[0].max() < 0.15 and len(dark) == 7


def test_radius_threshold_and_region_options():
    rng = np.random.default_rng(7)
    img = face(rng=rng, features=False)
    small = np.array([[100.3, 80.6], [220.1, 80.2]])
    big = np.array([[100.7, 170.4], [220.5, 170.9]])
    faint = np.array([[160.2, 125.3]])
    dots(img, small, radius=2.5)
    dots(img, big, radius=7.0)
    dots(img, faint, colour=(150, 180, 220), radius=4.0)  # a little brighter than the skin
    assert len(video.detect_markers(img, max_radius=8)) == 5
    only_big = video.detect_markers(img, min_radius=6.5, max_radius=8)
    assert nearest_errors(only_big, up(big))[1].max() < 0.2 and len(only_big) == 2
    only_small = video.detect_markers(img, max_radius=3.0)
    assert nearest_errors(only_small, up(small))[1].max() < 0.2 and len(only_small) == 2
    assert len(video.detect_markers(img, max_radius=8, threshold=60)) == 4  # the faint one drops out
    roi = video.detect_markers(img, max_radius=8, roi=(180, 40, 140, 80))  # x, y, width, height
    assert nearest_errors(roi, up(small[1:]))[1].max() < 0.2 and len(roi) == 1


def test_bad_detection_options_are_programming_errors():
    img = face()
    for kw in (
        {"color": "purple"},
        {"color": (1, 2)},
        {"color": (0, 0, 0)},
        {"min_radius": 0},
        {"min_radius": 5, "max_radius": 3},
        {"threshold": -1},
        {"roi": (0, 0, 0, 10)},
        {"roi": "face"},
        {"scale": 3},
        {"min_roundness": 2},
        {"max_radius": math.nan},
    ):
        with pytest.raises(OptionError):
            video.detect_markers(img, **kw)
    with pytest.raises(FaceLBSError, match="outside"):
        video.detect_markers(img, roi=(400, 10, 20, 20))


# ---------------------------------------------------------------- tracking (pure)


def test_track_detections_identity_gaps_and_reacquisition():
    """Points only: a lattice turning and sliding fast (up to 40% of its spacing a frame), one
    point gone for frames 6-13, detections shuffled every frame."""
    rng = np.random.default_rng(11)
    base = np.stack(np.meshgrid(np.arange(5) * 30.0, np.arange(4) * 30.0), -1).reshape(-1, 2)
    base += rng.uniform(-6, 6, base.shape)
    F = 30
    t = np.arange(F, dtype=np.float64)
    shift = np.stack([120 + 12 * t - 0.2 * t**2, 80 + 8 * np.sin(t / 3) * t / 4], -1)
    ang = 0.3 * np.sin(t / 6)
    truth = np.empty((F, len(base), 2))
    frames = []
    for k in range(F):
        c, s = math.cos(ang[k]), math.sin(ang[k])
        truth[k] = base @ np.array([[c, s], [-s, c]]) + shift[k]
        keep = np.ones(len(base), bool)
        if 6 <= k <= 13:
            keep[7] = False
        pts = truth[k][keep]
        frames.append(pts[rng.permutation(len(pts))])
    pos = video.track_detections(frames, 0)
    order = np.argmin(np.linalg.norm(truth[0][:, None] - pos[0][None], axis=-1), axis=1)
    pos = pos[:, order]
    gone = np.zeros((F, len(base)), bool)
    gone[6:14, 7] = True
    np.testing.assert_array_equal(np.isnan(pos[..., 0]), gone)
    np.testing.assert_allclose(pos[~gone], truth[~gone], atol=1e-9)


def test_track_detections_from_a_middle_neutral_frame_and_a_sudden_jump():
    base = np.array([[0, 0], [40, 5], [80, 0], [20, 40], [60, 45], [40, 80]], dtype=np.float64) + 100
    F = 16
    truth = np.stack([base + [3.0 * k, -2.0 * k] for k in range(F)])
    truth[10:] += [35.0, 0.0]  # the camera was bumped: every point jumps a spacing
    frames = [truth[k][::-1].copy() for k in range(F)]
    pos = video.track_detections(frames, 5)
    np.testing.assert_allclose(pos, truth[:, ::-1], atol=1e-9)


def test_track_detections_ignores_a_stray_dot_beyond_the_gate():
    base = np.array([[0, 0], [30, 0], [0, 30], [30, 30], [15, 60]], dtype=np.float64)
    frames = [base.copy() for _ in range(8)]
    for k in range(3, 6):
        frames[k] = np.vstack([base[[0, 1, 2, 4]], [[55, 31]]])  # marker 3 hidden, a stray 25 px away
    pos = video.track_detections(frames, 0, gate=10.0)  # (found again within 2 gates)
    assert np.isnan(pos[3:6, 3]).all() and np.isfinite(pos[6:, 3]).all()
    assert np.isfinite(np.delete(pos, 3, axis=1)).all()


def test_reading_order_rows():
    pts = np.array([[50, 12], [10, 10], [30, 9], [20, 40], [40, 41], [35, 70]], dtype=np.float64)
    np.testing.assert_array_equal(video.reading_order(pts), [1, 2, 0, 3, 4, 5])


# ---------------------------------------------------------------- whole takes


def moving_face_take(n=30, hide=None, rng=None, speed=1.0, fourcc="MJPG"):
    """Frames of the face turning and sliding with the 13 dots riding on it (plus a smile).

    Returns frames and the dots' OpenCV centres (n, 13, 2); hide: {dot: frames} not drawn.
    """
    rng = rng if rng is not None else np.random.default_rng(3)
    frames, truth = [], []
    for k in range(n):
        t = k / n
        ang = 12.0 * math.sin(2 * math.pi * t) * speed
        cx = W / 2 + 25 * math.sin(2 * math.pi * t * 1.5) * speed
        cy = H / 2 + 8 * math.sin(2 * math.pi * t) * speed
        c, s = math.cos(math.radians(ang)), math.sin(math.radians(ang))
        rel = FACE_PTS - [W / 2, H / 2]
        smile = np.zeros_like(rel)
        smile[-2:, 0] = [-4.0, 4.0]
        smile[-2:, 1] = -3.0
        rel = rel + smile * math.sin(math.pi * t) ** 2
        pts = np.stack([cx + c * rel[:, 0] - s * rel[:, 1], cy + s * rel[:, 0] + c * rel[:, 1]], -1)
        img = face(rng=rng, centre=(cx, cy), angle=ang)
        keep = [j for j in range(len(pts)) if not (hide and k in hide.get(j, ()))]
        frames.append(dots(img, pts[keep]))
        truth.append(pts)
    return frames, np.array(truth)


def test_extract_track_from_mjpg_avi(tmp_path):
    frames, truth = moving_face_take()
    path = write_video(tmp_path / "take.avi", frames, fps=25.0)
    tr = video.extract_track(path)
    assert (tr.units, tr.up_axis, tr.format, tr.dims) == ("px", "Y", "video", 2)
    assert tr.rate == 25.0 and tr.rate_from_file and tr.first_frame == 1 and tr.source == str(path)
    assert tr.n_frames == 30 and tr.names == [f"M{i:02d}" for i in range(1, 14)]
    assert any("y up" in w for w in tr.warnings)
    # Names in reading order of the neutral frame (0).
    order = video.reading_order(truth[0])
    err = np.linalg.norm(tr.positions - up(truth[:, order]), axis=-1)
    assert np.isfinite(err).all()
    assert np.median(err) < 0.15 and err.max() < 0.6, (np.median(err), err.max())


def test_fast_motion_keeps_identities(tmp_path):
    """Three times the motion (the face slides up to ~25 px a frame, dots 40-60 px apart): no swaps."""
    frames, truth = moving_face_take(n=24, speed=3.0)
    tr = video.extract_track(write_video(tmp_path / "fast.avi", frames))
    order = video.reading_order(truth[0])
    err = np.linalg.norm(tr.positions - up(truth[:, order]), axis=-1)
    assert np.isfinite(err).all() and err.max() < 0.8


def test_blink_is_a_gap_and_the_marker_comes_back(tmp_path):
    """Dot 5 hidden on frames 9-15 while the face moves, dot 12 on frames 20-21: gaps exactly there,
    the same names after, and the neighbours untouched."""
    hide = {5: range(9, 16), 12: range(20, 22)}
    frames, truth = moving_face_take(hide=hide)
    first = write_sequence(tmp_path / "frames", frames)
    tr = load_track(first, default_rate=30.0)
    assert tr.format == "video" and tr.rate == 30.0 and not tr.rate_from_file and tr.first_frame == 1
    order = list(video.reading_order(truth[0]))
    gone = np.zeros((30, 13), bool)
    for j, ks in hide.items():
        gone[list(ks), order.index(j)] = True
    np.testing.assert_array_equal(np.isnan(tr.positions[..., 0]), gone)
    err = np.linalg.norm(tr.positions - up(truth[:, order]), axis=-1)
    assert np.nanmax(err) < 0.15
    assert any("gaps" in w and tr.names[order.index(5)] in w for w in tr.warnings)


def test_neutral_frame_sets_identities_and_names(tmp_path):
    frames, truth = moving_face_take(n=20)
    path = write_video(tmp_path / "take.avi", frames)
    tr = video.extract_track(path, neutral_frame=12)
    order = video.reading_order(truth[12])
    err = np.linalg.norm(tr.positions - up(truth[:, order]), axis=-1)
    assert np.isfinite(err).all() and err.max() < 0.6
    with pytest.raises(FaceLBSError, match="neutral frame index 40 is past the end of the take \\(20 frames\\)"):
        video.extract_track(path, neutral_frame=40)


def test_dots_that_appear_later_are_not_markers(tmp_path):
    frames, truth = moving_face_take(n=12)
    for k in range(6, 12):
        dots(frames[k], [(40 + 3 * k, 200)])  # a stray bright speck on the backdrop
    tr = video.extract_track(write_video(tmp_path / "stray.avi", frames))
    assert tr.n_markers == 13 and np.isfinite(tr.positions).all()


def layout_face(names_pts, scale=180.0, angle=4.0, centre=(W / 2, H / 2 + 95)):
    """Draw a layout (y up, lateral = image right) as dots on a plain skin frame (OpenCV pixels)."""
    lay = np.array(list(names_pts.values()), dtype=np.float64)
    c, s = math.cos(math.radians(angle)), math.sin(math.radians(angle))
    x = centre[0] + scale * (c * lay[:, 0] - s * lay[:, 1])
    y = centre[1] - scale * (s * lay[:, 0] + c * lay[:, 1])
    return np.stack([x, y], -1)


def test_layout_names_the_markers(tmp_path):
    human = sample.LAYOUTS["HUMAN"]
    pts = layout_face(human, scale=230.0, centre=(W / 2 + 0.3, H - 4.7))
    rng = np.random.default_rng(9)
    pts += rng.uniform(-1.5, 1.5, pts.shape)  # the actor's face is not the layout's
    img = dots(np.full((H + 20, W, 3), SKINS["pale"], np.uint8), pts, radius=2.5)
    path = write_sequence(tmp_path / "one", [img])
    want = {n: up(p, H + 20) for n, p in zip(human, pts)}
    for layout in ("HUMAN", "optitrack_face_33", list(human.items()), dict(human)):
        tr = video.extract_track(path, layout=layout, min_radius=1.5)
        assert sorted(tr.names) == sorted(human), layout
        got = dict(zip(tr.names, tr.positions[0]))
        for n in human:
            np.testing.assert_allclose(got[n], want[n], atol=0.15, err_msg=f"{layout!r} {n}")
    # One dot missing and a stray one: the rest still named, the stray one M01, both reported.
    missing = list(human).index("Nose_Tip")
    img2 = dots(np.full((H + 20, W, 3), SKINS["pale"], np.uint8), np.delete(pts, missing, axis=0), radius=2.5)
    dots(img2, [(20.0, 20.0)], radius=2.5)
    tr = video.extract_track(write_sequence(tmp_path / "two", [img2]), layout="HUMAN", min_radius=1.5)
    assert "Nose_Tip" not in tr.names and "M01" in tr.names and len(tr.names) == 33
    assert any("match no layout point: named M01" in w for w in tr.warnings)
    assert any("have no marker on the neutral frame: Nose_Tip" in w for w in tr.warnings)


def test_bad_layouts(monkeypatch):
    with pytest.raises(FaceLBSError, match="no mapping preset 'nope'"):
        video.layout_points("nope")
    # A preset names the capture's markers; the positions are those of the feature points they map to.
    names, pts = video.layout_points("animface_41")
    m = mapping.mapping_of(mapping.load_preset("animface_41"))
    assert names == list(m)
    np.testing.assert_array_equal(pts, [sample.LAYOUTS["HUMAN"][m[n]] for n in names])
    odd = {"format": "facelbs-mapping", "version": 1, "name": "odd", "mapping": {"E": "Ear_L", "N": "Nose_Tip"}}
    monkeypatch.setattr(mapping, "load_preset", lambda name: odd)
    with pytest.raises(FaceLBSError, match="mapping preset 'odd' has no 2D positions for 'Ear_L'"):
        video.layout_points("odd")
    with pytest.raises(OptionError, match="names 'A' twice"):
        video.layout_points([("A", (0, 0)), ("A", (1, 1))])
    with pytest.raises(OptionError, match="a layout entry"):
        video.layout_points([("A", "here"), ("B", (1, 1))])


def test_no_markers_is_a_clear_error(tmp_path):
    rng = np.random.default_rng(4)
    path = write_video(tmp_path / "plain.avi", [face(rng=rng) for _ in range(3)])
    with pytest.raises(FaceLBSError) as info:
        video.extract_track(path)
    msg = str(info.value)
    assert msg.startswith("plain.avi, frame 0: no marker dots found on the neutral frame")
    assert "threshold" in msg and "color=" in msg and "roi=" in msg
    # Dots fainter than the threshold asked for: the message says how strong the strongest spot is.
    img = dots(face(rng=rng, features=False), FACE_PTS, colour=(130, 170, 220))
    path2 = write_sequence(tmp_path / "faint", [img])
    with pytest.raises(FaceLBSError, match=r"strongest spot reaches \d+\).*lower threshold"):
        video.extract_track(path2, threshold=120)


def test_unreadable_files(tmp_path):
    with pytest.raises(FaceLBSError, match="file not found"):
        video.extract_track(tmp_path / "nope.mp4")
    text = tmp_path / "notes.mp4"
    text.write_text("hello world\n")
    with pytest.raises(
        TrackFormatError,
        match="notes.mp4: OpenCV cannot read this video: it is not a video "
        "file OpenCV's FFmpeg knows; it looks like text starting 'hello",
    ):
        video.extract_track(text)
    good = write_video(tmp_path / "good.avi", [face() for _ in range(4)])
    data = good.read_bytes()
    cut = tmp_path / "cut.avi"
    cut.write_bytes(data[:300])
    with pytest.raises(
        TrackFormatError, match="cut.avi: OpenCV cannot read this video: the file is damaged or incomplete"
    ):
        video.extract_track(cut)
    # A container OpenCV's FFmpeg opens, with a codec it has no decoder for.
    odd = tmp_path / "odd.avi"
    odd.write_bytes(data.replace(b"MJPG", b"ZZZZ"))
    with pytest.raises(
        TrackFormatError,
        match=r"odd.avi: OpenCV cannot read this video: its codec \('ZZZZ'\) "
        r"is not one OpenCV's FFmpeg can decode",
    ):
        video.extract_track(odd)
    png = tmp_path / "broken_0001.png"
    png.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(range(256)) * 4)
    with pytest.raises(TrackFormatError, match="broken_0001.png: a PNG image that OpenCV cannot decode"):
        load_track(png)


def test_image_sequence_files(tmp_path):
    frames, _truth = moving_face_take(n=6)
    first = write_sequence(tmp_path / "seq", frames, start=7, prefix="shot.", digits=3)
    (tmp_path / "seq" / "shot.014.png").write_bytes((tmp_path / "seq" / "shot.007.png").read_bytes())
    (tmp_path / "seq" / "other.008.png").write_bytes((tmp_path / "seq" / "shot.007.png").read_bytes())
    files = video.image_sequence(first)
    assert [f.rsplit("/", 1)[-1] for f in files] == [f"shot.{k:03d}.png" for k in range(7, 13)]  # stops at 013
    tr = video.extract_track(first)
    assert tr.n_frames == 6 and tr.first_frame == 7 and tr.rate == 24.0 and not tr.rate_from_file
    assert any("image sequence has no frame rate" in w for w in tr.warnings)
    cv2.imwrite(str(tmp_path / "seq" / "shot.010.png"), np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(TrackFormatError, match="frame 3: image shot.010.png is 10x10, the sequence's first 320x240"):
        video.extract_track(first)


def test_mp4_and_load_track_options(tmp_path):
    frames, truth = moving_face_take(n=15)
    path = write_video(tmp_path / "take.mp4", frames, fps=30.0, fourcc="mp4v")
    assert readers.find_reader(path.read_bytes()[:64], path).name == "video"
    tr = load_track(path, color="white", max_radius=6, units="unknown")
    assert tr.rate == 30.0 and tr.units == "unknown" and tr.n_markers == 13
    order = video.reading_order(truth[0])
    err = np.linalg.norm(tr.positions - up(truth[:, order]), axis=-1)
    assert err.max() < 0.8
    with pytest.raises(OptionError, match="the video reader takes no option colour"):
        load_track(path, colour="white")


def test_progress_cancel_and_steps(tmp_path):
    frames, _truth = moving_face_take(n=40)
    path = write_video(tmp_path / "take.avi", frames)
    seen = []
    tr = video.extract_track(path, progress=lambda f: seen.append(f))
    assert tr.n_frames == 40 and seen[-1] == 1.0 and seen == sorted(seen) and len(seen) >= 3
    assert all(0.0 <= f <= 1.0 for f in seen)
    calls = []

    def stop(f):
        calls.append(f)
        return False

    with pytest.raises(video.ExtractionCancelled, match="take.avi: cancelled"):
        video.extract_track(path, progress=stop)
    assert len(calls) == 1
    with video.MarkerExtraction(path) as ex:
        assert (ex.width, ex.height, ex.rate) == (W, H, 25.0)
        steps = 0
        while ex.step(max_frames=5):
            steps += 1
            assert 0 < ex.fraction < 1 and ex.frames_read == 5 * steps
        assert ex.done and ex.n_frames == 40
        stepped = ex.result()
    np.testing.assert_array_equal(stepped.positions, tr.positions)
    assert stepped.names == tr.names


def test_reader_registration():
    r = next(r for r in readers.readers() if r.name == "video")
    assert readers.readers()[0] is r  # before the C3D sniffer (PNG's byte 1 is 'P')
    assert {".mp4", ".mov", ".avi", ".mkv", ".png", ".jpg"} <= set(r.extensions)
    mp4 = b"\x00\x00\x00\x20ftypisom" + bytes(64)
    mkv = b"\x1a\x45\xdf\xa3" + bytes(64)
    avi = b"RIFF\x00\x10\x00\x00AVI LIST" + bytes(64)
    png = b"\x89PNG\r\n\x1a\n" + bytes(64)
    for head in (mp4, mkv, avi, png):
        assert readers.find_reader(head, "x") is r
    assert readers.find_reader(b"\x00\x01\x02\x03" * 32, "clip.mts") is r  # by extension when binary
    assert readers.find_reader(b"BMI,height\n1,2\n", "x.csv").name == "csv"  # text starting 'BM'
    assert readers.find_reader(b"Frame,A_X,A_Y\n", "take.mp4").name == "csv"  # text is never a video
    ts_like = b"".join(b"G" + b"x,1,2\n" * 30 + b"abcdef\n" for _ in range(3))  # 188-byte rows: "G" at 0, 188, 376
    assert ts_like[188:189] == b"G" and ts_like[376:377] == b"G"
    assert readers.find_reader(ts_like, "x.csv").name == "csv"
