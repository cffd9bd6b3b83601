"""One robot's clips, assembled: the recorder and its tap on the agent, the store with its
quota, the writer, and the uploader (docs/robot.md, "Clips").

``ClipKeeper`` is what the robot process (``robot_agent.robot``) and the simulated fleet
robot (``sim.fleet_robot``) make from their settings:

- ``keeper.tap``: the ``ClipTap`` the run loop feeds (``begin``, ``after_tick``, ``trigger``,
  ``finish``) and wraps the agent's camera and perceiver with;
- finished clips are written either at once on the loop's thread (``background=False``: the
  simulator's lock-step, deterministic) or by a writer thread (``background=True``: a real
  robot, where a clip's write and fsync must not delay the 20 Hz supervisor);
- ``start_upload(...)``: the ``UploadWorker`` thread, when there is a fleet server.

A clip that cannot be written (disk full, folder gone) is reported as an event and dropped;
the run goes on.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from numpy.typing import NDArray

from cropfollow.camera import Camera as Intrinsics
from robot_agent.clips.recorder import ClipRecorder, FinishedClip
from robot_agent.clips.store import DEFAULT_QUOTA_BYTES, ClipStore, EventSink
from robot_agent.clips.tap import ClipTap
from robot_agent.clips.upload import ClipUploader, UploadWorker

MAX_WAITING_CLIPS = 4  # [clips] finished, not yet written (each a few MB in memory)
WRITER_CLOSE_S = 30.0  # [s] at exit, wait this long for the clips still to be written


class ClipKeeper:
    def __init__(
        self,
        folder: Path,
        *,
        quota_bytes: int = DEFAULT_QUOTA_BYTES,
        robot_id: int | None,
        intrinsics: Intrinsics | None,
        model_version: Callable[[], str | None],
        on_event: EventSink,
        background: bool,
        render: Callable[[], NDArray[np.uint8]] | None = None,
        live_models: Any = None,
        recorder: ClipRecorder | None = None,
    ) -> None:
        self.on_event = on_event
        self.store = ClipStore(folder, quota_bytes, on_event)
        self.upload: UploadWorker | None = None
        self.written = 0
        self._queue: queue.Queue[FinishedClip | None] | None = None
        self._writer: threading.Thread | None = None
        if background:
            self._queue = queue.Queue(MAX_WAITING_CLIPS)
            self._writer = threading.Thread(
                target=self._write_loop, name="clip-writer", daemon=True
            )
            self._writer.start()
        self.tap = ClipTap(
            recorder or ClipRecorder(),
            self._finished,
            robot_id=robot_id,
            intrinsics=intrinsics,
            model_version=model_version,
            render=render,
            live_models=live_models,
        )

    def start_upload(
        self,
        server: str,
        robot_id: int,
        robot_key: str,
        run_active: Callable[[], bool],
        transport: httpx.BaseTransport | None = None,
    ) -> UploadWorker:
        uploader = ClipUploader(
            self.store, server, robot_id, robot_key, run_active, transport=transport
        )
        self.upload = UploadWorker(uploader).start()
        return self.upload

    def wake_upload(self) -> None:
        if self.upload is not None:
            self.upload.wake()

    def close(self) -> None:
        """Write what is finished, stop the threads. The open clip, if any, is the tap's
        ``finish``'s to close first."""
        if self._queue is not None and self._writer is not None:
            self._queue.put(None)
            self._writer.join(WRITER_CLOSE_S)
        if self.upload is not None:
            self.upload.close()

    # ---- writing ---------------------------------------------------------------------------
    def _finished(self, clip: FinishedClip) -> None:
        if self._queue is None:
            self._write(clip)
            return
        try:
            self._queue.put_nowait(clip)
        except queue.Full:
            self._report_unwritten(clip, f"{MAX_WAITING_CLIPS} clips already wait to be written")

    def _write_loop(self) -> None:
        assert self._queue is not None
        while (clip := self._queue.get()) is not None:
            self._write(clip)

    def _write(self, clip: FinishedClip) -> None:
        try:
            if self.store.add(clip.data(), clip.meta) is not None:
                self.written += 1
                self.wake_upload()
        except OSError as exc:
            self._report_unwritten(clip, f"writing it failed: {exc}")

    def _report_unwritten(self, clip: FinishedClip, reason: str) -> None:
        m = clip.meta
        self.on_event(
            "clip_not_written",
            "error",
            {"trigger": m.trigger, "run_id": m.run_id, "trigger_stamp_s": m.trigger_stamp_s,
             "reason": reason[:500]},
        )  # fmt: skip
