"""OpenCV, imported when first needed: a missing cv2 is a FaceLBSError saying so, not an ImportError."""

from __future__ import annotations

from ...errors import FaceLBSError


def load_cv2():
    try:
        import cv2
    except ImportError as e:  # the extension bundles OpenCV; a bare checkout may lack it
        raise FaceLBSError(f"reading markers from video needs OpenCV (cv2), which cannot be imported: {e}") from None
    return cv2
