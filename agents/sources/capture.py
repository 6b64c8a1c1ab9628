"""Any OpenCV `VideoCapture` as a unit's frame source: a camera device, a video file, an HTTP
MJPEG or RTSP stream.

A grab thread reads frames as they come and keeps only the newest, stamped on arrival: FFmpeg
ignores CAP_PROP_BUFFERSIZE on network streams, so reading only when asked would hand out stale
frames. Opening and reading are bounded by timeouts, a stream that breaks is opened again, a
file is played at its own frame rate and ends; what the thread last knew (`SourceStatus`) is
judged by `health.source_refusal`.
"""

from __future__ import annotations

import contextlib
import logging
import os
import threading
import time
from collections.abc import Iterator
from dataclasses import replace

import cv2

from agents.contract_net.common import Refusal
from agents.io.clock import steady_ns
from agents.sources.frame import Frame, pixel_digest
from agents.sources.health import STALL_S, SourceStatus, paced_wait_s, source_refusal
from agents.sources.kinds import SourceKind, shown, source_kind
from agents.vision.frames import Latest

log = logging.getLogger(__name__)

OPEN_TIMEOUT_MS = 3000
READ_TIMEOUT_MS = 10_000
"""A read that long without a byte ends it and the stream is opened again; a stall is judged
sooner, from the time of the last frame (`health.STALL_S`)."""
REOPEN_S = 1.0
"""Between attempts to open a source that would not open or broke off."""
LOW_DELAY = "fflags;nobuffer|flags;low_delay"
"""FFmpeg options for live streams (no input buffering); a user's own setting wins. Never for
files: with them this build's FFV1 decoder reads no frame of a file at all (measured)."""
_OPTIONS = "OPENCV_FFMPEG_CAPTURE_OPTIONS"
_options_lock = threading.Lock()  # the options are read from the environment at each open


@contextlib.contextmanager
def _ffmpeg_options(options: str | None) -> Iterator[None]:
    """FFmpeg's capture options for one open (the environment is the only way in)."""
    with _options_lock:
        before = os.environ.get(_OPTIONS)
        if options is not None and before is None:
            os.environ[_OPTIONS] = options
        try:
            yield
        finally:
            if before is None:
                os.environ.pop(_OPTIONS, None)


class CaptureSource:
    """A `FrameSource` over `cv2.VideoCapture`.

    `every_frame` makes the grab thread wait for each frame to be taken before it reads the
    next (a file analysed frame by frame); otherwise newer frames replace untaken ones.
    """

    def __init__(self, target: str, *, stall_s: float | None = STALL_S, every_frame: bool = False,
                 reopen_s: float = REOPEN_S) -> None:
        self.target, self.kind = target, source_kind(target)
        if self.kind is SourceKind.ZENOH:
            raise ValueError("the sim's frames over Zenoh are not an OpenCV source")
        self.where = shown(target)
        self.stall_s, self.every_frame, self.reopen_s = stall_s, every_frame, reopen_s
        self._status = SourceStatus(self.where)
        self._lock = threading.Lock()
        self._box: Latest[Frame] = Latest()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._grab, name=f"grab {self.where}", daemon=True)

    # --- the consumer's side ----------------------------------------------------------------
    def start(self) -> None:
        self._thread.start()

    def next(self, timeout_s: float) -> Frame | None:
        return self._box.take(timeout_s)

    @property
    def status(self) -> SourceStatus:
        with self._lock:
            return self._status

    def refusal(self, now_s: float) -> Refusal | None:
        return source_refusal(self.status, now_s, self.stall_s)

    @property
    def dropped(self) -> int:
        """Frames replaced before they were taken."""
        return self._box.replaced

    def close(self) -> None:
        """Stop the grab thread; one blocked in a read ends at the read's timeout (it is a
        daemon: a process may end before)."""
        self._stop.set()
        self._box.close()
        self._thread.join(timeout=1.0)

    # --- the grab thread --------------------------------------------------------------------
    def _set(self, **changes: object) -> None:
        with self._lock:
            self._status = replace(self._status, **changes)

    def _grab(self) -> None:
        while not self._stop.is_set():
            cap = self._open()
            if cap is None:
                self._stop.wait(self.reopen_s)
                continue
            try:
                self._read_all(cap)
            finally:
                cap.release()
            if self.status.ended:
                return

    def _open(self) -> cv2.VideoCapture | None:
        if self.kind is SourceKind.FILE and not os.path.isfile(self.target):
            self._set(error="no such file")
            return None
        device = int(self.target) if self.target.isdigit() else self.target
        api = cv2.CAP_ANY if self.kind is SourceKind.DEVICE else cv2.CAP_FFMPEG
        params = [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, OPEN_TIMEOUT_MS,
                  cv2.CAP_PROP_READ_TIMEOUT_MSEC, READ_TIMEOUT_MS]
        with _ffmpeg_options(LOW_DELAY if self.kind is SourceKind.STREAM else None):
            cap = cv2.VideoCapture(device, api, params)
        if not cap.isOpened():
            cap.release()
            self._set(error="OpenCV could not open it")
            return None
        # The last frame's time stays: a stream opened again but silent is still stalled.
        self._set(opened_s=time.monotonic(), error="")
        log.info("source %s open (%s)", self.where, cap.getBackendName())
        return cap

    def _read_all(self, cap: cv2.VideoCapture) -> None:
        fps = cap.get(cv2.CAP_PROP_FPS) if self.kind is SourceKind.FILE else 0.0
        started, read = time.monotonic(), 0
        while not self._stop.is_set():
            if self.kind is SourceKind.FILE and not self.every_frame:
                self._stop.wait(paced_wait_s(started, read, fps, time.monotonic()))
            ok, image = cap.read()
            if not ok or image is None:
                if self.kind is SourceKind.FILE:
                    self._set(ended=True)
                    log.warning("source %s ended after %d frames", self.where, self.status.frames)
                else:
                    self._set(opened_s=None, error="the stream broke off")
                    log.warning("source %s broke off; opening it again", self.where)
                return
            read += 1
            stamp = steady_ns()
            self._set(last_frame_s=time.monotonic(), frames=self.status.frames + 1)
            if image.ndim == 2:
                image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
            self._box.put(Frame(image, self.status.frames, stamp, pixel_digest(image)))
            if self.every_frame:
                while not self._box.wait_taken(0.2):
                    if self._stop.is_set():
                        return
