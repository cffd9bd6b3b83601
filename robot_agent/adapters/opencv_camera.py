"""A camera through OpenCV (``cv2.VideoCapture``): a V4L2 device (its index, or a path such
as /dev/video0), an RTSP/HTTP stream URL, or a video file.

A grabber thread reads frames as the source delivers them, resizes each to the model's
input and stamps it with the monotonic time it was grabbed (DESIGN.md: a frame carries its
capture time); ``read()`` hands over the newest frame not yet read, never blocking, as the
``Camera`` Protocol asks. A video file is paced at its own frame rate (or ``fps``), so that
it plays as a camera would; at its end the camera goes silent (the agent's safety sees a
disconnected camera) unless ``loop`` is set.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from robot_agent.hardware import CameraFrame, Clock, MonotonicClock

if TYPE_CHECKING:
    from robot_agent.adapters import AdapterContext

DEFAULT_FILE_FPS = 20.0  # a file that does not say its rate plays at the paper's ~20 FPS
OPEN_TIMEOUT_S = 10.0  # a stream that gives no first frame in this long is refused


def parse_source(source: int | str) -> int | str:
    """A device index (0, "0"), or a path or URL as given."""
    if isinstance(source, int):
        return source
    return int(source) if source.isdigit() else source


def _is_file(source: int | str) -> bool:
    return isinstance(source, str) and "://" not in source and not source.startswith("/dev/")


class OpenCvCamera:
    def __init__(
        self,
        source: int | str,
        width: int,
        height: int,
        *,
        clock: Clock | None = None,
        fps: float | None = None,
        loop: bool = False,
    ) -> None:
        if width <= 0 or height <= 0:
            raise ValueError(f"the camera's output size must be positive, got {width}x{height}")
        self.source = parse_source(source)
        self.width, self.height = width, height
        self.clock = clock or MonotonicClock()
        self.loop = loop
        if _is_file(self.source) and not Path(str(self.source)).is_file():
            raise ValueError(f"camera source {self.source}: no such video file")
        self._cap = cv2.VideoCapture(self.source)
        if not self._cap.isOpened():
            raise ValueError(
                f"OpenCV cannot open camera source {self.source!r}: give a device index "
                "(0), a device path (/dev/video0), an rtsp:// URL or a video file"
            )
        file_fps = self._cap.get(cv2.CAP_PROP_FPS) if _is_file(self.source) else 0.0
        rate = fps or (file_fps if file_fps and file_fps > 0 else DEFAULT_FILE_FPS)
        # only a file needs pacing: a device or a stream delivers at its own rate
        self._period_s = 1.0 / rate if _is_file(self.source) or fps else 0.0
        self._lock = threading.Lock()
        self._frame: CameraFrame | None = None
        self._fresh = False
        self._seq = 0
        self.frames_grabbed = 0
        self.ended = threading.Event()  # the file ended (without loop) or the stream broke
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._grab, name="opencv-camera", daemon=True)
        self._thread.start()

    def _grab(self) -> None:
        next_s = time.monotonic()
        while not self._stop.is_set():
            ok, image = self._cap.read()
            if not ok:
                if self.loop and _is_file(self.source):
                    self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
                    continue
                self.ended.set()
                return
            stamp = self.clock.now()
            if image.shape[1] != self.width or image.shape[0] != self.height:
                image = cv2.resize(image, (self.width, self.height), interpolation=cv2.INTER_AREA)
            if image.ndim == 2:
                image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
            frame = CameraFrame(np.ascontiguousarray(image, np.uint8), stamp, self._seq)
            with self._lock:
                self._frame, self._fresh = frame, True
                self._seq += 1
                self.frames_grabbed += 1
            if self._period_s:
                next_s += self._period_s
                self._stop.wait(max(0.0, next_s - time.monotonic()))

    def read(self) -> CameraFrame | None:
        """The newest frame not yet read, or None."""
        with self._lock:
            if not self._fresh:
                return None
            self._fresh = False
            return self._frame

    def wait_first_frame(self, timeout_s: float = OPEN_TIMEOUT_S) -> None:
        """Block until the source delivered a frame; refuse a source that delivers none."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.frames_grabbed or self.ended.is_set():
                break
            time.sleep(0.01)
        if not self.frames_grabbed:
            self.close()
            raise ValueError(f"camera source {self.source!r} gave no frame in {timeout_s:g} s")

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(2.0)
        self._cap.release()


def make(options: dict[str, Any], context: AdapterContext) -> OpenCvCamera:
    """``[camera] adapter = "opencv"``: options ``source`` (required), ``fps``, ``loop``."""
    unknown = sorted(set(options) - {"source", "fps", "loop"})
    if unknown:
        raise ValueError(
            f"unknown option(s) {', '.join(unknown)}; the opencv camera takes source, fps, loop"
        )
    if "source" not in options:
        raise ValueError(
            'needs source = 0 (a device index), "/dev/video0", "rtsp://…" or a video file'
        )
    source = parse_source(options["source"])
    if _is_file(source) and not Path(str(source)).is_absolute():
        source = str(context.config_dir / str(source))
    camera = OpenCvCamera(
        source,
        context.input_width,
        context.input_height,
        clock=context.clock,
        fps=options.get("fps"),
        loop=bool(options.get("loop", False)),
    )
    camera.wait_first_frame()
    return camera
