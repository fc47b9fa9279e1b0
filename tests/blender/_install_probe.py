"""Runs inside a fresh Python of the test venv (HOME = a temp dir), driven by test_extension_install.py.

    python _install_probe.py install ZIP OUT.json   # install + enable the built zip like a user would
    python _install_probe.py run WORKDIR OUT.json   # "restart Blender": enable it, run the pipeline

Two processes because Blender puts the extensions' wheel site-packages in front
of the venv's site-packages only at startup; right after an install it is
appended, so the venv's own cv2 would shadow the bundled one until a restart.
Everything measured goes to OUT.json; the test does the asserting.
"""

import json
import os
import sys

import bpy

MODULE = "bl_ext.user_default.facelbs"
OPERATORS = ("import_track", "build_clusters", "bake", "clear")
MARKERS = ("Brow", "Jaw", "Cheek")
# Per-frame marker velocity (scene units per frame); frame k moves k * STEP.
STEP = ((0.010, -0.020, 0.030), (-0.015, 0.005, -0.025), (0.020, 0.030, 0.010))
N_FRAMES = 10
FPS = 24


def ext_site_packages():
    return os.path.join(
        bpy.utils.user_resource("EXTENSIONS"),
        ".local",
        "lib",
        "python{}.{}".format(*sys.version_info[:2]),
        "site-packages",
    )


def operator_info():
    info = {}
    for name in OPERATORS:
        cls = getattr(bpy.types, f"FACELBS_OT_{name}", None)
        try:
            getattr(bpy.ops.facelbs, name).get_rna_type()
            registered = True
        except (AttributeError, KeyError):
            registered = False
        info[name] = {"registered": registered, "module": getattr(cls, "__module__", None)}
    return info


def module_info():
    mod = sys.modules.get(MODULE)
    return {
        "module_file": getattr(mod, "__file__", None),
        "user_extensions": bpy.utils.user_resource("EXTENSIONS"),
        "repo_addon_imported": "addon" in sys.modules,
        "operators": operator_info(),
    }


def install(zip_path, out):
    result = bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
    import addon_utils

    data = {
        "result": sorted(result),
        "enabled": list(addon_utils.check(MODULE)),
        "ext_site_packages": ext_site_packages(),
        "cv2_installed": os.path.isfile(os.path.join(ext_site_packages(), "cv2", "__init__.py")),
        "scipy_installed": os.path.isfile(os.path.join(ext_site_packages(), "scipy", "__init__.py")),
        **module_info(),
    }
    json.dump(data, open(out, "w"), indent=1)


def make_mesh():
    import bmesh

    for ob in list(bpy.data.objects):
        bpy.data.objects.remove(ob)
    me = bpy.data.meshes.new("Face")
    bm = bmesh.new()
    bmesh.ops.create_icosphere(bm, subdivisions=2, radius=1.0)
    bm.to_mesh(me)
    bm.free()
    ob = bpy.data.objects.new("Face", me)
    bpy.context.scene.collection.objects.link(ob)
    bpy.context.view_layer.objects.active = ob
    ob.select_set(True)
    return ob


def read_co(mesh):
    import numpy as np

    co = np.empty(len(mesh.vertices) * 3, dtype=np.float32)
    mesh.vertices.foreach_get("co", co)
    return co.reshape(-1, 3)


def _kdtree_ok():
    # The bundled scipy's compiled parts load against Blender's numpy.
    import numpy as np
    from scipy.spatial import cKDTree

    d, i = cKDTree(np.eye(3)).query([[0.9, 0.0, 0.0]])
    return bool(i == 0 and abs(d - 0.1) < 1e-12)


def run(workdir, out):
    import addon_utils
    import numpy as np

    bpy.ops.preferences.addon_enable(module=MODULE)
    import cv2
    import scipy

    scene = bpy.context.scene
    scene.render.fps = FPS
    scene.render.fps_base = 1.0
    scene.frame_start = 1
    ob = make_mesh()
    rest = read_co(ob.data).astype(np.float64)

    # Feature points on three well separated vertices (exactly on them, so
    # snapping is unambiguous); the track starts at those positions.
    fp_index = [int(np.argmax(rest[:, 0])), int(np.argmax(rest[:, 1])), int(np.argmin(rest[:, 2]))]
    step = np.array(STEP)
    frames = np.arange(1, N_FRAMES + 1)
    # (frames, markers, 3): frame k (0-based) = neutral + k * step.
    pos = rest[fp_index][None] + (frames - 1)[:, None, None] * step[None]
    csv_path = os.path.join(workdir, "take.csv")
    with open(csv_path, "w") as fh:
        fh.write("Frame,Time," + ",".join(f"{m}_{a}" for m in MARKERS for a in "XYZ") + "\n")
        for k, f in enumerate(frames):
            vals = ",".join(f"{v:.6f}" for v in pos[k].ravel())
            fh.write(f"{f},{(f - 1) / FPS:.6f},{vals}\n")

    results = {}
    results["import_track"] = sorted(bpy.ops.facelbs.import_track(filepath=csv_path, align="NONE"))
    results["build_clusters"] = sorted(bpy.ops.facelbs.build_clusters(method="EUCLIDEAN", falloff="PAPER_AXIS"))
    results["bake"] = sorted(bpy.ops.facelbs.bake())

    # The written CSV (6 decimals) is what the add-on saw: use it for expectations.
    pos_file = np.loadtxt(csv_path, delimiter=",", skiprows=1)[:, 2:].reshape(N_FRAMES, len(MARKERS), 3)

    keys = ob.data.shape_keys
    evaluated = {}
    for f in (1, 4, N_FRAMES):
        scene.frame_set(int(f))
        dg = bpy.context.evaluated_depsgraph_get()
        ev = ob.evaluated_get(dg)
        me = ev.to_mesh()
        evaluated[str(f)] = read_co(me).astype(np.float64).tolist()
        ev.to_mesh_clear()

    data = {
        "enabled": list(addon_utils.check(MODULE)),
        "ext_site_packages": ext_site_packages(),
        "cv2_file": cv2.__file__,
        "cv2_version": cv2.__version__,
        "cv2_has_contrib": hasattr(cv2, "ximgproc"),
        "scipy_file": scipy.__file__,
        "scipy_kdtree_ok": _kdtree_ok(),
        **module_info(),
        "results": results,
        "markers": list(MARKERS),
        "fp_index": fp_index,
        "rest": rest.tolist(),
        "rest_after": read_co(ob.data).astype(np.float64).tolist(),
        "track": pos_file.tolist(),
        "vertex_groups": [g.name for g in ob.vertex_groups],
        "shape_keys": [k.name for k in keys.key_blocks] if keys else [],
        "shape_key_action": bool(keys and keys.animation_data and keys.animation_data.action),
        "evaluated": evaluated,
    }
    json.dump(data, open(out, "w"))


if __name__ == "__main__":
    mode, arg, out_path = sys.argv[-3:]
    if mode == "install":
        install(arg, out_path)
    elif mode == "run":
        run(arg, out_path)
    else:
        raise SystemExit(f"unknown mode {mode!r}")
