"""A capture that does not fit a face says so: BTK's full-body ballet take onto the MediaPipe face through the
command line warns that it is no face capture and names the markers that own no vertex; the real face takes
of ../shared/data give none of these warnings."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

bpy = pytest.importorskip("bpy")

from blhelpers import activate  # noqa: E402

from addon.blender import pipeline  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
ODD = ("do not look like a face capture", "own no vertex", "their own vertex alone", "never move")


def test_the_ballet_take_onto_a_face_warns_through_the_command_line(shared_data, tmp_path):
    proc = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "facelbs.py"), "--mesh", shared_data / "meshes" /
         "mediapipe_canonical_face_model.obj", "--track", shared_data / "trc" / "btk_ballet_reduced.trc",
         "--out", tmp_path / "ballet.blend"],
        capture_output=True, text=True, timeout=300, cwd=str(ROOT),
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    warnings = [ln for ln in proc.stdout.splitlines() if ln.startswith("[facelbs] warning: ")]
    face = [w for w in warnings if "do not look like a face capture" in w]
    assert len(face) == 1
    assert "named like body landmarks (C7, T10, CLAV, STRN, ...)" in face[0] and "LKNE 17.4 %" in face[0]
    lonely = [w for w in warnings if "own no vertex" in w]
    assert len(lonely) == 1 and "RFHD (on LFHD's vertex)" in lonely[0]


@pytest.mark.parametrize(
    "mesh, take",
    [("mediapipe_canonical_face_model.obj", "Cheeks"), ("mediapipe_canonical_face_model.obj", "Eyebrows"),
     ("ictfacekit_generic_neutral_mesh.obj", "Cheeks"), ("ictfacekit_generic_neutral_mesh.obj", "Eyebrows")],
)  # fmt: skip
def test_the_real_face_takes_give_none_of_them(scene, shared_data, mesh, take):
    assert bpy.ops.wm.obj_import(filepath=str(shared_data / "meshes" / mesh)) == {"FINISHED"}
    ob = activate(bpy.context.selected_objects[0])
    path = shared_data / "face_mocap" / f"AnimFace_{take}MoCap_41markers_60Hz.csv"
    said = pipeline.import_track(ob, path, align="AUTO", units="CM", up_axis="Y").warnings
    said += pipeline.build_clusters(ob).warnings
    assert not [w for w in said if any(k in w for k in ODD)], said
    # The paper's hard clusters on MediaPipe's 468 vertices do leave one marker a cluster of one vertex.
    paper = pipeline.build_clusters(ob, method="EUCLIDEAN", falloff="PAPER_AXIS").warnings
    lone = [w for w in paper if "their own vertex alone" in w]
    assert lone == [] if mesh.startswith("ict") else len(lone) <= 1
