"""The built extension zip installs into Blender and works from the installed copy.

The zip is built once per session with scripts/build_extension.py (wheels come
from the <repo>/wheels cache). Installing and running happen in fresh Python
processes of this venv with HOME pointing at a temp dir: the user's Blender
config is untouched and this process's own import of ``addon`` cannot stand in
for the installed copy (bl_ext.user_default.facelbs).
"""

import importlib.util
import json
import os
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import numpy as np
import pytest

from addon.core.deform import lbs, weights

ROOT = Path(__file__).resolve().parents[2]
BUILD = ROOT / "scripts" / "build_extension.py"
PROBE = Path(__file__).with_name("_install_probe.py")
TIMEOUT = 900


def _load_build_module():
    spec = importlib.util.spec_from_file_location("facelbs_build_extension", BUILD)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _tail(text, n=60):
    return "\n".join(text.splitlines()[-n:])


@pytest.fixture(scope="session")
def ext_zip(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ext_dist")
    proc = subprocess.run(
        [sys.executable, str(BUILD), "--output-dir", str(out)], capture_output=True, text=True, timeout=TIMEOUT
    )
    assert proc.returncode == 0, f"build failed:\n{proc.stdout}\n{_tail(proc.stderr)}"
    zip_path = Path(proc.stdout.strip().splitlines()[-1])
    assert zip_path == out / "facelbs-0.1.0.zip"
    assert zip_path.is_file()
    return zip_path


def _probe_env(home: Path) -> dict:
    env = {
        k: v
        for k, v in os.environ.items()
        if k not in ("PYTHONPATH", "XDG_CONFIG_HOME") and not k.startswith("BLENDER_USER_")
    }
    env["HOME"] = str(home)
    return env


def _run_probe(mode: str, arg: Path, home: Path) -> dict:
    out = home / f"{mode}.json"
    proc = subprocess.run(
        [sys.executable, str(PROBE), mode, str(arg), str(out)],
        cwd=home,
        env=_probe_env(home),
        capture_output=True,
        text=True,
        timeout=TIMEOUT,
    )
    assert proc.returncode == 0, (
        f"probe '{mode}' failed (exit {proc.returncode}):\n{_tail(proc.stdout)}\n{_tail(proc.stderr)}"
    )
    return json.loads(out.read_text())


@pytest.fixture(scope="session")
def installed(ext_zip, tmp_path_factory):
    """(install report, run report) of one fresh Blender user config."""
    home = tmp_path_factory.mktemp("blender_home")
    first = _run_probe("install", ext_zip, home)
    work = home / "work"
    work.mkdir()
    second = _run_probe("run", work, home)
    return first, second


def test_zip_layout_and_manifest(ext_zip):
    with zipfile.ZipFile(ext_zip) as z:
        names = z.namelist()
        manifest = tomllib.loads(z.read("blender_manifest.toml").decode())
    assert "__init__.py" in names
    assert "core/weights.py" in names
    assert not [n for n in names if "__pycache__" in n or n.endswith(".pyc")]
    wheels = [n for n in names if n.endswith(".whl")]
    assert sorted(w.split("/")[1].split("-")[0] for w in wheels) == ["opencv_contrib_python_headless", "scipy"]
    assert [w for w in wheels if w.startswith("wheels/opencv_contrib_python_headless-4.11.")]
    assert [w for w in wheels if w.startswith("wheels/scipy-1.17.")]
    assert not [n for n in names if "numpy" in n.lower()], "numpy ships with Blender; never bundle it"

    assert manifest["id"] == "facelbs"
    assert manifest["version"] == "0.1.0"
    assert manifest["blender_version_min"] == "4.5.0"
    assert manifest["platforms"] == ["linux-x64"]
    assert manifest["wheels"] == [f"./{w}" for w in wheels]
    # The repo manifest documents the default build; it must not drift from it.
    repo = tomllib.loads((ROOT / "blender_manifest.toml").read_text())
    assert (repo["platforms"], repo["wheels"]) == (manifest["platforms"], manifest["wheels"]), (
        "run scripts/build_extension.py --update-manifest"
    )
    assert {k: v for k, v in repo.items() if k not in ("platforms", "wheels")} == {
        k: v for k, v in manifest.items() if k not in ("platforms", "wheels")
    }


def test_zip_passes_blender_validate(ext_zip):
    cli, tags = _load_build_module().find_blender_ext()
    proc = subprocess.run(
        [sys.executable, str(cli), "validate", str(ext_zip), "--valid-tags", str(tags)],
        capture_output=True,
        text=True,
        timeout=TIMEOUT,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_install_enables_installed_copy(installed):
    first, _ = installed
    assert first["result"] == ["FINISHED"]
    assert first["enabled"] == [True, True]
    ext_dir = Path(first["user_extensions"])
    assert Path(first["module_file"]) == ext_dir / "user_default" / "facelbs" / "__init__.py"
    assert not first["repo_addon_imported"]
    for name, op in first["operators"].items():
        assert op["registered"], f"bpy.ops.facelbs.{name} is not registered by the installed extension"
        assert op["module"].startswith("bl_ext.user_default.facelbs."), (name, op["module"])
    assert first["cv2_installed"], "the bundled OpenCV wheel was not installed into the extensions site-packages"
    assert first["scipy_installed"], "the bundled scipy wheel was not installed into the extensions site-packages"


def test_bundled_cv2_is_used_after_restart(installed):
    _, second = installed
    assert second["enabled"] == [True, True]
    assert Path(second["cv2_file"]) == Path(second["ext_site_packages"]) / "cv2" / "__init__.py"
    assert second["cv2_version"].startswith("4.11.")
    assert second["cv2_has_contrib"]
    assert Path(second["scipy_file"]) == Path(second["ext_site_packages"]) / "scipy" / "__init__.py"
    assert second["scipy_kdtree_ok"]


def test_pipeline_through_installed_copy(installed):
    _, run = installed
    assert not run["repo_addon_imported"]
    assert run["results"] == {"import_track": ["FINISHED"], "build_clusters": ["FINISHED"], "bake": ["FINISHED"]}
    markers = run["markers"]
    for m in markers:
        for a in "XYZ":
            assert f"FP.{m}.{a}" in run["vertex_groups"]
            assert f"FaceLBS.{m}.{a}" in run["shape_keys"]
    assert run["shape_key_action"], "bake left the FaceLBS shape keys unanimated"

    rest = np.array(run["rest"])
    np.testing.assert_array_equal(np.array(run["rest_after"]), rest)  # the base mesh is not moved
    track = np.array(run["track"])  # (frames, markers, 3); file frame 1 = index 0
    dF = lbs.marker_offsets(track, 0)
    fp = run["fp_index"]
    assert np.abs(dF[-1]).max() > 0.2  # the take really moves

    # Reference: the paper's deformation from the pure core on the same data.
    cw = weights.build_clusters(rest, track[0], falloff="PAPER_AXIS")
    assert list(cw.centroid_index) == fp
    # Vertices (nearly) equidistant from two feature points may legitimately fall
    # either way; compare only vertices whose cluster is clear-cut.
    d = np.linalg.norm(rest[:, None, :] - rest[fp][None], axis=2)
    d.sort(axis=1)
    clear = d[:, 1] - d[:, 0] > 1e-4
    assert clear.sum() > 0.8 * len(rest)

    for frame, co in run["evaluated"].items():
        k = int(frame) - 1
        co = np.array(co)
        # The feature-point vertex moves exactly by its marker's dF.
        np.testing.assert_allclose(co[fp] - rest[fp], dF[k], atol=1e-5, err_msg=f"frame {frame}")
        expected = lbs.deform(rest, cw.dense(), dF[k])
        np.testing.assert_allclose(co[clear], expected[clear], atol=1e-5, err_msg=f"frame {frame}")
    assert np.abs(np.array(run["evaluated"]["1"]) - rest).max() < 1e-6  # neutral frame = rest
