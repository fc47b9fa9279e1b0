"""Blender side of FaceLBS: registration of properties, operators, the panel, the File > Import
entry and the drag-and-drop file handler."""

from __future__ import annotations

import bpy

from . import clip, live, mapping_ui, operators, panel, props, video_ops

# Registered in this order, unregistered in reverse: property groups before
# the pointer that uses them, operators before the file handler and the panel
# that name them.
CLASSES = (
    props.CLASSES
    + operators.CLASSES
    + clip.CLASSES
    + video_ops.CLASSES
    + operators.FILE_HANDLERS
    + panel.CLASSES
    + mapping_ui.CLASSES
)  # its sub-panel after the main panel


def register() -> None:
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.Object.facelbs = bpy.props.PointerProperty(type=props.FACELBS_PG_settings)
    mapping_ui.register_properties()
    menu = bpy.types.TOPBAR_MT_file_import
    menu.remove(operators.menu_func_import)  # never listed twice
    menu.append(operators.menu_func_import)
    live.register()


def unregister() -> None:
    live.unregister()
    bpy.types.TOPBAR_MT_file_import.remove(operators.menu_func_import)
    mapping_ui.unregister_properties()
    if hasattr(bpy.types.Object, "facelbs"):
        del bpy.types.Object.facelbs
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
