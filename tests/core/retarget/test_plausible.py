"""Does the capture look like a face: body landmark names, the fit's worst marker, the layout."""

from __future__ import annotations

import json

import numpy as np

from addon.core.capture.mapping import preset_path
from addon.core.retarget.plausible import FAR, body_names, layout_extents, not_a_face
from addon.core.take.plan import still_warnings

ANIMFACE = ["ForeHead_M", "Leyebrow_Inside", "NoseHead_L", "Leye_Up", "Lcheek_Down", "Mouth_Lend", "Mouth_DownL",
            "Chin_R2", "Chin"]  # fmt: skip
GAIT = ["LFHD", "RFHD", "C7", "T10", "CLAV", "STRN", "LSHO", "LELB", "LWRA", "LFIN", "LASI", "RPSI", "LTHI",
        "LKNE", "LTIB", "LANK", "LHEE", "LTOE", "RBAC", "LFWT", "LSHN", "LMT5"]  # fmt: skip


def test_body_landmarks_are_named_and_face_markers_are_not():
    assert set(body_names(GAIT)) == set(GAIT) - {"LFHD", "RFHD"}  # head markers are a face capture's too
    assert body_names(["R.Shoulder", "L.Elbow", "R.Knee", "Hip_L", "L_Wrist"]) == [
        "R.Shoulder", "L.Elbow", "R.Knee", "Hip_L", "L_Wrist"]  # fmt: skip
    layouts = [ANIMFACE]
    for preset in ("animface_41", "optitrack_face_33"):
        doc = json.loads(preset_path(preset).read_text())
        layouts += [list(doc["mapping"]), list(doc["mapping"].values()), list(doc.get("layout", []))]
    for names in layouts:
        assert body_names(names) == [], names


def face_like(rng, n=33):
    """A face's markers: an ellipsoid's front, 1 : 0.75 : 0.4."""
    u = rng.uniform(-1, 1, (n, 2))
    return np.stack([u[:, 0], 0.75 * u[:, 1], 0.4 * (1 - (u**2).sum(1) / 2)], axis=1)


def test_a_face_capture_is_not_flagged_and_a_body_capture_is():
    rng = np.random.default_rng(0)
    face = face_like(rng)
    names = [f"m{i}" for i in range(len(face))]
    assert not_a_face(names, face) is None
    assert not_a_face(names, face, np.full(len(face), 0.03), 1.0) is None  # every marker within 3 %
    far = np.full(len(face), 0.02)
    far[5] = FAR + 0.05
    msg = not_a_face(names, face, far, 1.0)
    assert msg.startswith("the markers do not look like a face capture") and "m5 15.0 %" in msg
    body = np.stack([rng.normal(0, 0.15, 22), rng.normal(0, 0.1, 22), np.linspace(0, 1.7, 22)], axis=1)
    msg = not_a_face(GAIT, body)
    assert "20 of 22 are named like body landmarks (C7, T10, CLAV, STRN, ...)" in msg and "Markers" in msg
    ext = layout_extents(face)
    assert ext[0] == 1.0 and 0.6 < ext[1] < 0.9 and ext[2] < ext[1] and layout_extents(body)[1] < 0.4


def test_markers_that_never_move_are_named():
    rng = np.random.default_rng(1)
    p = rng.normal(size=(50, 5, 3))
    p[:, 3] = [0.2, 0.1, 0.4]  # stuck
    p[10:20, 3] = np.nan  # and with a gap: still stuck
    p[:, 4] = np.nan  # no samples at all: the gap warnings' business
    out = still_warnings(p, ["a", "b", "c", "d", "e"])
    assert len(out) == 1 and "1 markers never move in the take" in out[0] and ": d;" in out[0]
    assert still_warnings(rng.normal(size=(50, 3, 3)), ["a", "b", "c"]) == []
