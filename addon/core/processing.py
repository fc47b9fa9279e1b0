"""Moved to addon.core.capture.processing; this path is the same module, kept for one release."""

import sys

from .capture import processing as _moved

sys.modules[__name__] = _moved
