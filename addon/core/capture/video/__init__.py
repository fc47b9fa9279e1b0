"""Face markers from video: dots found in every frame, tracked, named. numpy + OpenCV (cv2), no bpy.

    track = extract_track("take.mp4", progress=callback)     # or load_track("take.mp4")

frames (video and image-sequence decoding) -> detect (the dots of one frame) -> tracking (marker
identities through the take) -> naming (M01, ... or a layout's names) -> extract (the Track).
"""

from __future__ import annotations

from ..media import IMAGE_EXTENSIONS, VIDEO_EXTENSIONS
from .detect import COLORS, Detections, DetectSettings, default_max_radius, detect_markers
from .extract import FORMAT, ExtractionCancelled, MarkerExtraction, extract_track
from .frames import image_sequence
from .naming import layout_points, match_layout, reading_order
from .tracking import track_detections

__all__ = [
    "FORMAT",
    "COLORS",
    "ExtractionCancelled",
    "DetectSettings",
    "Detections",
    "detect_markers",
    "default_max_radius",
    "MarkerExtraction",
    "extract_track",
    "track_detections",
    "reading_order",
    "layout_points",
    "match_layout",
    "image_sequence",
    "IMAGE_EXTENSIONS",
    "VIDEO_EXTENSIONS",
]
