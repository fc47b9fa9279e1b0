"""scripts/facelbs.py, the command line, run as `python scripts/facelbs.py ...` with this interpreter.

The success path imports an OBJ face, bakes a CSV take, saves a .blend and renders two PNG frames;
the .blend is then read in another process that never loads the add-on. The error paths check the
exit code (1 bad input, 2 internal error) and that bad input is one line naming the thing and where.
While rendering the CLI reports its own progress and keeps Blender's per-frame lines out unless
--verbose.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from addon.core.capture import sample  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
CLI = ROOT / "scripts" / "facelbs.py"
TIMEOUT = 180
RATE, SECONDS = 24.0, 1.0  # a short take: 24 frames


def run_cli(*args, timeout=TIMEOUT):
    return subprocess.run(
        [sys.executable, str(CLI), *map(str, args)], capture_output=True, text=True, timeout=timeout, cwd=str(ROOT)
    )


def messages(stderr: str) -> list:
    """The CLI's own stderr lines (Blender's EGL and memory chatter left out)."""
    return [ln for ln in stderr.splitlines() if ln.startswith("facelbs:")]


def blender_render_lines(stdout: str) -> list:
    """Blender's own per-frame render lines (4.5 prints them bare, 5.0 after a time and 'render |')."""
    return [
        ln
        for ln in stdout.splitlines()
        if ln.startswith(("Fra:", "Time: ")) or "Append frame" in ln or "Video append frame" in ln or "Saved:" in ln
    ]


def render_log(stdout: str) -> list:
    return [ln[len("[facelbs] render: ") :] for ln in stdout.splitlines() if ln.startswith("[facelbs] render: ")]


PROGRESS = re.compile(r"(\d+)/(\d+) frames \((\d+)%\), [\d.]+ s elapsed, about [\d.]+ s left")


@pytest.fixture(scope="module")
def cli():
    """scripts/facelbs.py imported in this process, for its pure-Python parts."""
    sys.path.insert(0, str(ROOT / "scripts"))
    try:
        import facelbs
    finally:
        sys.path.remove(str(ROOT / "scripts"))
    return facelbs


def one_error(proc) -> str:
    assert proc.returncode == 1, f"exit {proc.returncode}\n{proc.stdout[-2000:]}\n{proc.stderr[-2000:]}"
    assert "Traceback" not in proc.stderr, proc.stderr
    lines = messages(proc.stderr)
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("facelbs: error: ")
    return lines[0]


@pytest.fixture(scope="module")
def inputs(tmp_path_factory, registered):
    """face.obj (a subdivided icosphere), take.csv (the sample take on it), scene.blend (the face + a camera)."""
    tmp = tmp_path_factory.mktemp("cli")
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=4, radius=1.0)
    ob = bpy.context.active_object
    ob.name = ob.data.name = "Head"
    n = len(ob.data.vertices)
    buf = np.empty(3 * n, dtype=np.float32)
    ob.data.vertices.foreach_get("co", buf)
    verts = buf.reshape(n, 3).astype(np.float64)
    bpy.ops.wm.obj_export(filepath=str(tmp / "face.obj"), export_materials=False, export_selected_objects=True)
    neutral = sample.place_markers(verts, front_axis="-Y", up_axis="Z")
    take = sample.sample_performance(neutral, rate=RATE, seconds=SECONDS, seed=1)
    sample.write_csv(take, tmp / "take.csv")
    cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    bpy.context.scene.collection.objects.link(cam)
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp / "scene.blend"), check_existing=False)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    return {
        "dir": tmp,
        "obj": tmp / "face.obj",
        "csv": tmp / "take.csv",
        "blend": tmp / "scene.blend",
        "n_verts": n,
        "take": take,
    }


_READ_BACK = r"""
import json, sys
import bpy
bpy.ops.wm.open_mainfile(filepath=sys.argv[1])
meshes = [o for o in bpy.data.objects if o.type == "MESH"]
ob = max(meshes, key=lambda o: len(o.data.vertices))
key = ob.data.shape_keys
act = key.animation_data.action if key and key.animation_data else None
sc = bpy.context.scene
print("RESULT " + json.dumps({
    "addon_loaded": any(m == "addon" or m.startswith("addon.") for m in sys.modules)
                    or hasattr(bpy.types, "FACELBS_OT_bake"),
    "face": ob.name, "n_verts": len(ob.data.vertices),
    "keys": [kb.name for kb in key.key_blocks] if key else [],
    "action": act.name if act else None,
    "frames": [sc.frame_start, sc.frame_end],
    "camera": sc.camera.name if sc.camera else None,
    "render": [sc.render.engine, sc.render.filepath, sc.render.resolution_x, sc.render.resolution_y],
}))
"""


@pytest.fixture(scope="module")
def baked(inputs):
    d = inputs["dir"]
    proc = run_cli(
        "--mesh",
        inputs["obj"],
        "--track",
        inputs["csv"],
        "--align",
        "NONE",
        "--take-name",
        "cli_take",
        "--out",
        d / "result.blend",
        "--render",
        d / "frames" / "####.png",
        "--frames",
        "3-4",
        "--resolution",
        "64x48",
    )
    assert proc.returncode == 0, f"exit {proc.returncode}\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    script = d / "read_back.py"
    script.write_text(_READ_BACK)
    check = subprocess.run(
        [sys.executable, str(script), str(d / "result.blend")], capture_output=True, text=True, timeout=TIMEOUT
    )
    assert check.returncode == 0, check.stderr[-3000:]
    line = [ln for ln in check.stdout.splitlines() if ln.startswith("RESULT ")][-1]
    return proc, json.loads(line[len("RESULT ") :])


def test_cli_bakes_an_obj_face_from_a_csv_take(inputs, baked):
    proc, res = baked
    out = proc.stdout
    for step in ("mesh", "import", "take", "clusters", "bake", "save", "render", "done"):
        assert f"[facelbs] {step}: " in out, f"no {step!r} progress line:\n{out}"
    assert "33 markers, 24 frames" in out.split("[facelbs] import: ")[1].splitlines()[0]
    assert "[facelbs] take: cli_take\n" in out
    assert "rendered 2 frames in " in out and not blender_render_lines(out), out
    assert not messages(proc.stderr), proc.stderr
    assert not res["addon_loaded"]
    assert res["face"] == "Head" and res["n_verts"] == inputs["n_verts"]
    ours = [k for k in res["keys"] if k.startswith("FaceLBS.")]
    assert res["keys"][0] == "Basis"
    # Every sample marker moves on some axis; each moving axis gets a key.
    assert {k.split(".")[1] for k in ours} == set(sample.FACE_MARKERS_33)
    assert 33 < len(ours) <= 99
    assert res["action"] == "FaceLBS.cli_take"
    assert res["frames"] == [3, 4]
    assert res["camera"] == "Camera"  # added in front of the face for the render
    # Saved with the render set up: `blender -b result.blend -a` renders the same frames.
    engine, path, w, h = res["render"]
    assert engine == "BLENDER_WORKBENCH" and path.endswith("/frames/####.png") and (w, h) == (64, 48)


def test_cli_bakes_a_named_object_of_a_blend(inputs):
    d = inputs["dir"]
    proc = run_cli(
        "--blend",
        inputs["blend"],
        "--mesh",
        "Head",
        "--track",
        inputs["csv"],
        "--align",
        "NONE",
        "--falloff",
        "LINEAR",
        "--out",
        d / "named.blend",
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert f"[facelbs] mesh: 'Head' in scene.blend: {inputs['n_verts']:,} vertices\n" in proc.stdout
    assert "(LINEAR, 33 groups)" in proc.stdout
    assert (d / "named.blend").stat().st_size > 100_000


def test_cli_renders_the_frame_range_to_png(inputs, baked):
    frames = inputs["dir"] / "frames"
    written = sorted(p.name for p in frames.iterdir())
    assert written == ["0003.png", "0004.png"]
    img = bpy.data.images.load(str(frames / "0004.png"))
    try:
        assert tuple(img.size) == (64, 48)
        px = np.empty(64 * 48 * 4, dtype=np.float32)
        img.pixels.foreach_get(px)
    finally:
        bpy.data.images.remove(img)
    assert px.reshape(-1, 4)[:, :3].std() > 0.02  # the face is in the picture, not a blank frame


def test_cli_render_reports_its_own_progress_not_blenders_lines(inputs):
    movie = inputs["dir"] / "progress" / "take.mp4"
    proc = run_cli(
        "--mesh",
        inputs["obj"],
        "--track",
        inputs["csv"],
        "--align",
        "NONE",
        "--render",
        movie,
        "--frames",
        "1-6",
        "--resolution",
        "64x64",
    )
    assert proc.returncode == 0, f"exit {proc.returncode}\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    out = proc.stdout
    assert not blender_render_lines(out), out
    assert "EGL Error" not in proc.stderr, proc.stderr
    log = render_log(out)
    assert any(ln.startswith("6 frames (1-6) at 64x64") for ln in log), out
    steps = [PROGRESS.fullmatch(ln) for ln in log if "elapsed" in ln]
    assert steps and all(steps), out
    assert [int(m.group(1)) for m in steps] == list(range(1, 6))  # each frame is a further 10 %: 1/6 ... 5/6
    assert {int(m.group(2)) for m in steps} == {6}
    assert re.fullmatch(r"rendered 6 frames in [\d.]+ s \([\d.]+ s a frame\)", log[-2]), out
    assert log[-1] == f"wrote {movie}"
    assert movie.stat().st_size > 1000


def test_cli_render_verbose_lets_blenders_lines_through(inputs):
    frames = inputs["dir"] / "verbose"
    proc = run_cli(
        "--mesh",
        inputs["obj"],
        "--track",
        inputs["csv"],
        "--align",
        "NONE",
        "--render",
        frames / "####.png",
        "--frames",
        "1-6",
        "--resolution",
        "64x64",
        "--verbose",
    )
    assert proc.returncode == 0, f"exit {proc.returncode}\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    saved = [ln for ln in proc.stdout.splitlines() if "Saved:" in ln]
    assert len(saved) == 6 and all(".png" in ln for ln in saved), proc.stdout
    assert "rendered 6 frames in " in proc.stdout  # the CLI's own progress as well
    assert sorted(p.name for p in frames.iterdir()) == [f"{f:04d}.png" for f in range(1, 7)]


def test_a_failed_render_is_one_line_and_exit_2(inputs):
    movie = inputs["dir"] / "blocked" / "take.mp4"
    movie.mkdir(parents=True)  # a folder where the movie goes: ffmpeg cannot open it
    proc = run_cli(
        "--mesh",
        inputs["obj"],
        "--track",
        inputs["csv"],
        "--align",
        "NONE",
        "--render",
        movie,
        "--frames",
        "1-4",
        "--resolution",
        "64x64",
    )
    assert proc.returncode == 2, f"exit {proc.returncode}\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    lines = messages(proc.stderr)
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("facelbs: internal error: RenderError: the render stopped after 0 of 4 frames: ")
    # Blender's own report of the error stays out of stdout: the one line says it.
    assert not [ln for ln in proc.stdout.splitlines() if ln.startswith("Error") or "Could not" in ln], proc.stdout
    assert "[facelbs] done: " not in proc.stdout


def test_a_render_folder_that_cannot_be_made_is_bad_input(inputs):
    (inputs["dir"] / "a_file").write_text("")
    line = one_error(
        run_cli(
            "--mesh",
            inputs["obj"],
            "--track",
            inputs["csv"],
            "--align",
            "NONE",
            "--render",
            inputs["dir"] / "a_file" / "####.png",
            "--frames",
            "1-2",
        )
    )
    assert line.startswith("facelbs: error: --render: cannot create the folder ") and "a_file" in line


_HIDDEN = r"""
import ctypes, os, sys
sys.path.insert(0, sys.argv[1])
import facelbs
libc = ctypes.CDLL(None)
hidden = facelbs.HiddenOutput(keep=3)
with hidden:
    libc.printf(b"C stdout line\n")
    os.write(2, b"EGL Error (0x3009): chatter\n")
    print("python print")
    print("python stderr", file=sys.stderr)
    with hidden.shown():
        print("[facelbs] render: shown")
    libc.printf(b"C last line\n")
print("LAST", hidden.last_lines)
"""


def test_hidden_output_holds_back_c_and_python_lines(inputs):
    script = inputs["dir"] / "hidden.py"
    script.write_text(_HIDDEN)
    proc = subprocess.run(
        [sys.executable, str(script), str(ROOT / "scripts")], capture_output=True, text=True, timeout=TIMEOUT
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.splitlines() == [
        "[facelbs] render: shown",
        "LAST ['python print', 'python stderr', 'C last line']",
    ], proc.stdout
    assert "EGL" not in proc.stderr and "python stderr" not in proc.stderr, proc.stderr


def test_render_progress_logs_every_10_percent_or_after_a_while(cli):
    lines = []
    p = cli.RenderProgress(100, lambda step, msg: lines.append((step, msg)), every=3600)
    for _ in range(100):
        p.frame_written(None)
    assert p.done == 100
    assert [m.split("/")[0] for _, m in lines] == [str(k) for k in range(10, 100, 10)]  # the end is the caller's
    assert all(step == "render" and PROGRESS.fullmatch(m) for step, m in lines)
    lines.clear()
    p = cli.RenderProgress(1000, lambda step, msg: lines.append(msg), every=0.0)
    for _ in range(5):
        p.frame_written(None)
    assert [m.split("/")[0] for m in lines] == ["1", "2", "3", "4", "5"]
    assert cli._duration(4.3) == "4.3 s" and cli._duration(125) == "2 min 05 s" and cli._duration(7300) == "2 h 01 min"


def test_missing_files_are_one_line_naming_the_file(inputs):
    line = one_error(run_cli("--mesh", inputs["obj"], "--track", inputs["dir"] / "nope.csv"))
    assert "--track" in line and "nope.csv" in line and "no such file" in line
    line = one_error(run_cli("--mesh", inputs["dir"] / "nope.obj", "--track", inputs["csv"]))
    assert "--mesh" in line and "nope.obj" in line and "no such file" in line


def test_a_bad_track_says_line_and_column(inputs):
    lines = inputs["csv"].read_text().splitlines()
    cells = lines[3].split(",")
    cells[4] = "abc"  # line 4 of the file, column 5: the first marker's Z
    lines[3] = ",".join(cells)
    bad = inputs["dir"] / "bad_take.csv"
    bad.write_text("\n".join(lines) + "\n")
    line = one_error(run_cli("--mesh", inputs["obj"], "--track", bad, "--align", "NONE"))
    assert line.startswith("facelbs: error: import: bad_take.csv, line 4, column 5")
    assert "'abc' is not a number" in line


def test_no_mesh_given(inputs):
    line = one_error(run_cli("--track", inputs["csv"]))
    assert "--mesh" in line


def test_unknown_or_wrong_object_name(inputs):
    line = one_error(run_cli("--blend", inputs["blend"], "--mesh", "Face", "--track", inputs["csv"]))
    assert "no object named 'Face'" in line and "scene.blend" in line and "'Head'" in line
    line = one_error(run_cli("--blend", inputs["blend"], "--mesh", "Camera", "--track", inputs["csv"]))
    assert "'Camera'" in line and "not a mesh" in line


def test_bad_options_are_bad_input(inputs):
    line = one_error(run_cli("--mesh", inputs["obj"], "--track", inputs["csv"], "--frames", "9-2"))
    assert "--frames" in line and "9-2" in line
    line = one_error(run_cli("--mesh", inputs["obj"], "--track", inputs["csv"], "--render", inputs["dir"] / "x.gif"))
    assert "--render" in line and "x.gif" in line
    # Checked by the pipeline itself: FaceLBSError becomes the same one line.
    line = one_error(run_cli("--mesh", inputs["obj"], "--track", inputs["csv"], "--falloff", "CUBIC"))
    assert line.startswith("facelbs: error: build clusters: ") and "falloff 'CUBIC'" in line
    line = one_error(run_cli("--mesh", inputs["obj"], "--track", inputs["csv"], "--solve-shapes", "--curvature", "-3"))
    assert "--curvature" in line and "AUTO or a number >= 0" in line and "'-3'" in line


def test_an_internal_error_is_exit_2_with_a_traceback(inputs):
    # A bug (not bad input) inside the run: the pipeline raising something that is not a FaceLBSError.
    code = (
        "import sys; sys.path.insert(0, sys.argv[1]); import facelbs\n"
        "def boom(*a, **k): raise ZeroDivisionError('simulated bug')\n"
        "facelbs.run_pipeline = boom\n"
        "sys.exit(facelbs.main(['facelbs.py', '--mesh', sys.argv[2], '--track', sys.argv[3]]))\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code, str(ROOT / "scripts"), str(inputs["obj"]), str(inputs["csv"])],
        capture_output=True,
        text=True,
        timeout=TIMEOUT,
    )
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "facelbs: internal error: ZeroDivisionError: simulated bug" in proc.stderr
    assert "Traceback" in proc.stderr


def test_arguments_come_after_a_double_dash(cli):
    facelbs = cli
    argv = ["blender", "-b", "scene.blend", "--python", "scripts/facelbs.py", "--", "--mesh", "Face"]
    assert facelbs.script_args(argv) == ["--mesh", "Face"]
    assert facelbs.script_args(["scripts/facelbs.py", "--mesh", "Face"]) == ["--mesh", "Face"]
    assert facelbs.parse_frames("10-20") == (10, 20) and facelbs.parse_frames("7") == (7, 7)
    with pytest.raises(facelbs.UsageError):
        facelbs.parse_frames("a-b")


def _curve_keys(path) -> int:
    """Keyframes on the FaceLBS shape-key curves of a saved .blend (opened in this process)."""
    from bpy_extras import anim_utils

    bpy.ops.wm.open_mainfile(filepath=str(path))
    act = bpy.data.actions["FaceLBS.cli_take"]
    bag = anim_utils.action_get_channelbag_for_slot(act, act.slots[0])
    return sum(len(fc.keyframe_points) for fc in bag.fcurves if fc.data_path.startswith('key_blocks["FaceLBS.'))


def test_cli_no_reduce_keys_every_sample_and_compress_saves_compressed(inputs):
    d = inputs["dir"]
    common = ("--mesh", inputs["obj"], "--track", inputs["csv"], "--align", "NONE", "--take-name", "cli_take")
    every, packed = d / "every.blend", d / "packed.blend"
    for extra in (("--no-reduce", "--out", every), ("--compress", "--key-tolerance", "0.5", "--out", packed)):
        proc = run_cli(*common, *extra)
        assert proc.returncode == 0, proc.stderr[-3000:]
    assert "shape-key keys:" in proc.stdout and "samples kept" in proc.stdout
    assert every.read_bytes()[:7] == b"BLENDER"
    assert packed.read_bytes()[:4] == b"\x28\xb5\x2f\xfd"  # zstd: Blender's compressed .blend
    n_every, n_packed = _curve_keys(every), _curve_keys(packed)
    assert n_every % 24 == 0 and n_packed < n_every  # 24 samples per key without reduction
    bpy.ops.wm.read_factory_settings(use_empty=True)
