"""The driver: a video or image sequence in, a 2D Track out (pixels, y up from the bottom edge as
Blender's movie-clip tracks; first_frame 1 for a video, the first file's number for a sequence).
``MarkerExtraction`` works in steps for a modal operator; ``extract_track`` loops over it.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass

import numpy as np

from ...errors import FaceLBSError, TrackFormatError
from ..readers.common import OptionError
from ..track import Track
from .detect import Detector, DetectSettings, positive_number, to_track_xy
from .frames import FrameSource
from .naming import layout_points, name_markers
from .opencv import load_cv2
from .tracking import track_detections

FORMAT = "video"


class ExtractionCancelled(FaceLBSError):
    """The progress callback returned False."""


@dataclass
class _Options:
    neutral_frame: int
    layout: object
    gate: float | None
    settings: DetectSettings


def _extract_options(neutral_frame=0, layout=None, gate=None, **detect) -> _Options:
    if isinstance(neutral_frame, bool) or not isinstance(neutral_frame, (int, np.integer)) or neutral_frame < 0:
        raise OptionError(f"neutral_frame must be a whole number >= 0, got {neutral_frame!r}")
    if gate is not None:
        gate = positive_number(gate, "gate")
    if layout is not None:
        layout_points(layout)  # checked now, not after the whole video
    try:
        settings = DetectSettings.make(**detect)
    except TypeError as e:
        raise OptionError(f"unknown video option: {e}") from None
    return _Options(int(neutral_frame), layout, gate, settings)


class MarkerExtraction:
    """extract_track in steps, for a caller that must stay responsive (a modal operator).

        ex = MarkerExtraction("take.mp4", color="green")
        while ex.step():              # a few frames per call
            ui.progress(ex.fraction)
        track = ex.result()           # tracking and naming; FaceLBSError if no markers
        ex.close()                    # (also on cancel; or use it as a context manager)

    Options as extract_track. Opening it reads the first frame (FaceLBSError for a file
    that is not a readable video or image sequence).
    """

    def __init__(self, path, *, default_rate=None, **options):
        self.path = os.fspath(path)
        self.options = _extract_options(**options)
        self._source = None
        self._cv2 = load_cv2()
        try:
            self._source = FrameSource(self.path, default_rate)
            src = self._source
            self.width, self.height = src.width, src.height
            self._detector = Detector(self.options.settings, src.width, src.height, path=self.path)
            size = (src.height, src.width)
            prepare = self._detector.prepare
            # The per-pixel half of the search runs on the decoding thread, beside this one.
            src.set_work(lambda f: prepare(f) if f.shape[:2] == size else None)
        except Exception:
            self.close()
            raise
        self._dets = []
        self._info = None
        self._done = False
        self._result = None

    # -- properties

    @property
    def rate(self) -> float:
        return self._source.rate

    @property
    def frames_read(self) -> int:
        return len(self._dets)

    @property
    def n_frames(self):
        """Frames in the take: exact for image sequences and once done, the header's estimate before."""
        return len(self._dets) if self._done else self._source.n_frames

    @property
    def fraction(self) -> float:
        """Progress 0..1 (detection is nearly all the work)."""
        if self._result is not None:
            return 1.0
        if self._done:
            return 0.99
        n = self._source.n_frames
        return 0.0 if not n else min(0.98, len(self._dets) / n)

    @property
    def done(self) -> bool:
        return self._done

    # -- work

    def step(self, max_frames=16, max_seconds=None) -> bool:
        """Read and search up to max_frames frames (or for about max_seconds); False when all are read."""
        if self._done:
            return False
        cv2 = self._cv2
        t0 = time.perf_counter()
        threads = cv2.getNumThreads()
        # One core decodes (the prefetch thread); OpenCV's own pool would fight it for the other.
        cv2.setNumThreads(1)
        try:
            for _ in range(max(1, int(max_frames))):
                item = self._source.next_frame()
                if item is None:
                    self._done = True
                    break
                frame, prepared = item
                if frame.shape[:2] != (self.height, self.width):
                    raise TrackFormatError(
                        f"frame is {frame.shape[1]}x{frame.shape[0]}, the first {self.width}x{self.height}",
                        path=self.path,
                        frame=len(self._dets),
                    )
                k = len(self._dets)
                det, info = self._detector.detect(frame, prepared=prepared, diagnose=True)
                if k == self.options.neutral_frame:
                    self._info = info
                self._dets.append(det)
                if max_seconds is not None and time.perf_counter() - t0 >= max_seconds:
                    break
        except cv2.error as e:
            raise TrackFormatError(
                f"OpenCV failed on the frame: {str(e).strip().splitlines()[-1]}", path=self.path, frame=len(self._dets)
            ) from None
        finally:
            cv2.setNumThreads(threads)
        return not self._done

    def result(self) -> Track:
        """The Track (after step() returned False). Raises FaceLBSError when the neutral frame has no markers."""
        while self.step(256):
            pass
        if self._result is not None:
            return self._result
        opt = self.options
        dets = self._dets
        F = len(dets)
        src = self._source
        if opt.neutral_frame >= F:
            raise FaceLBSError(
                f"the neutral frame index {opt.neutral_frame} is past the end of the take ({F} frames)", path=self.path
            )
        ref = dets[opt.neutral_frame]
        if len(ref) == 0:
            raise FaceLBSError(self._no_markers_message(), path=self.path, frame=opt.neutral_frame)
        xy_cv = track_detections([d.xy for d in dets], opt.neutral_frame, gate=opt.gate)
        order, names, warnings = name_markers(to_track_xy(ref.xy, self.height), ref.xy, opt.layout)
        xy_cv = xy_cv[:, order]
        pos = np.stack([xy_cv[..., 0] + 0.5, self.height - (xy_cv[..., 1] + 0.5)], axis=-1)
        notes = [
            f"markers found in the video: positions are pixels of the {self.width}x{self.height} frame, "
            f"y up from the bottom edge (Blender's movie-clip convention)",
            f"{len(names)} markers on the neutral frame (index {opt.neutral_frame}); dot threshold "
            f"{self._detector.threshold:.0f}",
        ]
        notes += src.warnings + warnings
        gaps = np.isnan(pos[..., 0])
        if gaps.any():
            per = gaps.sum(0)
            worst = np.argsort(-per, kind="stable")[:5]
            notes.append(
                f"{100 * gaps.mean():.1f}% gaps (blinks, occlusions, dots not found); most in "
                + ", ".join(f"{names[j]} ({int(per[j])} frame{'s' if per[j] != 1 else ''})" for j in worst if per[j])
            )
        if src.kind == "video" and src.n_frames and abs(src.n_frames - F) > 1:
            notes.append(f"the video holds {F} frames, its header said {src.n_frames}")
        self._result = Track(
            names=list(names),
            positions=pos,
            rate=float(src.rate),
            first_frame=int(src.first_number),
            units="px",
            up_axis="Y",
            source=self.path,
            rate_from_file=bool(src.rate_from_file),
            warnings=notes,
            format=FORMAT,
        )
        return self._result

    def _no_markers_message(self) -> str:
        info = self._info or {}
        st = self.options.settings
        d = self._detector
        what = {"auto": "bright or coloured", "bright": "bright", "dark": "dark", "color": "coloured"}[st.mode]
        msg = (
            f"no marker dots found on the neutral frame ({what} dots of radius "
            f"{d.min_r:g}-{d.max_r:g} px, threshold {d.threshold:.0f}"
        )
        peak = info.get("peak")
        if peak is not None:
            msg += f"; the strongest spot reaches {peak}"
        msg += ")"
        blobs, size_ok, round_ok = info.get("blobs", 0), info.get("size_ok", 0), info.get("round_ok", 0)
        if blobs and not size_ok:
            msg += f": {blobs} spot(s) stand out but none is dot-sized (set min_radius / max_radius)"
        elif size_ok and not round_ok:
            msg += f": {size_ok} dot-sized spot(s) but none round enough or of the right size once measured"
        hints = []
        if peak is not None and peak < d.threshold:
            hints.append(f"a lower threshold (e.g. threshold={max(1, int(peak * 0.6))})")
        hints.append("the dots' colour (color='white', 'green', 'blue', 'yellow', 'dark' or an (r, g, b))")
        hints.append("a region of interest around the face (roi=(x, y, width, height))")
        return msg + ". Try " + ", ".join(hints)

    def close(self):
        if self._source is not None:
            self._source.close()
            self._source_closed = True

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


def extract_track(
    path,
    *,
    progress=None,
    default_rate=None,
    neutral_frame=0,
    layout=None,
    gate=None,
    color="auto",
    min_radius=2.0,
    max_radius=None,
    threshold=None,
    roi=None,
    scale="auto",
    min_roundness=0.45,
) -> Track:
    """The face markers of a video or image sequence as a 2D Track (pixels, y up; see the module notes).

    progress: called with the fraction done (0..1) every few frames; returning False cancels
    (ExtractionCancelled, a FaceLBSError). default_rate: fps for an image sequence (and a video
    that does not say), 24 if None.
    neutral_frame: index (from 0) of the frame whose dots are the markers; layout: names them
    (see layout_points), else M01, M02, ... in reading order. gate: how far (px) a marker may move
    from its predicted position between frames (default: half its distance to its nearest
    neighbour on the neutral frame; a marker lost and found again by its neighbours' motion may be
    up to that whole distance, or 2 * gate, away).
    Detection: color 'auto' (bright or coloured dots), 'bright', 'dark', a name in COLORS or
    (r, g, b); min_radius / max_radius: dot radius in px (max default: 2% of the frame's
    shorter side, at least 6); threshold: markerness (0-255) a dot must exceed (default:
    from the first frame's noise, at least 20); roi: (x, y, width, height) pixels from the
    top-left corner; scale: search at 1/1, 1/2 or 1/4 resolution ('auto': the coarsest that
    keeps min_radius a pixel and 360 rows); min_roundness: minor/major axis ratio (0..1).
    Raises FaceLBSError (TrackFormatError) for a file that cannot be read or decoded and
    for a neutral frame without dots (saying what to adjust).
    """
    with MarkerExtraction(
        path,
        default_rate=default_rate,
        neutral_frame=neutral_frame,
        layout=layout,
        gate=gate,
        color=color,
        min_radius=min_radius,
        max_radius=max_radius,
        threshold=threshold,
        roi=roi,
        scale=scale,
        min_roundness=min_roundness,
    ) as ex:
        while ex.step(16):
            if progress is not None and progress(ex.fraction) is False:
                raise ExtractionCancelled("cancelled", path=path)
        track = ex.result()
    if progress is not None:
        progress(1.0)
    return track
