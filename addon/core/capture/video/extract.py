"""The driver: a video or image sequence in, a 2D Track out (pixels, y up from the bottom edge as
Blender's movie-clip tracks; first_frame 1 for a video, the first file's number for a sequence).
``MarkerExtraction`` works in steps for a modal operator; ``extract_track`` loops over it.
The detector learns the dots' paint on the neutral frame (the frames before it are sorted once it is
known); the frames after it are tracked as they are read (the decoding thread is the slower one).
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
from .tracking import DOUBTFUL, Follower, TrackingResult

FORMAT = "video"
# A take longer than this many frames drops the neutral frame's spots that no other frame has.
SEEN_AGAIN_FRAMES = 12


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


def doubtful_notes(names, doubtful) -> list:
    """The report's line on samples found but doubtful (F, M) bool: how many, and where most."""
    if not doubtful.any():
        return []
    per = doubtful.sum(0)
    worst = np.argsort(-per, kind="stable")[:5]
    return [
        f"{int(doubtful.sum())} samples doubtful (confidence under {DOUBTFUL:g}: far from where the other "
        f"markers put them, or close to another marker's place); most in "
        + ", ".join(f"{names[j]} ({int(per[j])})" for j in worst if per[j])
    ]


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
        self._follower = None
        self._forward = []  # (positions, confidence) of the frames after the neutral one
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
                self._dets.append(self._detect(frame, prepared))
                if max_seconds is not None and time.perf_counter() - t0 >= max_seconds:
                    break
        except cv2.error as e:
            raise TrackFormatError(
                f"OpenCV failed on the frame: {str(e).strip().splitlines()[-1]}", path=self.path, frame=len(self._dets)
            ) from None
        finally:
            cv2.setNumThreads(threads)
        return not self._done

    def _detect(self, frame, prepared):
        """One frame's detections. The paint is learned on the neutral frame: the frames before it
        are kept whole and sorted once it is known (result)."""
        k, neutral, d = len(self._dets), self.options.neutral_frame, self._detector
        if k == 0 and neutral > 0:
            d.learning = False
        det, info = d.detect(frame, prepared=prepared, diagnose=True)
        if k == neutral:
            if neutral > 0:
                det = d.learn(det, (prepared or d.prepare(frame))[1])
            self._info = info
            self._follower = Follower(det, gate=self.options.gate)
        elif k > neutral:
            # Tracked as read: the decoding thread is the slower, this one has time to spare.
            self._forward.append(self._follower.step(det))
        return det

    def _tracking(self, dets) -> TrackingResult:
        """The forward run done while reading, the frames before the neutral one followed backwards."""
        n = self.options.neutral_frame
        fol = self._follower
        N = fol.n_markers
        pos = np.full((len(dets), N, 2), np.nan)
        conf = np.zeros((len(dets), N))
        pos[n], conf[n] = fol.layout.ref, 1.0
        for t, (p, c) in enumerate(self._forward, start=n + 1):
            pos[t], conf[t] = p, c
        back = Follower(dets[n], gate=self.options.gate)
        for t in range(n - 1, -1, -1):
            pos[t], conf[t] = back.step(dets[t])
        return fol.finish(pos, conf, dets, n)

    def _seen_again(self, tracked) -> np.ndarray:
        """(N,) bool: the neutral frame's dots found on some other frame too. In a take of a dozen
        frames or more, a spot on the neutral frame alone is noise (said in ``notes``)."""
        n = self.options.neutral_frame
        found = np.isfinite(tracked.positions[..., 0])
        found[n] = False
        keep = found.any(0)
        if len(found) <= SEEN_AGAIN_FRAMES or keep.all():
            return np.ones(found.shape[1], dtype=bool)
        for x, y in tracked.positions[n][~keep]:
            self._detector.notes.append(
                f"a dot-like spot at ({x + 0.5:.0f}, {self.height - (y + 0.5):.0f}) px (y up) on the neutral "
                f"frame is not on any other frame: not a marker"
            )
        return keep

    def _paint_only(self, dets):
        """The frames before the neutral one with only the learned paint's dots on its skin."""
        paint = self._detector.paint
        n = min(self.options.neutral_frame, len(dets))
        if paint is None or n == 0:
            return dets
        out = list(dets)
        for t in range(n):
            det = dets[t]
            if len(det):
                out[t] = det.take(self._detector.of_paint(det))
        return out

    def result(self) -> Track:
        """The Track (after step() returned False). Raises FaceLBSError when the neutral frame has no markers."""
        while self.step(256):
            pass
        if self._result is not None:
            return self._result
        opt = self.options
        dets = self._paint_only(self._dets)
        F = len(dets)
        src = self._source
        if opt.neutral_frame >= F:
            raise FaceLBSError(
                f"the neutral frame index {opt.neutral_frame} is past the end of the take ({F} frames)", path=self.path
            )
        ref = dets[opt.neutral_frame]
        if len(ref) == 0:
            raise FaceLBSError(self._no_markers_message(), path=self.path, frame=opt.neutral_frame)
        tracked = self._tracking(dets)
        keep = self._seen_again(tracked)
        if not keep.all():
            ref = ref.take(keep)
            tracked = TrackingResult(tracked.positions[:, keep], tracked.confidence[:, keep])
        order, names, warnings = name_markers(to_track_xy(ref.xy, self.height), ref.xy, opt.layout)
        xy_cv = tracked.positions[:, order]
        conf = tracked.confidence[:, order]
        pos = np.stack([xy_cv[..., 0] + 0.5, self.height - (xy_cv[..., 1] + 0.5)], axis=-1)
        notes = [
            f"markers found in the video: positions are pixels of the {self.width}x{self.height} frame, "
            f"y up from the bottom edge (Blender's movie-clip convention)",
            f"{len(names)} markers on the neutral frame (index {opt.neutral_frame}); dot threshold "
            f"{self._detector.threshold:.0f}",
        ]
        notes += src.warnings + warnings + list(self._detector.notes)
        gaps = np.isnan(pos[..., 0])
        if gaps.any():
            per = gaps.sum(0)
            worst = np.argsort(-per, kind="stable")[:5]
            notes.append(
                f"{100 * gaps.mean():.1f}% gaps (blinks, occlusions, dots not found); most in "
                + ", ".join(f"{names[j]} ({int(per[j])} frame{'s' if per[j] != 1 else ''})" for j in worst if per[j])
            )
        notes += doubtful_notes(names, np.isfinite(pos[..., 0]) & (conf < DOUBTFUL))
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
            confidence=conf,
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
    min_roundness=DetectSettings.min_roundness,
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
    keeps min_radius a pixel and 360 rows); min_roundness: minor/major axis ratio (0..1; 0.25 lets a
    dot at a grazing angle pass, see DetectSettings).
    The Track's warnings say the spots that were dropped (off the face, of another colour, on the
    neutral frame alone) and the samples found but doubtful (Track.confidence under DOUBTFUL).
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
