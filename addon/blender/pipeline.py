"""FaceLBS on a Blender face, as plain functions: the operators, the command line and the tests all go
through here. Each step is a room of its own; this module is their one documented face.

- import_track(ob, path, options=None, **options) / import_track_data(ob, track, ...): marker empties
  (keyed location) + feature-point empties; gaps left after clean-up stored per marker (importer)
- snap_feature_points / build_clusters: vertex groups FP.<marker>[.X/.Y/.Z] (clusters); has_clusters: built for
  every marker of the track; smooth_weights: the groups the user painted smoothed as the clusters' own
  (smoothing)
- bake: shape keys FaceLBS.<marker>.<axis> + their value curves in the take's own action
  FaceLBS.<take> on the Key (bake, takes)
- solve_shapes: the take onto the face's own shape keys (weights keyed in the take's action), the
  rest optionally baked on top by LBS (shapes)
- set_take / remove_take: switch the Key between baked takes / drop one (takes); merge_take: a take
  of the same face baked in another .blend brought in (merge)
- clear: removes exactly what the above made (clear)

Options are ``addon.core.take.ImportOptions`` (one declaration: type, default, allowed values, words).
Every function raises FaceLBSError for anything the user can fix and returns a Result whose
message/warnings the operators report. See docs/ARCHITECTURE.md for the stages and the arrays
between them.
"""

from __future__ import annotations

from ..core.capture.names import parse_marker_list
from ..core.take.options import ImportOptions
from ..core.take.plan import scene_rate_for
from .bake import bake, bake_frames, gap_mask, marker_gains, neutral_sample_range, sample_markers
from .clear import clear
from .clusters import build_clusters, has_clusters, set_snapping, snap_feature_points
from .faceobjects import (
    AXES,
    KEY_PREFIX,
    MARKER_PROP,
    ROLE,
    ROLE_FEATURE,
    ROLE_KEY_ACTION,
    ROLE_MARKER,
    ROLE_MARKER_ACTION,
    USER_TRACK,
    Result,
    feature_points,
    key_name,
    key_path,
    marker_empties,
    marker_names,
    mesh_connectivity,
    mesh_triangles,
    rest_positions,
    scene_fps,
)
from .importer import import_track, import_track_data
from .merge import merge_take
from .shapes import add_keys, candidate_keys, solve_shapes, visible_keys
from .smoothing import smooth_weights
from .takes import active_take, find_take, remove_take, set_take

__all__ = [
    "AXES",
    "ImportOptions",
    "KEY_PREFIX",
    "MARKER_PROP",
    "ROLE",
    "ROLE_FEATURE",
    "ROLE_KEY_ACTION",
    "ROLE_MARKER",
    "ROLE_MARKER_ACTION",
    "USER_TRACK",
    "Result",
    "active_take",
    "add_keys",
    "bake",
    "bake_frames",
    "build_clusters",
    "candidate_keys",
    "clear",
    "feature_points",
    "find_take",
    "gap_mask",
    "has_clusters",
    "import_track",
    "import_track_data",
    "key_name",
    "key_path",
    "marker_empties",
    "marker_gains",
    "marker_names",
    "merge_take",
    "mesh_connectivity",
    "mesh_triangles",
    "neutral_sample_range",
    "parse_marker_list",
    "remove_take",
    "rest_positions",
    "sample_markers",
    "scene_fps",
    "scene_rate_for",
    "set_snapping",
    "set_take",
    "smooth_weights",
    "snap_feature_points",
    "solve_shapes",
    "visible_keys",
]
