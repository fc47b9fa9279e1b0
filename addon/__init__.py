"""FaceLBS: marker-driven facial animation by linear blend skinning of translations.

The Blender side is imported lazily so that ``import addon.core`` works in plain
Python (tests, the CLI's pure parts, pipelines without bpy).
"""


def register() -> None:
    from . import blender

    blender.register()


def unregister() -> None:
    from . import blender

    blender.unregister()
