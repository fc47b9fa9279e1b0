"""ARKit's 52 blendshape names found in the spellings characters carry them under."""

from __future__ import annotations

import pytest

from addon.core.deform.arkit import ARKIT_52, arkit_keys, spelling


def test_the_52_are_52_and_distinct():
    assert len(ARKIT_52) == 52 == len({spelling(n) for n in ARKIT_52})


@pytest.mark.parametrize(
    "name, arkit",
    [
        ("jawOpen", "jawOpen"),  # Apple, Faceit
        ("JawOpen", "jawOpen"),  # VRM perfect sync
        ("jaw_open", "jawOpen"),
        ("mouthSmile_L", "mouthSmileLeft"),  # ICT-FaceKit
        ("mouth_smile_left", "mouthSmileLeft"),
        ("mouthSmile.L", "mouthSmileLeft"),  # Blender's own side suffix
        ("blendShape1.mouthSmileLeft", "mouthSmileLeft"),  # a glTF/FBX export
        ("EyeBlinkRight", "eyeBlinkRight"),
        ("jawLeft", "jawLeft"),  # a motion to the side: its Left is no side
        ("mouthLeft", "mouthLeft"),
    ],
)
def test_spellings(name, arkit):
    assert arkit_keys([name]) == {arkit: name}


def test_other_keys_are_not_arkits():
    assert arkit_keys(["cheekRaiser_L", "PupilDilate_R", "Basis", "smile", "jaw"]) == {}
    # The first spelling of a shape wins; one face key per ARKit name.
    assert arkit_keys(["jawOpen", "JawOpen"]) == {"jawOpen": "jawOpen"}
