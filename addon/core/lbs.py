"""Moved to addon.core.deform.lbs; this path is the same module, kept for one release."""

import sys

from .deform import lbs as _moved

sys.modules[__name__] = _moved
