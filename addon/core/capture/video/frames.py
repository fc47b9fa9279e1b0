"""Frames of a video or an image sequence, decoded ahead on a background thread.

A video is anything OpenCV's FFmpeg backend decodes; an image sequence is given by one of its
numbered files (``frames/0001.png``: the files next to it with the same prefix, digit count and
extension, from that number on, without a hole). A video that will not open says why (codec,
damage, not a video), from what FFmpeg printed meanwhile and the container's own codec field.
"""

from __future__ import annotations

import math
import os
import queue
import re
import threading

import numpy as np

from ...errors import FaceLBSError, TrackFormatError
from ..media import IMAGE_EXTENSIONS, image_magic, video_magic
from ..readers.common import describe_head, fallback_rate, read_bytes, snap_rate
from .opencv import load_cv2

_SEQ_RE = re.compile(r"^(.*?)(\d+)$")


def image_sequence(path) -> list:
    """The files of the image sequence that ``path`` (one of its numbered files) starts:
    same prefix, digit count and extension, consecutive numbers from path's on. [path] if unnumbered."""
    path = os.fspath(path)
    folder, base = os.path.split(path)
    stem, ext = os.path.splitext(base)
    m = _SEQ_RE.match(stem)
    if m is None:
        return [path]
    prefix, digits = m.group(1), m.group(2)
    start, width = int(digits), len(digits)
    try:
        names = os.listdir(folder or ".")
    except OSError:
        return [path]
    numbers = set()
    pat = re.compile(re.escape(prefix) + rf"(\d{{{width}}})" + re.escape(ext) + "$")
    for n in names:
        mm = pat.match(n)
        if mm:
            numbers.add(int(mm.group(1)))
    out = []
    k = start
    while k in numbers:
        out.append(os.path.join(folder, f"{prefix}{k:0{width}d}{ext}"))
        k += 1
    return out or [path]


class _EndOfFrames:
    pass


class _Failure:
    def __init__(self, exc):
        self.exc = exc


def _gray_to_bgr(frame):
    return np.ascontiguousarray(np.repeat(frame[:, :, None], 3, axis=2))


class Prefetch:
    """Frames decoded on a background thread (OpenCV releases the GIL while it works), with
    ``work`` (the per-pixel half of the dot search) done there too: decoding and searching the
    next frames overlaps measuring and tracking the dots of this one."""

    def __init__(self, read, close, depth=4):
        self._read, self._close = read, close
        # Applied to each frame on the thread once set: (frame) -> anything, handed out with it.
        self.work = None
        self._q = queue.Queue(depth)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="facelbs-video-decode", daemon=True)
        self._thread.start()

    def _put(self, item):
        while not self._stop.is_set():
            try:
                self._q.put(item, timeout=0.05)
                return True
            except queue.Full:
                continue
        return False

    def _run(self):
        try:
            while not self._stop.is_set():
                frame = self._read()
                if frame is None:
                    self._put(_EndOfFrames)
                    return
                if frame.ndim == 2:
                    frame = _gray_to_bgr(frame)
                work = self.work
                if not self._put((frame, work(frame) if work is not None else None)):
                    return
        except BaseException as e:  # noqa: BLE001 - handed to the reading thread
            self._put(_Failure(e))

    def get(self):
        """(frame, work(frame) or None), or None at the end."""
        item = self._q.get()
        if item is _EndOfFrames:
            self._q.put(_EndOfFrames)  # later calls see the end too
            return None
        if isinstance(item, _Failure):
            raise item.exc
        return item

    def close(self):
        self._stop.set()
        try:
            while True:
                self._q.get_nowait()
        except queue.Empty:
            pass
        self._thread.join(timeout=5.0)
        if not self._thread.is_alive():  # never release a capture a stuck decode still uses
            self._close()


class _CapturedStderr:
    """Collect what native code (OpenCV, FFmpeg) prints on stderr meanwhile, so a failed open
    can say why without its log lines in the user's console. A no-op where fd 2 cannot be swapped."""

    def __enter__(self):
        self.text = ""
        self._saved = None
        try:
            import tempfile

            self._tmp = tempfile.TemporaryFile()
            self._saved = os.dup(2)
            os.dup2(self._tmp.fileno(), 2)
        except (OSError, ValueError):
            self._saved = None
        return self

    def __exit__(self, *exc):
        if self._saved is not None:
            try:
                os.dup2(self._saved, 2)
                os.close(self._saved)
                self._tmp.seek(0)
                self.text = self._tmp.read(65536).decode("utf-8", "replace")
            except OSError:
                pass
            finally:
                self._tmp.close()
        return False


def _container_codec(path) -> str:
    """The video codec's four-character code as the container states it (AVI 'strh', MP4/MOV 'stsd'),
    from the file's first and last MiB; '' if not found."""
    try:
        size = os.path.getsize(path)
        with open(path, "rb") as fh:
            data = fh.read(1 << 20)
            if size > 2 << 20:
                fh.seek(size - (1 << 20))
                data += fh.read()
    except OSError:
        return ""
    at = data.find(b"strh")
    if at >= 0 and data[at + 8 : at + 12] == b"vids":
        code = data[at + 12 : at + 16]  # chunk id, size, stream type, handler
    else:
        at = data.find(b"stsd")
        if at < 0:
            return ""
        code = data[at + 16 : at + 20]  # box header, version/flags, entry count, entry size, format
    text = code.decode("latin-1")
    return text.strip("\x00 ") if all(32 <= b < 127 for b in code) else ""


class FrameSource:
    """Frames of a video or an image sequence: size, rate, frame count (an estimate for videos)."""

    def __init__(self, path, default_rate=None):
        cv2 = load_cv2()
        self.path = os.fspath(path)
        read_bytes(self.path, 1)  # missing file, folder, no permission: FaceLBSError
        self.warnings = []
        self.first_number = 1
        ext = os.path.splitext(self.path)[1].lower()
        head = read_bytes(self.path, 64)
        if ext in IMAGE_EXTENSIONS or image_magic(head):
            self._open_sequence(cv2, default_rate)
        else:
            self._open_video(cv2, default_rate)

    # image sequences

    def _open_sequence(self, cv2, default_rate):
        self.kind = "image sequence"
        self.files = image_sequence(self.path)
        first = self._imread(cv2, self.files[0])
        self.height, self.width = first.shape[:2]
        self.n_frames = len(self.files)
        m = _SEQ_RE.match(os.path.splitext(os.path.basename(self.files[0]))[0])
        self.first_number = int(m.group(2)) if m else 1
        self.rate, w = fallback_rate(default_rate, "an image sequence has no frame rate")
        self.rate_from_file = False
        self.warnings.append(w)
        self._pending = first
        self._k = 0

        def read():
            if self._pending is not None:
                f, self._pending = self._pending, None
                self._k = 1
                return f
            if self._k >= len(self.files):
                return None
            f = self._imread(cv2, self.files[self._k])
            if f.shape[:2] != (self.height, self.width):
                raise TrackFormatError(
                    f"image {os.path.basename(self.files[self._k])} is "
                    f"{f.shape[1]}x{f.shape[0]}, the sequence's first "
                    f"{self.width}x{self.height}",
                    path=self.path,
                    frame=self._k,
                )
            self._k += 1
            return f

        self._frames = Prefetch(read, lambda: None)

    def _imread(self, cv2, file):
        try:
            data = np.fromfile(file, dtype=np.uint8)  # np.fromfile: non-ASCII paths work on every OS
        except OSError as e:
            raise FaceLBSError(f"cannot read {file}: {e.strerror or e}", path=file) from None
        img = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
        if img is None:
            what = describe_head(data[:64].tobytes()) if data.size else "an empty file"
            raise TrackFormatError(f"{what} that OpenCV cannot decode (damaged, or a kind it does not read)", path=file)
        return img

    # videos

    def _open_video(self, cv2, default_rate):
        self.kind = "video"
        with _CapturedStderr() as log:
            # One FFmpeg thread: the prefetch thread (decoding, then the per-pixel search) and the
            # main thread (blobs, tracking) already keep two cores busy.
            cap = cv2.VideoCapture(self.path, cv2.CAP_FFMPEG, [cv2.CAP_PROP_N_THREADS, 1])
            opened = cap.isOpened()
            ok, first = cap.read() if opened else (False, None)
        codec = _container_codec(self.path)
        if opened and not codec:
            fourcc = int(cap.get(cv2.CAP_PROP_FOURCC) or 0)
            codec = bytes((fourcc >> (8 * i)) & 0xFF for i in range(4)).decode("latin-1").strip("\x00 ")
        named = f" ({codec!r})" if codec and codec.isprintable() else ""
        fix = "convert it to H.264 MP4 or to an image sequence"
        said = log.text.lower()
        if not opened or not ok or first is None:
            cap.release()
            head = read_bytes(self.path, 512)
            if "could not find decoder" in said or "unsupported codec" in said:
                why = f"its codec{named} is not one OpenCV's FFmpeg can decode ({fix})"
            elif video_magic(head):
                why = (
                    f"the file is damaged or incomplete (a recording cut off?), or its codec{named} is not one "
                    f"OpenCV's FFmpeg can decode ({fix} if it plays elsewhere)"
                )
            else:
                why = f"it is not a video file OpenCV's FFmpeg knows; it looks like {describe_head(head)}"
            raise TrackFormatError(f"OpenCV cannot read this video: {why}", path=self.path)
        self.codec = codec
        self.height, self.width = first.shape[:2]
        n = cap.get(cv2.CAP_PROP_FRAME_COUNT)
        self.n_frames = int(n) if n and math.isfinite(n) and n > 0 else None
        fps = cap.get(cv2.CAP_PROP_FPS)
        if fps and math.isfinite(fps) and 0 < fps <= 10000:
            self.rate, self.rate_from_file = snap_rate(float(fps)), True
        else:
            self.rate, w = fallback_rate(default_rate, "the video does not say its frame rate")
            self.rate_from_file = False
            self.warnings.append(w)
        pending = [first]

        def read():
            if pending:
                return pending.pop()
            ok, f = cap.read()
            return f if ok else None

        self._frames = Prefetch(read, cap.release)

    def next_frame(self):
        """(the next BGR uint8 frame, what the decoding thread's work made of it or None), or None at the end."""
        return self._frames.get()

    def set_work(self, work):
        """work(frame) is done on the decoding thread for the frames it decodes from now on."""
        self._frames.work = work

    def close(self):
        self._frames.close()
