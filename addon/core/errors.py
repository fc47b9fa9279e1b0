"""The one error type users see. Every rejected input says what and where."""

from __future__ import annotations

import os


class FaceLBSError(Exception):
    """A problem with the user's input, phrased for the user.

    ``where`` parts (file, line, column, frame, marker) are optional and are
    rendered in front of the message so the report reads
    ``take.csv, line 12, column 4 (Jaw_Y): 'abc' is not a number``.
    """

    def __init__(self, message: str, *, path=None, line=None, column=None, frame=None, marker=None):
        self.message = message
        self.path = os.fspath(path) if path is not None else None
        self.line = line
        self.column = column
        self.frame = frame
        self.marker = marker
        super().__init__(self.__str__())

    def where(self) -> str:
        parts = []
        if self.path:
            parts.append(os.path.basename(self.path))
        if self.line is not None:
            parts.append(f"line {self.line}")
        if self.column is not None:
            parts.append(f"column {self.column}")
        if self.frame is not None:
            parts.append(f"frame {self.frame}")
        if self.marker is not None:
            parts.append(f"marker {self.marker!r}")
        return ", ".join(parts)

    def __str__(self) -> str:
        w = self.where()
        return f"{w}: {self.message}" if w else self.message

    def at_path(self, path) -> FaceLBSError:
        """The same error naming the file, when it names none yet (errors raised below the reader)."""
        if self.path is not None or not path:
            return self
        return type(self)(
            self.message, path=path, line=self.line, column=self.column, frame=self.frame, marker=self.marker
        )


class TrackFormatError(FaceLBSError):
    """A marker-track file that cannot be read."""
