"""A .blend baked by FaceLBS 0.1.0 (tests/fixtures/legacy_0.1.0.blend, written once by
make_legacy_blend.py) opens with today's code, plays what it played, and re-bakes to the same keys."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

import addon  # noqa: E402
from addon.blender import pipeline  # noqa: E402

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"
BLEND = FIXTURES / "legacy_0.1.0.blend"


@pytest.fixture
def legacy(registered):
    ref = dict(np.load(FIXTURES / "legacy_0.1.0.npz"))
    bpy.ops.wm.open_mainfile(filepath=str(BLEND), load_ui=False)
    if not hasattr(bpy.types.Object, "facelbs"):
        addon.register()
    return bpy.data.objects["Face"], ref


def _keys(ob) -> dict:
    out = {}
    for kb in ob.data.shape_keys.key_blocks:
        buf = np.empty(3 * len(kb.points), dtype=np.float32)
        kb.points.foreach_get("co", buf)
        out[kb.name] = buf.reshape(-1, 3)
    return out


def _curves(action) -> dict:
    from bpy_extras import anim_utils

    bag = anim_utils.action_get_channelbag_for_slot(action, action.slots[0])
    out = {}
    for fc in bag.fcurves:
        co = np.empty(2 * len(fc.keyframe_points), dtype=np.float32)
        fc.keyframe_points.foreach_get("co", co)
        out[fc.data_path] = co.reshape(-1, 2)
    return out


def _check_keys(ob, ref):
    got = _keys(ob)
    want = {k[4:]: v for k, v in ref.items() if k.startswith("key:")}
    assert sorted(got) == sorted(want)
    for name, co in want.items():
        np.testing.assert_allclose(got[name], co, atol=1e-6, err_msg=name)


def _check_curves(ob, ref, take):
    s = ob.facelbs
    action = s.takes[pipeline.find_take(ob, take)].action
    got = _curves(action)
    prefix = f"curve:{take}:"
    want = {k[len(prefix) :]: v for k, v in ref.items() if k.startswith(prefix)}
    assert sorted(got) == sorted(want)
    for path, co in want.items():
        np.testing.assert_allclose(got[path], co, atol=1e-6, err_msg=path)


def test_legacy_file_opens_with_its_takes_and_user_data(legacy):
    ob, ref = legacy
    s = ob.facelbs
    assert [t.name for t in s.takes] == list(ref["takes"])
    assert pipeline.active_take(ob) == str(ref["active"])
    assert pipeline.marker_names(ob) == list(ref["markers"])
    assert "UserGroup" in ob.vertex_groups and "UserSmile" in ob.data.shape_keys.key_blocks
    _check_keys(ob, ref)
    for take in ref["takes"]:
        _check_curves(ob, ref, str(take))


def test_legacy_file_rebakes_to_the_same_keys(legacy):
    ob, ref = legacy
    take = str(ref["active"])
    res = pipeline.bake(ob, reduce_keys=False)  # keyed as 0.1.0 keyed it: one key per sample
    assert len(res.info["keys"]) > 0
    _check_keys(ob, ref)
    for t in ref["takes"]:
        _check_curves(ob, ref, str(t))
    # The other take still switches in and plays its own curves.
    other = next(str(t) for t in ref["takes"] if str(t) != take)
    pipeline.set_take(ob, other)
    assert pipeline.active_take(ob) == other
    _check_curves(ob, ref, other)
    # The user's own animated key survived everything.
    user = ob.data.shape_keys.animation_data
    assert user is not None
    assert any(tr.name == pipeline.USER_TRACK for tr in user.nla_tracks)
