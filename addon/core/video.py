"""Moved to addon.core.capture.video; this path is the same module, kept for one release."""

import sys

from .capture import video as _moved

sys.modules[__name__] = _moved
