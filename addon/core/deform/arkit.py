"""ARKit's 52 face blendshapes and the spellings characters carry them under (Faceit's and Apple's
jawOpen, VRM "perfect sync" JawOpen, jaw_open, mouthSmile_L, blendShape1.mouthSmileLeft ...), so a face
with those keys needs no set-up: ``arkit_keys(names)`` finds them."""

from __future__ import annotations

import re

ARKIT_52 = (
    "eyeBlinkLeft", "eyeLookDownLeft", "eyeLookInLeft", "eyeLookOutLeft", "eyeLookUpLeft", "eyeSquintLeft",
    "eyeWideLeft", "eyeBlinkRight", "eyeLookDownRight", "eyeLookInRight", "eyeLookOutRight", "eyeLookUpRight",
    "eyeSquintRight", "eyeWideRight", "jawForward", "jawLeft", "jawRight", "jawOpen", "mouthClose",
    "mouthFunnel", "mouthPucker", "mouthLeft", "mouthRight", "mouthSmileLeft", "mouthSmileRight",
    "mouthFrownLeft", "mouthFrownRight", "mouthDimpleLeft", "mouthDimpleRight", "mouthStretchLeft",
    "mouthStretchRight", "mouthRollLower", "mouthRollUpper", "mouthShrugLower", "mouthShrugUpper",
    "mouthPressLeft", "mouthPressRight", "mouthLowerDownLeft", "mouthLowerDownRight", "mouthUpperUpLeft",
    "mouthUpperUpRight", "browDownLeft", "browDownRight", "browInnerUp", "browOuterUpLeft", "browOuterUpRight",
    "cheekPuff", "cheekSquintLeft", "cheekSquintRight", "noseSneerLeft", "noseSneerRight", "tongueOut",
)  # fmt: skip


def spelling(name: str) -> str:
    """A name as its letters alone, the side as a final l / r: 'mouthSmile_L', 'MouthSmileLeft',
    'mouth_smile_left' and 'blendShape1.mouthSmileLeft' are all 'mouthsmilel'."""
    base = name.rsplit(".", 1)[-1] if re.match(r"^blendShape\d*\.", name) else name
    m = re.match(r"^(.*?)[_.\-\s]?(Left|Right|left|right|L|R)$", base)
    side = ""
    if m and m.group(1) and not re.fullmatch(r"(?i)(jaw|mouth)", m.group(1)):
        base, side = m.group(1), m.group(2)[0].lower()
    return re.sub(r"[^a-z0-9]", "", base.lower()) + side


_BY_SPELLING = {spelling(n): n for n in ARKIT_52}


def arkit_keys(names) -> dict:
    """ARKit name -> the face's key for it, for the keys among ``names`` that are ARKit's in any spelling."""
    out = {}
    for n in names:
        a = _BY_SPELLING.get(spelling(n))
        if a is not None and a not in out:
            out[a] = n
    return out
