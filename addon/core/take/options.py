"""Every import option, declared once: ``ImportOptions``.

Each field carries its type, default, allowed values, check and the words the UI shows
(``Option`` in the field's metadata). The operator's properties, the import dialog's sections,
the command line's flags and ``pipeline.import_track``'s keywords are all made from this table,
so a new option is one field here plus, where it needs one, a line in the code that uses it.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field, fields
from typing import Any

from ..errors import FaceLBSError

# ---------------------------------------------------------------- choices (identifier, label, description)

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


def _orientation_items() -> tuple:
    items = [("AUTO", "Auto", "Search every orientation (the 24 axis-aligned ones and principal axes)")]
    for up in ("Y", "Z", "X", "-Y", "-Z", "-X"):
        for fwd in ("Z", "-Z", "Y", "-Y", "X", "-X"):
            if fwd.lstrip("-") == up.lstrip("-"):
                continue
            items.append(
                (
                    f"{up}_UP_{fwd}_FORWARD",
                    f"{up} Up, {fwd} Forward",
                    f"The capture's {up} axis points up and its face looks along {fwd}",
                )
            )
    return tuple(items)


# The capture's axes, as 'Y_UP_Z_FORWARD' (align.parse_orientation) mapped onto the mesh's up and front.
ORIENTATION_ITEMS = _orientation_items()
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

# Identifiers -> what the core's functions take.
FILL_METHODS = {"PCHIP": "pchip", "CUBIC": "cubic", "LINEAR": "linear"}
FILTER_METHODS = {"BUTTERWORTH": "butterworth", "ONE_EURO": "one_euro"}
UNITS = {"FILE": None, "M": "m", "CM": "cm", "MM": "mm", "PX": "px", "UNKNOWN": "unknown"}
UP_AXES = {"FILE": None, "Y": "Y", "Z": "Z"}

# The import dialog's sections, in order: (identifier, title).
SECTIONS = (
    ("align", "Alignment"),
    ("retarget", "Retargeting"),
    ("gaps", "Gaps & Jitter"),
    ("timing", "Timing"),
    ("markers", "Markers"),
    ("keys", "Keyframes"),
)


@dataclass(frozen=True)
class Option:
    """How one import option looks and what it allows (a field's metadata in ImportOptions)."""

    label: str
    description: str
    section: str
    items: tuple = ()  # enum choices (identifier, label, description)
    min: float | None = None
    max: float | None = None
    soft_max: float | None = None
    text: str = ""  # shorter label in the dialog ('' = label)
    # The dialog shows it only when this other (bool or enum) option is on / not 'NONE'.
    active_if: str = ""
    cli: bool = True  # the command line gets a --flag for it
    what: str = ""  # how messages name it ('' = the label in lower case)
    nonnegative: bool = False  # refused below 0 (min and max are the UI's bounds)
    strict_items: bool = True  # only the items are allowed (False: a parser checks the value)


def _opt(default, **meta) -> Any:
    return field(default=default, metadata={"option": Option(**meta)})


@dataclass(frozen=True)
class ImportOptions:
    """What an import does with a track: alignment, retargeting, clean-up, timing and marker choice.

    The defaults are the operator's. ``ImportOptions.from_kwargs(**kw)`` checks every value and says
    what is wrong (FaceLBSError); ``replace(**kw)`` gives a checked copy.
    """

    # Alignment
    align: str = _opt(
        "AUTO",
        what="alignment",
        label="Align",
        description="How the track's coordinates map onto the face",
        section="align",
        items=ALIGN_ITEMS,
    )
    neutral_frame: int = _opt(
        0,
        what="neutral frame",
        label="Neutral Frame",
        section="align",
        min=0,
        cli=False,
        description="Index (from 0) of the imported sample where the face is at rest, "
        "counted after the frame range and resampling",
    )
    neutral_frame_end: int = _opt(
        -1,
        what="neutral range end",
        label="Neutral End",
        section="align",
        min=-1,
        cli=False,
        description="-1: the neutral pose is the Neutral Frame alone; else it is "
        "averaged over the samples Neutral Frame..Neutral End",
    )
    up_axis: str = _opt(
        "FILE",
        what="up axis",
        label="Capture Up",
        section="align",
        items=UP_AXIS_ITEMS,
        active_if="align",
        description="The capture's up axis (a preference for the automatic fit)",
    )
    orientation: str = _opt(
        "AUTO",
        strict_items=False,
        label="Orientation",
        section="align",
        items=ORIENTATION_ITEMS,
        active_if="align",
        description="The capture's axes (up and the direction its face looks along), instead of searching for them",
    )
    mesh_up: str = _opt(
        "AUTO",
        what="mesh up axis",
        label="Mesh Up",
        section="align",
        items=MESH_UP_ITEMS,
        active_if="align",
        description="The face mesh's up axis (it decides which way is left and up)",
    )
    # Retargeting (3D tracks)
    stabilize: bool = _opt(
        True,
        label="Stabilize Head",
        section="retarget",
        description="3D tracks: take the rigid head motion out of the markers (fitted per "
        "frame on the stable markers), so only the face's own motion deforms it",
    )
    stable_markers: str = _opt(
        "",
        label="Stable Markers",
        section="retarget",
        active_if="stabilize",
        description="Comma-separated markers that move rigidly with the skull "
        "(forehead, temples, nose bridge); empty: the most rigid set "
        "of the take is chosen",
    )
    head_motion: str = _opt(
        "NONE",
        label="Head Motion",
        section="retarget",
        items=HEAD_MOTION_ITEMS,
        active_if="stabilize",
        description="What becomes of the head motion the stabilization removed",
    )
    gain: float = _opt(
        1.0,
        nonnegative=True,
        label="Gain",
        section="retarget",
        min=0.0,
        soft_max=3.0,
        description="All marker motion is multiplied by this when baking (editable in the "
        "panel afterwards, as are per-marker gains)",
    )
    local_scale: bool = _opt(
        False,
        label="Local Proportions",
        section="retarget",
        description="Scale each marker's motion by how much bigger the character is around it than the actor",
    )
    # Gaps & jitter
    fill_gaps: bool = _opt(
        True,
        label="Fill Gaps",
        section="gaps",
        description="Interpolate short gaps inside the take; longer gaps and gaps at its "
        "ends stay gaps, where the bake holds the marker at rest",
    )
    max_gap: int = _opt(
        10,
        what="longest gap to fill",
        label="Max Gap",
        section="gaps",
        min=0,
        soft_max=120,
        active_if="fill_gaps",
        description="Longest gap to fill, in frames of the capture",
    )
    fill_method: str = _opt(
        "PCHIP",
        what="gap-fill method",
        label="Method",
        section="gaps",
        items=FILL_METHOD_ITEMS,
        active_if="fill_gaps",
        description="How gaps are filled",
    )
    filter_jitter: bool = _opt(
        False,
        label="Filter Jitter",
        section="gaps",
        description="Smooth high-frequency jitter without lag (after gap filling)",
    )
    cutoff_hz: float = _opt(
        10.0,
        what="jitter filter cutoff",
        label="Cutoff",
        section="gaps",
        min=0.01,
        soft_max=30.0,
        active_if="filter_jitter",
        description="Filter cutoff in Hz; must be below half the capture rate",
    )
    filter_method: str = _opt(
        "BUTTERWORTH",
        what="jitter filter",
        label="Filter",
        section="gaps",
        items=FILTER_METHOD_ITEMS,
        active_if="filter_jitter",
        description="The jitter filter",
    )
    # Timing
    rate_mode: str = _opt(
        "RESAMPLE",
        what="rate mode",
        label="Rate",
        section="timing",
        items=RATE_MODE_ITEMS,
        description="How the capture's rate maps onto the scene's frames",
    )
    frame_range_start: int = _opt(
        0,
        label="Start",
        text="Frames Start",
        section="timing",
        description="First frame to import, in the file's frame numbers (0: the take's first)",
    )
    frame_range_end: int = _opt(
        0,
        label="End",
        section="timing",
        description="Last frame to import, in the file's frame numbers (0: the take's last)",
    )
    frame_offset: int = _opt(
        0,
        what="frame offset",
        label="Frame Offset",
        section="timing",
        description="Scene frames added to the scene's start frame for the first sample",
    )
    # Markers
    take_name: str = _opt(
        "",
        label="Take Name",
        section="markers",
        cli=False,
        description="Names the take and its baked action FaceLBS.<take> (empty: the file name without extension)",
    )
    markers: str = _opt(
        "",
        label="Markers",
        section="markers",
        description="Comma-separated names of the markers to import (empty: all)",
    )
    strip_prefixes: bool = _opt(
        True,
        label="Strip Prefixes",
        section="markers",
        description="'Subject:Marker' becomes 'Marker' (as long as names stay unique)",
    )
    include_unlabeled: bool = _opt(
        False,
        label="Include Unlabeled",
        section="markers",
        description="OptiTrack Motive CSV and TRC: also import the unlabelled "
        "markers (Motive's 'Unlabeled', TRC's columns past the "
        "named markers)",
    )
    units: str = _opt(
        "FILE",
        what="units",
        label="Units",
        section="markers",
        items=UNITS_ITEMS,
        description="Units of the coordinates (a label; the values are not scaled)",
    )

    # Keyframes
    reduce_keys: bool = _opt(
        True,
        label="Reduce Keys",
        section="keys",
        description="Key the marker curves (and the bake's shape-key curves) only where a line between keys "
        "would stray more than the tolerance from the samples; rests near 0 become exactly 0",
    )
    key_tolerance: float = _opt(
        0.05,
        nonnegative=True,
        what="key tolerance",
        label="Tolerance %",
        section="keys",
        min=0.0,
        soft_max=1.0,
        active_if="reduce_keys",
        description="The largest change reducing the keys may make, along any axis, in per cent of the "
        "face's size (the diagonal of its bounding box)",
    )

    def __post_init__(self):
        for f in fields(self):
            object.__setattr__(self, f.name, _checked(f, getattr(self, f.name)))
        if self.neutral_frame_end >= 0 and self.neutral_frame_end < self.neutral_frame:
            raise FaceLBSError(f"the neutral range {self.neutral_frame}-{self.neutral_frame_end} ends before it starts")
        if self.orientation != "AUTO":
            # Checked by the parser that uses it, so its message names what is wrong.
            from ..retarget.align import axis_frame, parse_orientation

            parse_orientation(self.orientation, axis_frame("Z", "-Y"))

    @classmethod
    def from_kwargs(cls, **kwargs) -> ImportOptions:
        """Options from keywords; ``frame_range=(start, end)`` (None: open) is taken too."""
        kw = dict(kwargs)
        if "frame_range" in kw:
            start, end = kw.pop("frame_range") or (None, None)
            kw["frame_range_start"] = 0 if start is None else start
            kw["frame_range_end"] = 0 if end is None else end
        unknown = [k for k in kw if k not in OPTION_NAMES]
        if unknown:
            raise TypeError(f"unknown import option {unknown[0]!r}")
        return cls(**kw)

    def replace(self, **kwargs) -> ImportOptions:
        """A checked copy with these options changed (frame_range too)."""
        return ImportOptions.from_kwargs(**{**self.as_dict(), **kwargs})

    def as_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @property
    def frame_range(self):
        """(start, end) in the file's frame numbers for processing.select_frames, None: the whole take."""
        start = self.frame_range_start or None
        end = self.frame_range_end or None
        return None if start is None and end is None else (start, end)


def option_fields() -> tuple:
    """(field, Option) of every import option, in declaration order."""
    return tuple((f, f.metadata["option"]) for f in fields(ImportOptions))


OPTION_NAMES = tuple(f.name for f in fields(ImportOptions))


def _checked(f, value):
    opt: Option = f.metadata["option"]
    what = opt.what or opt.label.lower()
    kind = type(f.default)
    if kind is bool:
        if not isinstance(value, bool):
            # Blender and argparse hand over ints for bools; anything else is a mistake.
            if value in (0, 1) and not isinstance(value, float):
                return bool(value)
            raise FaceLBSError(f"the option {f.name} ({what}) is on or off, not {value!r}")
        return value
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, numbers.Integral):
            raise FaceLBSError(f"the {what} must be a whole number, not {value!r}")
        value = int(value)
    elif kind is float:
        try:
            value = float(value)
        except (TypeError, ValueError):
            raise FaceLBSError(f"the {what} must be a number, not {value!r}") from None
        if not math.isfinite(value):
            raise FaceLBSError(f"the {what} must be a finite number, not {value:g}")
    elif kind is str:
        if value is None:
            value = ""
        if not isinstance(value, str):
            raise FaceLBSError(f"the {what} must be text, not {value!r}")
        if opt.items and opt.strict_items:
            allowed = [i[0] for i in opt.items]
            if value not in allowed:
                raise FaceLBSError(f"unknown {what} {value!r}; expected one of {', '.join(allowed)}")
    if opt.nonnegative and value < 0:
        raise FaceLBSError(f"the {what} must be a number >= 0, not {value:g}")
    return value
