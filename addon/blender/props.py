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

FALLOFF_ITEMS = (
    ("PAPER_AXIS", "Paper (per axis)", "w_a = 1 - n_a / n_max,a on each axis: groups FP.<marker>.X/.Y/.Z"),
    ("LINEAR", "Linear", "w = 1 - |v - c| / max |v - c| on all axes: one group FP.<marker>"),
    (
        "SMOOTH",
        "Smooth",
        "Seam-free weights over the surface, 1 at the marker's own feature point: one group FP.<marker>",
    ),
)
METHOD_ITEMS = (
    ("EUCLIDEAN", "Euclidean", "Each vertex joins the cluster of its nearest feature point"),
    (
        "GEODESIC",
        "Geodesic",
        "Nearest feature point over the surface: parts not connected to it (eyes, teeth, the other lip) get nothing",
    ),
)
ALIGN_ITEMS = (
    (
        "AUTO",
        "Auto",
        "3D tracks: fit the neutral markers onto the face surface (units, axes, scale, position found "
        "automatically, marker names keep left/right and up/down right); feature points are the closest "
        "surface points",
    ),
    ("NONE", "None", "Track coordinates are the face object's local coordinates"),
)
HEAD_MOTION_ITEMS = (
    ("NONE", "None", "Drop the head motion the stabilization removed: the face stays where it is"),
    (
        "EMPTY",
        "Empty",
        "Key the removed head motion onto an empty '<face>.HEAD' and make the face its Child Of "
        "(inverse set, so the rest pose is unchanged): the head turns like the actor's",
    ),
)
UP_AXIS_ITEMS = (
    ("FILE", "From File", "The up axis the file states (none: found by the fit)"),
    ("Y", "Y", "The capture's Y axis points to the top of the head"),
    ("Z", "Z", "The capture's Z axis points to the top of the head"),
)
MESH_UP_ITEMS = (
    ("AUTO", "Auto", "Try Blender's Z up (face looking along -Y), then Y up (face looking along +Z)"),
    ("Z", "Z", "The face mesh is Z up, looking along -Y (Blender's front view)"),
    ("Y", "Y", "The face mesh is Y up, looking along +Z (imported without axis conversion)"),
)


def _orientation_items():
    items = [("AUTO", "Auto", "Search every orientation (the 24 axis-aligned ones and principal axes)")]
    for up in ("Y", "Z", "X", "-Y", "-Z", "-X"):
        for fwd in ("Z", "-Z", "Y", "-Y", "X", "-X"):
            if fwd.lstrip("-") == up.lstrip("-"):
                continue
            ident = f"{up}_UP_{fwd}_FORWARD"
            items.append(
                (ident, f"{up} Up, {fwd} Forward", f"The capture's {up} axis points up and its face looks along {fwd}")
            )
    return tuple(items)


# The capture's axes, as 'Y_UP_Z_FORWARD' (align.parse_orientation) mapped onto the mesh's up and front.
ORIENTATION_ITEMS = _orientation_items()
# Import options (the identifiers are what pipeline.import_track takes).
RATE_MODE_ITEMS = (
    (
        "RESAMPLE",
        "Resample to Scene",
        "Resample the capture to the scene's frame rate: one key per scene frame (a faster capture is "
        "low-passed first so it does not alias)",
    ),
    (
        "TIME",
        "Keep Samples",
        "Keep every captured sample and place it by time: sample k on scene frame start + k * scene fps / "
        "capture rate (fractional frames when the rates differ)",
    ),
    ("SET_SCENE", "Set Scene Rate", "Change the scene's frame rate to the capture's and key one sample per frame"),
)
FILL_METHOD_ITEMS = (
    ("PCHIP", "PCHIP", "Shape-preserving cubic: smooth, never overshoots the samples around the gap"),
    ("CUBIC", "Cubic Spline", "Cubic spline: smoothest on smooth motion, can overshoot next to a sudden move"),
    ("LINEAR", "Linear", "Straight line across the gap"),
)
FILTER_METHOD_ITEMS = (
    ("BUTTERWORTH", "Butterworth", "Zero-phase Butterworth low-pass at the cutoff (no lag)"),
    ("ONE_EURO", "One Euro", "1\u20ac filter run forward and backward (cutoff = its minimum cutoff)"),
)
UNITS_ITEMS = (
    ("FILE", "From File", "The units the file states"),
    ("M", "Meters", ""),
    ("CM", "Centimeters", ""),
    ("MM", "Millimeters", ""),
    ("PX", "Pixels", ""),
    ("UNKNOWN", "Unknown", ""),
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
    """A baked take: its own action on the face's Key (see pipeline's "Takes")."""

    # ``name`` (built in) is the take name.
    action: PointerProperty(
        type=bpy.types.Action, name="Action", description="The take's action FaceLBS.<take> (one slot for the Key)"
    )
    frame_start: FloatProperty(name="Start", description="First baked frame")
    frame_end: FloatProperty(name="End", description="Last baked frame")
    n_markers: IntProperty(name="Markers", min=0, description="Markers of the take when it was baked")
    n_keys: IntProperty(name="Shape Keys", min=0, description="Shape keys the take animates")


def _snap_update(self, context):
    # Imported lazily: pipeline imports this module.
    from . import pipeline

    scene = context.scene if context is not None else bpy.context.scene
    pipeline.set_snapping(scene, self, self.snap)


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
    align: EnumProperty(name="Align", items=ALIGN_ITEMS, default="AUTO")
    neutral_frame: IntProperty(
        name="Neutral Frame",
        min=0,
        description="Index (from 0) of the imported sample where the face is at rest "
        "(counted after frame range and resampling)",
    )
    neutral_frame_end: IntProperty(
        name="Neutral End",
        default=-1,
        min=-1,
        description="-1: the neutral pose is the Neutral Frame; else the last sample "
        "of the range [Neutral Frame, Neutral End] it is averaged over",
    )
    gain: FloatProperty(
        name="Gain",
        default=1.0,
        min=0.0,
        soft_max=3.0,
        description="All marker motion is multiplied by this at bake time",
    )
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
    cluster_method: EnumProperty(name="Method", items=METHOD_ITEMS, default="EUCLIDEAN")
    cluster_falloff: EnumProperty(name="Falloff", items=FALLOFF_ITEMS, default="PAPER_AXIS")
    cluster_mask_group: StringProperty(
        name="Mask", description="Only vertices in this vertex group are clustered (empty: the whole mesh)"
    )
    # ... and what the last build actually did.
    built_method: StringProperty(name="Built Method")
    built_falloff: StringProperty(name="Built Falloff")
    built_mask_group: StringProperty(name="Built Mask")
    n_groups: IntProperty(name="Groups", min=0)

    # Bake (step 4)
    n_keys: IntProperty(name="Shape Keys", min=0)
    bake_frame_start: FloatProperty(name="Bake Start")
    bake_frame_end: FloatProperty(name="Bake End")
    made_basis: BoolProperty(
        name="Made Basis", default=False, description="The add-on created the mesh's Basis shape key"
    )

    # Takes (step 5): one action per baked take; the active one is the Key's active action.
    takes: CollectionProperty(type=FACELBS_PG_take, name="Takes")
    take_index: IntProperty(name="Take", default=0, description="The take selected in the list")
    # The user's own shape-key action, moved into an NLA track by the first bake (clear restores it).
    user_action: PointerProperty(type=bpy.types.Action, name="Your Action", options={"HIDDEN"})
    user_slot: StringProperty(options={"HIDDEN"})
    user_track: StringProperty(options={"HIDDEN"})
    user_blend: StringProperty(options={"HIDDEN"})


CLASSES = (FACELBS_PG_gap, FACELBS_PG_marker, FACELBS_PG_take, FACELBS_PG_settings)
