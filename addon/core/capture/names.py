"""Marker names: selecting, renaming and un-prefixing markers, and matching names between namings."""

from __future__ import annotations

import difflib
import re

import numpy as np

from ..errors import FaceLBSError
from .track import Track
from .trackops import derive


def _suggest(name: str, names) -> str:
    """' (did you mean ...?)' from difflib, comparing case-insensitively and without prefixes."""
    keys = {}
    for n in names:
        keys.setdefault(str(n).lower(), n)
        keys.setdefault(str(n).rsplit(":", 1)[-1].lower(), n)
    close = difflib.get_close_matches(str(name).lower(), list(keys), n=6, cutoff=0.6)
    hits = list(dict.fromkeys(keys[c] for c in close))[:3]
    return f" (did you mean {', '.join(repr(h) for h in hits)}?)" if hits else ""


def unknown_names(names: list, available, what="marker") -> FaceLBSError:
    """The error for names not in ``available``, each with its nearest match suggested."""
    parts = [f"{n!r}{_suggest(n, available)}" for n in names]
    s = "s" if len(names) > 1 else ""
    shown = ", ".join(list(available)[:12]) + (", ..." if len(available) > 12 else "")
    return FaceLBSError(f"unknown {what}{s} {'; '.join(parts)}; the track has: {shown}")


def select_markers(track: Track, names=None, exclude=None) -> Track:
    """Only the markers ``names`` (in that order; None: all), minus ``exclude``.

    Unknown names raise FaceLBSError with close matches; so does a selection
    that leaves no markers.
    """
    names = list(track.names) if names is None else [names] if isinstance(names, str) else list(names)
    exclude = [] if exclude is None else [exclude] if isinstance(exclude, str) else list(exclude)
    have = set(track.names)
    bad = [n for n in dict.fromkeys(names + exclude) if n not in have]
    if bad:
        raise unknown_names(bad, track.names)
    drop = set(exclude)
    keep = [n for n in dict.fromkeys(names) if n not in drop]
    if not keep:
        raise FaceLBSError("the marker selection leaves no markers", path=track.source or None)
    if keep == list(track.names):
        return derive(track)
    idx = [track.names.index(n) for n in keep]
    out = derive(track, positions=np.array(track.positions[:, idx], copy=True), names=keep)
    out.warnings.append(f"kept {len(keep)} of {track.n_markers} markers")
    return out


def strip_prefixes(names) -> list:
    """Names without their 'Subject:' prefixes, as long as they stay unique.

    'Subject:LBrow' -> 'LBrow'. Where two names would become the same, those
    keep as many ':' parts as it takes to tell them apart ('Body1:Marker1',
    'Body2:Marker1'); a name without a prefix keeps its spot.
    """
    parts = [str(n).split(":") for n in names]
    level = [1] * len(parts)

    def label(i):
        return ":".join(parts[i][-level[i] :])

    while True:
        seen = {}
        for i in range(len(parts)):
            seen.setdefault(label(i), []).append(i)
        grow = [i for group in seen.values() if len(group) > 1 for i in group if level[i] < len(parts[i])]
        if not grow:
            return [label(i) for i in range(len(parts))]
        for i in grow:
            level[i] += 1


def strip_subject_prefixes(track: Track) -> Track:
    """The track with ``strip_prefixes`` applied to its marker names."""
    new = strip_prefixes(track.names)
    out = derive(track, names=new)
    changed = [(a, b) for a, b in zip(track.names, new) if a != b]
    if changed:
        kept = sum(1 for a, b in zip(track.names, new) if ":" in b)
        out.warnings.append(
            f"removed name prefixes from {len(changed)} markers (e.g. {changed[0][0]!r} -> "
            f"{changed[0][1]!r})" + (f"; {kept} kept a prefix to stay unique" if kept else "")
        )
    return out


def rename_markers(track: Track, mapping: dict) -> Track:
    """Markers renamed by ``mapping`` (old -> new); names not in it stay.

    Unknown old names, empty new names and renames that would give two
    markers the same name raise FaceLBSError.
    """
    bad = [k for k in mapping if k not in set(track.names)]
    if bad:
        raise unknown_names(bad, track.names)
    new = [str(mapping.get(n, n)) for n in track.names]
    empty = [k for k, v in mapping.items() if not str(v).strip()]
    if empty:
        raise FaceLBSError(f"empty new name for marker {empty[0]!r}")
    dup = sorted({n for n in new if new.count(n) > 1})
    if dup:
        who = [f"{o!r}" for o, n in zip(track.names, new) if n == dup[0]]
        raise FaceLBSError(f"renaming would give {len(who)} markers the name {dup[0]!r}: {', '.join(who)}")
    out = derive(track, names=new)
    n = sum(1 for a, b in zip(track.names, new) if a != b)
    if n:
        out.warnings.append(f"renamed {n} markers")
    return out


_SEP = re.compile(r"[_\-\s.]+")
_WORD = re.compile(r"[A-Z]+(?![a-z])|[A-Z]?[a-z]+|\d+")
_SIDES = {"l": "L", "left": "L", "r": "R", "right": "R"}


def _tokens(name: str):
    """(sides, words): the name without its prefix, split at separators and camelCase humps."""
    base = str(name).rsplit(":", 1)[-1]
    words = [w.lower() for chunk in _SEP.split(base) for w in _WORD.findall(chunk)]
    sides = tuple(sorted({_SIDES[w] for w in words if w in _SIDES}))
    return sides, [w for w in words if w not in _SIDES]


def _keys(name: str):
    """Ever looser keys for one name; a match at an earlier key is more certain."""
    sides, words = _tokens(name)
    base = str(name).rsplit(":", 1)[-1]
    return (
        str(name),
        _SEP.sub("", base).lower(),  # case, prefix and separators ignored
        (sides, "".join(words)),  # side written anywhere: LBrow_Out ~ Brow_L_Out
        (sides, tuple(sorted(words))),  # word order ignored: Lip_Upper_L ~ L_Upper_Lip
    )


def match_names(source_names, target_names) -> dict:
    """Confident source -> target name matches, one to one.

    Names are compared at ever looser levels: exactly; ignoring case, the
    'Subject:' prefix and the separators '_', '-', ' ', '.'; with the side
    (L/R/Left/Right, also as a leading capital 'LBrow') taken out wherever it
    is written; finally ignoring word order. A pair matches only when, at the
    first level that links them, no other source or target name (matched or
    not) shares the key; names left unmatched are not in the result. 'Subject:LBrow_Out' matches 'Brow_L_Out';
    'Brow_Out' never matches 'Brow_L_Out' (the side must agree).
    """
    src = list(dict.fromkeys(source_names))
    tgt = list(dict.fromkeys(target_names))
    skeys = {s: _keys(s) for s in src}
    tkeys = {t: _keys(t) for t in tgt}
    result = {}
    used = set()
    for level in range(4):
        # Keys are counted over ALL names, matched or not: if 'Jaw' took 'Jaw', 'jaw' is
        # still as close to 'Jaw' as to 'JAW', so it gets neither.
        by_s, by_t = {}, {}
        for s in src:
            by_s.setdefault(skeys[s][level], []).append(s)
        for t in tgt:
            by_t.setdefault(tkeys[t][level], []).append(t)
        for k, ss in by_s.items():
            tt = by_t.get(k)
            if (
                len(ss) == 1
                and tt is not None
                and len(tt) == 1
                and k not in ("", ((), ""), ((), ()))
                and ss[0] not in result
                and tt[0] not in used
            ):
                result[ss[0]] = tt[0]
                used.add(tt[0])
    return {s: result[s] for s in src if s in result}


def parse_marker_list(markers) -> list | None:
    """Names from 'A, B,C' (or a list of names), in order, once each; None when none is given."""
    if markers is None:
        return None
    items = markers.split(",") if isinstance(markers, str) else [str(m) for m in markers]
    names = [m.strip() for m in items if m.strip()]
    return list(dict.fromkeys(names)) or None
