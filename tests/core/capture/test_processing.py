"""Track processing: gap filling, jitter filters, resampling, frame/marker selection, names, pipeline (no bpy)."""

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from addon.core.capture import filters
from addon.core.capture import processing as P
from addon.core.errors import FaceLBSError
from addon.core.track import Track, load_track


def make_track(pos, names=None, rate=100.0, first_frame=0, **kw):
    pos = np.array(pos, dtype=np.float64)  # a copy: tests punch gaps into it and keep the clean signal
    if names is None:
        names = [f"M{j}" for j in range(pos.shape[1])]
    return Track(names=list(names), positions=pos, rate=rate, first_frame=first_frame, **kw)


def sine_track(n=400, rate=100.0, freq=1.0, markers=2, first_frame=0):
    """Marker j, axis a: (j + 1) * sin(2 pi f t + a) + a, a smooth signal with different phases per axis."""
    t = np.arange(n) / rate
    pos = np.empty((n, markers, 3))
    for j in range(markers):
        for a in range(3):
            pos[:, j, a] = (j + 1) * np.sin(2 * np.pi * freq * t + a) + a
    return make_track(pos, rate=rate, first_frame=first_frame), pos


def snapshot(track):
    return (track.positions.copy(), list(track.names), list(track.warnings), track.rate, track.first_frame)


def assert_unchanged(track, snap):
    pos, names, warnings, rate, first = snap
    np.testing.assert_array_equal(track.positions, pos)  # NaN == NaN here
    assert track.names == names and track.warnings == warnings
    assert track.rate == rate and track.first_frame == first


def rms(a, b):
    d = (a - b)[np.isfinite(a - b)]
    return float(np.sqrt(np.mean(d**2)))


# ---------------------------------------------------------------- fill_gaps


def test_cubic_fill_reproduces_smooth_signal():
    tr, clean = sine_track()
    gaps = [(40, 3), (120, 6), (250, 10)]
    for s, n in gaps:
        tr.positions[s : s + n, 0] = np.nan
    tr.positions[300:304, 1, 2] = np.nan  # one axis only
    snap = snapshot(tr)

    out, rep = P.fill_gaps(tr, max_gap=10, method="cubic")
    assert_unchanged(tr, snap)
    assert out is not tr and out.positions is not tr.positions
    assert np.isfinite(out.positions).all()
    err = np.abs(out.positions - clean)
    assert err.max() < 1e-3, err.max()
    # Valid samples are untouched.
    ok = ~np.isnan(tr.positions)
    np.testing.assert_array_equal(out.positions[ok], clean[ok])
    # Much better than a straight line through the same gaps, or the test proves nothing.
    lin, _ = P.fill_gaps(tr, max_gap=10, method="linear")
    assert np.abs(lin.positions - clean).max() > 20 * err.max()

    assert rep.filled == 3 + 6 + 10 + 4
    assert [(g.marker, g.start, g.length, g.kind) for g in rep.filled_gaps] == [
        ("M0", 40, 3, "filled"),
        ("M0", 120, 6, "filled"),
        ("M0", 250, 10, "filled"),
        ("M1", 300, 4, "filled"),
    ]
    assert rep.unfilled == [] and rep.mostly_missing == []
    assert rep.gap_percent["M0"] == pytest.approx(100 * 19 / 400)
    assert rep.remaining_percent == {"M0": 0.0, "M1": 0.0}
    assert rep.filled_per_marker == {"M0": 19, "M1": 4}
    assert out.warnings == tr.warnings + [
        "filled 23 missing samples in 4 gaps of at most 10 frames (cubic interpolation)"
    ]


def test_pchip_fill_never_overshoots():
    # A marker that jumps just before a gap: a cubic spline flies past the new level, PCHIP holds it.
    x = (np.arange(40) >= 18).astype(float)
    tr = make_track(np.stack([x, -x, x], -1)[:, None])
    tr.positions[19:25] = np.nan
    out, rep = P.fill_gaps(tr, 10, "pchip")
    assert rep.filled == 6 and rep.method == "pchip"
    np.testing.assert_allclose(out.positions[19:25, 0], [[1.0, -1.0, 1.0]] * 6, atol=1e-12)
    cub, _ = P.fill_gaps(tr, 10, "cubic")
    assert cub.positions[19:25, 0, 0].max() > 1.5


def test_linear_fill_is_exact_on_linear_signal():
    n = 60
    f = np.arange(n, dtype=np.float64)
    pos = np.stack([0.5 * f - 3.0, -2.0 * f + 1.0, 0.25 * f], -1)[:, None]
    tr = make_track(pos)
    tr.positions[10:15] = np.nan
    tr.positions[30] = np.nan
    out, rep = P.fill_gaps(tr, max_gap=5, method="linear")
    np.testing.assert_allclose(out.positions, pos, rtol=0, atol=1e-12)
    assert rep.filled == 6
    # A cubic through a straight line is that line too.
    cub, _ = P.fill_gaps(tr, max_gap=5, method="cubic")
    np.testing.assert_allclose(cub.positions, pos, rtol=0, atol=1e-9)


def test_long_and_edge_gaps_stay_nan_and_are_reported_in_file_frames():
    tr, clean = sine_track(n=100, markers=4, first_frame=1)  # TRC-style numbering: index 0 is frame 1
    p = tr.positions
    p[0:4, 0] = np.nan  # leading, frames 1-4
    p[20:23, 0] = np.nan  # short, frames 21-23: filled
    p[50:62, 0] = np.nan  # 12 > max_gap: long, frames 51-62
    p[95:, 0] = np.nan  # trailing, frames 96-100
    p[10:70, 1] = np.nan  # 60 % missing, long
    p[:, 2] = np.nan  # never seen
    snap = snapshot(tr)

    out, rep = P.fill_gaps(tr, max_gap=10)
    assert_unchanged(tr, snap)
    assert [(g.marker, g.start, g.end, g.length, g.kind) for g in rep.unfilled] == [
        ("M0", 1, 4, 4, "leading"),
        ("M0", 51, 62, 12, "long"),
        ("M0", 96, 100, 5, "trailing"),
        ("M1", 11, 70, 60, "long"),
        ("M2", 1, 100, 100, "all"),
    ]
    assert [(g.start, g.length) for g in rep.filled_gaps] == [(21, 3)]
    assert rep.filled == 3
    q = out.positions
    assert np.isnan(q[0:4, 0]).all() and np.isnan(q[50:62, 0]).all() and np.isnan(q[95:, 0]).all()
    assert np.isnan(q[10:70, 1]).all() and np.isnan(q[:, 2]).all()
    assert np.isfinite(q[:, 3]).all() and np.isfinite(q[20:23, 0]).all()
    assert np.abs(q[20:23, 0] - clean[20:23, 0]).max() < 1e-3
    np.testing.assert_array_equal(P.gap_mask(out)[:, 0], np.isnan(q[:, 0, 0]))
    assert rep.gap_percent == {"M0": 24.0, "M1": 60.0, "M2": 100.0, "M3": 0.0}
    assert rep.remaining_percent == {"M0": 21.0, "M1": 60.0, "M2": 100.0, "M3": 0.0}
    assert rep.mostly_missing == ["M1", "M2"]
    text = " | ".join(out.warnings)
    assert "M0 frames 51-62 (12 frames, long)" in text and "M0 frames 1-4 (4 frames, leading)" in text
    assert "M1 (60%), M2 (100%)" in text

    # max_gap 12 fills the long one too; nothing at the ends, ever.
    out2, rep2 = P.fill_gaps(tr, max_gap=12)
    assert np.isfinite(out2.positions[50:62, 0]).all()
    assert np.isnan(out2.positions[0:4, 0]).all() and np.isnan(out2.positions[95:, 0]).all()
    assert [g.kind for g in rep2.unfilled] == ["leading", "trailing", "long", "all"]


def test_gap_next_to_long_gap_is_filled_from_its_own_segment():
    # Samples beyond a long gap (here wildly off) must not steer a short gap's spline.
    tr, clean = sine_track(n=200, markers=1)
    tr.positions[100:] += 1000.0
    tr.positions[60:80] = np.nan  # long: splits the marker
    tr.positions[40:45] = np.nan  # short, before the long gap
    out, _ = P.fill_gaps(tr, max_gap=10)
    assert np.abs(out.positions[40:45] - clean[40:45]).max() < 1e-3


def test_fill_gaps_bad_options():
    tr, _ = sine_track(n=20)
    with pytest.raises(FaceLBSError, match="gap-fill method"):
        P.fill_gaps(tr, 5, "spline")
    with pytest.raises(FaceLBSError, match="whole number of frames"):
        P.fill_gaps(tr, -1)
    with pytest.raises(FaceLBSError, match="whole number of frames"):
        P.fill_gaps(tr, 2.5)


# ---------------------------------------------------------------- filter_jitter


def test_butterworth_removes_noise_without_lag_and_keeps_gaps():
    n, rate = 1000, 100.0
    tr, clean = sine_track(n=n, rate=rate, freq=0.25, markers=3)
    rng = np.random.default_rng(7)
    noisy = clean + rng.normal(0.0, 0.05, clean.shape)
    noisy[300:320, 1] = np.nan  # a gap splits marker 1 into two runs
    noisy[700:702, 2] = np.nan
    tr.positions = noisy
    snap = snapshot(tr)

    out = P.filter_jitter(tr, cutoff_hz=2.0)
    assert_unchanged(tr, snap)
    before, after = rms(noisy, clean), rms(out.positions, clean)
    assert before == pytest.approx(0.05, rel=0.1)
    assert after < before / 3, (before, after)
    # Gaps are still gaps, everything else is finite.
    np.testing.assert_array_equal(np.isnan(out.positions), np.isnan(noisy))
    # Both runs of the split marker are filtered, not just copied.
    for sl in (slice(0, 300), slice(320, n)):
        assert rms(out.positions[sl, 1], clean[sl, 1]) < rms(noisy[sl, 1], clean[sl, 1]) / 3
    assert out.warnings[-1] == "jitter filtered: zero-phase Butterworth low-pass, order 2, 2 Hz"

    # Zero phase: a clean sine's peaks stay on their frames (a causal filter would shift them).
    clean_tr = make_track(clean, rate=rate)
    f = P.filter_jitter(clean_tr, cutoff_hz=2.0).positions
    for j in range(3):
        for lo in (0, 400):  # one peak per 4 s period
            seg = slice(lo, lo + 400)
            assert np.argmax(f[seg, j, 0]) == np.argmax(clean[seg, j, 0])
    assert np.abs(f[100:900] - clean[100:900]).max() < 0.01


def test_butterworth_short_runs():
    tr, clean = sine_track(n=60, markers=1)
    p = tr.positions
    p[2] = np.nan  # run 0-1: 2 samples, left alone
    p[10] = np.nan  # run 3-9: 7 samples, shorter than the default pad (9)
    out = P.filter_jitter(tr, cutoff_hz=5.0)
    np.testing.assert_array_equal(out.positions[0:2], p[0:2])
    assert np.isfinite(out.positions[3:10]).all()
    assert not np.array_equal(out.positions[3:10], p[3:10])
    assert "1 runs of fewer than 3 samples" in out.warnings[-1]


@pytest.mark.parametrize("cutoff", [50.0, 60.0, 0.0, -1.0, float("nan")])
def test_cutoff_must_be_below_nyquist(cutoff):
    tr, _ = sine_track(n=50)
    with pytest.raises(FaceLBSError) as info:
        P.filter_jitter(tr, cutoff)
    assert "below half the track's sample rate (50 Hz for 100 Hz)" in str(info.value)
    with pytest.raises(FaceLBSError, match="50 Hz for 100 Hz"):
        P.filter_jitter(tr, cutoff, method="one_euro")


def test_one_euro_smooths_and_has_no_lag():
    n, rate = 1000, 100.0
    t = np.arange(n) / rate
    clean = np.zeros((n, 1, 3))
    clean[:, 0, 0] = 0.2 * np.sin(2 * np.pi * 0.2 * t)  # slow drift
    clean[:, 0, 1] = 5.0
    rng = np.random.default_rng(3)
    noisy = clean + rng.normal(0, 0.05, clean.shape)
    noisy[500:510] = np.nan
    tr = make_track(noisy, rate=rate)
    snap = snapshot(tr)
    out = P.filter_jitter(tr, 1.0, method="one_euro", beta=0.0)
    assert_unchanged(tr, snap)
    np.testing.assert_array_equal(np.isnan(out.positions), np.isnan(noisy))
    assert rms(out.positions, clean) < rms(noisy, clean) / 3
    assert "1€ filter forward and backward, min cutoff 1 Hz" in out.warnings[-1]

    # Forward and backward averaged: the peak of a sine does not move; a forward-only pass lags.
    s = make_track(np.sin(2 * np.pi * 0.5 * t)[:, None, None].repeat(3, 2), rate=rate)
    f = P.filter_jitter(s, 2.0, method="one_euro", beta=0.5).positions[:, 0, 0]
    x = s.positions[:, 0, 0]
    for lo in (0, 200, 400, 600):
        seg = slice(lo, lo + 200)
        assert np.argmax(f[seg]) == np.argmax(x[seg])
    # A sample with one axis missing keeps its other axes (as the Butterworth path does).
    part = make_track(noisy, rate=rate)
    part.positions[100, 0, 2] = np.nan
    q = P.filter_jitter(part, 1.0, method="one_euro").positions
    assert np.isnan(q[100, 0, 2]) and q[100, 0, 0] == noisy[100, 0, 0]
    fwd = filters._one_euro_pass(s.positions, rate, 2.0, 0.5, 1.0)[:, 0, 0]
    assert np.argmax(fwd[200:400]) - np.argmax(x[200:400]) >= 2

    # beta: a higher cutoff while moving fast, so a fast motion is followed more closely.
    fast = make_track(np.sin(2 * np.pi * 2.0 * t)[:, None, None].repeat(3, 2), rate=rate)
    e0 = rms(P.filter_jitter(fast, 1.0, method="one_euro", beta=0.0).positions, fast.positions)
    e1 = rms(P.filter_jitter(fast, 1.0, method="one_euro", beta=1.0).positions, fast.positions)
    assert e1 < e0 / 3


# ---------------------------------------------------------------- resample


def f_known(t):
    return np.sin(2 * np.pi * 0.5 * t) + 0.3 * t


@pytest.mark.parametrize("method", ["linear", "cubic"])
def test_resample_100hz_to_24fps(method):
    n = 1000
    t = np.arange(n) / 100.0
    pos = np.stack([f_known(t), 2 * f_known(t), -f_known(t) + 1], -1)[:, None]
    tr = make_track(pos, rate=100.0, first_frame=1)
    tr.positions[300:321] = np.nan  # source times 3.00-3.20 s
    snap = snapshot(tr)

    out = P.resample(tr, 24.0, method=method)
    assert_unchanged(tr, snap)
    assert out.n_frames == math.floor(9.99 * 24) + 1 == 240
    assert out.rate == 24.0 and out.first_frame == 1
    tn = P.time_of(out)
    np.testing.assert_allclose(tn, np.arange(240) / 24.0)
    assert tn[0] == P.time_of(tr)[0] == 0.0
    # NaN exactly where a neighbouring source sample is a gap.
    src = tn * 100.0
    lo, hi = np.floor(src + 1e-9).astype(int), np.ceil(src - 1e-9).astype(int)
    expect_nan = ((lo >= 300) & (lo <= 320)) | ((hi >= 300) & (hi <= 320))
    got_nan = np.isnan(out.positions[:, 0, 0])
    np.testing.assert_array_equal(got_nan, expect_nan)
    assert expect_nan.sum() == 6  # 2.9583 s (299.58: next is 300) ... 3.2083 s (320.8)
    ok = ~got_nan
    want = np.stack([f_known(tn), 2 * f_known(tn), -f_known(tn) + 1], -1)
    assert np.abs(out.positions[ok, 0] - want[ok]).max() < 1e-3
    assert "low-passed at 12 Hz before downsampling" in out.warnings[-1]
    assert "100 Hz to 24 Hz" in out.warnings[-1] and "1000 -> 240 samples" in out.warnings[-1]


def test_resample_sample_counts_and_upsampling():
    for n, src, dst, expect in [
        (101, 100.0, 24.0, 25),
        (100, 100.0, 24.0, 24),
        (1, 60.0, 24.0, 1),
        (61, 60.0, 24.0, 25),
        (11, 10.0, 30.0, 31),
        (1499, 60.0, 24.0, 600),
    ]:
        tr = make_track(np.zeros((n, 1, 3)), rate=src)
        assert P.resample(tr, dst).n_frames == expect == math.floor((n - 1) / src * dst + 1e-9) + 1
    # Upsampling 10 -> 30 Hz of a cubic: linear is exact on the source samples, cubic everywhere.
    t = np.arange(11) / 10.0
    y = t**3 - t
    tr = make_track(np.stack([y, y, y], -1)[:, None], rate=10.0)
    lin = P.resample(tr, 30.0)
    cub = P.resample(tr, 30.0, "cubic")
    tn = P.time_of(cub)
    np.testing.assert_allclose(lin.positions[::3, 0, 0], y, atol=1e-12)
    np.testing.assert_allclose(cub.positions[:, 0, 0], tn**3 - tn, atol=1e-12)
    assert "low-passed" not in lin.warnings[-1]


def test_resample_bad_rate():
    tr, _ = sine_track(n=10)
    for bad in (0, -24, float("inf"), "fast"):
        with pytest.raises(FaceLBSError, match="new sample rate"):
            P.resample(tr, bad)


# ---------------------------------------------------------------- frames


def test_select_frames_and_first_frame():
    tr, clean = sine_track(n=100, markers=2, first_frame=1)
    snap = snapshot(tr)
    out = P.select_frames(tr, 11, 20)
    assert_unchanged(tr, snap)
    assert out.first_frame == 11 and out.n_frames == 10
    np.testing.assert_array_equal(out.positions, clean[10:20])
    assert out.warnings[-1] == "kept frames 11-20 of 1-100"
    # Clamped, open ends.
    assert P.select_frames(tr, -50, 5).n_frames == 5
    o = P.select_frames(tr, 90, 1000)
    assert (o.first_frame, o.n_frames) == (90, 11)
    o = P.select_frames(tr, None, 3)
    assert (o.first_frame, o.n_frames) == (1, 3)
    assert P.select_frames(tr).warnings == tr.warnings
    for a, b in [(101, 200), (50, 40), (-10, 0)]:
        with pytest.raises(FaceLBSError, match="selects no frames: the take has frames 1-100"):
            P.select_frames(tr, a, b)

    moved = P.with_first_frame(tr, 1000)
    assert moved.first_frame == 1000 and tr.first_frame == 1
    assert moved.warnings[-1] == "frames renumbered from 1000 (the file starts at 1)"
    np.testing.assert_array_equal(moved.positions, tr.positions)
    assert moved.positions is not tr.positions
    o = P.select_frames(moved, 1010, 1019)
    np.testing.assert_array_equal(o.positions, clean[10:20])
    # Reports use the new numbering.
    moved.positions[5:8, 0] = np.nan
    _, rep = P.fill_gaps(moved, 2)
    assert [(g.start, g.length) for g in rep.unfilled] == [(1005, 3)]
    with pytest.raises(FaceLBSError, match="whole number"):
        P.with_first_frame(tr, 1.5)


# ---------------------------------------------------------------- markers and names


def test_select_markers():
    pos = np.arange(4 * 5 * 3, dtype=float).reshape(4, 5, 3)
    tr = make_track(pos, names=["Nose", "Brow_L", "Brow_R", "Jaw", "Chin"])
    snap = snapshot(tr)
    out = P.select_markers(tr, ["Jaw", "Nose"])
    assert_unchanged(tr, snap)
    assert out.names == ["Jaw", "Nose"]
    np.testing.assert_array_equal(out.positions, pos[:, [3, 0]])
    out = P.select_markers(tr, exclude=["Brow_L", "Brow_R"])
    assert out.names == ["Nose", "Jaw", "Chin"]
    np.testing.assert_array_equal(out.positions, pos[:, [0, 3, 4]])
    assert out.warnings[-1] == "kept 3 of 5 markers"
    assert P.select_markers(tr, "Chin").names == ["Chin"]

    with pytest.raises(FaceLBSError) as info:
        P.select_markers(tr, ["Nose", "brow_l", "Eyelid"])
    msg = str(info.value)
    assert "unknown markers 'brow_l' (did you mean 'Brow_L'" in msg and "'Eyelid'" in msg
    assert "the track has: Nose, Brow_L, Brow_R, Jaw, Chin" in msg
    with pytest.raises(FaceLBSError, match="unknown marker 'Chn' \\(did you mean 'Chin'"):
        P.select_markers(tr, exclude=["Chn"])
    with pytest.raises(FaceLBSError, match="leaves no markers"):
        P.select_markers(tr, ["Jaw"], exclude=["Jaw"])


def test_strip_prefixes():
    assert P.strip_prefixes(["Subject:LBrow", "Subject:Nose", "Jaw"]) == ["LBrow", "Nose", "Jaw"]
    # Collisions keep their prefix; the rest are stripped.
    assert P.strip_prefixes(["Body1:Marker1", "Body2:Marker1", "Body1:Marker2", "Unlabeled:1000"]) == [
        "Body1:Marker1",
        "Body2:Marker1",
        "Marker2",
        "1000",
    ]
    # A bare name keeps its spot, the prefixed one keeps its prefix.
    assert P.strip_prefixes(["Marker1", "RigidBody:Marker1"]) == ["Marker1", "RigidBody:Marker1"]
    # Only as many parts as needed.
    assert P.strip_prefixes(["A:X:M", "B:Y:M", "A:Z:N"]) == ["X:M", "Y:M", "N"]
    assert P.strip_prefixes(["A:X:M", "B:X:M"]) == ["A:X:M", "B:X:M"]
    assert P.strip_prefixes([]) == []

    tr = make_track(np.zeros((3, 3, 3)), names=["Sub:Nose", "Sub:Jaw", "Other:Jaw"])
    snap = snapshot(tr)
    out = P.strip_subject_prefixes(tr)
    assert_unchanged(tr, snap)
    assert out.names == ["Nose", "Sub:Jaw", "Other:Jaw"]
    assert out.warnings[-1] == (
        "removed name prefixes from 1 markers (e.g. 'Sub:Nose' -> 'Nose'); 2 kept a prefix to stay unique"
    )


def test_strip_prefixes_on_real_motive_names(shared_data):
    # Names as a real OptiTrack Motive export writes them (its 'Name' header row, one per X/Y/Z column).
    import csv

    with open(shared_data / "motive_csv" / "hmv-s16_sample_optitrack_take_v1.21.csv", newline="") as f:
        rows = list(csv.reader(f))
    kinds, names = rows[2], rows[3]
    markers = list(dict.fromkeys(n for k, n in zip(kinds, names) if k in ("Marker", "Rigid Body Marker")))
    assert markers == [
        "Rigid Body 1_1",
        "Rigid Body 1_2",
        "Rigid Body 1_3",
        "Unlabeled:108",
        "Unlabeled:110",
        "Unlabeled:111",
        "Rigid Body 1:Marker1",
        "Rigid Body 1:Marker2",
        "Rigid Body 1:Marker3",
        "Unlabeled:105",
        "Unlabeled:107",
        "Unlabeled:106",
    ]
    assert P.strip_prefixes(markers) == [
        "Rigid Body 1_1",
        "Rigid Body 1_2",
        "Rigid Body 1_3",
        "108",
        "110",
        "111",
        "Marker1",
        "Marker2",
        "Marker3",
        "105",
        "107",
        "106",
    ]
    # Two rigid bodies with the same marker names keep their body names.
    two = markers[6:9] + [n.replace("Body 1", "Body 2") for n in markers[6:9]]
    assert P.strip_prefixes(two) == two


def test_rename_markers():
    tr = make_track(np.zeros((2, 3, 3)), names=["a", "b", "c"])
    snap = snapshot(tr)
    out = P.rename_markers(tr, {"a": "Nose", "c": "Jaw"})
    assert_unchanged(tr, snap)
    assert out.names == ["Nose", "b", "Jaw"] and out.warnings[-1] == "renamed 2 markers"
    assert P.rename_markers(tr, {"a": "b", "b": "a"}).names == ["b", "a", "c"]
    with pytest.raises(FaceLBSError, match="2 markers the name 'c': 'a', 'c'"):
        P.rename_markers(tr, {"a": "c"})
    with pytest.raises(FaceLBSError, match="unknown marker 'd'"):
        P.rename_markers(tr, {"d": "x"})
    with pytest.raises(FaceLBSError, match="empty new name for marker 'b'"):
        P.rename_markers(tr, {"b": " "})


def test_match_names():
    targets = [
        "Brow_L_Out",
        "Brow_R_Out",
        "Brow_L_In",
        "Nose_Tip",
        "Mouth_Corner_L",
        "Mouth_Corner_R",
        "Lip_Upper_M",
        "Chin_M",
        "ForeHead_L",
    ]
    sources = [
        "Subject:LBrow_Out",
        "Subject:RBrow_Out",
        "subject:brow-l-in",
        "NOSE TIP",
        "Left_Mouth_Corner",
        "Mouth.Corner.Right",
        "M_Upper_Lip",
        "Chin",
        "Forehead_L",
        "Ear_L",
    ]
    m = P.match_names(sources, targets)
    assert m == {
        "Subject:LBrow_Out": "Brow_L_Out",
        "Subject:RBrow_Out": "Brow_R_Out",
        "subject:brow-l-in": "Brow_L_In",
        "NOSE TIP": "Nose_Tip",
        "Left_Mouth_Corner": "Mouth_Corner_L",
        "Mouth.Corner.Right": "Mouth_Corner_R",
        "M_Upper_Lip": "Lip_Upper_M",
        "Forehead_L": "ForeHead_L",
    }
    # 'Chin' vs 'Chin_M' and 'Ear_L' are not confident: left out.
    assert "Chin" not in m and "Ear_L" not in m
    # Sides must agree; an ambiguous key matches nothing; one-to-one.
    assert P.match_names(["Brow_Out"], ["Brow_L_Out", "Brow_R_Out"]) == {}
    assert P.match_names(["LBrow"], ["Brow_L", "L_Brow"]) == {"LBrow": "L_Brow"}  # 'lbrow' exact wins
    assert P.match_names(["Brow-L", "Brow L"], ["Brow_L"]) == {}  # two claim it
    assert P.match_names(["Jaw", "jaw"], ["Jaw", "JAW"]) == {"Jaw": "Jaw"}
    assert P.match_names(["Nose"], ["Nose"]) == {"Nose": "Nose"}
    assert P.match_names([], ["Nose"]) == {}


# ---------------------------------------------------------------- summary and pipeline


def test_summarize_and_format():
    tr, _ = sine_track(n=121, rate=60.0, markers=3, first_frame=1)
    tr.units = "cm"
    tr.positions[10:13, 0] = np.nan
    tr.positions[:80, 2] = np.nan
    out, rep = P.fill_gaps(tr, 5)
    d = P.summarize(out, rep)
    assert d["markers"] == 3 and d["names"] == ["M0", "M1", "M2"]
    assert d["frames"] == 121 and d["first_frame"] == 1 and d["last_frame"] == 121
    assert d["rate"] == 60.0 and d["duration"] == pytest.approx(2.0) and d["units"] == "cm" and d["dims"] == 3
    assert d["gap_percent"] == pytest.approx(100 * 80 / 363)
    assert d["gap_percent_per_marker"]["M2"] == pytest.approx(100 * 80 / 121)
    assert d["filled"] == 3 and d["unfilled_gaps"] == 1 and d["mostly_missing"] == ["M2"]
    assert d["warnings"] == out.warnings
    assert P.format_summary(d) == (
        "3 markers, 121 frames (1-121) at 60 Hz, 2.00 s, 3D, units cm, 22.0% gaps, "
        "3 samples filled, 1 gaps unfilled, 1 markers mostly missing"
    )
    plain = P.summarize(tr)
    assert plain["filled"] == 0 and plain["unfilled_gaps"] is None
    tr.rate_from_file = False
    assert "at 60 Hz (assumed)" in P.format_summary(P.summarize(tr))


def test_process_runs_the_steps_in_order():
    n, rate = 600, 100.0
    t = np.arange(n) / rate
    clean = np.stack([np.sin(2 * np.pi * 0.5 * t), np.cos(2 * np.pi * 0.5 * t), 0.1 * t], -1)
    clean = np.stack([clean, 2 * clean, clean + 1], 1)  # 3 markers
    rng = np.random.default_rng(11)
    noisy = clean + rng.normal(0, 0.03, clean.shape)
    noisy[200:208, 0] = np.nan  # short gap: filled, then filtered
    noisy[400:450, 1] = np.nan  # long gap: stays
    tr = make_track(noisy, names=["S:Nose", "S:Jaw", "S:Chin"], rate=rate, first_frame=1)
    snap = snapshot(tr)

    out, summary = P.process(
        tr,
        strip_prefixes=True,
        markers=["Nose", "S:Jaw"],
        frame_range=(51, 550),
        fill_max_gap=10,
        fill_method="cubic",
        cutoff_hz=20.0,
        rate=24.0,
    )
    assert_unchanged(tr, snap)
    assert summary["steps"] == [
        "strip_prefixes",
        "select_markers",
        "select_frames",
        "fill_gaps",
        "filter_jitter",
        "resample",
    ]
    assert out.names == ["Nose", "Jaw"]
    # 20 Hz is fine at 100 Hz but above 24 fps's Nyquist: the filter ran before the resample.
    assert out.rate == 24.0 and out.first_frame == 51
    assert out.n_frames == math.floor(499 / 100 * 24) + 1
    tn = P.time_of(out) + 0.5  # frame 51 is 0.5 s into the take
    want = np.stack([np.sin(2 * np.pi * 0.5 * tn), np.cos(2 * np.pi * 0.5 * tn), 0.1 * tn], -1)
    # The filled gap (source 2.00-2.07 s) is finite and on the curve; the long gap is still a gap.
    in_gap = (tn >= 2.0) & (tn < 2.08)
    assert in_gap.sum() == 2
    assert np.isfinite(out.positions[in_gap, 0]).all()
    assert np.abs(out.positions[in_gap, 0] - want[in_gap]).max() < 0.1
    long_gap = (tn >= 4.0) & (tn <= 4.49)
    assert np.isnan(out.positions[long_gap, 1]).all() and np.isfinite(out.positions[~long_gap, 1]).all()
    assert np.isfinite(out.positions[:, 0]).all()
    assert rms(out.positions[:, 0], want) < 0.03 / 1.5
    rep = summary["gap_report"]
    assert [(g.marker, g.start, g.length) for g in rep.filled_gaps] == [("Nose", 201, 8)]
    assert [(g.marker, g.start, g.length, g.kind) for g in rep.unfilled] == [("Jaw", 401, 50, "long")]
    assert summary["filled"] == 8 and summary["rate"] == 24.0 and summary["frames"] == out.n_frames
    text = " | ".join(out.warnings)
    order = [
        text.index(s)
        for s in (
            "removed name prefixes",
            "kept 2 of 3",
            "kept frames 51-550",
            "filled 8",
            "jitter filtered",
            "resampled",
        )
    ]
    assert order == sorted(order)

    # Filtering first would have smeared noise into the gap's neighbours and left the gap NaN:
    # the pipeline fills first, so the gap is finite after the filter.
    f_only, _ = P.process(tr, cutoff_hz=5.0)
    assert np.isnan(f_only.positions[200:208, 0]).all()
    both, _ = P.process(tr, fill_max_gap=10, cutoff_hz=5.0)
    assert np.isfinite(both.positions[200:208, 0]).all()
    assert np.abs(both.positions[200:208, 0] - clean[200:208, 0]).max() < 0.05

    # A frame range applied before filling: a gap at the range's start is a leading gap.
    _, s2 = P.process(tr, frame_range=(201, 600), fill_max_gap=10)
    assert [(g.start, g.length, g.kind) for g in s2["gap_report"].unfilled][:1] == [(201, 8, "leading")]

    # Nothing asked: a copy, no steps.
    same, s3 = P.process(tr)
    assert same is not tr and s3["steps"] == [] and s3["gap_report"] is None
    np.testing.assert_array_equal(same.positions, tr.positions)
    # Same rate: no resampling.
    assert P.process(tr, rate=100.0)[1]["steps"] == []


def test_process_on_real_animface_take(shared_data):
    path = shared_data / "face_mocap" / "AnimFace_CheeksMoCap_41markers_60Hz.csv"
    tr = load_track(path, default_rate=25.0)
    raw = tr.positions.copy()
    out, summary = P.process(
        tr,
        fill_max_gap=10,
        cutoff_hz=6.0,
        rate=24.0,
        frame_range=(100, 1099),
        markers=["ForeHead_M", "Mouth_Lend", "Chin_R2"],
    )
    np.testing.assert_array_equal(tr.positions, raw)
    assert out.names == ["ForeHead_M", "Mouth_Lend", "Chin_R2"]
    assert out.n_frames == math.floor(999 / 60 * 24) + 1 == 400 and out.first_frame == 100
    assert np.isfinite(out.positions).all()
    # The cleaned take follows the raw capture closely (6 Hz keeps facial motion), at the new times.
    j = [tr.names.index(n) for n in out.names]
    src = 100 + P.time_of(out) * 60.0
    ref = np.empty_like(out.positions)
    for k, m in enumerate(j):
        for a in range(3):
            ref[:, k, a] = np.interp(src, np.arange(tr.n_frames), raw[:, m, a])
    motion = np.ptp(raw[100:1100, j], axis=0).max()
    assert motion > 1.0
    assert np.abs(out.positions - ref).max() < 0.05 * motion
    line = P.format_summary(summary)
    assert line.startswith("3 markers, 400 frames (100-499) at 24 Hz, 16.62 s, 3D, units unknown, 0.0% gaps")


def test_importing_the_module_does_not_load_scipy():
    code = (
        "import sys; import addon.core.processing, addon.core; "
        "print(any(m == 'scipy' or m.startswith('scipy.') for m in sys.modules))"
    )
    root = Path(__file__).resolve().parents[3]
    res = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True, check=True)
    assert res.stdout.strip() == "False"
