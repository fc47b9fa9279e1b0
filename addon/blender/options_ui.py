"""The import options in Blender, made from their one declaration (core.take.ImportOptions): the
operator's properties, the import dialog's sections, and the ImportOptions an operator's values make."""

from __future__ import annotations

import bpy

from ..core.take.options import SECTIONS, ImportOptions, option_fields


def _property(f, opt, **overrides):
    kw = {"name": opt.label, "description": opt.description, "default": f.default}
    kind = type(f.default)
    if opt.items:
        kw["items"] = opt.items
        make = bpy.props.EnumProperty
    elif kind is bool:
        make = bpy.props.BoolProperty
    elif kind is int:
        make = bpy.props.IntProperty
    elif kind is float:
        make = bpy.props.FloatProperty
    else:
        make = bpy.props.StringProperty
    if kind in (int, float) and not opt.items:
        for key in ("min", "max", "soft_max"):
            if getattr(opt, key) is not None:
                kw[key] = getattr(opt, key)
    kw.update(overrides)
    return make(**kw)


def import_properties(names=None, **overrides) -> dict:
    """name -> bpy.props property of each import option (all, or ``names``); overrides: name -> dict."""
    out = {}
    for f, opt in option_fields():
        if names is None or f.name in names:
            out[f.name] = _property(f, opt, **overrides.get(f.name, {}))
    return out


def add_properties(cls, props: dict) -> type:
    """Give an operator or property group class these properties (before it is registered)."""
    ann = cls.__dict__.get("__annotations__")
    if ann is None:
        ann = {}
        cls.__annotations__ = ann
    ann.update(props)
    return cls


def _value(v):
    # A FloatProperty holds float32: 0.05 comes back as 0.0500000007; its 7 digits are the value.
    return float(f"{v:.7g}") if isinstance(v, float) else v


def options_of(op) -> ImportOptions:
    """The ImportOptions an operator's (or property group's) import properties hold."""
    return ImportOptions(**{f.name: _value(getattr(op, f.name)) for f, _opt in option_fields() if hasattr(op, f.name)})


def _active(op, opt) -> bool:
    if not opt.active_if:
        return True
    v = getattr(op, opt.active_if)
    return v != "NONE" if isinstance(v, str) else bool(v)


def draw_section(op, layout, section) -> None:
    """One section of the import dialog: each option of it, dimmed while the option it follows is off."""
    col = layout.column()
    for f, opt in option_fields():
        if opt.section != section:
            continue
        row = col.row()
        row.active = _active(op, opt)
        row.prop(op, f.name, text=opt.text or opt.label)


def draw_import_options(op, layout) -> None:
    """The import dialog (and the file browser's side bar): the sections of ImportOptions, in order."""
    layout.use_property_split = True
    layout.use_property_decorate = False
    for idname, title in SECTIONS:
        header, body = layout.panel(f"FACELBS_import_{idname}", default_closed=False)
        header.label(text=title)
        if body is not None:
            draw_section(op, body, idname)
