"""A 3D take onto the character's face, in order: neutral pose -> head stabilization -> alignment of the
neutral markers onto the mesh -> local proportions. Out come face-local marker positions (``Retarget``)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..capture.names import parse_marker_list
from ..capture.processing import unknown_names
from ..deform.meshgeom import MeshIndex
from ..deform.weights import nearest_vertices
from ..errors import FaceLBSError
from . import align as core_align
from . import stabilize as core_stab
from .neutral import neutral_positions
from .plausible import not_a_face
from .proportions import local_scale_ratios

AXES = "XYZ"
MESH_UPS = ("AUTO", "Z", "Y")
# The mesh's (up, front) in its own coordinates: Blender's convention (face looking along -Y, Z up), and a
# Y-up mesh looking along +Z (an OBJ/FBX read without axis conversion, or one whose object rotation does it).
MESH_FRAMES = {"Z": ("Z", "-Y"), "Y": ("Y", "Z")}
# A Z-up fit this clean (no name check broken, median residual below this x face size) is not second-guessed.
_CLEAN_FIT = 0.02
# Stabilization whose stable set misfits more than this x face size (median over frames) is flagged.
_LOOSE_STABLE = 0.01


@dataclass
class Retarget:
    """What the 3D retargeting did: face-local marker positions for the empties and what to report."""

    positions: np.ndarray  # (F, M, 3) face-local, NaN in gaps
    neutral: np.ndarray  # (M, 3) face-local neutral of ``positions``
    feature_points: np.ndarray | None  # (M, 3) surface points (AUTO), None: nearest vertices of neutral
    head: np.ndarray | None  # (F, 4, 4) head motion in face-local space (neutral head -> frame f)
    stab: object = None  # stabilize.Stabilization or None
    fit: object = None  # align.AlignResult or None
    sim: object = None  # align.Similarity capture -> face-local
    ratios: np.ndarray | None = None  # local scale ratios (M,) or None
    stable_names: list = field(default_factory=list)
    face_size: float = 0.0  # capture units
    summary: list = field(default_factory=list)
    warnings: list = field(default_factory=list)


def axis_label(v) -> str | None:
    """'Z', '-Y', ... for a unit vector along a coordinate axis; None otherwise."""
    i = int(np.argmax(np.abs(v)))
    if abs(v[i]) < 0.999:
        return None
    return ("-" if v[i] < 0 else "") + AXES[i]


def mesh_frames(rotation, mesh_up="AUTO") -> list:
    """The (up, front) axes of the face in its mesh coordinates to try, most likely first.

    rotation (3, 3): the object's world rotation. AUTO: first the frame that shows the face upright in
    Blender's front view (world Z up, looking along world -Y) through that rotation, as an OBJ import's
    axis conversion leaves it; then Z up and Y up in the mesh's own coordinates.
    """
    if mesh_up not in MESH_UPS:
        raise FaceLBSError(f"unknown mesh up axis {mesh_up!r}; expected one of {', '.join(MESH_UPS)}")
    if mesh_up != "AUTO":
        return [MESH_FRAMES[mesh_up]]
    rot = np.asarray(rotation, dtype=np.float64)
    world = (axis_label(rot.T @ np.array([0.0, 0.0, 1.0])), axis_label(rot.T @ np.array([0.0, -1.0, 0.0])))
    out = [world] if None not in world else []
    for f in (MESH_FRAMES["Z"], MESH_FRAMES["Y"]):
        if f not in out:
            out.append(f)
    return out


def stable_indices(stable_markers, names) -> list | None:
    """Indices of the user's stable markers ('A, B, C' or a list), None for automatic."""
    picked = parse_marker_list(stable_markers)
    if picked is None:
        return None
    unknown = [m for m in picked if m not in names]
    if unknown:
        raise unknown_names(unknown, names, "stable marker")
    return [names.index(m) for m in picked]


def _safe_units(units):
    try:
        core_align.unit_scale(units)
    except FaceLBSError:
        return None
    return units


def fit_in_mesh_frames(neutral, rest, tris, names, units, up_axis, orientation, frames) -> core_align.AlignResult:
    """align.auto_align in the first mesh frame of ``frames`` that gives a clean fit (else the best)."""
    index = MeshIndex(rest, tris)
    orient = None if orientation in (None, "", "AUTO") else orientation
    best = None
    for mu, mf in frames:
        r = core_align.auto_align(
            neutral,
            rest,
            tris,
            names=names,
            units=_safe_units(units),
            up_axis=up_axis,
            mesh_units=None,
            mesh_up=mu,
            mesh_front=mf,
            orientation=orient,
            index=index,
        )
        r.mesh_frame = (mu, mf)
        if best is None or r.score < best.score:
            best = r
        clean = not any(v > 0 for v in r.penalties.values()) and np.nanmedian(r.relative_residuals) < _CLEAN_FIT
        if clean or orient is not None:
            break
    return best


def _stabilized(p, neutral0, names, stable_markers, first_frame, face_size, warnings, src):
    """The head stabilization step: (Stabilization or None); notes go onto ``warnings``."""
    user_stable = stable_indices(stable_markers, names)
    if user_stable is None:
        try:
            stable = core_stab.choose_stable_markers(p, neutral0, names)
        except FaceLBSError as err:
            warnings.append(f"not stabilized: {err.message}")
            return None
    else:
        stable = user_stable
    try:
        stab = core_stab.stabilize(p, neutral0, stable, names=names, first_frame=first_frame)
    except FaceLBSError as err:
        if user_stable is not None:
            raise FaceLBSError(
                f"cannot stabilize on the stable markers given: {err.message}", path=src, marker=err.marker
            ) from None
        warnings.append(f"not stabilized: {err.message}")
        return None
    warnings.extend(stab.warnings)
    res = stab.residual[np.isfinite(stab.residual)]
    med = float(np.median(res)) if len(res) else 0.0
    if face_size > 0 and med > _LOOSE_STABLE * face_size:
        warnings.append(
            f"the stable markers do not move as one rigid body (median misfit "
            f"{100 * med / face_size:.1f}% of the face size): stabilization may add motion; "
            f"pick the stable markers by hand or turn stabilization off"
        )
    return stab


def _aligned(neutral, rest, tris, names, units, up_axis, orientation, frames, warnings, src):
    """The alignment step: (AlignResult, its similarity)."""
    try:
        fit = fit_in_mesh_frames(neutral, rest, tris, names, units, up_axis, orientation, frames)
    except FaceLBSError as err:
        raise FaceLBSError(
            f"automatic alignment: {err.message} (Align: None uses the track's coordinates as the face's own)",
            path=src,
            marker=err.marker,
        ) from None
    warnings.extend(fit.warnings)
    return fit, fit.sim


def _local_ratios(neutral, neutral_l, ok, fps, rest, sim, names, warnings):
    """Each marker's character/actor proportion around it (local_scale); ok: markers seen at rest."""
    fp_ref = fps
    if fp_ref is None:  # NONE: the feature points will be the nearest vertices
        fp_ref = np.full((len(neutral), 3), np.nan)
        if ok.any():
            fp_ref[ok] = rest[nearest_vertices(rest, neutral_l[ok])]
    notes = []
    ratios = local_scale_ratios(neutral, fp_ref, sim.s, names=names, notes=notes)
    warnings.extend(notes)
    return ratios


def retarget_3d(
    p,
    names,
    rng,
    *,
    align="AUTO",
    stabilize=True,
    stable_markers="",
    units=None,
    up_axis=None,
    orientation="AUTO",
    mesh_frames=(("Z", "-Y"),),
    local_scale=False,
    rest=None,
    tris=None,
    first_frame=0,
    src=None,
) -> Retarget:
    """Neutral pose -> head stabilization -> alignment onto the mesh -> face-local marker positions.

    p (F, M, 3): the capture (NaN in gaps); rng: neutral (start, end) sample range. The result's
    positions are sim(stabilized) (local_scale: each marker's offset from its neutral scaled by the
    character/actor proportions around it), where sim is the fitted capture -> face similarity (AUTO)
    or the identity (NONE: coordinates already face-local). mesh_frames: the mesh's (up, front)
    axes to try (see mesh_frames()). rest (N, 3), tris (T, 3): the face's rest mesh.
    """
    warnings = []
    neutral0 = neutral_positions(p, rng, names)
    lo, hi = rng
    summary = [f"neutral frame {lo}" if lo == hi else f"neutral averaged over samples {lo}-{hi}"]
    ok_n = np.isfinite(neutral0).all(axis=1)
    face_size = float(np.ptp(neutral0[ok_n], axis=0).max()) if ok_n.sum() >= 2 else 0.0

    stab, pos, neutral = None, p, neutral0
    if stabilize:
        stab = _stabilized(p, neutral0, names, stable_markers, first_frame, face_size, warnings, src)
    if stab is not None:
        pos = stab.positions
        neutral = neutral_positions(pos, rng, names)  # refined: averaged in head coordinates
    fit, fps = None, None
    if align == "AUTO":
        fit, sim = _aligned(neutral, rest, tris, names, units, up_axis, orientation, mesh_frames, warnings, src)
        fps = fit.closest
    else:
        sim = core_align.Similarity.identity()
    odd = not_a_face(names, neutral, *((fit.residuals, fit.face_size) if fit is not None else ()))
    if odd:
        warnings.append(odd)
    aligned = sim.apply(pos)
    neutral_l = sim.apply(neutral)
    ratios = None
    if local_scale:
        ratios = _local_ratios(neutral, neutral_l, ok_n, fps, rest, sim, names, warnings)
        aligned = neutral_l[None] + ratios[None, :, None] * (aligned - neutral_l[None])
    head = core_stab.head_motion(stab, to_mesh=sim if align == "AUTO" else None) if stab is not None else None
    return Retarget(
        positions=aligned,
        neutral=neutral_l,
        feature_points=fps,
        head=head,
        stab=stab,
        fit=fit,
        sim=sim,
        ratios=ratios,
        stable_names=[names[k] for k in stab.stable] if stab is not None else [],
        face_size=face_size,
        summary=summary,
        warnings=warnings,
    )
