"""Farm-safe: a baked .blend renders the same frames on a machine without the add-on.

A baking process (add-on registered) bakes a short take with head motion onto Suzanne, saves
the .blend and renders three frames (rest, smile, jaw open) with Workbench. A second, fresh
process - factory settings, the add-on never imported or installed - opens the .blend, renders
the same frames and compares them pixel by pixel; it also checks the shape keys and the head
motion evaluate there, and exports the result with Blender's glTF exporter.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("bpy")

ROOT = Path(__file__).resolve().parents[2]
TIMEOUT = 300
SIZE = 96  # render size (square): small, the comparison is exact anyway

_BAKE = r"""
import json, sys
from pathlib import Path
root, out, size = Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3])
sys.path[:0] = [str(root), str(root / "scripts")]
import bpy
import numpy as np
import facelbs as cli
from addon.core.capture import sample

bpy.ops.wm.read_factory_settings(use_empty=True)
api = cli.load_addon()
try:
    sc = bpy.context.scene
    sc.render.fps, sc.render.fps_base = 24, 1.0
    sc.frame_start = 1
    bpy.ops.mesh.primitive_monkey_add(size=2.0)
    ob = bpy.context.active_object
    ob.name = "Suzanne"
    mod = ob.modifiers.new("Subdivision", "SUBSURF")
    mod.levels = 1
    bpy.ops.object.modifier_apply(modifier=mod.name)
    n = len(ob.data.vertices)
    buf = np.empty(3 * n, dtype=np.float32)
    ob.data.vertices.foreach_get("co", buf)
    neutral = sample.place_markers(buf.reshape(n, 3).astype(np.float64), layout="SUZANNE")
    take = sample.sample_performance(neutral, rate=24.0, seconds=2.0, seed=2, head_motion=True,
                                     head_turn=12.0, head_nod=4.0)
    sample.write_csv(take, out / "take.csv")
    cli.run_pipeline(api, ob, str(out / "take.csv"), align="NONE", falloff="PAPER_AXIS",
                     stabilize=True, head_motion="EMPTY",
                     take_name="farm", scene=sc)
    sc.frame_end = 48
    sc.render.resolution_x = sc.render.resolution_y = size
    sc.render.resolution_percentage = 100
    cli.add_front_camera(sc, ob, margin=1.3)
    cli.set_engine(sc, "workbench")
    cli.set_output_format(sc, str(out / "x.png"))
    keys = sample.key_frames(24.0, 2.0)
    frames = {"rest": 1, "smile": 1 + keys["smile"], "jaw_open": 1 + keys["jaw_open"]}
    bpy.ops.wm.save_as_mainfile(filepath=str(out / "baked.blend"), check_existing=False)
    for name, f in frames.items():
        sc.frame_set(f)
        sc.render.filepath = str(out / f"bake_{name}.png")
        bpy.ops.render.render(write_still=True)
    print("RESULT " + json.dumps({"frames": frames, "head": True, "n_keys": ob.facelbs.n_keys,
                                  "n_verts": n}))
finally:
    api.unregister()
"""

_FARM = r"""
import json, sys
from pathlib import Path
out = Path(sys.argv[1])
frames = json.loads(sys.argv[2])
import bpy
import addon_utils
import numpy as np

bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.wm.open_mainfile(filepath=str(out / "baked.blend"))
res = {
    "modules": sorted(m for m in sys.modules if m == "addon" or m.startswith("addon.") or "facelbs" in m),
    "enabled_addons": sorted(bpy.context.preferences.addons.keys()),
    "facelbs_addon_modules": sorted(m.__name__ for m in addon_utils.modules() if "facelbs" in m.__name__),
    "facelbs_types": sorted(t for t in dir(bpy.types) if t.startswith("FACELBS_")),
    "object_has_facelbs_rna": hasattr(bpy.types.Object, "facelbs"),
    "drivers": sum(len(o.animation_data.drivers) for o in bpy.data.objects if o.animation_data)
               + sum(len(k.animation_data.drivers) for k in bpy.data.shape_keys if k.animation_data),
}
sc = bpy.context.scene
ob = bpy.data.objects["Suzanne"]
n = len(ob.data.vertices)

def evaluated(f):
    sc.frame_set(f)
    dg = bpy.context.evaluated_depsgraph_get()
    e = ob.evaluated_get(dg)
    buf = np.empty(3 * n, dtype=np.float32)
    e.data.vertices.foreach_get("co", buf)
    return buf.reshape(n, 3), np.array(e.matrix_world)

def pixels(path):
    img = bpy.data.images.load(str(path))
    px = np.empty(img.size[0] * img.size[1] * 4, dtype=np.float32)
    img.pixels.foreach_get(px)
    size = list(img.size)
    bpy.data.images.remove(img)
    return px.reshape(size[1], size[0], 4), size

rest_co, rest_mw = evaluated(frames["rest"])
res["moved"], res["turned"] = {}, {}
for name, f in frames.items():
    co, mw = evaluated(f)
    res["moved"][name] = float(np.abs(co - rest_co).max())
    res["turned"][name] = float(np.abs(mw[:3, :3] - rest_mw[:3, :3]).max())
    sc.render.filepath = str(out / f"farm_{name}.png")
    bpy.ops.render.render(write_still=True)

res["max_diff"], res["vs_rest"], res["vs_rest_share"], res["sizes"] = {}, {}, {}, {}
rest_px, _ = pixels(out / "farm_rest.png")
for name in frames:
    farm, size = pixels(out / f"farm_{name}.png")
    bake, _ = pixels(out / f"bake_{name}.png")
    res["sizes"][name] = size
    res["max_diff"][name] = float(np.abs(farm - bake).max())
    d = np.abs(farm[..., :3] - rest_px[..., :3]).max(axis=2)
    res["vs_rest"][name] = float(d.mean())
    res["vs_rest_share"][name] = float((d > 0.05).mean())

# Blender's own glTF exporter, in this add-on-free process.
glb = out / "farm.glb"
for o in bpy.context.view_layer.objects:
    o.select_set(o == ob)
bpy.ops.export_scene.gltf(filepath=str(glb), export_format="GLB", use_selection=True, export_morph=True,
                          export_animations=True, export_morph_animation=True, export_animation_mode="SCENE")
data = glb.read_bytes()
doc = json.loads(data[20:20 + int.from_bytes(data[12:16], "little")])
res["gltf_targets"] = max(len(p.get("targets", [])) for m in doc["meshes"] for p in m["primitives"])
res["gltf_channels"] = sorted(c["target"]["path"] for a in doc.get("animations", []) for c in a["channels"])
print("RESULT " + json.dumps(res))
"""

# Blender chatter that is not about the file: the headless GL context, and 4.5's module exit report.
_NOISE = ("EGL Error", "Not freed memory blocks", "total unfreed memory")


def _result(proc):
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, f"exit {proc.returncode}\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    return json.loads(lines[-1][len("RESULT ") :])


@pytest.fixture(scope="module")
def farm(tmp_path_factory):
    out = tmp_path_factory.mktemp("farm")
    (out / "bake.py").write_text(_BAKE)
    (out / "farm.py").write_text(_FARM)
    baked = _result(
        subprocess.run(
            [sys.executable, str(out / "bake.py"), str(ROOT), str(out), str(SIZE)],
            capture_output=True,
            text=True,
            timeout=TIMEOUT,
        )
    )
    proc = subprocess.run(
        [sys.executable, str(out / "farm.py"), str(out), json.dumps(baked["frames"])],
        capture_output=True,
        text=True,
        timeout=TIMEOUT,
    )
    return baked, _result(proc), proc


def test_the_farm_process_has_no_facelbs(farm):
    _, res, _ = farm
    assert res["modules"] == []
    assert not any(a.rsplit(".", 1)[-1] == "facelbs" for a in res["enabled_addons"])
    assert res["facelbs_addon_modules"] == []
    assert res["facelbs_types"] == [] and not res["object_has_facelbs_rna"]
    assert res["drivers"] == 0


def test_the_farm_renders_the_baking_sessions_frames(farm):
    baked, res, _ = farm
    assert set(res["max_diff"]) == {"rest", "smile", "jaw_open"}
    for name, diff in res["max_diff"].items():
        assert res["sizes"][name] == [SIZE, SIZE]
        assert diff <= 2.0 / 255.0, (name, diff)


def test_the_farm_frames_are_not_the_rest_pose(farm):
    baked, res, _ = farm
    for name in ("smile", "jaw_open"):
        # Pixels: a real share of the picture changes, not a few noisy ones.
        assert res["vs_rest_share"][name] > 0.01, (name, res["vs_rest_share"])
        assert res["vs_rest"][name] > 0.002, (name, res["vs_rest"])
        # The shape keys play (mesh-local vertices move), and the head motion plays (the face turns).
        assert res["moved"][name] > 0.05, (name, res["moved"])
        if baked["head"]:
            assert res["turned"][name] > 0.05, (name, res["turned"])
    assert res["moved"]["rest"] == 0.0


def test_the_farm_process_prints_no_errors(farm):
    _, _, proc = farm
    lines = (proc.stdout + "\n" + proc.stderr).splitlines()
    bad = [
        ln
        for ln in lines
        if any(w in ln.lower() for w in ("error", "traceback", "warning", "not found"))
        and not any(n in ln for n in _NOISE)
    ]
    assert bad == []


def test_the_farm_exports_gltf_without_the_addon(farm):
    baked, res, _ = farm
    assert res["gltf_targets"] == baked["n_keys"] > 33
    assert res["gltf_channels"].count("weights") == 1
    if baked["head"]:
        assert "rotation" in res["gltf_channels"]
