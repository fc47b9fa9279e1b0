"""Extract from Video end to end: the rendered take of test_video_fixture (a head with dots) through
facelbs.extract_video onto a head mesh of the same shape, a movie clip with its tracks, clusters and
a bake; the evaluated mesh follows the dots' true (projected) motion. Also the cancel paths (the
step helper with a cancelling progress callback, the modal handler given Esc) and a bad file."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")
pytest.importorskip("cv2")

from blhelpers import activate, evaluated_coords, mesh_coords  # noqa: E402
from test_video_fixture import DOTS, FPS, HEAD, N_FRAMES, _sphere_mesh, footage  # noqa: E402,F401

from addon.blender import pipeline, video_ops  # noqa: E402
from addon.core.capture import video  # noqa: E402

BLINK_NAME = "Brow_L"


def _head(scene):
    ob = bpy.data.objects.new("Head", _sphere_mesh("HeadMesh", 1.0, 64, 32, HEAD))
    scene.collection.objects.link(ob)
    return activate(ob)


def _state():
    return (len(bpy.data.objects), len(bpy.data.movieclips), len(bpy.data.actions), len(bpy.data.collections))


def test_extracted_video_drives_the_face(scene, footage):
    scene.render.fps = FPS
    ob = _head(scene)
    assert bpy.ops.facelbs.extract_video(filepath=str(footage["mp4"]), write_clip=True) == {"FINISHED"}
    s = ob.facelbs
    assert s.has_track and s.dims == 2 and s.units == "px" and s.n_frames == N_FRAMES
    names = [m.name for m in s.markers]
    assert len(names) == len(DOTS)
    assert sorted(pipeline.marker_empties(ob)) == sorted(names)
    assert sorted(pipeline.feature_points(ob)) == sorted(names)
    # The clip: the footage, one track per marker, a marker on every frame the dot was seen.
    (clip,) = bpy.data.movieclips
    assert tuple(clip.size) == (640, 480) and clip.frame_start == scene.frame_start
    tracks = {t.name: t for t in clip.tracking.tracks}
    assert sorted(tracks) == sorted(names)

    assert pipeline.build_clusters(ob, method="EUCLIDEAN", falloff="PAPER_AXIS").message
    pipeline.bake(ob)

    # Which dot each marker is: nearest on the neutral frame (truth is in the Track's pixels).
    truth = footage["truth"]  # (frames, dots, 2) px, y up
    fp = pipeline.feature_points(ob)
    emp = pipeline.marker_empties(ob)
    scene.frame_set(scene.frame_start)
    neutral_px = np.array(
        [[t.markers.find_frame(1).co[0] * 640, t.markers.find_frame(1).co[1] * 480] for t in (tracks[n] for n in names)]
    )
    dot_of = np.linalg.norm(neutral_px[:, None] - truth[0][None], axis=-1).argmin(1)
    assert sorted(dot_of.tolist()) == list(range(len(DOTS)))
    # The 2D path maps pixels (x, y up) onto the face's X, Z by a similarity (box fit: no rotation);
    # its scale from the feature points' spread against the dots' neutral pixels.
    fp_xz = np.array([tuple(fp[n].location) for n in names])[:, [0, 2]]
    px0 = truth[0][dot_of]
    a, b = fp_xz - fp_xz.mean(0), px0 - px0.mean(0)
    scale = float((a * b).sum() / (b * b).sum())
    assert scale > 0
    rest = mesh_coords(ob)
    fp_vert = np.array([np.linalg.norm(rest - np.array(tuple(fp[n].location)), axis=1).argmin() for n in names])
    blink = footage["names"].index(BLINK_NAME)
    report = []
    for frame in (9, 18, 24):  # expression rising, full, and head turned back
        k = frame - scene.frame_start
        want = scale * (truth[k][dot_of] - truth[0][dot_of])  # (markers, 2): X, Z motion
        got = (evaluated_coords(ob, frame) - rest)[fp_vert][:, [0, 2]]
        seen = (dot_of != blink) | footage["visible"][k, blink]
        mag = np.linalg.norm(want, axis=1)
        err = np.linalg.norm(got - want, axis=1)
        assert (mag[seen] > 0.005).all(), (frame, mag)  # the dots really moved
        assert (err[seen] <= 0.2 * mag[seen] + 1e-3).all(), (frame, err / mag)
        assert (np.einsum("ij,ij->i", got, want)[seen] > 0).all()  # the right direction
        report.append((frame, float(np.median(err / mag)), float((err / mag)[seen].max()), float(mag.mean())))
        # The marker empties hold the same motion the mesh follows.
        scene.frame_set(frame)
        loc = np.array([tuple(emp[n].location) for n in names])[:, [0, 2]]
        scene.frame_set(scene.frame_start)
        loc0 = np.array([tuple(emp[n].location) for n in names])[:, [0, 2]]
        assert np.all(np.linalg.norm((loc - loc0) - want, axis=1)[seen] <= 0.2 * mag[seen] + 1e-3)
    print("video e2e: frame, median rel err, max rel err, mean motion (units):", report)


def test_cancelled_extraction_leaves_nothing_behind(scene, footage):
    ob = _head(scene)
    before = _state()
    calls = []
    ex = video_ops.open_extraction(str(footage["mp4"]))
    with pytest.raises(video.ExtractionCancelled, match="Extraction cancelled"):
        video_ops.run_steps(ex, progress=lambda f: calls.append(f) or len(calls) < 2, max_seconds=0.0)
    assert len(calls) == 2 and ex.frames_read < N_FRAMES
    assert ex._source_closed
    assert _state() == before and not ob.facelbs.has_track and not pipeline.marker_empties(ob)


class _FakeOp:
    """The modal operator's methods on a plain object: headless bpy has no window for a real
    timer or Esc key, so its handler is driven with fake TIMER and ESC events."""

    modal = video_ops.FACELBS_OT_extract_video.modal
    _stop = video_ops.FACELBS_OT_extract_video._stop
    _status = video_ops.FACELBS_OT_extract_video._status

    def __init__(self, ex):
        self._ex, self._timer, self._ob_name, self.reports = ex, object(), "Head", []

    def report(self, kind, msg):
        self.reports.append((set(kind), msg))


def test_modal_handler_steps_on_timer_and_cancels_on_escape(scene, footage):
    ob = _head(scene)
    before = _state()
    log = []
    wm = SimpleNamespace(
        progress_update=lambda v: log.append(("progress", v)),
        progress_end=lambda: log.append(("end",)),
        event_timer_remove=lambda t: log.append(("timer_removed",)),
    )
    ctx = SimpleNamespace(window_manager=wm, area=None, workspace=None, scene=scene)
    op = _FakeOp(video_ops.open_extraction(str(footage["mp4"])))
    other = SimpleNamespace(type="MOUSEMOVE", value="NOTHING", timer=None)
    assert op.modal(ctx, other) == {"PASS_THROUGH"}
    tick = SimpleNamespace(type="TIMER", value="NOTHING", timer=op._timer)
    assert op.modal(ctx, tick) == {"RUNNING_MODAL"}
    assert op._ex.frames_read >= 1 and log[0][0] == "progress"
    esc = SimpleNamespace(type="ESC", value="PRESS", timer=None)
    assert op.modal(ctx, esc) == {"CANCELLED"}
    assert op.reports == [({"WARNING"}, "Extraction cancelled")]
    assert ("timer_removed",) in log and ("end",) in log and op._ex._source_closed
    assert _state() == before and not ob.facelbs.has_track


def test_unreadable_file_reports_an_error(scene, tmp_path):
    ob = _head(scene)
    bad = tmp_path / "broken.mp4"
    bad.write_bytes(b"\x00\x00\x00\x18ftypmp42" + bytes(range(256)) * 8)
    before = _state()
    with pytest.raises(RuntimeError, match="broken.mp4"):
        bpy.ops.facelbs.extract_video(filepath=str(bad))
    with pytest.raises(RuntimeError, match="does not exist"):
        bpy.ops.facelbs.extract_video(filepath=str(tmp_path / "missing.mp4"))
    assert _state() == before and not ob.facelbs.has_track
