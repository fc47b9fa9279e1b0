"""Marker -> feature point name mappings: JSON files, presets, applying and guessing them. Pure Python.

A capture names its markers its own way ('Leyebrow_Inside'); the face's
feature points have the layout's names ('Brow_L_In'). A mapping file says which
is which:

    {"format": "facelbs-mapping", "version": 1, "name": "AnimFace 41",
     "mapping": {"Leyebrow_Inside": "Brow_L_In", ...},
     "layout": ["ForeHead_L", ...],          # optional: every target name of the layout
     "stable": ["ForeHead_M", ...]}          # optional: targets that move only with the skull

``stable`` and ``layout`` are target (feature point) names, so one preset
serves every capture naming of the same layout; ``stable_markers`` turns them
into the track's marker names. Presets ship in ``presets/`` next to this file.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

from ..errors import FaceLBSError
from .names import match_names

__all__ = [
    "FORMAT",
    "VERSION",
    "PRESETS_DIR",
    "load_mapping",
    "save_mapping",
    "apply_mapping",
    "auto_mapping",
    "stable_markers",
    "list_presets",
    "preset_path",
    "load_preset",
    "mapping_of",
]

FORMAT = "facelbs-mapping"
VERSION = 1
PRESETS_DIR = Path(__file__).resolve().with_name("presets")

_KEYS = ("format", "version", "name", "mapping", "layout", "stable")
_REQUIRED = ("format", "version", "mapping")


def _line_of(text: str, key: str):
    """Line and column (1-based) where ``"key":`` first appears in the file, or (None, None)."""
    if text is None:
        return None, None
    m = re.search(re.escape(json.dumps(key)) + r"\s*:", text)
    if m is None:
        m = re.search(re.escape(json.dumps(key)), text)
    if m is None:
        return None, None
    line = text.count("\n", 0, m.start()) + 1
    col = m.start() - (text.rfind("\n", 0, m.start()) + 1) + 1
    return line, col


def _err(msg, path, text=None, key=None, marker=None):
    line, col = _line_of(text, key) if key is not None else (None, None)
    return FaceLBSError(msg, path=path, line=line, column=col, marker=marker)


def _pairs_no_duplicates(path, text):
    def hook(pairs):
        seen = set()
        for k, _v in pairs:
            if k in seen:
                # The second occurrence is the one JSON would silently keep.
                line, col = None, None
                if text is not None:
                    hits = [m.start() for m in re.finditer(re.escape(json.dumps(k)) + r"\s*:", text)]
                    if len(hits) > 1:
                        pos = hits[1]
                        line = text.count("\n", 0, pos) + 1
                        col = pos - (text.rfind("\n", 0, pos) + 1) + 1
                raise FaceLBSError(f"the key {k!r} appears twice", path=path, line=line, column=col)
            seen.add(k)
        return dict(pairs)

    return hook


def _names_list(value, what, path, text, key):
    if not isinstance(value, list) or not all(isinstance(n, str) and n.strip() for n in value):
        raise _err(f"{what!r} must be a list of non-empty names", path, text, key)
    dup = [n for i, n in enumerate(value) if n in value[:i]]
    if dup:
        raise _err(f"{what!r} lists {dup[0]!r} twice", path, text, key)
    return list(value)


def _validate(doc, path=None, text=None) -> dict:
    """The document checked and normalized (a new dict); FaceLBSError saying what and where otherwise."""
    _check_header(doc, path, text)
    name = doc.get("name", "")
    if not isinstance(name, str):
        raise _err(f"'name' must be text, got {name!r}", path, text, "name")
    m = doc["mapping"]
    targets = _check_pairs(m, path, text)
    out = {"format": FORMAT, "version": VERSION, "name": name, "mapping": dict(m)}
    _check_lists(doc, out, targets, path, text)
    return out


def _check_header(doc, path, text) -> None:
    """The document is an object with known keys, the required ones, and a format and version this reads."""
    if not isinstance(doc, dict):
        raise FaceLBSError(
            f"a mapping file holds one JSON object, not a {type(doc).__name__}",
            path=path,
            line=1 if text is not None else None,
        )
    unknown = [k for k in doc if k not in _KEYS]
    if unknown:
        import difflib

        near = difflib.get_close_matches(unknown[0], _KEYS, n=1)
        hint = f" (did you mean {near[0]!r}?)" if near else f"; known keys: {', '.join(_KEYS)}"
        raise _err(f"unknown key {unknown[0]!r}{hint}", path, text, unknown[0])
    for k in _REQUIRED:
        if k not in doc:
            raise FaceLBSError(f"the key {k!r} is missing; a FaceLBS mapping has {', '.join(_REQUIRED)}", path=path)
    if doc["format"] != FORMAT:
        raise _err(
            f"'format' is {doc['format']!r}, not {FORMAT!r}: this is not a FaceLBS mapping file", path, text, "format"
        )
    ver = doc["version"]
    if isinstance(ver, bool) or not isinstance(ver, int):
        raise _err(f"'version' must be a whole number, got {ver!r}", path, text, "version")
    if ver > VERSION:
        raise _err(
            f"mapping format version {ver} is newer than this FaceLBS reads ({VERSION}); update the add-on",
            path,
            text,
            "version",
        )
    if ver < 1:
        raise _err(f"'version' must be 1 or more, got {ver}", path, text, "version")


def _check_pairs(m, path, text) -> dict:
    """feature point -> marker of a checked 'mapping' object: names non-empty, each feature point taken once."""
    if not isinstance(m, dict):
        raise _err(
            f"'mapping' must be an object of marker -> feature point names, not a {type(m).__name__}",
            path,
            text,
            "mapping",
        )
    targets = {}
    for marker, target in m.items():
        if not marker.strip():
            raise _err("a marker name in 'mapping' is empty", path, text, marker)
        if not isinstance(target, str) or not target.strip():
            raise _err(
                f"the feature point name must be non-empty text, got {target!r}", path, text, marker, marker=marker
            )
        if target in targets:
            raise _err(
                f"markers {targets[target]!r} and {marker!r} both map to {target!r}; "
                "one feature point takes one marker",
                path,
                text,
                marker,
                marker=marker,
            )
        targets[target] = marker
    return targets


def _check_lists(doc, out, targets, path, text) -> None:
    """'layout' and 'stable' checked against the mapping and each other, copied into ``out``."""
    if "layout" in doc:
        out["layout"] = _names_list(doc["layout"], "layout", path, text, "layout")
        outside = [t for t in targets if t not in set(out["layout"])]
        if outside:
            raise _err(
                f"maps to {outside[0]!r}, which is not in the file's 'layout'",
                path,
                text,
                targets[outside[0]],
                marker=targets[outside[0]],
            )
    if "stable" in doc:
        out["stable"] = _names_list(doc["stable"], "stable", path, text, "stable")
        pool = set(out.get("layout", targets))
        outside = [t for t in out["stable"] if t not in pool]
        if outside:
            where = "'layout'" if "layout" in out else "the mapping's feature point names"
            raise _err(f"stable name {outside[0]!r} is not in {where}", path, text, "stable")


def load_mapping(path) -> dict:
    """Read and check a mapping file: a dict with format, version, name, mapping (and layout, stable if given).

    Any problem raises FaceLBSError naming the file and, where it can, the line
    and column (JSON syntax errors exactly; other errors at the key concerned).
    """
    path = os.fspath(path)
    try:
        with open(path, "rb") as fh:
            raw = fh.read()
    except FileNotFoundError:
        raise FaceLBSError("no such mapping file", path=path) from None
    except IsADirectoryError:
        raise FaceLBSError("this is a folder, not a mapping file", path=path) from None
    except OSError as e:
        raise FaceLBSError(f"cannot read the mapping file: {e.strerror or e}", path=path) from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        line = raw.count(b"\n", 0, e.start) + 1
        raise FaceLBSError(f"not UTF-8 text (byte {raw[e.start]:#04x})", path=path, line=line) from None
    if not text.strip():
        raise FaceLBSError("the mapping file is empty", path=path)
    try:
        doc = json.loads(text, object_pairs_hook=_pairs_no_duplicates(path, text))
    except json.JSONDecodeError as e:
        raise FaceLBSError(f"not valid JSON: {e.msg}", path=path, line=e.lineno, column=e.colno) from None
    return _validate(doc, path, text)


def mapping_of(mapping) -> dict:
    """The marker -> feature point dict of a mapping document, or ``mapping`` itself if it is a plain dict."""
    if isinstance(mapping, dict) and mapping.get("format") == FORMAT and isinstance(mapping.get("mapping"), dict):
        return mapping["mapping"]
    if not isinstance(mapping, dict):
        raise FaceLBSError(f"a mapping is a dict of marker -> feature point names, not a {type(mapping).__name__}")
    return mapping


def save_mapping(mapping, path, *, name=None, layout=None, stable=None) -> str:
    """Write a mapping file. ``mapping``: a document (as load_mapping gives) or a plain marker -> name dict.

    name/layout/stable override or add those entries. The document is checked
    first (same rules as load_mapping), so a saved file always loads.
    """
    if isinstance(mapping, dict) and mapping.get("format") == FORMAT:
        doc = dict(mapping)
    else:
        doc = {"format": FORMAT, "version": VERSION, "name": "", "mapping": dict(mapping_of(mapping))}
    if name is not None:
        doc["name"] = name
    if layout is not None:
        doc["layout"] = list(layout)
    if stable is not None:
        doc["stable"] = list(stable)
    if any(not isinstance(k, str) for k in doc["mapping"]):
        raise FaceLBSError("marker names in a mapping must be text")
    doc = _validate(doc)
    path = os.fspath(path)
    text = json.dumps(doc, indent=2, ensure_ascii=False) + "\n"
    tmp = path + ".tmp"
    try:
        with open(tmp, "w", encoding="utf-8", newline="\n") as fh:
            fh.write(text)
        # Replace in one step: an interrupted save never leaves half a file.
        os.replace(tmp, path)
    except OSError as e:
        try:
            os.remove(tmp)
        except OSError:
            pass
        raise FaceLBSError(f"cannot write the mapping file: {e.strerror or e}", path=path) from None
    return path


def _base(name: str) -> str:
    return str(name).rsplit(":", 1)[-1]


def apply_mapping(track_names, mapping) -> list:
    """The feature point name of each track marker (None where the mapping has none), in track order.

    A marker is looked up by its exact name, then without a 'Subject:' prefix.
    Two markers landing on one feature point raise FaceLBSError.
    """
    m = mapping_of(mapping)
    by_base = {}
    for k in m:
        by_base.setdefault(_base(k), []).append(k)
    out = []
    owner = {}
    for n in track_names:
        if n in m:
            t = m[n]
        else:
            keys = by_base.get(_base(n), [])
            t = m[keys[0]] if len(keys) == 1 else None
        if t is not None:
            if t in owner:
                raise FaceLBSError(f"markers {owner[t]!r} and {n!r} both map to feature point {t!r}", marker=n)
            owner[t] = n
        out.append(t)
    return out


def auto_mapping(track_names, target_names, base=None) -> dict:
    """A marker -> target guess: ``base`` (a mapping) first, then confident name matches for the rest.

    Name matching is names.match_names (case, separators, 'Subject:'
    prefixes, where the side is written and word order are ignored; only
    unambiguous one-to-one pairs). Markers that match nothing are left out.
    """
    names = list(track_names)
    targets = list(target_names)
    result = {}
    if base is not None:
        for n, t in zip(names, apply_mapping(names, base)):
            if t is not None and t in set(targets):
                result[n] = t
    taken = set(result.values())
    rest = [n for n in names if n not in result]
    free = [t for t in targets if t not in taken]
    result.update(match_names(rest, free))
    return {n: result[n] for n in names if n in result}


def stable_markers(track_names, mapping) -> list:
    """Track marker names whose feature point is listed as stable in the mapping document (track order)."""
    stable = set(mapping.get("stable", ())) if isinstance(mapping, dict) else set()
    return [n for n, t in zip(track_names, apply_mapping(track_names, mapping)) if t in stable]


def list_presets() -> list:
    """Names of the shipped presets (file names without .json), sorted."""
    if not PRESETS_DIR.is_dir():
        return []
    return sorted(p.stem for p in PRESETS_DIR.glob("*.json"))


def preset_path(name: str) -> Path:
    """The file of a shipped preset; FaceLBSError listing the presets if there is none by that name."""
    stem = str(name)[:-5] if str(name).endswith(".json") else str(name)
    p = PRESETS_DIR / f"{stem}.json"
    if os.sep in stem or "/" in stem or not p.is_file():
        raise FaceLBSError(f"no mapping preset {name!r}; presets: {', '.join(list_presets()) or 'none'}")
    return p


def load_preset(name: str) -> dict:
    return load_mapping(preset_path(name))
