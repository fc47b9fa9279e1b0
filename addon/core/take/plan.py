"""What an import computes from a Track and the face's mesh arrays (``TakePlan``), and what a bake computes
from the marker curves (``bake_offsets``, ``bake_keys``). A Track goes in, arrays come out; nothing here
knows Blender: the Blender side writes the plan into the scene and reads the curves back for the bake."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..capture.processing import runs
from ..capture.track import Track
from ..deform import lbs
from ..deform.weights import nearest_vertices
from ..errors import FaceLBSError
from ..retarget.chain import Retarget, retarget_3d
from ..retarget.neutral import neutral_positions, neutral_range
from .options import UP_AXES, ImportOptions

MAX_FPS = 32767  # Blender's RenderSettings.fps hard maximum
SHOWN_MARKERS = 5  # markers named in one warning


@dataclass
class TakePlan:
    """An imported take, face-local: everything the scene gets, as arrays.

    positions (F, M, 3) NaN in gaps; neutral (M, 3) the rest pose as the bake reads it (NaN: never
    seen); feature_points (M, 3) where each marker's feature point goes (NaN: none); gaps (F, M);
    axes: the coordinates the marker empties are keyed on; retarget: what the 3D chain did (None
    for 2D tracks).
    """

    names: list
    positions: np.ndarray
    neutral: np.ndarray
    neutral_range: tuple
    feature_points: np.ndarray
    gaps: np.ndarray
    axes: tuple = (0, 1, 2)
    retarget: Retarget | None = None
    warnings: list = field(default_factory=list)

    def gap_runs(self, j) -> tuple:
        """(starts, lengths) of marker j's unfilled gaps, in samples."""
        return runs(self.gaps[:, j])


def named(items) -> str:
    """The first few of ``items``, then how many more."""
    shown = ", ".join(items[:SHOWN_MARKERS])
    return shown + (f" and {len(items) - SHOWN_MARKERS} more" if len(items) > SHOWN_MARKERS else "")


def scene_rate_for(rate) -> tuple:
    """(fps, fps_base) for Blender's RenderSettings playing ``rate`` frames per second.

    The nearest whole fps with fps_base = fps / rate, so 29.97 Hz (30000/1001) is 30 / 1.001, as
    Blender's own frame-rate presets write it; a base within 1e-5 of 1 or 1.001 is snapped to it
    (a file that prints 29.97 means NTSC).
    """
    rate = float(rate)
    fps = int(min(MAX_FPS, max(1, round(rate))))
    base = fps / rate
    for nice in (1.0, 1.001):
        if abs(base - nice) <= 1e-5 * nice:
            base = nice
    return fps, base


def sample_frames(n, rate, scene_fps, first) -> tuple:
    """(frames (n,), step): sample k on scene frame first + k * step, step = scene fps / track rate."""
    step = float(scene_fps) / float(rate)
    if math.isclose(step, 1.0, rel_tol=1e-9):
        step = 1.0
    return first + np.arange(n, dtype=np.float64) * step, step


def check_track(track: Track) -> None:
    """A Track an import can use: samples, a positive rate, 2 or 3 coordinates."""
    src = track.source or None
    if track.n_markers == 0 or track.n_frames == 0:
        raise FaceLBSError("the track has no samples", path=src)
    if not (np.isfinite(track.rate) and track.rate > 0):
        raise FaceLBSError(f"sample rate {track.rate!r} is not a positive number", path=src)
    if track.dims not in (2, 3):
        raise FaceLBSError(f"tracks must have 2 or 3 coordinates per marker, got {track.dims}", path=src)


def face_local(track: Track) -> np.ndarray:
    """(F, M, 3) of a 3D track as it is, or of a 2D (image) track on the face's front plane (x -> X,
    y -> Z): the coordinates Align None takes as the face's own. A sample with any NaN is NaN."""
    p = np.asarray(track.positions, dtype=np.float64)
    if track.dims == 2:
        local = np.zeros(p.shape[:2] + (3,))
        local[..., 0] = p[..., 0]
        local[..., 2] = p[..., 1]
    else:
        local = p.copy()
    local[np.isnan(p).any(axis=2)] = np.nan
    return local


def _gap_warnings(gaps, names, nf) -> list:
    n_markers = len(names)
    unfilled = [j for j in range(n_markers) if gaps[:, j].any() and not gaps[:, j].all()]
    out = []
    if unfilled:
        out.append(
            f"{len(unfilled)} markers have unfilled gaps, where the bake holds them at their neutral offset: "
            + named([f"{names[j]} ({100 * gaps[:, j].mean():.0f}%)" for j in unfilled])
        )
    at_rest_missing = [names[j] for j in unfilled if gaps[nf, j]]
    if at_rest_missing:
        out.append(
            f"{len(at_rest_missing)} markers are missing at the neutral frame {nf}; their rest positions "
            f"are interpolated from the samples around it: {named(at_rest_missing)}"
        )
    out += [f"marker {names[j]!r} has no samples in the take: it will not move anything" for j in
            range(n_markers) if gaps[:, j].all()]  # fmt: skip
    return out


STILL = 1e-6  # a marker whose samples spread less than this share of the capture's size never moves


def still_warnings(p, names) -> list:
    """One line naming the markers (p (F, M, 3), NaN in gaps) whose samples never move: a stuck or
    placeholder marker moves nothing and pulls its part of the face to rest."""
    ok = np.isfinite(p).all(axis=2)
    if not ok.any():
        return []
    flat = p[ok]
    size = float(np.linalg.norm(np.ptp(flat, axis=0)))
    spread = (np.fmax.reduce(p, axis=0) - np.fmin.reduce(p, axis=0)).max(axis=1)  # gaps left out
    still = [names[j] for j in np.flatnonzero((ok.sum(axis=0) > 1) & (spread <= STILL * size))]
    if not still:
        return []
    return [f"{len(still)} markers never move in the take (stuck, or placeholders?): {named(still)}; they hold "
            "their part of the face at rest: leave them out (Markers) if they are not on the face"]  # fmt: skip


def plan_take(track: Track, local, rest, tris, options: ImportOptions, *, mesh_frames=(("Z", "-Y"),)) -> TakePlan:
    """The take on the face: local (F, M, 3) face-local positions (face_local, or a 2D lift) ->
    for 3D tracks the retargeting chain (neutral, stabilization, alignment, proportions) -> the
    neutral pose, the feature points (closest surface points, else the vertices nearest the neutral
    markers) and the gaps. rest (N, 3), tris (T, 3) or None: the face's rest mesh."""
    src = track.source or None
    n = track.n_frames
    names = list(track.names)
    rng = neutral_range(options.neutral_frame, options.neutral_frame_end, n, src)
    if len(rest) == 0:
        raise FaceLBSError("the face has no vertices")
    warnings = list(track.warnings) + still_warnings(local, names)
    rt = None
    if track.dims == 3:
        up = track.up_axis if options.up_axis == "FILE" else UP_AXES[options.up_axis]
        try:
            rt = retarget_3d(
                local, names, rng, align=options.align, stabilize=options.stabilize,
                stable_markers=options.stable_markers, units=track.units, up_axis=up,
                orientation=options.orientation, mesh_frames=mesh_frames, local_scale=options.local_scale,
                rest=rest, tris=tris if options.align == "AUTO" else None, first_frame=track.first_frame, src=src,
            )  # fmt: skip
        except FaceLBSError as err:
            raise err.at_path(src) from None
        local = rt.positions
        warnings.extend(rt.warnings)
        if options.head_motion == "EMPTY" and rt.head is None:
            warnings.append("head motion: nothing to key, the take was not stabilized")
    elif options.head_motion != "NONE" or options.local_scale:
        warnings.append("head motion and local scaling apply to 3D tracks only: ignored")
    gaps = np.isnan(local).any(axis=2)
    warnings += _gap_warnings(gaps, names, rng[0])
    # The neutral pose as bake reads it (linear between keys; averaged over a range).
    neutral = rt.neutral.copy() if rt is not None else neutral_positions(local, rng)
    neutral[gaps.all(axis=0)] = np.nan
    return TakePlan(
        names=names,
        positions=local,
        neutral=neutral,
        neutral_range=rng,
        feature_points=_feature_points(neutral, rt, rest),
        gaps=gaps,
        axes=(0, 2) if track.dims == 2 and options.align == "NONE" else (0, 1, 2),
        retarget=rt,
        warnings=warnings,
    )


def _feature_points(neutral, rt, rest) -> np.ndarray:
    """(M, 3): the closest surface points of the aligned neutral markers, else their nearest vertices."""
    out = np.full(neutral.shape, np.nan)
    seen = np.flatnonzero(np.isfinite(neutral).all(axis=1))
    surface = rt.feature_points if rt is not None else None
    if surface is not None:
        seen = seen[np.isfinite(surface[seen]).all(axis=1)]
        out[seen] = surface[seen]
    elif len(seen):
        out[seen] = rest[nearest_vertices(rest, neutral[seen])]
    return out


# ---------------------------------------------------------------- the bake


def bake_offsets(positions, rng, gains, held) -> np.ndarray:
    """dF (F, M, 3) = (marker(t) - neutral) * gain, 0 where the marker is held at rest or unknown.

    positions (F, M, 3): the marker curves sampled at the bake frames; rng: the neutral (start, end)
    sample range (averaged); gains (M,); held (F, M): gaps the bake holds at the neutral offset.
    """
    pos = np.asarray(positions, dtype=np.float64)
    lo, hi = rng
    with np.errstate(invalid="ignore"):
        neutral = pos[lo] if hi == lo else np.nanmean(pos[lo : hi + 1], axis=0)
    dF = lbs.marker_offsets(pos, neutral) * np.asarray(gains, dtype=np.float64)[None, :, None]
    dF[np.asarray(held, dtype=bool)] = 0.0
    dF[np.isnan(dF)] = 0.0
    return dF


def bake_keys(dF, groups) -> tuple:
    """(keys, scales): of ``groups`` [(marker j, axis a, group)], those whose marker moves on that axis
    (a key that stays zero all take long is not made), and the key scales s_ja = max_t |dF_ja(t)|."""
    moving = np.any(np.asarray(dF) != 0.0, axis=0)  # (M, 3)
    keys = [(j, a, g) for j, a, g in groups if moving[j, a]]
    return keys, lbs.axis_key_scales(dF)
