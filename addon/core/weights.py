"""Moved to addon.core.deform.weights; this path is the same module, kept for one release."""

import sys

from .deform import weights as _moved

sys.modules[__name__] = _moved
