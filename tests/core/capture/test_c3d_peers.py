"""C3D files FaceLBS writes, opened by other readers: py-c3d (in this venv) and ezc3d.

ezc3d's wheels need numpy 2, which the bpy venvs cannot hold, so a small venv of its
own is made once at <repo>/.venv-ezc3d (git-ignored; remade when EZC3D_STAMP changes)
and tests/core/_ezc3d_probe.py runs there on the files these tests write. Set
FACELBS_NO_EZC3D=1 to skip those tests instead of building the venv.
"""

import fcntl
import json
import os
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from addon.core.capture.readers.c3d import write_c3d
from addon.core.track import Track, load_track

ROOT = Path(__file__).resolve().parents[3]
EZC3D_VENV = ROOT / ".venv-ezc3d"
EZC3D_PINS = ("ezc3d==1.7.2", "numpy==2.4.6")
EZC3D_STAMP = " ".join(EZC3D_PINS) + " python3.11"
PROBE = Path(__file__).with_name("_ezc3d_probe.py")

# (name, markers, frames, gaps, units, storage, processor, first frame)
CASES = [
    ("one_mm_float", 1, 1, 0.0, "mm", "float", "intel", 0),
    ("one_m_gaps", 1, 60, 0.3, "m", "float", "intel", 1),
    ("one_mm_int_gaps", 1, 60, 0.3, "mm", "int", "intel", 1),
    ("many_mm_float", 100, 250, 0.0, "mm", "float", "intel", 1),
    ("many_mm_float_gaps", 100, 250, 0.15, "mm", "float", "intel", 1),
    ("many_m_float_gaps", 100, 37, 0.15, "m", "float", "intel", 0),
    ("many_mm_int_gaps", 100, 250, 0.15, "mm", "int", "intel", 1),
    ("many_m_int", 100, 37, 0.0, "m", "int", "intel", 1),
    ("many_mm_dec_float_gaps", 100, 37, 0.15, "mm", "float", "dec", 1),
    ("many_m_dec_int_gaps", 100, 37, 0.15, "m", "int", "dec", 1),
    ("many_mm_sgi_float_gaps", 100, 37, 0.15, "mm", "float", "sgi", 1),
    ("many_m_sgi_int", 100, 37, 0.0, "m", "int", "sgi", 1),
]
CASE_IDS = [c[0] for c in CASES]
STORAGE = {c[0]: c[5] for c in CASES}
PROCESSOR = {c[0]: c[6] for c in CASES}


def make_track(markers, frames, gaps, units, first, seed):
    rng = np.random.default_rng(seed)
    spread = 300.0 if units == "mm" else 0.3  # a face-to-body sized volume either way
    pos = rng.normal(0.0, spread, (frames, markers, 3))
    pos[rng.random((frames, markers)) < gaps] = np.nan
    names = [f"Face:M{i:03d}" for i in range(markers)]
    return Track(
        names=names, positions=pos, rate=120.0 if markers > 1 else 59.94, first_frame=first, units=units, up_axis="Z"
    )


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    """{case name: (path, track)} for every case, written once for both peers."""
    out = tmp_path_factory.mktemp("c3d_peers")
    files = {}
    for seed, (name, markers, frames, gaps, units, storage, processor, first) in enumerate(CASES):
        track = make_track(markers, frames, gaps, units, first, seed)
        path = out / f"{name}.c3d"
        write_c3d(path, track, storage=storage, processor=processor)
        files[name] = (path, track)
    return files


def tolerance(track, storage):
    """Largest expected error: float32 rounding, or half the integer quantum the writer uses."""
    top = float(np.nanmax(np.abs(track.positions)))
    if storage == "float":
        return top * 2.0**-24
    return 0.5 * float(np.float32(top / 32000.0)) + top * 2.0**-23


def assert_points(got, track, storage):
    """got: (frames, points, 3) with NaN gaps; the track's gaps and positions must come back."""
    want = track.positions
    assert got.shape == want.shape
    gap = np.isnan(want).any(axis=2)
    np.testing.assert_array_equal(np.isnan(got).any(axis=2), gap)
    if (~gap).any():
        err = float(np.max(np.abs(got[~gap] - want[~gap])))
        assert err <= tolerance(track, storage), (err, tolerance(track, storage))


# ---------------------------------------------------------------- py-c3d


@pytest.fixture(scope="module")
def pyc3d():
    return pytest.importorskip("c3d", reason="py-c3d is not installed (pip install c3d==0.6.0, requirements-dev.txt)")


def pyc3d_read(pyc3d, path):
    """(reader, points (frames, points, 5), messages of the warnings it gave)."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with open(path, "rb") as f:
            reader = pyc3d.Reader(f)
            frames = [points.copy() for _, points, _ in reader.read_frames()]
    return reader, np.asarray(frames), [str(w.message) for w in caught]


@pytest.mark.parametrize("case", CASE_IDS)
def test_pyc3d_reads_what_we_write(pyc3d, written, case):
    path, track = written[case]
    storage = STORAGE[case]
    reader, frames, messages = pyc3d_read(pyc3d, path)
    # Only notes that optional parameters or analog data are absent; nothing inconsistent.
    benign = [m for m in messages if m.startswith("missing parameter") or m == "No analog data found in file."]
    assert messages == benign, messages
    assert [s.strip() for s in reader.point_labels] == track.names
    assert reader.point_rate == np.float32(track.rate)
    assert reader.frame_count == track.n_frames and frames.shape == (track.n_frames, track.n_markers, 5)
    assert reader.analog_used == 0
    assert reader.get("POINT:UNITS").string_value.strip() == track.units
    gap = np.isnan(track.positions).any(axis=2)
    # py-c3d marks an invalid marker with residual -1.
    np.testing.assert_array_equal(frames[..., 3] == -1, gap)
    assert (frames[..., 3][~gap] >= 0).all()
    got = np.where(gap[..., None], np.nan, frames[..., :3].astype(np.float64))
    assert_points(got, track, storage)


def test_we_read_what_pyc3d_writes(pyc3d, tmp_path):
    rng = np.random.default_rng(7)
    points = np.zeros((20, 3, 5), dtype=np.float32)
    points[..., :3] = rng.normal(0.0, 300.0, (20, 3, 3))
    points[5, 1, 3] = -1  # an invalid marker
    writer = pyc3d.Writer(point_rate=100.0, point_units="mm")
    writer.set_point_labels(["A", "B", "C"])
    writer.add_frames([(points[i], np.zeros((0, 0), dtype=np.float32)) for i in range(20)])
    path = tmp_path / "pyc3d.c3d"
    with open(path, "wb") as f, warnings.catch_warnings():
        warnings.simplefilter("ignore")  # py-c3d notes the frames have no analog data
        writer.write(f)
    t = load_track(path)
    assert t.warnings == []
    assert t.names == ["A", "B", "C"] and t.rate == 100.0 and t.n_frames == 20
    assert np.isnan(t.positions[5, 1]).all() and np.isnan(t.positions).sum() == 3
    want = points[..., :3].astype(np.float64)
    want[5, 1] = np.nan
    np.testing.assert_array_equal(t.positions, want)


# ---------------------------------------------------------------- ezc3d


def _base_python():
    """A python3.11 that is not this venv's (a venv made from a venv's python is fragile)."""
    base = getattr(sys, "_base_executable", None)
    if base and Path(base).exists() and sys.version_info[:2] == (3, 11):
        return base
    return shutil.which("python3.11")


def _clean_env():
    env = dict(os.environ)
    for key in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV", "PYTHONSTARTUP"):
        env.pop(key, None)
    return env


def _ezc3d_venv():
    """The venv's python, made now if missing or stamped for other pins; (None, why) if that fails. Both
    Blender versions' suites may run at once (scripts/test.sh): one makes it, the other waits."""
    with open(ROOT / ".venv-ezc3d.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        return _make_ezc3d_venv()


def _make_ezc3d_venv():
    python = EZC3D_VENV / "bin" / "python"
    stamp = EZC3D_VENV / "facelbs-stamp.txt"
    if python.exists() and stamp.exists() and stamp.read_text().strip() == EZC3D_STAMP:
        return python, ""
    base = _base_python()
    if base is None:
        return None, "no python3.11 to make the ezc3d venv with"
    if EZC3D_VENV.exists():
        if not (EZC3D_VENV / "pyvenv.cfg").exists():
            return None, f"{EZC3D_VENV} exists and is not a venv; not touching it"
        shutil.rmtree(EZC3D_VENV)  # stamped for other pins (or half made): start again
    # Short network timeouts: offline, the skip should come in seconds, not after pip's retries.
    steps = (
        (f"{base} -m venv {EZC3D_VENV}", [base, "-m", "venv", str(EZC3D_VENV)]),
        (
            f"pip install {' '.join(EZC3D_PINS)}",
            [
                str(python),
                "-m",
                "pip",
                "install",
                "--disable-pip-version-check",
                "-q",
                "--timeout",
                "30",
                "--retries",
                "1",
                *EZC3D_PINS,
            ],
        ),
    )
    for what, cmd in steps:
        try:
            done = subprocess.run(cmd, capture_output=True, text=True, timeout=900, env=_clean_env(), check=False)
            failed = done.returncode != 0
            why = " | ".join((done.stderr or done.stdout).strip().splitlines()[-2:])
        except (OSError, subprocess.TimeoutExpired) as e:
            failed, why = True, str(e)
        if failed:
            shutil.rmtree(EZC3D_VENV, ignore_errors=True)  # nothing half made left in the repo
            return None, f"{what} failed (no network or package registry?): {why}"
    stamp.write_text(EZC3D_STAMP + "\n")  # last: a venv without it is remade
    return python, ""


@pytest.fixture(scope="session")
def ezc3d_python():
    if os.environ.get("FACELBS_NO_EZC3D"):
        pytest.skip("FACELBS_NO_EZC3D is set: the ezc3d venv is not made")
    python, why = _ezc3d_venv()
    if python is None:
        pytest.skip(f"ezc3d is not available: {why}")
    return python


@pytest.fixture(scope="module")
def ezc3d_seen(ezc3d_python, written, tmp_path_factory):
    """What ezc3d reads from every written file: {case: (report, points (frames, points, 3), residuals)}."""
    out = tmp_path_factory.mktemp("ezc3d_out")
    paths = [str(p) for p, _ in written.values()]
    done = subprocess.run(
        [str(ezc3d_python), str(PROBE), str(out), *paths],
        capture_output=True,
        text=True,
        timeout=300,
        env=_clean_env(),
        check=False,
    )
    assert done.returncode == 0, done.stderr
    report = json.loads(done.stdout.strip().splitlines()[-1])
    seen = {}
    for name, (path, _) in written.items():
        info = report["files"][path.name]
        if info["error"] is None:
            seen[name] = (info, np.load(out / f"{path.stem}.npy"), np.load(out / f"{path.stem}.res.npy"))
        else:
            seen[name] = (info, None, None)
    return seen


@pytest.mark.parametrize("case", CASE_IDS)
def test_ezc3d_reads_what_we_write(ezc3d_seen, written, case):
    _, track = written[case]
    storage, processor = STORAGE[case], PROCESSOR[case]
    info, points, residuals = ezc3d_seen[case]
    if processor == "sgi":
        # ezc3d 1.7.2 refuses every big-endian file; make sure that is still the reason.
        assert "MIPS processor type not supported" in info["error"], info
        pytest.skip("ezc3d 1.7.2 does not read SGI/MIPS (big-endian) C3D files")
    assert info["error"] is None, info["error"]
    assert info["labels"] == track.names
    assert info["rate"] == float(np.float32(track.rate))
    assert info["frames"] == track.n_frames
    assert info["units"] == [track.units] and info["analog_used"] == 0
    gap = np.isnan(track.positions).any(axis=2)
    np.testing.assert_array_equal(residuals < 0, gap)
    assert_points(points, track, storage)
