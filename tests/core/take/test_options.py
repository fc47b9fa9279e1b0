"""ImportOptions: every import option declared once, with its type, default, allowed values and check."""

import dataclasses

import pytest

from addon.core.errors import FaceLBSError
from addon.core.take import options as O
from addon.core.take.options import ImportOptions


def test_defaults_are_the_documented_ones():
    o = ImportOptions()
    assert (o.align, o.neutral_frame, o.neutral_frame_end, o.stabilize, o.head_motion) == ("AUTO", 0, -1, True, "NONE")
    assert (o.fill_gaps, o.max_gap, o.fill_method, o.filter_jitter, o.cutoff_hz) == (True, 10, "PCHIP", False, 10.0)
    assert (o.rate_mode, o.frame_range, o.frame_offset, o.markers, o.units) == ("RESAMPLE", None, 0, "", "FILE")
    assert o.strip_prefixes and not o.include_unlabeled and o.gain == 1.0 and o.take_name == ""


def test_every_option_has_words_a_section_and_a_valid_default():
    sections = {s for s, _ in O.SECTIONS}
    for f, opt in O.option_fields():
        assert opt.label and opt.description and opt.section in sections, f.name
        if opt.items:
            assert f.default in [i[0] for i in opt.items], f.name
        if opt.active_if:
            assert opt.active_if in O.OPTION_NAMES, f.name
    assert len(O.OPTION_NAMES) == 28


@pytest.mark.parametrize(
    "kw, message",
    [
        ({"align": "SIDEWAYS"}, "unknown alignment 'SIDEWAYS'; expected one of AUTO, NONE"),
        ({"rate_mode": "FAST"}, "unknown rate mode 'FAST'"),
        ({"head_motion": "PARENT"}, "unknown head motion 'PARENT'"),
        ({"gain": -1.0}, "the gain must be a number >= 0, not -1"),
        ({"gain": "lots"}, "the gain must be a number, not 'lots'"),
        ({"neutral_frame": 1.5}, "the neutral frame must be a whole number, not 1.5"),
        ({"neutral_frame": True}, "the neutral frame must be a whole number"),
        ({"neutral_frame": 8, "neutral_frame_end": 4}, "the neutral range 8-4 ends before it starts"),
        ({"orientation": "UP_Y"}, "orientation 'UP_Y' is not like"),
        ({"stabilize": "yes"}, "is on or off, not 'yes'"),
        ({"cutoff_hz": float("nan")}, "must be a finite number"),
    ],
)
def test_bad_values_are_one_clear_error(kw, message):
    with pytest.raises(FaceLBSError, match=message.replace("(", r"\(").replace(")", r"\)")):
        ImportOptions.from_kwargs(**kw)


def test_keywords_frame_range_and_replace():
    o = ImportOptions.from_kwargs(frame_range=(105, None), stable_markers=None, stabilize=1)
    assert (o.frame_range_start, o.frame_range_end, o.frame_range) == (105, 0, (105, None))
    assert o.stable_markers == "" and o.stabilize is True
    p = o.replace(gain=2, orientation="Y_UP_Z_FORWARD")
    assert p.gain == 2.0 and isinstance(p.gain, float) and p.frame_range == (105, None) and o.gain == 1.0
    assert dataclasses.asdict(p) == p.as_dict()
    with pytest.raises(TypeError, match="unknown import option 'delimiter'"):
        ImportOptions.from_kwargs(delimiter=";")
    with pytest.raises(dataclasses.FrozenInstanceError):
        o.gain = 3.0
