"""What FaceLBS remembers about a face: ``Object.facelbs`` (a PropertyGroup).

Everything here is plain RNA data saved in the .blend; the baked result itself
never depends on it (shape keys, groups and actions play without the add-on).
"""

import bpy
from bpy.props import (
    BoolProperty,
    CollectionProperty,
    EnumProperty,
    FloatProperty,
    FloatVectorProperty,
    IntProperty,
    PointerProperty,
    StringProperty,
)

from . import live
from .clusters import FALLOFF, METHOD, set_snapping
from .options_ui import add_properties, import_properties

FALLOFF_ITEMS = (
    ("PAPER_AXIS", "Paper (per axis)", "The paper's: w_a = 1 - n_a / n_max,a on each axis: groups FP.<marker>.X/.Y/.Z"),
    ("LINEAR", "Linear", "w = 1 - |v - c| / max |v - c| on all axes: one group FP.<marker>"),
    (
        "SMOOTH",
        "Smooth",
        "Seam-free weights over the surface, smooth down to a vertex, 1 at the marker's own feature point; "
        "on a head with a jaw, the skin's share of it: one group FP.<marker>",
    ),
    (
        "SHEPARD",
        "Shepard",
        "Smooth's weights before their diffusion (FaceLBS's first seam-free weights): one group FP.<marker>",
    ),
)
METHOD_ITEMS = (
    ("EUCLIDEAN", "Euclidean (paper)", "The paper's: each vertex joins the cluster of its nearest feature point"),
    (
        "GEODESIC",
        "Geodesic",
        "Nearest feature point over the surface: parts not connected to it (eyes, teeth, the other lip) get nothing",
    ),
)


class FACELBS_PG_gap(bpy.types.PropertyGroup):
    """A run of samples the import had no position for (after gap filling): the bake holds the
    marker's neutral offset (dF = 0) there unless the marker has been keyed inside it since."""

    start: IntProperty(name="Start", min=0, description="First missing sample (index from 0 in the take)")
    length: IntProperty(name="Length", min=1, description="Number of missing samples")


class FACELBS_PG_marker(bpy.types.PropertyGroup):
    # ``name`` (built in) is the marker name from the track file.
    gap_fraction: FloatProperty(
        name="Gaps",
        subtype="FACTOR",
        min=0.0,
        max=1.0,
        description="Fraction of the take's samples where this marker is still "
        "missing after gap filling (held at its neutral offset)",
    )
    filled: IntProperty(
        name="Filled", min=0, description="Samples of the capture that gap filling interpolated for this marker"
    )
    gaps: CollectionProperty(type=FACELBS_PG_gap, name="Unfilled Gaps")
    # Retargeting (3D tracks)
    gain: FloatProperty(
        name="Gain",
        default=1.0,
        min=0.0,
        soft_max=3.0,
        description="This marker's motion is multiplied by this at bake time (on top of the "
        "take's gain): above 1 exaggerates its region, below 1 damps it",
    )
    residual: FloatProperty(
        name="Fit Residual",
        min=0.0,
        subtype="DISTANCE",
        description="Distance of this neutral marker from the face surface after the "
        "automatic alignment (face-local units; 0: not aligned)",
    )
    stable: BoolProperty(
        name="Stable", default=False, description="In the set of markers the head stabilization holds still"
    )
    scale_ratio: FloatProperty(
        name="Local Scale",
        default=1.0,
        description="Local proportions character / actor around this marker "
        "(applied to its motion when Local Scale was on)",
    )


class FACELBS_PG_take(bpy.types.PropertyGroup):
    """A baked take: its own action on the face's Key (see the takes room)."""

    # ``name`` (built in) is the take name.
    action: PointerProperty(
        type=bpy.types.Action, name="Action", description="The take's action FaceLBS.<take> (one slot for the Key)"
    )
    frame_start: FloatProperty(name="Start", description="First baked frame")
    frame_end: FloatProperty(name="End", description="Last baked frame")
    n_markers: IntProperty(name="Markers", min=0, description="Markers of the take when it was baked")
    n_keys: IntProperty(name="Shape Keys", min=0, description="Shape keys the take animates")


PART_KINDS = (
    ("SKIN", "Skin", "Moves with the clusters and weights"),
    ("ON_SKIN", "On Skin", "Follows the skin where it sits (lashes, brow cards, tear and occlusion shells)"),
    ("RIGID", "Rigid", "Never bends and stays with the head (eyeballs, upper teeth)"),
    ("JAW", "Rigid, Jaw", "Never bends and rides on the jaw, fitted to the chin and jaw markers (lower teeth, tongue)"),
)


class FACELBS_PG_part(bpy.types.PropertyGroup):
    """One mesh island of the face as Build Clusters found it; the user may give it another kind."""

    # ``name`` (built in): its material's name, or 'part N'.
    kind: EnumProperty(name="Kind", items=PART_KINDS, default="SKIN", description="How the part moves")
    found: EnumProperty(name="Found", items=PART_KINDS, default="SKIN", description="The kind the geometry gave")
    first_vertex: IntProperty(name="First Vertex", min=0, description="Its lowest vertex index (which part it is)")
    n_vertices: IntProperty(name="Vertices", min=0)


def _snap_update(self, context):
    scene = context.scene if context is not None else bpy.context.scene
    set_snapping(scene, self, self.snap)


class FACELBS_PG_settings(bpy.types.PropertyGroup):
    # Track (step 1)
    has_track: BoolProperty(name="Has Track", default=False)
    source_path: StringProperty(name="Source", subtype="FILE_PATH")
    take: StringProperty(
        name="Take",
        description="The imported take (file stem or the import's take name); names its baked action FaceLBS.<take>",
    )
    summary: StringProperty(name="Summary", description="What the last import brought in")
    n_warnings: IntProperty(name="Warnings", min=0, description="Warnings the last import reported")
    source_rate: FloatProperty(name="Capture Rate", description="Samples per second of the file as read")
    source_frames: IntProperty(name="Capture Frames", min=0, description="Samples in the file as read")
    rate_mode: StringProperty(name="Rate Mode", description="How the last import mapped the capture's rate")
    markers: CollectionProperty(type=FACELBS_PG_marker)
    marker_index: IntProperty(name="Active Marker", default=0)
    n_frames: IntProperty(name="Frames", min=0)
    rate: FloatProperty(name="Rate", description="Track samples per second")
    rate_from_file: BoolProperty(
        name="Rate From File", description="False: the file gave no rate and the scene fps was used"
    )
    dims: IntProperty(name="Dimensions", min=0, max=3)
    units: StringProperty(name="Units")
    # align, neutral_frame, neutral_frame_end and gain: the import's options (added below, options_ui).
    # Retargeting: what the last import did (3D tracks).
    stabilized: BoolProperty(name="Stabilized", default=False)
    stable_markers: StringProperty(
        name="Stable Markers", description="The markers the head stabilization held still, comma-separated"
    )
    stable_residual_median: FloatProperty(
        name="Stable Residual (median)",
        min=0.0,
        description="Median over frames of the stable markers' RMS misfit after stabilization (face-local units)",
    )
    stable_residual_max: FloatProperty(
        name="Stable Residual (max)",
        min=0.0,
        description="Worst frame's RMS misfit of the stable markers (face-local units)",
    )
    n_flagged: IntProperty(
        name="Flagged Frames",
        min=0,
        description="Frames with too few stable markers seen: head transform interpolated or held",
    )
    stabilize_summary: StringProperty(name="Stabilization")
    jaw_markers: StringProperty(
        name="Jaw Markers",
        description="The markers whose rigid motion the parts on the jaw follow, comma-separated (Build Clusters "
        "picks the ones named chin or jaw, else the lowest on the face)",
    )
    face_up: StringProperty(name="Face Up", description="The face's up axis in its mesh coordinates, as aligned")
    aligned: BoolProperty(name="Aligned", default=False)
    align_summary: StringProperty(name="Alignment")
    align_orientation: StringProperty(
        name="Orientation", description="The capture's axes as the fit turned them onto the mesh"
    )
    align_scale: FloatProperty(name="Scale", description="Capture units to face-local units")
    align_face_size: FloatProperty(
        name="Face Size", min=0.0, description="Largest extent of the aligned neutral markers (face-local)"
    )
    align_residual_median: FloatProperty(
        name="Residual (median)",
        subtype="PERCENTAGE",
        description="Median distance of the markers from the surface, % of the face size",
    )
    align_residual_max: FloatProperty(
        name="Residual (worst)",
        subtype="PERCENTAGE",
        description="Worst marker's distance from the surface, % of the face size",
    )
    align_matrix: FloatVectorProperty(
        name="Similarity",
        size=16,
        default=tuple(float(i % 5 == 0) for i in range(16)),
        description="Capture -> face-local similarity (row-major 4x4)",
    )
    local_scale: BoolProperty(
        name="Local Scale",
        default=False,
        description="Marker motion was scaled by the local proportions character / actor",
    )
    head_object: PointerProperty(
        type=bpy.types.Object,
        name="Head Motion",
        description="The empty carrying the removed head motion (the face is its Child Of)",
    )
    # Source sample k sits at scene frame key_frame_start + k * frame_step.
    key_frame_start: FloatProperty(name="First Key Frame")
    key_frame_end: FloatProperty(name="Last Key Frame")
    frame_step: FloatProperty(
        name="Frame Step", default=1.0, description="Scene frames per track sample (scene fps / track rate)"
    )
    collection: PointerProperty(type=bpy.types.Collection, name="Collection")

    # Feature points (step 2)
    snap: BoolProperty(
        name="Snap",
        default=False,
        update=_snap_update,
        description="Snap to vertices / nearest face while moving feature points "
        "(restores the scene's snapping when switched off)",
    )
    snap_applied: BoolProperty(options={"HIDDEN"})
    saved_use_snap: BoolProperty(options={"HIDDEN"})
    saved_snap_elements: StringProperty(options={"HIDDEN"})

    # Clusters (step 3): the inputs the panel edits ...
    cluster_method: EnumProperty(name="Method", items=METHOD_ITEMS, default=METHOD)
    cluster_falloff: EnumProperty(name="Falloff", items=FALLOFF_ITEMS, default=FALLOFF)
    cluster_mask_group: StringProperty(
        name="Mask", description="Only vertices in this vertex group are clustered (empty: the whole mesh)"
    )
    # ... and what the last build actually did.
    built_method: StringProperty(name="Built Method")
    built_falloff: StringProperty(name="Built Falloff")
    built_mask_group: StringProperty(name="Built Mask")
    n_groups: IntProperty(name="Groups", min=0)
    # What Build Clusters wrote into each group (JSON: a fingerprint per group): one that no longer matches
    # was painted, and the next Build Clusters keeps it unless told to replace painted groups.
    written_groups: StringProperty(options={"HIDDEN"})

    # Bake (step 4)
    n_keys: IntProperty(name="Shape Keys", min=0)
    bake_frame_start: FloatProperty(name="Bake Start")
    bake_frame_end: FloatProperty(name="Bake End")
    made_basis: BoolProperty(
        name="Made Basis", default=False, description="The add-on created the mesh's Basis shape key"
    )
    live: BoolProperty(
        name="Live",
        default=False,
        description="Re-bake what changed after each weight-paint stroke on the active group (and its mirror) "
        "and each edit of a marker curve. A background render opening the file re-bakes nothing",
        update=lambda self, _context: live.toggled(self.id_data),
    )
    live_status: StringProperty(name="Live Status", options={"HIDDEN"})

    # The face's parts (step 3): its mesh islands, as found and as the user set them.
    parts: CollectionProperty(type=FACELBS_PG_part, name="Parts")
    part_index: IntProperty(name="Part", default=0)

    # Takes (step 5): one action per baked take; the active one is the Key's active action.
    takes: CollectionProperty(type=FACELBS_PG_take, name="Takes")
    take_index: IntProperty(name="Take", default=0, description="The take selected in the list")
    # The user's own shape-key action, moved into an NLA track by the first bake (clear restores it).
    user_action: PointerProperty(type=bpy.types.Action, name="Your Action", options={"HIDDEN"})
    user_slot: StringProperty(options={"HIDDEN"})
    user_track: StringProperty(options={"HIDDEN"})
    user_blend: StringProperty(options={"HIDDEN"})


# What the last import used; the panel edits the neutral range and the gain before a re-bake.
add_properties(
    FACELBS_PG_settings,
    import_properties(
        ("align", "neutral_frame", "neutral_frame_end", "gain", "reduce_keys", "key_tolerance"),
        gain={"description": "All marker motion is multiplied by this at bake time"},
    ),
)

CLASSES = (FACELBS_PG_gap, FACELBS_PG_marker, FACELBS_PG_take, FACELBS_PG_part, FACELBS_PG_settings)
