"""The take: what one import is asked to do (options: ImportOptions, every option declared once) and
what it computes from a Track and the mesh arrays (plan)."""

from .options import ImportOptions

__all__ = ["ImportOptions"]
