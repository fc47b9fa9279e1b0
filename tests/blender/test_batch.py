"""The batch command line: a folder (or files, or a glob) of real takes from ../shared/data onto one face,
each take its own action on the one .blend (clusters shared) or its own .blend; a broken file fails alone."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from blhelpers import evaluated_coords  # noqa: E402

from addon.blender import pipeline  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
CLI = ROOT / "scripts" / "facelbs.py"
CHEEKS, BROWS = "AnimFace_CheeksMoCap_41markers_60Hz", "AnimFace_EyebrowsMoCap_41markers_60Hz"
GAIT, BROKEN = "btk_Eb015pi", "ezc3dtf_Kistler"  # a C3D with other markers; a C3D with no markers at all


def run_cli(*args, timeout=300):
    return subprocess.run([sys.executable, str(CLI), *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, cwd=str(ROOT))  # fmt: skip


@pytest.fixture
def day(scene, shared_data, tmp_path):
    """A capture day's folder: the real takes linked in place (never copied)."""
    folder = tmp_path / "day"
    folder.mkdir()
    for rel in (f"face_mocap/{CHEEKS}.csv", f"face_mocap/{BROWS}.csv", f"c3d/{GAIT}.c3d", f"c3d/{BROKEN}.c3d"):
        (folder / Path(rel).name).symlink_to(shared_data / rel)
    return folder, shared_data / "meshes" / "mediapipe_canonical_face_model.obj"


def errors(stderr) -> list:
    return [ln for ln in stderr.splitlines() if ln.startswith("facelbs:")]


def summary(stdout) -> dict:
    """take -> its row of the summary table (frames, markers, warnings, seconds, result)."""
    lines = stdout[stdout.index("[facelbs] summary: ") :].splitlines()[2:]
    return {ln.split()[0]: ln.split(None, 5)[1:] for ln in lines if ln and not ln.startswith("[facelbs]")}


def test_a_folder_of_takes_bakes_into_one_blend_and_a_broken_file_fails_alone(day, tmp_path):
    folder, mesh = day
    out = tmp_path / "all.blend"
    proc = run_cli("--mesh", mesh, "--track", folder, "--out", out, "--falloff", "SMOOTH")
    assert proc.returncode == 1, proc.stdout[-3000:] + proc.stderr[-3000:]
    # The broken file: one line with the take, its file and why.
    (line,) = errors(proc.stderr)
    assert line.startswith(f"facelbs: error: take {BROKEN}: {folder / BROKEN}.c3d: import: ")
    assert "no marker data" in line
    rows = summary(proc.stdout)
    assert "[facelbs] summary: 3 of 4 takes" in proc.stdout
    assert [rows[t][0] for t in (CHEEKS, BROWS, GAIT)] == ["600", "361", "216"]  # frames at the scene's 24 fps
    assert [rows[t][1] for t in (CHEEKS, BROWS, GAIT)] == ["41", "41", "26"]
    assert rows[BROKEN][:3] == ["-", "-", "-"] and rows[BROKEN][4].startswith("failed: import: ")
    # The clusters are built once for the 41 AnimFace markers, again for the gait take's own markers.
    assert proc.stdout.count("[facelbs] clusters: ") == 2

    bpy.ops.wm.open_mainfile(filepath=str(out))
    ob = bpy.data.objects["mediapipe_canonical_face_model"]
    assert [t.name for t in ob.facelbs.takes] == [CHEEKS, BROWS, GAIT]
    rest = pipeline.rest_positions(ob)
    size = float(np.linalg.norm(np.ptp(rest, axis=0)))
    seen = {}
    bpy.context.view_layer.objects.active = ob
    for take, frame in ((CHEEKS, 300), (BROWS, 300), (GAIT, 100)):
        assert bpy.ops.facelbs.set_take(take=take) == {"FINISHED"}  # the panel's switch
        assert pipeline.active_take(ob) == take
        seen[take] = evaluated_coords(ob, frame)
        assert np.abs(seen[take] - rest).max() > 0.01 * size  # each take plays
    assert np.abs(seen[CHEEKS] - seen[BROWS]).max() > 0.01 * size
    assert bpy.context.scene.frame_start == 1 and bpy.context.scene.frame_end == 600  # every take's frames


def test_one_blend_per_take_each_from_the_scene_as_it_was(day, tmp_path):
    folder, mesh = day
    out = tmp_path / "takes"
    proc = run_cli("--mesh", mesh, "--track", f"{folder}/*.csv", folder / f"{GAIT}.c3d", "--out-dir", out)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert sorted(p.name for p in out.iterdir()) == sorted(f"{t}.blend" for t in (CHEEKS, BROWS, GAIT))
    # The first take of the batch and the same take alone: the same .blend contents.
    alone = tmp_path / "alone.blend"
    assert run_cli("--mesh", mesh, "--track", folder / f"{BROWS}.csv", "--out", alone).returncode == 0
    played = []
    for path in (out / f"{BROWS}.blend", alone):
        bpy.ops.wm.open_mainfile(filepath=str(path))
        ob = bpy.data.objects["mediapipe_canonical_face_model"]
        assert [t.name for t in ob.facelbs.takes] == [BROWS]
        played.append(evaluated_coords(ob, 200))
    np.testing.assert_allclose(played[0], played[1], atol=1e-6)


def test_batch_usage_errors(day, tmp_path):
    folder, mesh = day
    for extra, words in (
        (["--take-name", "x"], "--take-name: names one take; 4 tracks were given"),
        (["--render", tmp_path / "x.mp4"], "--render: renders one take; 4 were given"),
        (["--out", tmp_path / "a.blend", "--out-dir", tmp_path / "d"], "--out and --out-dir: give one"),
    ):
        proc = run_cli("--mesh", mesh, "--track", folder, *extra)
        assert proc.returncode == 1 and len(errors(proc.stderr)) == 1, proc.stderr
        assert errors(proc.stderr)[0].startswith(f"facelbs: error: {words}")
    proc = run_cli("--mesh", mesh, "--track", f"{folder}/*.bvh")
    assert proc.returncode == 1 and "--track: " in errors(proc.stderr)[0] and "no file matches" in proc.stderr


def _played(path, frame=200) -> dict:
    """take -> the face it plays at ``frame``, for every take of a .blend."""
    bpy.ops.wm.open_mainfile(filepath=str(path))
    ob = bpy.data.objects["mediapipe_canonical_face_model"]
    out = {}
    for take in [t.name for t in ob.facelbs.takes]:
        pipeline.set_take(ob, take)
        out[take] = evaluated_coords(ob, frame)
    return out


def test_jobs_give_the_same_takes_in_the_same_order(day, tmp_path):
    """--jobs 2: the first take here, the others in two worker processes, merged in take order; the .blend
    plays every take as the one-process run does (the gait take's keys are new ones, below 0 too)."""
    folder, mesh = day
    one, two = tmp_path / "one.blend", tmp_path / "two.blend"
    p1 = run_cli("--mesh", mesh, "--track", folder, "--out", one, "--falloff", "SMOOTH")
    p2 = run_cli("--mesh", mesh, "--track", folder, "--out", two, "--falloff", "SMOOTH", "--jobs", "2")
    assert p1.returncode == p2.returncode == 1, p2.stdout[-3000:] + p2.stderr[-3000:]
    assert errors(p2.stderr) == errors(p1.stderr)  # the broken file, in the same words
    assert "[facelbs] jobs: 3 takes, 2 processes" in p2.stdout
    r1, r2 = summary(p1.stdout), summary(p2.stdout)
    assert list(r1) == list(r2) == [CHEEKS, BROWS, GAIT, BROKEN]
    assert all(r1[t][:3] == r2[t][:3] for t in r1)  # frames, markers, warnings
    a, b = _played(one), _played(two)
    assert list(a) == list(b) == [CHEEKS, BROWS, GAIT]
    for take in a:
        np.testing.assert_allclose(b[take], a[take], atol=1e-5, err_msg=take)
    out = tmp_path / "dir"
    p3 = run_cli("--mesh", mesh, "--track", f"{folder}/*.csv", "--out-dir", out, "--jobs", "2")
    assert p3.returncode == 0, p3.stderr[-2000:]
    assert sorted(p.name for p in out.iterdir()) == [f"{CHEEKS}.blend", f"{BROWS}.blend"]
    assert list(_played(out / f"{BROWS}.blend")) == [BROWS]


def test_a_merged_take_replaces_one_of_its_name(day, tmp_path):
    folder, mesh = day
    base, other = tmp_path / "base.blend", tmp_path / "other.blend"
    assert run_cli("--mesh", mesh, "--track", folder / f"{CHEEKS}.csv", "--out", base).returncode == 0
    proc = run_cli("--blend", base, "--mesh", "mediapipe_canonical_face_model", "--track", folder / f"{BROWS}.csv",
                   "--keep-clusters", "--out", other)  # fmt: skip
    assert proc.returncode == 0 and "[facelbs] clusters: " not in proc.stdout  # kept, not built again
    bpy.ops.wm.open_mainfile(filepath=str(base))
    ob = bpy.data.objects["mediapipe_canonical_face_model"]
    n_actions = len(bpy.data.actions)
    for _ in range(2):
        res = pipeline.merge_take(ob, other, BROWS)
        assert [t.name for t in ob.facelbs.takes] == [CHEEKS, BROWS] and pipeline.active_take(ob) == BROWS
    assert len(bpy.data.actions) == n_actions + 1 and len(bpy.data.meshes) == 1  # nothing else came along
    assert "123 keys" in res.message
    with pytest.raises(Exception, match="take 'nope' is not the one its face plays"):
        pipeline.merge_take(ob, other, "nope")


def test_an_interrupted_batch_keeps_the_takes_it_finished(day, tmp_path):
    """Ctrl-C after the first take is saved: exit 130, and the .blend holds that take."""
    import signal

    folder, mesh = day
    # Takes enough after the first that the signal lands before the batch ends on a busy machine too.
    for i in range(8):
        (folder / f"{BROWS}_{i}.csv").symlink_to((folder / f"{BROWS}.csv").resolve())
    out = tmp_path / "all.blend"
    # Ctrl-C as from a terminal: a child inherits an ignored SIGINT, and the test process's may be (Blender).
    proc = subprocess.Popen([sys.executable, str(CLI), "--mesh", str(mesh), "--track", str(folder), "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=str(ROOT),
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))  # fmt: skip
    try:
        for line in proc.stdout:
            if line.startswith("[facelbs] save: "):
                proc.send_signal(signal.SIGINT)
                break
        rest, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 130, err[-2000:]
    assert "facelbs: interrupted: the takes done are saved" in err
    bpy.ops.wm.open_mainfile(filepath=str(out))
    ob = bpy.data.objects["mediapipe_canonical_face_model"]
    assert [t.name for t in ob.facelbs.takes][:1] == [CHEEKS]
