"""Moved to addon.core.capture.sample; this path is the same module, kept for one release."""

import sys

from .capture import sample as _moved

sys.modules[__name__] = _moved
