"""Marker identity through a take (tracking + identity, points only): 30 dots on a head that turns
+-25 degrees and nods under a perspective camera, dots hidden by the brow or a blink, stray blobs
beside a hidden dot, motion blur that leaves 0-2 dots for a few frames, lips pressed together.
The rule: a sample is its own dot or a gap, never another's."""

from __future__ import annotations

import math

import numpy as np
import pytest

from addon.core.capture import video
from addon.core.capture.video import depth, identity, relink, tracking

# (longitude, latitude) degrees of 30 dots on an ellipsoid head (0, 0: the front).
DOTS = [
    (-22, 38), (0, 40), (22, 38), (-30, 24), (-12, 22), (12, 22), (30, 24),
    (-26, 8), (26, 8), (-8, 6), (8, 6), (0, -2), (-38, -4), (38, -4),
    (-18, -12), (18, -12), (-6, -18), (6, -18), (-20, -26), (20, -26),
    (0, -22), (0, -29), (-40, -22), (40, -22), (-30, -36), (30, -36),
    (-12, -44), (12, -44), (0, -50), (-46, 10),
]  # fmt: skip
HEAD = np.array([80.0, 78.0, 105.0])  # semi-axes: lateral, depth, height (px at the head's distance)


def head_take(F=120, seed=0, yaw=25.0, nod=12.0):
    """truth (F, 30, 2) image positions (y down) and facing (F, 30) (dot turned towards the camera)."""
    lon = np.radians([d[0] for d in DOTS])
    lat = np.radians([d[1] for d in DOTS])
    a, b, c = HEAD
    p = np.stack([a * np.cos(lat) * np.sin(lon), -b * np.cos(lat) * np.cos(lon), c * np.sin(lat)], -1)
    n = p / HEAD**2
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    t = np.arange(F) / F
    yaws = np.radians(yaw * np.sin(2 * math.pi * t))
    nods = np.radians(nod * np.sin(2 * math.pi * 2 * t))
    truth, facing = np.empty((F, len(DOTS), 2)), np.empty((F, len(DOTS)))
    for k in range(F):
        cy, sy, cp, sp = math.cos(yaws[k]), math.sin(yaws[k]), math.cos(nods[k]), math.sin(nods[k])
        Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
        Rx = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
        R = Rx @ Rz
        q = p @ R.T
        q[:, 2] += 4 * math.sin(2 * math.pi * 3 * t[k])  # mouth-ish bob of the whole head
        depth = 700.0 + q[:, 1]
        f = 700.0
        truth[k] = np.stack([320 + f * q[:, 0] / depth, 240 - f * q[:, 2] / depth], -1)
        facing[k] = -(n @ R.T)[:, 1]
    return truth, facing


def frames_of(truth, visible, rng, noise=0.15, strays=()):
    out = [truth[0][visible[0]].copy()]  # the neutral frame in truth order
    for k in range(1, len(truth)):
        pts = truth[k][visible[k]] + rng.normal(0, noise, (int(visible[k].sum()), 2))
        extra = [s for (kk, s) in strays if kk == k]
        if extra:
            pts = np.vstack([pts, np.array(extra, dtype=np.float64)])
        out.append(pts[rng.permutation(len(pts))])
    return out


def score(pos, truth, visible):
    """(samples more than 3 px from their dot, visible samples missed); columns matched to truth
    on the first frame (the neutral one)."""
    d = np.linalg.norm(truth[0][:, None] - pos[0][None], axis=-1)
    pos = pos[:, np.argmin(d, axis=1)]
    err = np.linalg.norm(pos - truth, axis=-1)
    found = np.isfinite(err)
    wrong = int((found & ~(err <= 3.0)).sum()) + int((found & ~visible).sum())
    missed = int((visible & ~found).sum())
    return wrong, missed


def test_turning_nodding_head_keeps_identities():
    truth, facing = head_take()
    rng = np.random.default_rng(1)
    visible = facing > 0.15
    res = tracking.track_markers(frames_of(truth, visible, rng), 0)
    wrong, missed = score(res.positions, truth, visible)
    assert wrong == 0 and missed <= 0.02 * visible.sum(), (wrong, missed)
    assert res.confidence.shape == visible.shape
    assert (res.confidence[~np.isfinite(res.positions[..., 0])] == 0).all()
    assert np.median(res.confidence[visible]) > 0.8


def test_a_hidden_dot_is_a_gap_not_its_neighbour_and_strays_are_left():
    """Brow dots hidden for 20 frames, a stray blob appearing beside each, a neighbour hidden too:
    the hidden markers are gaps, nobody takes a neighbour's dot or a stray."""
    truth, facing = head_take(F=80)
    rng = np.random.default_rng(2)
    visible = facing > 0.15
    visible[20:40, 4] = visible[20:40, 5] = False  # the brow ridge during a nod
    visible[25:32, 9] = False  # and the neighbour below for a while
    strays = [(k, truth[k, 4] + [9.0, 5.0]) for k in range(22, 38)]
    strays += [(k, truth[k, 5] + [-8.0, -6.0]) for k in range(30, 40)]
    res = tracking.track_markers(frames_of(truth, visible, rng, strays=strays), 0)
    wrong, missed = score(res.positions, truth, visible)
    assert wrong == 0, wrong
    assert missed <= 0.02 * visible.sum(), missed
    assert np.isnan(res.positions[20:40, [4, 5]]).all()


def test_motion_blur_then_every_marker_found_again_none_one_over():
    """A fast turn with 6 blurred frames (0-2 dots found, some of them streak centres off by a few
    px: never taken), then sharp again: every marker back on its own dot."""
    truth, facing = head_take(F=60, yaw=25.0)
    truth[30:] += np.linspace(0, 1, 30)[:, None, None] * [90.0, 10.0]  # and a fast slide
    truth[36:] += [28.0, 0.0]  # the face moved during the blur a dot spacing and more
    rng = np.random.default_rng(3)
    visible = facing > 0.15
    blur = np.zeros(len(truth), bool)
    blur[30:36] = True
    seen = visible.copy()
    seen[blur] = False
    seen[31, 11] = seen[33, [3, 20]] = True
    res = tracking.track_markers(frames_of(truth, seen, rng), 0)
    wrong, missed = score(res.positions, truth, seen)
    assert wrong == 0, wrong
    assert missed <= 0.02 * seen[~blur].sum(), missed


def test_pressed_lips_and_a_close_pair_keep_apart():
    truth, facing = head_take(F=60, yaw=8.0, nod=4.0)
    t = np.sin(np.linspace(0, math.pi, 60)) ** 2
    mid = 0.5 * (truth[:, 20] + truth[:, 21])
    # Upper and lower lip dots pressed to 1.4 diameters (about 10 px) and back.
    for j in (20, 21):
        truth[:, j] += (mid - truth[:, j]) * (0.5 * t)[:, None]
    rng = np.random.default_rng(4)
    visible = facing > 0.15
    visible[28:33, 21] = False
    res = tracking.track_markers(frames_of(truth, visible, rng), 0)
    wrong, missed = score(res.positions, truth, visible)
    assert wrong == 0 and missed <= 0.02 * visible.sum(), (wrong, missed)


def test_a_lost_marker_is_not_found_on_an_ambiguous_dot():
    """Marker 1 lost; a dot appears half-way between its predicted place and marker 0's: not taken."""
    base = np.array([[0, 0], [30, 0], [0, 30], [30, 30], [15, 60], [60, 15]], dtype=np.float64) + 100
    frames = [base.copy() for _ in range(8)]
    for k in range(2, 6):
        frames[k] = np.vstack([base[[0, 2, 3, 4, 5]]])
    frames[6] = np.vstack([base[[0, 2, 3, 4, 5]], [[115.0, 100.0]]])
    res = tracking.track_markers(frames, 0)
    assert np.isnan(res.positions[2:7, 1]).all() and np.isfinite(res.positions[7, 1]).all()


def test_detection_confidence_lowers_the_sample_confidence():
    base = np.array([[0, 0], [30, 0], [0, 30], [30, 30]], dtype=np.float64)
    z = np.zeros(4)
    dets = [video.Detections(base.copy(), z + 4, z + 1, z + 50) for _ in range(3)]
    dets[2].score = np.array([1.0, 0.4, 1.0, 1.0])
    res = tracking.track_markers(dets, 0)
    assert res.confidence[1].min() > 0.9 and res.confidence[2, 1] == pytest.approx(0.4, abs=0.02)
    assert res.doubtful[2].tolist() == [False, True, False, False]


def test_register_finds_a_jump_of_the_whole_face():
    rng = np.random.default_rng(5)
    pred = rng.uniform(0, 200, (25, 2))
    c, s = math.cos(0.05), math.sin(0.05)
    det = 1.02 * pred @ np.array([[c, -s], [s, c]]).T + [37.0, -12.0]
    motion, sc = identity.register(pred, det[rng.permutation(25)], np.full(25, 8.0), np.full(25, 16.0))
    np.testing.assert_allclose(identity.apply_motion(motion, pred), det, atol=1e-6)
    assert sc == pytest.approx(25.0)


def _head_depths():
    lon = np.radians([d[0] for d in DOTS])
    lat = np.radians([d[1] for d in DOTS])
    return -HEAD[1] * np.cos(lat) * np.cos(lon)  # towards the camera is negative: the nose's side


def test_depth_learned_from_the_tracks_predicts_a_turned_head():
    """Depths learned from the 2D tracks of a turning head: in the dots' order of true depth, and
    a hidden dot's place from the others is several times closer than a flat layout's."""
    truth, facing = head_take(F=90)
    visible = facing > 0.15
    cur = np.where(visible[..., None], truth, np.nan)
    dep = depth.LayoutDepth(truth[0], identity.Layout.of(truth[0]).spacing)
    for k in range(len(truth)):
        dep.add(cur[k], visible[k])
    flat = depth.LayoutDepth(truth[0], identity.Layout.of(truth[0]).spacing)
    held = 11  # the dot at the front (a nose tip), left out of each frame's fit
    errs, flat_errs = [], []
    for k in range(len(truth)):
        seen = visible[k].copy()
        seen[held] = False
        p, q = dep.predict(cur[k], seen), flat.predict(cur[k], seen)
        if visible[k, held] and p is not None:
            errs.append(np.linalg.norm(p[held] - truth[k, held]))
            flat_errs.append(np.linalg.norm(q[held] - truth[k, held]))
    z = dep.z
    assert abs(np.corrcoef(z, _head_depths())[0, 1]) > 0.9, z
    assert np.max(errs) < 2.0 and np.max(flat_errs) > 3 * np.max(errs), (np.max(errs), np.max(flat_errs))


def test_a_flat_face_learns_no_depth():
    """Dots on a plane that slides, turns in the image and scales: no depth to learn, all zeros."""
    rng = np.random.default_rng(4)
    ref = rng.uniform(100, 300, (20, 2))
    dep = depth.LayoutDepth(ref, identity.Layout.of(ref).spacing)
    for k in range(60):
        a, s = 0.01 * k, 1 + 0.003 * k
        R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        cur = s * ref @ R.T + [2.0 * k, -k] + rng.normal(0, 0.1, ref.shape)
        dep.add(cur, np.ones(20, bool))
    assert dep.predict(cur, np.ones(20, bool)) is not None
    np.testing.assert_array_equal(dep.z, 0.0)


def test_short_runs_between_gaps_are_gaps():
    """A marker seen again for 1 or 2 frames between gaps becomes a gap; 3 frames stay, and so do
    the neutral frame and runs at the take's ends."""
    F = 14
    pos = np.zeros((F, 1, 2))
    seen = np.array([1, 1, 0, 1, 0, 0, 1, 1, 0, 1, 1, 1, 0, 1], bool)
    pos[~seen] = np.nan
    conf = seen[:, None].astype(float)
    p, c = tracking.without_lone_samples(pos, conf, neutral=0)
    kept = np.isfinite(p[:, 0, 0])
    np.testing.assert_array_equal(kept, [1, 1, 0, 0, 0, 0, 0, 0, 0, 1, 1, 1, 0, 1])
    assert (c[~kept] == 0).all()
    p, _c = tracking.without_lone_samples(pos, conf, neutral=3)
    assert np.isfinite(p[3, 0, 0])


def test_relink_closes_gaps_from_the_samples_next_to_them():
    """A chin dot (far behind the face's plane) lost for 10 frames while the jaw drops it 12 px (its
    neighbours do not follow): found again on its own dot all through, from the sample before the
    gap moved by the face's motion; where its dot is hidden, a stray beside it is not taken, and a
    neighbour lost at the same time keeps its own dot."""
    truth, _facing = head_take(F=80)
    chin, nb = 28, 27
    truth[:, chin, 1] += 12.0 * np.clip((np.arange(80) - 30) / 8.0, 0, 1)  # the jaw opens and stays open
    lay = identity.Layout.of(truth[0])
    pos = truth.copy()
    pos[30:40, chin] = np.nan
    pos[34:37, nb] = np.nan
    frames = [(truth[k].copy(), None) for k in range(80)]
    hidden = [36, 37]
    for k in hidden:  # the chin's dot hidden, a stray 5 px beside it
        xy = np.delete(truth[k], chin, axis=0)
        frames[k] = (np.vstack([xy, truth[k, chin] + [5.0, 0.0]]), None)
    tol = 0.3 * lay.spacing  # the tracker's reacquisition tolerance
    out, conf = relink.relink(pos, np.isfinite(pos[..., 0]).astype(float), frames, lay.ref, lay.spacing, tol)
    back = [k for k in range(30, 40) if k not in hidden]
    np.testing.assert_allclose(out[back, chin], truth[back, chin], atol=1e-9)
    assert np.isnan(out[hidden, chin]).all()
    np.testing.assert_allclose(out[34:37, nb], truth[34:37, nb], atol=1e-9)
    assert (conf[back, chin] > 0.3).all() and (conf[hidden, chin] == 0).all()
    # The spatial look the tracker has is 12 px off by then: this is what it could not do.
    G = depth.camera_places(lay.ref, np.zeros(30), np.where(np.isfinite(pos), pos, np.nan), 2.0)
    assert np.linalg.norm(G[39, chin] - truth[39, chin]) > 8.0


def test_relink_drops_a_marker_found_again_mid_whip():
    """A whip of 30 px a frame (dots of 4 px radius smear over their size even at a short shutter): a
    marker lost in it and found again on its third frame, on a piece of its streak 3 px off, is a gap;
    markers followed through it keep their samples, and so does everything without a dot size."""
    truth, _facing = head_take(F=40, yaw=0.0, nod=0.0)
    whip = np.clip(np.arange(40) - 10, 0, 6) * 30.0
    truth = truth + whip[:, None, None] * [1.0, 0.0]
    lay = identity.Layout.of(truth[0])
    pos = truth.copy()
    pos[11:13, 5] = np.nan
    pos[13, 5] += [3.0, 0.0]
    frames = [(truth[k].copy(), None) for k in range(40)]
    conf = np.isfinite(pos[..., 0]).astype(float)
    out, c = relink.relink(pos, conf, frames, lay.ref, lay.spacing, 0.3 * lay.spacing, dot_radius=4.0)
    assert np.isnan(out[13, 5]).all() and c[13, 5] == 0
    np.testing.assert_allclose(out[10:17, 4], truth[10:17, 4])
    kept, _c = relink.relink(pos, conf, frames, lay.ref, lay.spacing, 0.3 * lay.spacing)
    np.testing.assert_allclose(kept[13, 5], truth[13, 5] + [3.0, 0.0])
