"""scripts/demo.py end to end: the files it writes, and the saved scene played WITHOUT the add-on.

The demo runs in a fresh process of this interpreter (its movie limited to 12 frames to keep the
test short); the .blend is opened in another one that never imports ``addon``, so the check also
proves the result is native Blender data (shape keys, an action, an empty and a constraint) that
plays on its own: the face smiles, opens its jaw and turns its head there.
"""

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from addon.core.capture import sample
from addon.core.track import load_track

ROOT = Path(__file__).resolve().parents[2]
DEMO = ROOT / "scripts" / "demo.py"
TIMEOUT = 600
VIDEO_FRAMES = (1, 12)
RATE, SECONDS = 24.0, 8.0

# Run in the checking process: plain bpy, no add-on.
_CHECK = r"""
import json, sys
import bpy
import numpy as np

blend, out = sys.argv[1], sys.argv[2]
frames = json.loads(sys.argv[3])
bpy.ops.wm.open_mainfile(filepath=blend)
sc = bpy.context.scene
ob = bpy.data.objects["Suzanne"]
me = ob.data
key = me.shape_keys
n = len(me.vertices)
basis = np.empty(3 * n, dtype=np.float32)
key.reference_key.points.foreach_get("co", basis)
res = {
    "addon_loaded": (any(m == "addon" or m.startswith("addon.") or "facelbs" in m for m in sys.modules)
                     or hasattr(bpy.types, "FACELBS_OT_bake")),
    "n_verts": n,
    "basis": basis.reshape(n, 3).tolist(),
    "keys": [kb.name for kb in key.key_blocks],
    "reference": key.reference_key.name,
    "action": key.animation_data.action.name if key.animation_data and key.animation_data.action else None,
    "camera": sc.camera is not None and sc.camera.type == "CAMERA",
    "lights": sum(1 for o in sc.objects if o.type == "LIGHT"),
    "frame_range": [sc.frame_start, sc.frame_end],
    "fps": sc.render.fps / sc.render.fps_base,
    "groups": len([g for g in ob.vertex_groups if g.name.startswith("FP.")]),
    "constraints": [(c.type, c.target.name if c.target else None) for c in ob.constraints],
    "engine": sc.render.engine,
    "output": [sc.render.filepath, sc.render.image_settings.file_format, sc.render.ffmpeg.codec],
    "coords": {}, "matrix": {},
}
for label, f in frames.items():
    sc.frame_set(f)
    dg = bpy.context.evaluated_depsgraph_get()
    e = ob.evaluated_get(dg)
    buf = np.empty(3 * n, dtype=np.float32)
    e.data.vertices.foreach_get("co", buf)
    res["coords"][label] = buf.reshape(n, 3).tolist()
    res["matrix"][label] = [list(r) for r in e.matrix_world]
img = bpy.data.images.load(sys.argv[4])
res["contact_size"] = list(img.size)
px = np.empty(img.size[0] * img.size[1] * 4, dtype=np.float32)
img.pixels.foreach_get(px)
res["contact_std"] = float(px.reshape(-1, 4)[:, :3].std())
clip = bpy.data.movieclips.load(sys.argv[5])
res["movie"] = [clip.frame_duration, list(clip.size), clip.fps]
with open(out, "w") as fh:
    json.dump(res, fh)
"""


def _tail(text, n=40):
    return "\n".join(text.splitlines()[-n:])


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo_out")
    proc = subprocess.run(
        [sys.executable, str(DEMO), "--out", str(out), "--video-frames", "{}-{}".format(*VIDEO_FRAMES)],
        capture_output=True,
        text=True,
        timeout=TIMEOUT,
    )
    assert proc.returncode == 0, f"demo failed (exit {proc.returncode}):\n{_tail(proc.stdout)}\n{_tail(proc.stderr)}"
    return out, proc.stdout


@pytest.fixture(scope="module")
def played(demo):
    out, _ = demo
    keys = sample.key_frames(RATE, SECONDS)
    # The take starts at scene frame 1 (the demo's frame_start).
    frames = {name: 1 + k for name, k in keys.items()}
    script = out / "check_demo.py"
    script.write_text(_CHECK)
    res_path = out / "check.json"
    proc = subprocess.run(
        [
            sys.executable,
            str(script),
            str(out / "demo.blend"),
            str(res_path),
            json.dumps(frames),
            str(out / "demo_contact.png"),
            str(out / "demo.mp4"),
        ],
        capture_output=True,
        text=True,
        timeout=TIMEOUT,
    )
    assert proc.returncode == 0, f"check failed:\n{_tail(proc.stdout)}\n{_tail(proc.stderr)}"
    res = json.loads(res_path.read_text())
    res["coords"] = {k: np.array(v) for k, v in res["coords"].items()}
    res["matrix"] = {k: np.array(v) for k, v in res["matrix"].items()}
    res["basis"] = np.array(res["basis"])
    return res


def test_demo_writes_its_files_and_says_where(demo):
    out, stdout = demo
    for name in ("demo_take.c3d", "demo.blend", "demo.mp4", "demo_contact.png"):
        assert (out / name).is_file() and (out / name).stat().st_size > 10_000, name
        assert str(out / name) in stdout, f"the demo does not say where {name} is"


def test_demo_take_is_a_c3d_in_millimetres_with_head_motion_jitter_and_a_gap(demo, played):
    out, _ = demo
    tr = load_track(out / "demo_take.c3d")
    assert tr.format == "c3d" and tr.units == "mm"
    assert tr.names == list(sample.FACE_MARKERS_33)
    assert tr.positions.shape == (192, 33, 3) and tr.rate == RATE
    # Suzanne's 2.7 m wide head... in millimetres: markers over a metre apart.
    assert np.ptp(tr.positions[0], axis=0).max() > 1000
    # One short gap (blank samples in the file).
    gap = np.isnan(tr.positions).any(axis=2)
    assert gap.sum() == 7 and gap[:, tr.names.index("Cheek_L_Upper")].sum() == 7
    # The head moves: the forehead markers (which no expression moves) travel by centimetres.
    fh = tr.positions[:, tr.names.index("ForeHead_M")]
    assert np.linalg.norm(fh - fh[0], axis=1).max() > 50
    # Jitter: the take is not smooth sample to sample.
    d2 = np.diff(tr.positions[:40, tr.names.index("Nose_Tip")], n=2, axis=0)
    assert 0.1 < np.abs(d2).max() < 20


def test_demo_blend_is_a_baked_suzanne(played):
    assert not played["addon_loaded"]
    assert 3000 <= played["n_verts"] <= 10000
    ours = [k for k in played["keys"] if k.startswith("FaceLBS.")]
    assert len(ours) == 33 * 3
    assert set(ours) == {f"FaceLBS.{m}.{a}" for m in sample.FACE_MARKERS_33 for a in "XYZ"}
    assert played["reference"] == "Basis" and played["keys"][0] == "Basis"
    assert played["action"] == "FaceLBS.demo_take"
    assert played["groups"] >= 33
    assert played["camera"] and played["lights"] >= 1
    assert played["frame_range"] == [1, 192] and played["fps"] == RATE
    # Saved ready for `blender -b demo.blend -a`: Workbench into demo.mp4 beside it.
    assert played["engine"] == "BLENDER_WORKBENCH"
    assert played["output"] == ["//demo.mp4", "FFMPEG", "H264"]
    # The head motion is an empty the face follows.
    assert ("CHILD_OF", "Suzanne.HEAD") in [tuple(c) for c in played["constraints"]]


def _truth(played):
    """The take's expression-only motion (no head motion, no jitter) on the saved Suzanne."""
    neutral = sample.place_markers(played["basis"], layout="SUZANNE")
    return neutral, sample.sample_performance(neutral, rate=RATE, seconds=SECONDS, jitter=0.0).positions


def test_demo_plays_the_expressions(played):
    keys = sample.key_frames(RATE, SECONDS)
    rest = played["coords"]["neutral"]
    np.testing.assert_allclose(rest, played["basis"], atol=0.01)
    neutral, truth = _truth(played)
    size = sample.face_size(neutral)
    idx = sample.FACE_MARKERS_33.index

    def vertex(marker):
        return int(np.argmin(np.linalg.norm(rest - neutral[idx(marker)], axis=1)))

    smile = played["coords"]["smile"]
    for m in ("Mouth_Corner_L", "Mouth_Corner_R"):
        moved = smile[vertex(m)] - rest[vertex(m)]
        assert moved[2] > 0.03 * size  # up
        # The feature point's vertex follows its marker (fitted and stabilized: not exact).
        np.testing.assert_allclose(moved, truth[keys["smile"], idx(m)] - neutral[idx(m)], atol=0.01 * size)
    assert smile[vertex("Mouth_Corner_L"), 0] - rest[vertex("Mouth_Corner_L"), 0] > 0.02 * size
    assert smile[vertex("Mouth_Corner_R"), 0] - rest[vertex("Mouth_Corner_R"), 0] < -0.02 * size
    # The top of the head does not smile; the brows rise in surprise; the jaw opens down.
    far = rest[:, 2] > rest[:, 2].max() - 0.1
    assert np.abs(smile[far] - rest[far]).max() < 0.01 * size
    surprise = played["coords"]["surprise"]
    assert surprise[vertex("Brow_L_Mid"), 2] - rest[vertex("Brow_L_Mid"), 2] > 0.04 * size
    jaw = played["coords"]["jaw_open"]
    assert jaw[vertex("Chin_M"), 2] - rest[vertex("Chin_M"), 2] < -0.08 * size


def test_demo_head_turns_left_then_right(played):
    keys = sample.key_frames(RATE, SECONDS)

    def yaw(label):
        m = played["matrix"][label]
        return math.degrees(math.atan2(m[1][0], m[0][0]))

    assert abs(yaw("neutral")) < 0.5
    # The sample turns the head by 12 degrees * sin(2 pi t / 8 s): left during the smile, right
    # during the jaw opening; the stabilized head motion puts that turn on the face.
    for label in ("smile", "jaw_open"):
        want = 12.0 * math.sin(2 * math.pi * keys[label] / RATE / SECONDS)
        assert abs(yaw(label) - want) < 1.0, (label, yaw(label), want)
    assert yaw("smile") > 10 and yaw("jaw_open") < -8


def test_demo_movie_and_contact_sheet(played):
    n, size, fps = played["movie"]
    assert n == VIDEO_FRAMES[1] - VIDEO_FRAMES[0] + 1 and size == [480, 480] and fps == RATE
    w, h = played["contact_size"]
    assert (w, h) == (3 * 400, 2 * 400)
    assert played["contact_std"] > 0.05  # a picture, not a blank
