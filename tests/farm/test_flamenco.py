"""The Flamenco job type (farm/flamenco/facelbs_bake_render.js) compiled under Node against a shim of
Flamenco's job-compiler API (tests/farm/flamenco_shim.js), and the bake commands it writes run for real
with the bpy module: they make the same .blend takes as the batch command line."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
JOB_TYPE = ROOT / "farm" / "flamenco" / "facelbs_bake_render.js"
SHIM = Path(__file__).with_name("flamenco_shim.js")
CLI = ROOT / "scripts" / "facelbs.py"
NODE = shutil.which("node")
needs_node = pytest.mark.skipif(NODE is None, reason="node (Node.js) not found: the job type is JavaScript")

BASE = {
    "blendfile": "/farm/scene.blend",
    "face": "Face",
    "takes": "/cap/a.c3d;/cap/b.csv\n/cap/c.trc;/cap/a.c3d",  # semicolons or lines; a repeat counts once
    "frames": "1-20",
    "chunk_size": 10,
    "fps": 30.0,
    "output_root": "/out",
    "facelbs_cli": "/repo/scripts/facelbs.py",
    "bake_args": "--units CM --up-axis Y",
}


def compile_job(tmp_path, **settings):
    path = tmp_path / "settings.json"
    path.write_text(json.dumps({**BASE, **settings}))
    proc = subprocess.run([NODE, str(SHIM), str(JOB_TYPE), str(path)], capture_output=True, text=True, timeout=60)
    assert proc.returncode in (0, 3), proc.stderr
    return json.loads(proc.stdout)


@needs_node
def test_three_takes_two_chunks_each(tmp_path):
    out = compile_job(tmp_path)
    tasks = {t["name"]: t for t in out["tasks"]}
    takes = ("a", "b", "c")
    per_take = ("bake-{}", "render-{}-1-10", "render-{}-11-20", "video-{}")
    assert list(tasks) == [n.format(t) for t in takes for n in per_take]
    for t, file in zip(takes, ("/cap/a.c3d", "/cap/b.csv", "/cap/c.trc")):
        bake = tasks[f"bake-{t}"]
        assert bake["type"] == "misc" and bake["dependencies"] == []
        ((cmd),) = bake["commands"]
        assert cmd["name"] == "exec" and cmd["parameters"]["exe"] == "{blender}"
        assert cmd["parameters"]["args"] == [
            "-b", "/farm/scene.blend", "--python", "/repo/scripts/facelbs.py", "--",
            "--mesh", "Face", "--track", file, "--take-name", t, "--align", "AUTO", "--method", "GEODESIC",
            "--falloff", "SMOOTH", "--units", "CM", "--up-axis", "Y", "--frames", "1-20",
            "--out", f"/out/{t}/{t}.blend",
        ]  # fmt: skip
        for first, last in ((1, 10), (11, 20)):
            render = tasks[f"render-{t}-{first}-{last}"]
            assert render["type"] == "blender" and render["dependencies"] == [f"bake-{t}"]
            ((cmd),) = render["commands"]
            assert cmd["name"] == "blender-render"
            p = cmd["parameters"]
            assert (p["exe"], p["exeArgs"], p["argsBefore"], p["blendfile"]) == (
                "{blender}", "{blenderArgs}", [], f"/out/{t}/{t}.blend"
            )  # fmt: skip
            assert p["args"] == ["--render-output", f"/out/{t}/frames/######", "--render-format", "PNG",
                                 "--render-frame", f"{first}..{last}"]  # fmt: skip
        video = tasks[f"video-{t}"]
        assert video["type"] == "ffmpeg"
        assert video["dependencies"] == [f"render-{t}-1-10", f"render-{t}-11-20"]
        ((cmd),) = video["commands"]
        assert cmd["name"] == "frames-to-video"
        assert cmd["parameters"]["inputGlob"] == f"/out/{t}/frames/*.png"
        assert cmd["parameters"]["outputFile"] == f"/out/{t}/{t}.mp4" and cmd["parameters"]["fps"] == 30.0


@needs_node
def test_bake_only_and_bad_takes(tmp_path):
    out = compile_job(tmp_path, render=False)
    assert [t["name"] for t in out["tasks"]] == ["bake-a", "bake-b", "bake-c"]
    assert "no takes" in compile_job(tmp_path, takes=" ; ")["error"]
    assert "two takes are both named a" in compile_job(tmp_path, takes="/x/a.c3d;/y/a.c3d")["error"]
    # Defaults fill what the submission leaves out, as the Manager does.
    out = compile_job(tmp_path, frames="1-3", chunk_size=None)
    assert {"takes_folder", "takes_pattern", "render", "chunk_size", "falloff"} <= {s["key"] for s in out["settings"]}


@needs_node
def test_the_takes_setting_lists_the_folder_at_submission(tmp_path):
    """The 'takes' eval (Python, run by the Flamenco add-on in Blender when the job is submitted) lists the
    capture files of the folder that match the patterns, sorted."""
    (expr,) = [s["eval"] for s in compile_job(tmp_path)["settings"] if s["key"] == "takes"]
    for name in ("b.c3d", "a.CSV", "a.csv", "notes.md", "t.trc"):
        (tmp_path / name).write_text("x")
    settings = type("S", (), {"takes_folder": str(tmp_path), "takes_pattern": "*.c3d;*.csv;*.trc"})
    got = eval(expr, {"Path": Path, "abspath": lambda p: str(Path(p).absolute()), "settings": settings})  # noqa: S307
    assert got.split(";") == [str(tmp_path / n) for n in ("a.csv", "b.c3d", "t.trc")]


@needs_node
def test_the_bake_commands_make_the_batch_cli_takes(tmp_path, shared_data):
    bpy = pytest.importorskip("bpy")
    mesh = shared_data / "meshes" / "mediapipe_canonical_face_model.obj"
    takes = [shared_data / "face_mocap" / f"AnimFace_{t}MoCap_41markers_60Hz.csv" for t in ("Cheeks", "Eyebrows")]
    # The submitted scene: the face on its own.
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.wm.obj_import(filepath=str(mesh))
    face = bpy.context.selected_objects[0].name
    scene = tmp_path / "scene.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(scene))
    farm, batch = tmp_path / "farm", tmp_path / "batch"
    out = compile_job(tmp_path, blendfile=str(scene), face=face, takes=";".join(map(str, takes)), frames="1-40",
                      output_root=str(farm), facelbs_cli=str(CLI), bake_args="", render=False)  # fmt: skip
    for task in out["tasks"]:
        args = task["commands"][0]["parameters"]["args"]
        # `blender -b SCENE --python CLI -- ...` with the bpy module: `python CLI --blend SCENE ...`
        assert args[:5] == ["-b", str(scene), "--python", str(CLI), "--"]
        proc = subprocess.run([sys.executable, str(CLI), "--blend", str(scene), *args[5:]], capture_output=True,
                              text=True, timeout=300, cwd=str(ROOT))  # fmt: skip
        assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    proc = subprocess.run([sys.executable, str(CLI), "--blend", str(scene), "--mesh", face, "--track", *map(str, takes),
                           "--out-dir", str(batch), "--align", "AUTO", "--method", "GEODESIC", "--falloff", "SMOOTH",
                           "--frames", "1-40"], capture_output=True, text=True, timeout=300, cwd=str(ROOT))  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    for take in takes:
        name = take.stem
        got = [_take_data(bpy, path, face) for path in (farm / name / f"{name}.blend", batch / f"{name}.blend")]
        assert got[0][0] == got[1][0] == [f"FaceLBS.{name}"]  # the take's action, and no other
        assert set(got[0][1]) == set(got[1][1]) and len(got[0][1]) == 123
        for key in got[0][1]:
            assert got[0][1][key] == pytest.approx(got[1][1][key], abs=1e-6), key
        assert got[0][2] == got[1][2] == (1, 40)


def _take_data(bpy, path, face):
    """(take action names, {key name: its points and value curve}, frame range) of a baked .blend, read with
    nothing but Blender's own API (the add-on need not be there)."""
    import numpy as np

    bpy.ops.wm.open_mainfile(filepath=str(path))
    ob = bpy.data.objects[face]
    key = ob.data.shape_keys
    act = key.animation_data.action
    curves = {}
    from bpy_extras import anim_utils

    bag = anim_utils.action_get_channelbag_for_slot(act, key.animation_data.action_slot)
    for fc in bag.fcurves:
        co = np.empty(2 * len(fc.keyframe_points), np.float32)
        fc.keyframe_points.foreach_get("co", co)
        name = fc.data_path.split('"')[1]
        pts = np.empty(3 * len(key.key_blocks[name].points), np.float32)
        key.key_blocks[name].points.foreach_get("co", pts)
        curves[name] = list(co) + list(pts[::97])
    names = sorted(a.name for a in bpy.data.actions if a.name.startswith("FaceLBS.") and a.users)
    return names, curves, (bpy.context.scene.frame_start, bpy.context.scene.frame_end)
