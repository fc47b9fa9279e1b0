"""Helpers shared by the reader tests: write a test file, expect the reader's own clear error."""

import pytest

from addon.core.errors import TrackFormatError
from addon.core.track import load_track


def write_file(tmp_path, text, name, encoding="utf-8"):
    p = tmp_path / name
    p.write_bytes(text if isinstance(text, bytes) else text.encode(encoding))
    return p


def format_error(tmp_path, text, name, **kw):
    """The TrackFormatError message for a bad file: it names the file and comes from the
    reader's own checks (not the registry's 'unexpected ...' safety net)."""
    with pytest.raises(TrackFormatError) as info:
        load_track(write_file(tmp_path, text, name), **kw)
    msg = str(info.value)
    assert msg.startswith(name), msg
    assert "unexpected" not in msg, msg
    return msg
