"""The bake: the vertex groups and the marker curves as they are now -> shape keys FaceLBS.<marker>.<axis>
and their value curves in the take's own action. dF and the key scales come from the core
(take.plan.bake_offsets / bake_keys); this room reads the curves and groups and writes keys in bulk."""

from __future__ import annotations

import bpy
import numpy as np

from ..core.deform import weights
from ..core.errors import FaceLBSError
from ..core.retarget.neutral import neutral_range
from ..core.take.options import ImportOptions
from ..core.take.plan import bake_keys, bake_offsets
from ..core.take.reduce import AXIS_SHARE, face_bound, key_tolerance, reduce_scaled, reduction_note
from . import anim, jaw, samples
from .faceobjects import (
    AXES,
    FCURVE_GROUP,
    KEY_PREFIX,
    SCALES_PROP,
    Result,
    bbox_diagonal,
    check_face,
    check_track,
    cover_frames,
    key_name,
    key_path,
    marker_empties,
    marker_names,
    rest_positions,
)
from .progress import Progress
from .takes import (
    active_take,
    assign_take,
    ensure_take,
    fcurve_abs_max,
    find_take,
    is_solved_curve,
    keys_used,
    push_user_action,
    rest_unkeyed,
    scale_fcurve,
    solved_keys,
    take_channelbag,
)


def bake_frames(ob) -> np.ndarray:
    """Scene frames of the take's samples (where markers and shape keys are keyed)."""
    s = ob.facelbs
    return s.key_frame_start + np.arange(s.n_frames, dtype=np.float64) * s.frame_step


def sample_markers(ob, frames=None) -> np.ndarray:
    """(F, M, 3) face-local marker positions: the take's samples for each axis whose location curve is as
    the import wrote it (samples: what the import reduced away counts for nothing), else the curve as it is
    now (an animator's edits count), linear between keys, held past the ends; an axis with no curve holds
    its location. NaN for markers whose empty is gone."""
    names = marker_names(ob)
    at = bake_frames(ob)
    frames = at if frames is None else np.asarray(frames, dtype=np.float64)
    empties = marker_empties(ob)
    out = np.full((len(frames), len(names), 3), np.nan)
    for j, m in enumerate(names):
        e = empties.get(m)
        if e is None:
            continue
        own = samples.kept_of(e, len(at))
        for a in range(3):
            cur = anim.read_fcurve(e, "location", a)
            y = samples.kept(own, a, cur)
            if y is not None:
                out[:, j, a] = y if frames is at else np.interp(frames, at, y)
            elif cur is None or len(cur[0]) == 0:
                out[:, j, a] = e.location[a]
            else:
                order = np.argsort(cur[0], kind="stable")
                out[:, j, a] = np.interp(frames, cur[0][order], cur[1][order])
    return out


def _key_frames(e) -> np.ndarray:
    """Sorted frames of all keys on an empty's location curves (any axis)."""
    got = [anim.read_fcurve(e, "location", a) for a in range(3)]
    keys = [g[0] for g in got if g is not None and len(g[0])]
    return np.sort(np.concatenate(keys)) if keys else np.zeros(0)


def gap_mask(ob, frames=None) -> np.ndarray:
    """(F, M) bool at ``frames`` (the bake frames if None): True where the bake holds marker m at
    its neutral offset (dF = 0) because there is no data for it.

    The scheme, chosen to survive saving and to follow the animator's edits: the import keys a
    marker empty only on samples it has data for and stores the runs it had none for (after gap
    filling) on the marker (``ob.facelbs.markers[m].gaps``, sample indices). A stored run is a gap
    for as long as the marker's location curves have no key inside it (between the samples around
    it); once the animator keys the marker anywhere in the run, their curve is data there like any
    other. Key spacing alone is not used: thinning keys (Decimate, Clean, deleting by hand) would
    then turn smooth stretches into gaps that pop the face to rest.
    """
    s = ob.facelbs
    frames = bake_frames(ob) if frames is None else np.asarray(frames, dtype=np.float64)
    out = np.zeros((len(frames), len(s.markers)), dtype=bool)
    step = float(s.frame_step)
    half = 0.5 * abs(step)
    empties = marker_empties(ob)
    for j, item in enumerate(s.markers):
        k = len(item.gaps)
        if k == 0:
            continue
        start = np.empty(k, dtype=np.int32)
        length = np.empty(k, dtype=np.int32)
        item.gaps.foreach_get("start", start)
        item.gaps.foreach_get("length", length)
        end = start.astype(np.int64) + length - 1
        lo = s.key_frame_start + start * step - half
        hi = s.key_frame_start + end * step + half
        # Nothing before the first sample or after the last one either.
        lo[start <= 0] = -np.inf
        hi[end >= s.n_frames - 1] = np.inf
        e = empties.get(item.name)
        keys = _key_frames(e) if e is not None else np.zeros(0)
        keyed = np.zeros(k, dtype=bool)
        if len(keys):
            i = np.searchsorted(keys, lo, side="right")  # the first key after lo
            keyed = (i < len(keys)) & (keys[np.minimum(i, len(keys) - 1)] < hi)
        for a, b in zip(lo[~keyed], hi[~keyed]):
            out[(frames > a) & (frames < b), j] = True
    return out


def neutral_sample_range(ob) -> tuple:
    """(start, end) sample indices of the take's neutral pose (end == start: one sample)."""
    s = ob.facelbs
    return neutral_range(s.neutral_frame, s.neutral_frame_end, s.n_frames)


def marker_gains(ob) -> np.ndarray:
    """(M,) what bake multiplies each marker's motion by: the take's gain times the marker's."""
    s = ob.facelbs
    g = np.empty(len(s.markers), dtype=np.float32)
    s.markers.foreach_get("gain", g)
    return g.astype(np.float64) * float(s.gain)


def _bake_plan(ob, names):
    """[(marker index, axis, group name)] from the groups as they are now, plus warnings."""
    plan, warnings = [], []
    vg = ob.vertex_groups
    for j, m in enumerate(names):
        per_axis = weights.group_names(m, "PAPER_AXIS")
        single = weights.group_names(m, "LINEAR")[0]
        present = [g in vg for g in per_axis]
        if any(present):
            for a, g in enumerate(per_axis):
                if present[a]:
                    plan.append((j, a, g))
                else:
                    warnings.append(f"marker {m!r}: no group {g!r}, so no motion on {AXES[a]}")
        elif single in vg:
            plan += [(j, a, single) for a in range(3)]
        else:
            warnings.append(f"marker {m!r} has no FP.{m} group: it contributes nothing")
    return plan, warnings


def bake_inputs(ob, s):
    """(names, frames, dF, held, gains, groups to key [(j, a, group)], warnings) of the face's take now
    (the groups' list is empty before clusters are built)."""
    names = marker_names(ob)
    rng = neutral_sample_range(ob)
    gains = marker_gains(ob)
    plan, warnings = _bake_plan(ob, names)
    empties = marker_empties(ob)
    warnings += [f"marker {m!r} has no marker empty: it contributes nothing" for m in names if m not in empties]
    frames = bake_frames(ob)
    # Gains are applied here, not at import, so animators can tweak them and re-bake; where a marker
    # has no data it holds its neutral offset (see gap_mask).
    held = gap_mask(ob, frames)
    dF = bake_offsets(sample_markers(ob, frames), rng, gains, held)
    return names, frames, dF, held, gains, plan, warnings


def _face_key(ob):
    """The face's Key, relative, with a Basis (made, and remembered as made, if there was none)."""
    me = ob.data
    if me.shape_keys is not None and not me.shape_keys.use_relative:
        raise FaceLBSError(
            f"the shape keys of {ob.name!r} are absolute ('Relative' is off): FaceLBS needs relative shape keys"
        )
    if me.shape_keys is None:
        ob.shape_key_add(name="Basis", from_mix=False)
        ob.facelbs.made_basis = True
    return me.shape_keys


def _drop_stale(ob, key, wanted, others, scales):
    """This take's curves for keys it no longer has; the keys themselves go once no take uses them."""
    ref = key.reference_key
    stale = {kb.name for kb in key.key_blocks if kb.name.startswith(KEY_PREFIX) and kb != ref and kb.name not in wanted}
    if not stale:
        return
    stale_paths = {key_path(n) for n in stale}
    anim.remove_fcurves(key, lambda fc: fc.data_path in stale_paths)
    for n in stale - keys_used(key, others):
        ob.shape_key_remove(key.key_blocks[n])
        scales.pop(n, None)


def _other_bags(s, take) -> list:
    """The channelbags of the face's other baked takes (their curves share the keys' scales)."""
    return [bag for bag in (take_channelbag(t.action) for t in s.takes if t.name != take) if bag is not None]


def shared_scale(name, sc, scales, others) -> tuple:
    """(the key's common scale, curves re-normalised): the largest motion of any take on this key.
    Raising it divides the other takes' curves by the same factor, so what they evaluate to stays."""
    path = key_path(name)
    old = scales.get(name)
    n = 0
    if old is not None:
        theirs = [fc for fc in (bag.fcurves.find(path, index=0) for bag in others) if fc is not None]
        for fc in theirs:
            sc = max(sc, fcurve_abs_max(fc) * old)
        if sc != old:
            for fc in theirs:
                scale_fcurve(fc, old / sc)
                n += 1
    return sc, n


def set_key_options(s, reduce_keys=None, key_tolerance=None) -> None:
    """Keep a bake's or solve's reduce_keys / key_tolerance (per cent) on the face's settings s (None: as they are)."""
    if reduce_keys is not None:
        s.reduce_keys = bool(reduce_keys)
    if key_tolerance is not None:
        s.key_tolerance = ImportOptions(key_tolerance=key_tolerance).key_tolerance  # the import's own check


def _key_column(basis, a, w, sc) -> np.ndarray:
    """Axis a of a key's points as the bake writes them (float32): the basis moved by w * sc."""
    return basis[:, a] + w * np.float32(sc)


def key_curves(ob, wanted, dF, frames, scale_of, size, reach=None):
    """name -> (frames, values) of each wanted key's value curve as the bake keys it: dF / scale,
    reduced (ob.facelbs.reduce_keys) so that no key moves a vertex by more than the tolerance (of
    the face's size ``size``) off it along its axis, rests exactly 0; and the reduction (None when off).
    reach: name -> what the tolerance is divided by for that key (the jaw's; 1 when not given)."""
    names = list(wanted)
    if not names:
        return {}, None
    vals = np.stack([dF[:, j, a] / scale_of[n] for n, (j, a, _g) in wanted.items()], axis=1)
    s = ob.facelbs
    tol = key_tolerance(s.reduce_keys, s.key_tolerance, size)
    # A value error e moves a vertex of weight w by w * e * scale along the key's axis; an axis' weights sum
    # to at most 1, and the three axes share the tolerance (AXIS_SHARE): no vertex moves more than it.
    curves, red = reduce_scaled(frames, vals, None if tol is None else tol * AXIS_SHARE,
                                [scale_of[n] * (reach or {}).get(n, 1.0) for n in names])  # fmt: skip
    return dict(zip(names, curves)), red


def _write_keys(ob, key, act, wanted, dF, scale, frames, others, scales, prog, channels) -> tuple:
    """The shape keys (data and value curves) of ``wanted``; (the number of other takes' curves
    rescaled, the curves' key reduction or None, the summary's line on it)."""
    ref = key.reference_key
    gnames = sorted({g for (_j, _a, g) in wanted.values()})
    col = {g: i for i, g in enumerate(gnames)}
    W = jaw.group_weights(ob, gnames, channels.weights) if gnames else None
    basis = rest_positions(ob).astype(np.float32)
    co = basis.copy()
    prog.step()
    n_rescaled = 0
    for name, (j, a, _g) in wanted.items():
        scales[name], n = shared_scale(name, float(scale[j, a]), scales, others)
        n_rescaled += n
    size = bbox_diagonal(basis)
    curves, red = key_curves(ob, wanted, dF, frames, scales, size, channels.reach)
    bound = None
    if red is not None:  # what the reduced keys can add up to on any vertex, with the weights as they are
        plan = list(wanted.values())
        err = red.error / np.array([channels.reach.get(n, 1.0) for n in wanted])  # per unit of weight
        bound = face_bound(W, [col[g] for _j, _a, g in plan], [a for _j, a, _g in plan], err)
    for name, (_j, a, g) in wanted.items():
        sc = scales[name]
        kb = key.key_blocks.get(name)
        if kb is None:
            kb = ob.shape_key_add(name=name, from_mix=False)
        # Only axis a differs from the basis: offset that column, write, restore it.
        co[:, a] = _key_column(basis, a, W[:, col[g]], sc)
        kb.points.foreach_set("co", co.ravel())
        co[:, a] = basis[:, a]
        kb.relative_key = ref
        kb.vertex_group = ""
        kb.slider_min = -1.0
        kb.slider_max = 1.0
        kb.mute = False
        anim.write_fcurve(key, key_path(name), 0, *curves[name], group=FCURVE_GROUP,
                          default_action_name=act.name)  # fmt: skip
        prog.step()
    return n_rescaled, red, reduction_note("shape-key", red, size, bound)


def _bake_message(s, act, wanted, frames, pushed, n_rescaled, held, gains, scene) -> str:
    msg = f"Baked {len(wanted)} shape keys, frames {frames[0]:g}-{frames[-1]:g} into action {act.name!r}"
    if pushed:
        msg += f"; {pushed}"
    if n_rescaled:
        msg += f"; {n_rescaled} curves of other takes re-normalised to the shared key scales (same result)"
    n_held = int(held.any(axis=0).sum())
    if n_held:
        msg += f"; {n_held} markers held at rest in their gaps ({int(held.sum())} marker-frames)"
    extended = cover_frames(scene, frames[-1])
    if extended:
        msg += f"; {extended}"
    if np.any(gains != 1.0):
        msg += f"; gain {s.gain:g}" + (", per-marker gains" if np.ptp(gains) > 0 else "")
    return msg


def _offsets_dF(offsets, shape, held) -> np.ndarray:
    """What another solve leaves over (solve_shapes' residual) as the bake's dF: the same frames and
    markers, held gaps at rest."""
    if np.shape(offsets) != shape:
        raise FaceLBSError(f"offsets must be {shape} (frames, markers, 3), not {np.shape(offsets)}")
    return np.where(held[:, :, None], 0.0, np.nan_to_num(np.asarray(offsets, dtype=np.float64)))


def bake(
    ob, *, scene=None, context=None, groups=None, markers=None, reduce_keys=None, key_tolerance=None, offsets=None
) -> Result:
    """Shape keys FaceLBS.<marker>.<axis> and their value curves from the current groups and marker curves.

    groups / markers: the vertex groups whose weights and the markers whose curves changed since the
    take was baked. Only their keys are looked at, and of those only the ones whose data or value
    curve now differ from what a bake writes are rewritten (info["keys"]; info["partial"] True). A
    take not baked as it stands (not the one playing, a key or curve missing, a key that would now be
    made or dropped) gets the whole bake instead. Both None: the whole bake.

    reduce_keys, key_tolerance (per cent of the face's size): fewer keys on the value curves (see
    README, "What the bake makes"); None: as the import set them (ob.facelbs), kept there if given.
    offsets (F, M, 3): bake these instead of the markers' motion (a whole bake), e.g. what the face's
    own shape keys leave over (shapes.solve_shapes, residual='LBS').
    """
    check_face(ob)
    s = check_track(ob)
    set_key_options(s, reduce_keys, key_tolerance)
    scene = scene if scene is not None else bpy.context.scene
    if groups and not markers and offsets is None and jaw.JAW_GROUP not in groups:
        part = _rebake_weights(ob, s, set(groups))
        if part is not None:
            return Result(*part)
    names, frames, dF, held, gains, plan, warnings = bake_inputs(ob, s)
    if not plan:
        raise FaceLBSError(
            f"no FP.* vertex groups for the markers of {s.take!r} on {ob.name!r}: "
            "build clusters first (FaceLBS panel, step 3)"
        )
    if offsets is not None:
        dF = _offsets_dF(offsets, dF.shape, held)
        groups = markers = None
        channels = jaw.JawChannels()
    else:  # the jaw rides on the markers' motion, not on what a solve leaves over
        names, dF, plan, groups, markers, channels = jaw.extend(ob, names, dF, plan, groups, markers)
    keys, scale = bake_keys(dF, plan)
    wanted = {key_name(names[j], a): (j, a, g) for j, a, g in keys}
    if groups is not None or markers is not None:
        part = _rebake(ob, s, names, wanted, dF, scale, frames, set(groups or ()), set(markers or ()), channels)
        if part is not None:
            return Result(part[0], warnings, {**part[1], "dF": dF, "frames": frames, "held": held, "gains": gains})
    key = _face_key(ob)
    take = s.take or "take"
    pushed = push_user_action(ob, key)
    item = ensure_take(ob, key, take)
    act = item.action
    assign_take(key, act)
    others = _other_bags(s, take)
    scales = dict(key[SCALES_PROP].to_dict()) if SCALES_PROP in key else {}
    # A take solved onto the face's own keys becomes an LBS take: their curves go, or both would move it.
    bag = anim.channelbag(key) if offsets is None else None
    solved = solved_keys([bag]) if bag is not None else set()
    n_solved = anim.remove_fcurves(key, is_solved_curve) if solved else 0
    rest_unkeyed(key, sorted(solved))
    with Progress(len(wanted) + 2, context) as prog:
        _drop_stale(ob, key, wanted, others, scales)
        n_rescaled, red, reduced = _write_keys(ob, key, act, wanted, dF, scale, frames, others, scales, prog, channels)
        key[SCALES_PROP] = scales
        prog.step()
    ob.data.update()
    s.n_keys = item.n_keys = len(wanted)
    s.bake_frame_start = item.frame_start = float(frames[0])
    s.bake_frame_end = item.frame_end = float(frames[-1])
    item.n_markers = len(names)
    s.take_index = list(s.takes).index(item)
    msg = _bake_message(s, act, wanted, frames, pushed, n_rescaled, held, gains, scene)
    n_jaw = sum(1 for n in wanted if n in channels.reach)
    if n_jaw:
        msg += f"; {n_jaw} of them move the parts on the jaw rigidly and the skin by its share, fitted to "
        msg += s.jaw_markers
    if n_solved:
        msg += f"; the take's {n_solved} solved shape-key curves replaced by this bake"
    if reduced:
        msg += f"; {reduced}"
    info = {"keys": list(wanted), "frames": frames, "dF": dF, "scales": scale, "held": held, "gains": gains,
            "action": act, "key_scales": {k: scales[k] for k in wanted}, "partial": False,
            "reduced": red}  # fmt: skip
    return Result(msg, warnings, info)


def take_is_baked(ob) -> bool:
    """True if the take playing now is the track's, baked (a partial bake can bring it up to date)."""
    return _take_bag(ob, ob.facelbs) is not None


def take_is_solved(ob) -> bool:
    """True if the take playing now was solved onto the face's own keys (solve_shapes)."""
    found = _take_bag(ob, ob.facelbs)
    return found is not None and any(is_solved_curve(fc) for fc in found[1].fcurves)


def _take_bag(ob, s):
    """(Key, the channelbag of the take that plays now) if it is the track's take, else None."""
    key = ob.data.shape_keys
    take = s.take or "take"
    i = find_take(ob, take)
    if key is None or i < 0 or active_take(ob) != take or SCALES_PROP not in key:
        return None
    bag = take_channelbag(s.takes[i].action)
    return None if bag is None else (key, bag)


def _has_keys(key, bag, names) -> bool:
    scales = key[SCALES_PROP]
    return all(n in key.key_blocks and n in scales and bag.fcurves.find(key_path(n), index=0) for n in names)


def _baked_as_planned(ob, s, wanted):
    """(Key, the take's channelbag) if the take plays and has exactly wanted's keys, curves and scales, else None."""
    found = _take_bag(ob, s)
    if found is None:
        return None
    key, bag = found
    have = {fc.data_path for fc in bag.fcurves if fc.data_path.startswith(f'key_blocks["{KEY_PREFIX}')}
    if have != {key_path(n) for n in wanted} or not _has_keys(key, bag, wanted):
        return None
    if any(is_solved_curve(fc) for fc in bag.fcurves):
        return None  # its FaceLBS keys carry a residual: new marker motion needs the solve again
    return key, bag


def _write_points(ob, key, redo, scale_of, basis, computed=None) -> list:
    """Rewrite the points of the keys redo {name: (j, a, group)} whose data differ from the bake's now
    (scale_of: name -> the key's scale; basis: the rest positions, float32; computed: the jaw's channels'
    weights); the names written."""
    gnames = sorted({g for (_j, _a, g) in redo.values()})
    W = jaw.group_weights(ob, gnames, computed) if gnames else None
    buf = np.empty(basis.size, dtype=np.float32)
    written = []
    for name, (_j, a, g) in redo.items():
        want = basis.copy()
        want[:, a] = _key_column(basis, a, W[:, gnames.index(g)], scale_of[name])
        kb = key.key_blocks[name]
        kb.points.foreach_get("co", buf)
        if not np.array_equal(buf, want.ravel()):
            kb.points.foreach_set("co", want.ravel())
            written.append(name)
    return written


def _partial_message(written, n_keys) -> str:
    msg = f"Re-baked {len(written)} of {n_keys} shape keys" + (f": {', '.join(written[:6])}" if written else "")
    return msg + (f" and {len(written) - 6} more" if len(written) > 6 else "")


def _rebake_weights(ob, s, groups):
    """The partial bake of changed groups alone (no marker curve read): (message, warnings, info), or
    None when a key they feed is missing (made by the whole bake, or an axis without motion)."""
    found = _take_bag(ob, s)
    if found is None or any(g not in ob.vertex_groups for g in groups):
        return None  # a group gone takes its keys with it: the whole bake
    key, bag = found
    names = marker_names(ob)
    plan, _warnings = _bake_plan(ob, names)
    look = {key_name(names[j], a): (j, a, g) for j, a, g in plan if g in groups}
    if not _has_keys(key, bag, look):
        return None
    scales = key[SCALES_PROP]
    basis = rest_positions(ob).astype(np.float32)
    written = _write_points(ob, key, look, {n: float(scales[n]) for n in look}, basis)
    if written:
        ob.data.update()
    info = {"keys": written, "looked_at": list(look), "partial": True}
    return _partial_message(written, len(bag.fcurves)), [], info


def _curve_is(fc, frames, values) -> bool:
    """True if the curve's keys are exactly (frames, values) as write_fcurve would store them."""
    kp = fc.keyframe_points
    if len(kp) != len(frames):
        return False
    co = np.empty(2 * len(kp), dtype=np.float32)
    kp.foreach_get("co", co)
    return np.array_equal(co[0::2], frames.astype(np.float32)) and np.array_equal(co[1::2], values.astype(np.float32))


def _rebake(ob, s, names, wanted, dF, scale, frames, groups, markers, channels):
    """The partial bake (see bake): (message, info), or None when the take needs the whole bake."""
    found = _baked_as_planned(ob, s, wanted)
    if found is None:
        return None
    key, bag = found
    take = s.take or "take"
    others = _other_bags(s, take)
    scales = dict(key[SCALES_PROP].to_dict())
    look = {n: v for n, v in wanted.items() if v[2] in groups or names[v[0]] in markers}
    new_scale, n_rescaled = {}, 0
    for name, (j, a, _g) in look.items():
        if names[j] in markers:
            new_scale[name], n = shared_scale(name, float(scale[j, a]), scales, others)
            n_rescaled += n
        else:
            new_scale[name] = scales[name]
    # The points change with a changed group or scale; reading the groups is the costly part.
    redo = {n: v for n, v in look.items() if v[2] in groups or new_scale[n] != scales[n]}
    basis = rest_positions(ob).astype(np.float32)
    written = set(_write_points(ob, key, redo, new_scale, basis, channels.weights))
    act_name = s.takes[find_take(ob, take)].action.name
    curves, _red = key_curves(ob, look, dF, frames, new_scale, bbox_diagonal(basis), channels.reach)
    for name in look:
        at, values = curves[name]
        if not _curve_is(bag.fcurves.find(key_path(name), index=0), at, values):
            anim.write_fcurve(key, key_path(name), 0, at, values, group=FCURVE_GROUP, default_action_name=act_name)
            written.add(name)
        scales[name] = new_scale[name]
    key[SCALES_PROP] = scales
    if written:
        ob.data.update()
    written = [n for n in look if n in written]
    msg = _partial_message(written, len(wanted))
    if n_rescaled:
        msg += f"; {n_rescaled} curves of other takes re-normalised to the shared key scales (same result)"
    info = {"keys": written, "looked_at": list(look), "scales": scale, "key_scales": {k: scales[k] for k in wanted},
            "partial": True}  # fmt: skip
    return msg, info
