"""scripts/quality_head.py (`quality.py head`) on a few cases: ICT-FaceKit's head with the real AnimFace layout,
expression targets baked as held poses with the defaults, and a real take against the nearest blend of
expressions. The README's "Production heads" table is the whole run."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

bpy = pytest.importorskip("bpy")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "scripts"))
import quality_head  # noqa: E402

FEW = ("jawLeft", "jawForward", "mouthSmile_L", "browDown_L", "cheekRaiser_L", "mouthClose")


@pytest.fixture(scope="module")
def layout(registered):
    data = ROOT.parent / "shared" / "data"
    if not (data / quality_head.HEAD).is_file():
        pytest.skip(f"ICT-FaceKit's head not present in {data / 'meshes'}")
    names, vertices = quality_head.feature_vertices(data)
    return data, names, vertices


def test_the_layout_is_the_real_one_on_the_skin(layout):
    data, names, vertices = layout
    assert len(names) == 41 and names[0] == "ForeHead_M" and "Chin_L2" in names
    assert len(set(vertices.tolist())) == 41 and vertices.max() < 14062  # on the skin island


def test_few_expressions_bend_no_more_than_the_real_ones(layout):
    data, names, vertices = layout
    rows = {r["name"]: r for r in quality_head.expressions(names, vertices, data, which=FEW)}
    assert set(rows) == set(FEW)
    # Measured with the defaults: bend 0.47-0.78, rel 0.22 (jawLeft) - 0.59 (mouthClose).
    for name, r in rows.items():
        assert r["bend"] <= 1.0, name
    goals = {"jawLeft": 0.3, "jawForward": 0.45, "mouthSmile_L": 0.45, "browDown_L": 0.45,
             "cheekRaiser_L": 0.55, "mouthClose": 0.65}  # fmt: skip
    for name, most in goals.items():
        assert 0.1 < rows[name]["rel"] <= most, name
    # The same with the seam-free weights before their diffusion: the jaw creases (bend 2.4, 3.0).
    old = {r["name"]: r for r in quality_head.expressions(names, vertices, data, build={"falloff": "SHEPARD"},
                                                          which=("jawLeft", "jawForward"))}  # fmt: skip
    assert min(r["bend"] for r in old.values()) > 2.0
    assert old["jawLeft"]["rel"] > rows["jawLeft"]["rel"] + 0.05


def test_a_real_take_bends_like_a_natural_face(layout):
    data, _names, _vertices = layout
    rows = quality_head.take_frames("Cheeks", data)
    assert len(rows) >= 30  # its moving frames, every 10th sample
    bends = np.array([r["bend"] for r in rows])
    assert bends.max() <= 1.5 and 0.02 < np.median(bends)  # measured: median 0.21, max 0.52


def test_the_metrics_from_first_principles():
    # A path of 4 vertices: the Laplacian of a linear field is 0 inside, of a kink 1 at its tip.
    verts = np.arange(4)
    edges = np.array([[0, 1], [1, 2], [2, 3]])
    line = np.stack([np.arange(4.0), np.zeros(4), np.zeros(4)], axis=1)
    lap = quality_head.laplacian_norm(line, verts, edges)
    assert lap[1] == lap[2] == 0.0 and lap[0] == lap[3] == 1.0
    kink = np.array([[0.0, 0, 0], [1, 0, 0], [0, 0, 0], [0, 0, 0]])
    assert quality_head.laplacian_norm(kink, verts, edges)[1] == 1.0
    assert quality_head.rel_error(line * 2, line, verts) == pytest.approx(1.0)
    assert quality_head.bend(line, line, verts, edges) == pytest.approx(1.0)
