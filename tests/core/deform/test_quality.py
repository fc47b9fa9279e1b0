"""scripts/quality.py on the ICT FaceKit neutral -> mouthSmile_L pair, and on expressions
the weights were not chosen on: the mirrored smile and smooth fields built here."""

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[3]
SHARED_DATA = ROOT.parent / "shared" / "data"  # as tests/conftest.py: referenced in place, never copied

spec = importlib.util.spec_from_file_location("facelbs_quality", ROOT / "scripts" / "quality.py")
quality = importlib.util.module_from_spec(spec)
sys.modules[spec.name] = quality
spec.loader.exec_module(quality)

from addon.core.deform import surface_weights  # noqa: E402
from addon.core.errors import FaceLBSError  # noqa: E402

FACE_SKIN = np.arange(9409)  # ICT FaceKit: vertices 0-9408 are the face skin
# 33 markers: farthest-point sampling over the surface of the front face skin (face-skin vertices
# whose normal is within 60 degrees of +Z), starting at the nose tip (the most forward vertex).
# test_marker_list_is_the_fps_sample re-derives it.
MARKERS = [
    4841,
    8776,
    7964,
    7237,
    8343,
    9305,
    3225,
    966,
    225,
    8882,
    2661,
    2062,
    9326,
    2208,
    8614,
    2817,
    9107,
    9134,
    7115,
    7842,
    6297,
    1865,
    2142,
    9069,
    8253,
    5605,
    1606,
    5300,
    8944,
    4836,
    3630,
    9045,
    2464,
]


@pytest.fixture(scope="module")
def ict():
    meshes = SHARED_DATA / "meshes"
    if not (meshes / "ictfacekit_generic_neutral_mesh.obj").is_file():
        pytest.skip(f"ICT FaceKit meshes not present in {meshes}")
    neutral, tris = quality.load_obj(meshes / "ictfacekit_generic_neutral_mesh.obj")
    target, tris_t = quality.load_obj(meshes / "ictfacekit_mouthSmile_L.obj")
    assert neutral.shape == (26719, 3) and np.array_equal(tris, tris_t)
    return neutral, target, tris, meshes


HARD = ("PAPER_AXIS", "LINEAR")


def by_pair(rows):
    return {(r["method"], r["falloff"]): r for r in rows}


def test_smile_meets_the_goal(ict):
    neutral, target, tris, _ = ict
    rows = by_pair(quality.evaluate(neutral, target, tris, MARKERS, FACE_SKIN))
    assert len(rows) == 8
    smooth = rows[("GEODESIC", "SMOOTH")]
    assert smooth["rms"] <= 0.45 and smooth["seam"] <= 2.0
    assert 0.35 < smooth["rms"]  # a real measurement, not a degenerate one
    # The diffusion smooths the Shepard weights without losing accuracy.
    shepard = rows[("GEODESIC", "SHEPARD")]
    assert smooth["seam"] < 0.8 * shepard["seam"] and smooth["rms"] < shepard["rms"] + 0.02
    for (method, falloff), r in rows.items():
        if falloff in HARD:  # the hard clusters have seams and do worse
            assert r["seam"] > 3.0 and r["rms"] > smooth["rms"] + 0.02, (method, falloff)
    assert rows[("EUCLIDEAN", "SMOOTH")]["seam"] <= 2.0


def test_marker_list_is_the_fps_sample(ict):
    neutral, _, tris, _ = ict
    cands = quality.front_candidates(neutral, tris, FACE_SKIN, "+Z", 0.5)
    seed = int(cands[np.argmax(neutral[cands, 2])])
    picked = quality.farthest_point_sampling(neutral, cands, 33, tris=tris, seed=seed)
    assert picked.tolist() == MARKERS


def mirror_map(verts):
    from scipy.spatial import cKDTree

    dist, idx = cKDTree(verts).query(verts * [-1.0, 1.0, 1.0])
    assert dist.max() < 0.05  # the ICT head is symmetric
    return idx


def test_unseen_mirrored_smile(ict):
    # mouthSmile_R made from mouthSmile_L by the head's symmetry: the markers are not symmetric,
    # so this is a new sampling of a new expression.
    neutral, target, tris, _ = ict
    idx = mirror_map(neutral)
    right = neutral + (target - neutral)[idx] * [-1.0, 1.0, 1.0]
    rows = by_pair(quality.evaluate(neutral, right, tris, MARKERS, FACE_SKIN))
    smooth = rows[("GEODESIC", "SMOOTH")]
    assert smooth["rms"] <= 0.45 and smooth["seam"] <= 2.0
    assert smooth["rms"] < min(r["rms"] for (m, f), r in rows.items() if f in HARD) - 0.05


def test_unseen_smooth_fields(ict):
    neutral, _, tris, _ = ict
    face = FACE_SKIN
    # A broad smooth bump on the right cheek (straight-line falloff) ...
    c = neutral[face][np.argmin(np.linalg.norm(neutral[face] - [-4.0, -2.0, 9.0], axis=1))]
    bump = np.exp(-((neutral - c) ** 2).sum(axis=1) / (2 * 3.0**2))[:, None] * [0.3, 0.8, 0.4]
    # ... and random bumps that follow the surface (each lip on its own).
    from scipy.sparse import csgraph

    g = surface_weights.mesh_graph(neutral, tris=tris)
    centres = ([2, -4.5, 10.5], [-3, 4, 10], [0, -7, 10])
    src = [int(np.argmin(np.linalg.norm(neutral[face] - p, axis=1))) for p in centres]
    d = np.nan_to_num(csgraph.dijkstra(g, indices=src).T, posinf=1e3)
    amp = np.random.default_rng(1).normal(size=(3, 3)) * 0.6
    surf = sum(np.exp(-((d[:, i] / 3.0) ** 2))[:, None] * amp[i] for i in range(3))
    for name, field, bound in (("cheek bump", bump, 0.35), ("surface bumps", surf, 0.65)):
        rows = by_pair(quality.evaluate(neutral, neutral + field, tris, MARKERS, face))
        smooth = rows[("GEODESIC", "SMOOTH")]
        assert smooth["rms"] <= bound and smooth["seam"] <= 2.0, name
        assert smooth["rms"] < min(r["rms"] for (m, f), r in rows.items() if f in HARD) - 0.05, name


def test_geodesic_keeps_the_lips_apart(ict):
    # The closed lips touch (< 1 mm) but are connected only at the mouth corners.
    neutral, _, tris, _ = ict
    from addon.core.deform import weights

    lower, upper = 5519, 5532
    assert np.linalg.norm(neutral[lower] - neutral[upper]) < 0.1
    mk = MARKERS + [lower]
    geo = weights.build_clusters(neutral, neutral[mk], falloff="SMOOTH", method="GEODESIC", tris=tris)
    euc = weights.build_clusters(neutral, neutral[mk], falloff="SMOOTH", method="EUCLIDEAN", tris=tris)
    # Over the surface the lower-lip marker reaches the upper lip only around the corner.
    assert geo.full[upper, -1] < 0.1 and euc.full[upper, -1] > 0.5
    # Eyes and teeth are separate parts: no face marker moves them.
    comp = surface_weights.component_labels(surface_weights.mesh_graph(neutral, tris=tris))
    other = comp != comp[MARKERS[0]]
    assert other.sum() > 10000 and np.all(geo.full[other] == 0.0)


def test_cli_prints_every_pair(ict, capsys):
    _, _, _, meshes = ict
    rc = quality.main(
        [
            str(meshes / "ictfacekit_generic_neutral_mesh.obj"),
            str(meshes / "ictfacekit_mouthSmile_L.obj"),
            "--region",
            "0-9408",
            "--fps",
            "33",
            "--front",
            "+Z",
        ]
    )
    out = capsys.readouterr().out
    assert rc == 0
    assert "markers: " + ",".join(map(str, MARKERS)) in out
    lines = [ln.split() for ln in out.splitlines() if ln.startswith(("EUCLIDEAN", "GEODESIC"))]
    assert len(lines) == 8
    got = {(ln[0], ln[1]): float(ln[2]) for ln in lines}
    assert got[("GEODESIC", "SMOOTH")] <= 0.45


def test_cli_errors(ict, capsys, tmp_path):
    _, _, _, meshes = ict
    other = tmp_path / "tri.obj"
    other.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    rc = quality.main([str(meshes / "ictfacekit_generic_neutral_mesh.obj"), str(other), "--markers", "1,2"])
    assert rc == 2 and "topology" in capsys.readouterr().err
    with pytest.raises(FaceLBSError, match="outside the mesh"):
        quality.parse_ranges("0-30000", 26719)


def test_metrics_from_first_principles():
    true = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]])
    off = np.array([[0.0, 0, 0], [1, 0, 0], [1, 0, 0]])
    assert quality.relative_rms(off, true, np.arange(3)) == pytest.approx(np.sqrt(1 / 5))
    assert quality.relative_rms(np.zeros_like(true), true, np.arange(3)) == pytest.approx(1.0)
    edges = np.array([[0, 1], [1, 2]])
    assert quality.seam_metric(true, true, edges) == pytest.approx(1.0)
    assert quality.seam_metric(off * 3, true, edges) == pytest.approx(3.0, rel=1e-2)
