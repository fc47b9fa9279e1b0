"""Import: a marker-track file or an in-memory Track onto a face. The core plans the take
(take.plan.plan_take: retargeting, neutral pose, feature points, gaps); this room reads the file, runs
the clean-up, and writes the plan into the scene: animated marker empties, feature-point empties, the
head-motion empty and the import report on ``Object.facelbs``."""

from __future__ import annotations

import math
import os

import bpy
import numpy as np

from ..core import track as core_track
from ..core.capture import processing, readers
from ..core.capture.names import parse_marker_list
from ..core.errors import FaceLBSError
from ..core.retarget.neutral import neutral_range
from ..core.take.options import FILL_METHODS, FILTER_METHODS, OPTION_NAMES, UNITS, ImportOptions
from ..core.take.plan import check_track, face_local, named, plan_take, sample_frames, scene_rate_for
from ..core.take.reduce import key_tolerance, reduce_keys, reduction_note
from . import anim, samples
from .faceobjects import (
    FEATURE_SIZE,
    MARKER_FCURVE_GROUP,
    MARKER_SIZE,
    ROLE,
    ROLE_FEATURE,
    ROLE_MARKER,
    ROLE_MARKER_ACTION,
    Result,
    all_group_names,
    bbox_diagonal,
    check_face,
    check_marker_names,
    cover_frames,
    face_collection,
    feature_points,
    marker_empties,
    mesh_frames,
    mesh_triangles,
    new_empty,
    remove_empties,
    rest_positions,
    scene_fps,
)
from .head import key_head_motion, remove_head_motion
from .progress import Progress


def split_options(options, kwargs) -> tuple:
    """(ImportOptions, the rest of kwargs: the reader's options) from an options object and/or keywords."""
    base = options if options is not None else ImportOptions()
    mine = {k: v for k, v in kwargs.items() if k in OPTION_NAMES or k == "frame_range"}
    rest = {k: v for k, v in kwargs.items() if k not in mine}
    return (base.replace(**mine) if mine else base), rest


def _sniff_reader(path):
    try:
        with open(path, "rb") as f:
            head = f.read(readers.SNIFF_BYTES)
    except OSError:
        return None  # load_track says what is wrong with the file
    return readers.find_reader(head, path)


def _read(path, opts: ImportOptions, fps, reader_options) -> tuple:
    """(the track as read, the processed track, processing's summary) of a file."""
    notes = []
    reader = _sniff_reader(path)
    if reader is not None and readers.takes_option(reader, "include_unlabeled"):
        reader_options["include_unlabeled"] = opts.include_unlabeled
    elif opts.include_unlabeled:
        notes.append("'Include Unlabeled' applies to OptiTrack Motive CSV and TRC files only: ignored")
    try:
        tr = core_track.load_track(path, default_rate=fps, units=UNITS[opts.units], **reader_options)
    except OSError as err:
        raise FaceLBSError(f"cannot read the track: {err.strerror or err}", path=path) from err
    check_track(tr)
    try:
        out, summary = processing.process(
            tr,
            fill_max_gap=opts.max_gap if opts.fill_gaps else None,
            fill_method=FILL_METHODS[opts.fill_method],
            cutoff_hz=opts.cutoff_hz if opts.filter_jitter else None,
            filter_method=FILTER_METHODS[opts.filter_method],
            rate=fps if opts.rate_mode == "RESAMPLE" else None,
            frame_range=opts.frame_range,
            markers=parse_marker_list(opts.markers),
            strip_prefixes=opts.strip_prefixes,
        )
    except FaceLBSError as err:
        raise err.at_path(path) from None
    except ImportError as err:
        # Gap filling (cubic/PCHIP), the jitter filter and downsampling use SciPy.
        raise FaceLBSError(
            f"this clean-up needs SciPy, which this Blender cannot import ({err}): use Linear "
            f"gap filling, no jitter filter and Keep Samples timing",
            path=path,
        ) from None
    out.warnings.extend(notes)
    return tr, out, summary


def import_track(ob, path, options: ImportOptions | None = None, *, scene=None, context=None, **kwargs) -> Result:
    """Read a marker-track file, clean it up and put it on ``ob`` (import_track_data).

    options: an ImportOptions (core.take.options: every option, its default and meaning), and/or the
    same options as keywords (``frame_range=(start, end)`` too); other keywords go to the reader
    (CSV: delimiter). Processing (core.capture.processing.process) runs strip_prefixes -> markers ->
    frame_range -> fill_gaps -> filter_jitter -> rate; neutral_frame indexes the PROCESSED samples.
    """
    check_face(ob)
    opts, reader_options = split_options(options, kwargs)
    scene = scene if scene is not None else bpy.context.scene
    path = bpy.path.abspath(os.fspath(path))
    tr, out, summary = _read(path, opts, scene_fps(scene), reader_options)
    return import_track_data(ob, out, opts, scene=scene, context=context,
                             set_scene_rate=opts.rate_mode == "SET_SCENE", gap_report=summary["gap_report"],
                             original=tr, rate_mode=opts.rate_mode)  # fmt: skip


def _lift(ob, track, opts, nf):
    """Face-local (F, M, 3) of a track: a 2D one lifted onto the face (retarget2d), else as it is."""
    if track.dims == 2 and opts.align != "NONE":
        # Pixels onto the face's front plane through its feature points, depth from the surface
        # (options: ob.facelbs_mapping); the notes go onto track.warnings.
        from . import retarget2d

        return retarget2d.lift_for_import(ob, track, nf)
    return face_local(track)


def _timing(scene, track, set_scene_rate, frame_start, offset) -> tuple:
    """(frames, step, a note if the scene's rate was changed): where each sample is keyed."""
    rate_note = ""
    if set_scene_rate:
        old = scene_fps(scene)
        fps_i, base = scene_rate_for(track.rate)
        if scene.render.fps != fps_i or not math.isclose(scene.render.fps_base, base, rel_tol=1e-7):
            scene.render.fps = fps_i
            scene.render.fps_base = base
            rate_note = f"scene frame rate set from {old:g} to {scene_fps(scene):g} fps"
    first = (scene.frame_start if frame_start is None else frame_start) + offset
    # With the scene at the track's rate, one sample per frame.
    rate = scene_fps(scene) if set_scene_rate else track.rate
    frames, step = sample_frames(track.n_frames, rate, scene_fps(scene), first)
    return frames, step, rate_note


def _marker_keys(plan, frames, tol):
    """(F, M, A) bool samples to key and (F, M, A) their values: every sample with data, or those
    reduce_keys keeps within tol (None: no reduction) along each axis; and the reduction (or None)."""
    axes = list(plan.axes)
    vals = np.where(plan.gaps[:, :, None], np.nan, plan.positions[:, :, axes])
    if tol is None:
        return np.isfinite(vals), vals, None
    F, M, A = vals.shape
    red = reduce_keys(frames, vals.reshape(F, M * A), tol)
    return red.kept.reshape(F, M, A), red.values.reshape(F, M, A), red


def _write_empties(ob, plan, frames, scene, diag, head_motion, context, tol=None) -> tuple:
    """Marker empties keyed on the plan's positions (reduced to within tol if given), feature-point
    empties, the head motion; (the number of feature points, the key reduction or None)."""
    remove_empties(list(marker_empties(ob).values()) + list(feature_points(ob).values()))
    remove_head_motion(ob)
    coll = face_collection(ob, scene)
    names = plan.names
    keep, values, red = _marker_keys(plan, frames, tol)
    with Progress(len(names) + 1, context) as prog:
        for j, m in enumerate(names):
            e = new_empty(ob, coll, f"{ob.name}.MK.{m}", ROLE_MARKER, m, "PLAIN_AXES", MARKER_SIZE * diag)
            ok = ~plan.gaps[:, j]
            if ok.any():
                for i, a in enumerate(plan.axes):
                    k = keep[:, j, i]
                    anim.write_fcurve(e, "location", a, frames[k], values[k, j, i],
                                      group=MARKER_FCURVE_GROUP, default_action_name=e.name)  # fmt: skip
                e.animation_data.action[ROLE] = ROLE_MARKER_ACTION
                e.location = plan.neutral[j]
                if tol is not None:  # reduced: the samples themselves beside the curves (the bake reads them)
                    samples.keep(e, plan.positions[:, j])
            prog.step()
        seen = np.flatnonzero(np.isfinite(plan.feature_points).all(axis=1))
        for j in seen:
            fp = new_empty(ob, coll, f"{ob.name}.FP.{names[j]}", ROLE_FEATURE, names[j], "SPHERE", FEATURE_SIZE * diag)
            fp.location = plan.feature_points[j]
        rt = plan.retarget
        if rt is not None and rt.head is not None and head_motion == "EMPTY":
            key_head_motion(ob, coll, frames, rt.head, diag)
        prog.step()
    return int(len(seen)), red


def _store_markers(s, plan, gap_report):
    """The take's marker items: gaps (runs), filled counts, per-marker gains kept by name. Returns the
    names whose gains were kept."""
    filled = gap_report.filled_per_marker if gap_report is not None else {}
    old_gains = {m.name: m.gain for m in s.markers}
    s.markers.clear()
    for j, m in enumerate(plan.names):
        item = s.markers.add()
        item.name = m
        item.gap_fraction = float(plan.gaps[:, j].mean())
        item.filled = int(filled.get(m, 0))
        item.gain = old_gains.get(m, 1.0)
        starts, lengths = plan.gap_runs(j)
        for _ in range(len(starts)):
            item.gaps.add()
        if len(starts):
            item.gaps.foreach_set("start", starts.astype(np.int32))
            item.gaps.foreach_set("length", lengths.astype(np.int32))
    s.marker_index = 0
    return [m for m in plan.names if old_gains.get(m, 1.0) != 1.0]


def _store_take(ob, track, plan, opts, frames, step, *, original, rate_mode, set_scene_rate, take_name):
    s = ob.facelbs
    s.has_track = True
    s.source_path = track.source
    stem = os.path.splitext(os.path.basename(track.source))[0] if track.source else ""
    s.take = take_name or stem or "take"
    s.n_frames = track.n_frames
    s.rate = float(track.rate)
    s.rate_from_file = bool(track.rate_from_file)
    s.source_rate = float(original.rate if original is not None else track.rate)
    s.source_frames = int(original.n_frames if original is not None else track.n_frames)
    s.rate_mode = rate_mode or ("SET_SCENE" if set_scene_rate else "TIME")
    s.dims = track.dims
    s.units = track.units
    s.align = opts.align
    s.neutral_frame, end = plan.neutral_range
    s.neutral_frame_end = end if opts.neutral_frame_end >= 0 else -1
    s.gain = float(opts.gain)
    s.reduce_keys, s.key_tolerance = bool(opts.reduce_keys), float(opts.key_tolerance)
    store_retarget(s, plan.retarget, track.units)
    s.key_frame_start = float(frames[0])
    s.key_frame_end = float(frames[-1])
    s.frame_step = float(step)
    s.n_groups = sum(1 for g in all_group_names(plan.names) if g in ob.vertex_groups)


def _summary(s, track, gap_report, warnings) -> tuple:
    d = processing.summarize(track, gap_report)
    text = processing.format_summary(d)
    if gap_report is not None and not d["filled"]:
        text += ", 0 samples filled"
    if s.source_rate != s.rate:
        text += f", captured at {s.source_rate:g} Hz"
    text += f", {len(warnings)} warning{'' if len(warnings) == 1 else 's'}"
    s.summary = text
    s.n_warnings = len(warnings)
    return d, text


def _scene_warnings(ob, plan, opts, frames, scene) -> list:
    out = []
    rt = plan.retarget
    if rt is not None and rt.head is not None and opts.head_motion == "EMPTY":
        sc = np.array(ob.matrix_world.to_scale())
        if np.ptp(sc) > 1e-6 * np.abs(sc).max():
            out.append(
                f"{ob.name!r} is scaled non-uniformly: the head motion on the empty is its closest "
                f"rigid motion (apply the scale for an exact one)"
            )
    if frames[0] < scene.frame_start:
        out.append(f"the take starts on frame {frames[0]:g}, before the scene's start frame {scene.frame_start}")
    return out


def import_track_data(
    ob, track, options: ImportOptions | None = None, *, scene=None, context=None, frame_start=None,
    set_scene_rate=False, gap_report=None, original=None, rate_mode=None, **kwargs,
) -> Result:  # fmt: skip
    """Put an in-memory Track on ``ob``: animated marker empties and feature points.

    The track is used as it is: no gap filling, filtering or resampling (import_track does those).
    options / keywords: ImportOptions (the retargeting, neutral and timing ones act here). Sample k is
    keyed on scene frame ``frame_start + frame_offset + k * scene fps / track.rate`` (frame_start: the
    scene's start frame if None); set_scene_rate=True first sets the scene's fps to the track's rate
    (scene_rate_for), so sample k is frame ``frame_start + frame_offset + k``. NaN samples are not
    keyed; each marker's runs of them are stored as its gaps, where the bake holds the marker's neutral
    offset. gap_report: processing.fill_gaps' report, for the filled counts. original: the track as
    read (before processing) for the summary. Re-importing replaces the previous take's empties;
    vertex groups and a previous bake stay until the next build/bake replaces them.
    """
    check_face(ob)
    opts, extra = split_options(options, kwargs)
    if extra:
        raise TypeError(f"import_track_data() got an unexpected keyword argument {next(iter(extra))!r}")
    scene = scene if scene is not None else bpy.context.scene
    check_track(track)
    src = track.source or None
    nf, _ne = neutral_range(opts.neutral_frame, opts.neutral_frame_end, track.n_frames, src)
    check_marker_names(track.names, src)
    local = _lift(ob, track, opts, nf)
    rest = rest_positions(ob)
    if len(rest) == 0:
        raise FaceLBSError(f"{ob.name!r} has no vertices")
    tris = mesh_triangles(ob) if track.dims == 3 and opts.align == "AUTO" else None
    plan = plan_take(track, local, rest, tris, opts, mesh_frames=mesh_frames(ob, opts.mesh_up))
    # Everything above only looked; from here on the scene and the face change.
    frames, step, rate_note = _timing(scene, track, set_scene_rate, frame_start, float(opts.frame_offset))
    warnings = plan.warnings + _scene_warnings(ob, plan, opts, frames, scene)
    diag = bbox_diagonal(rest)
    tol = key_tolerance(opts.reduce_keys, opts.key_tolerance, diag)
    n_fp, red = _write_empties(ob, plan, frames, scene, diag, opts.head_motion, context, tol)
    s = ob.facelbs
    kept = _store_markers(s, plan, gap_report)
    _store_take(ob, track, plan, opts, frames, step, original=original, rate_mode=rate_mode,
                set_scene_rate=set_scene_rate, take_name=opts.take_name)  # fmt: skip
    if kept:
        warnings.append(f"per-marker gains kept from the previous import: {named(kept)}")
    d, text = _summary(s, track, gap_report, warnings)
    msg = f"Imported {s.take}: {text}; keys on scene frames {frames[0]:g}-{frames[-1]:g}"
    reduced = reduction_note("marker", red, diag)
    for part in (s.stabilize_summary, s.align_summary, rate_note, reduced, cover_frames(scene, frames[-1])):
        if part:
            msg += f"; {part}"
    info = {"track": track, "frames": frames, "n_feature_points": n_fp, "summary": d, "gaps": plan.gaps,
            "retarget": plan.retarget, "reduced": red}  # fmt: skip
    return Result(msg, warnings, info)


def _pct(x) -> str:
    return f"{100 * x:.2f}%"


def store_retarget(s, rt, units) -> None:
    """The retargeting report on ob.facelbs (take) and its marker items."""
    s.stabilized = s.aligned = s.local_scale = False
    s.stable_markers = s.stabilize_summary = s.align_summary = s.align_orientation = s.face_up = ""
    s.stable_residual_median = s.stable_residual_max = 0.0
    s.n_flagged = 0
    s.align_scale = 1.0
    s.align_face_size = 0.0
    s.align_residual_median = s.align_residual_max = 0.0
    s.align_matrix = tuple(float(i % 5 == 0) for i in range(16))
    for item in s.markers:
        item.residual, item.stable, item.scale_ratio = 0.0, False, 1.0
    if rt is None:
        return
    scale = float(rt.sim.s)
    size = rt.face_size
    if rt.stab is not None:
        st = rt.stab
        res = st.residual[np.isfinite(st.residual)]
        med, worst = (float(np.median(res)), float(res.max())) if len(res) else (0.0, 0.0)
        s.stabilized = True
        s.stable_markers = ", ".join(rt.stable_names)
        s.stable_residual_median, s.stable_residual_max = med * scale, worst * scale
        s.n_flagged = int(st.flagged.sum())
        u = "" if units in ("unknown", "", None) else f" {units}"
        rel = f" ({_pct(med / size)} / {_pct(worst / size)} of the face size)" if size > 0 else ""
        text = f"stabilized on {len(rt.stable_names)} markers: misfit median {med:.3g}{u}, max {worst:.3g}{u}{rel}"
        if s.n_flagged:
            text += f", {s.n_flagged} frames flagged"
        s.stabilize_summary = text
        for k in st.stable:
            s.markers[k].stable = True
    if rt.fit is not None:
        fit = rt.fit
        rel = fit.relative_residuals[np.isfinite(fit.residuals)]
        s.aligned = True
        s.align_orientation = fit.orientation_used
        s.align_scale = scale
        s.align_face_size = float(fit.face_size)
        s.align_residual_median = float(100 * np.median(rel)) if len(rel) else 0.0
        s.align_residual_max = float(100 * rel.max()) if len(rel) else 0.0
        text = fit.summary()
        mu, mf = getattr(fit, "mesh_frame", ("Z", "-Y"))
        s.face_up = mu
        if (mu, mf) != ("Z", "-Y"):
            text += f", mesh {mu} up looking along {mf}"
        s.align_summary = text
        for j, r in enumerate(fit.residuals):
            s.markers[j].residual = float(r) if np.isfinite(r) else 0.0
    s.align_matrix = tuple(float(v) for v in rt.sim.matrix().ravel())
    if rt.ratios is not None:
        s.local_scale = True
        for j, r in enumerate(rt.ratios):
            s.markers[j].scale_ratio = float(r)
