"""The clip recorder: on a trigger, the frames of ``before_s`` before it and ``after_s`` after
it become one clip (docs/flywheel.md; docs/robot.md, "Clips").

Pure bookkeeping on the frames' capture stamps: frames go in (``add_frame``), triggers go in
(``trigger``), and finished clips come out (``add_frame``, ``poll``, ``flush``), each with
its clip.json record (``ClipMeta``) and its JPEGs. Writing them is the store's job.

Overlapping triggers (the rule, so that neither frames nor clips repeat, and a trigger keeps
its 10 s before whenever it can):

- A trigger whose before-window reaches into the open clip (its stamp − ``before_s`` ≤ the
  clip's end) is merged into it: the clip's end moves to the trigger's stamp + ``after_s``
  (never beyond ``max_clip_s`` after the clip's first frame), and the frames between the old
  end and the trigger, kept by the ring, join it. Every trigger is listed in clip.json's
  ``triggers``; ``trigger`` names the most important of them (``TRIGGER_PRIORITY``; ties:
  the earliest), and ``trigger_stamp_s``, ``intervention_cause`` and the tags are that
  trigger's. So an intervention 2 s after a high-σ clip makes one clip named for the
  intervention, with its whole 10 s before.
- A clip is therefore written ``before_s`` after its end (once no trigger can join it), or
  as soon as its end reaches ``max_clip_s`` (full), or on ``flush`` (a run's end: it keeps
  what it has).
- A trigger that cannot join (the clip is full) closes it and opens a new clip, which starts
  after the closed clip's last frame: a frame is in at most one clip.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from cropfollow.camera import Camera
from cropfollow.messages import InterventionCause
from robot_agent.clips.clipfile import (
    CLIP_TRIGGERS,
    ClipMeta,
    ClipTags,
    ClipTrigger,
    TriggerRecord,
    build_clip,
)
from robot_agent.clips.ring import STAMP_EPS_S, ClipFrame, FrameRing

BEFORE_S = 10.0  # [s] kept before a trigger: design choice, 6–8 m of approach at 0.6–0.8 m/s
AFTER_S = 5.0  # [s] kept after it: design choice, the robot's reaction and stop
MAX_CLIP_S = 30.0  # [s] a clip extended by merged triggers ends this long after its first
# frame: bounds its memory and file (30 s at 15 FPS, 450 frames) and keeps uploads small
MAX_RING_FRAMES = 1200  # [frames] BEFORE_S at 120 FPS: bounds memory whatever the camera
CLOSE_GRACE_S = 0.2  # [s] a frame captured before the end may arrive this late (transfer)
RING_MARGIN_S = 1.0  # [s] the ring keeps this beyond before_s: a trigger stamped a little in
# the past (a frame's capture time) still finds the whole window
# Which trigger names a clip that holds several: what a person did or was asked first, then
# the robot's own stops, then what only suggests a hard frame.
TRIGGER_PRIORITY: tuple[ClipTrigger, ...] = (
    "intervention",
    "help_request",
    "estop",
    "capture",
    "shadow_disagreement",
    "high_sigma",
)


@dataclass(frozen=True)
class Trigger:
    kind: ClipTrigger
    stamp_s: float  # the robot's clock
    distance_m: float  # along the row
    cause: InterventionCause | None = None
    detail: str = ""

    def __post_init__(self) -> None:
        if self.kind not in CLIP_TRIGGERS:
            raise ValueError(
                f"unknown clip trigger {self.kind!r}: one of {', '.join(CLIP_TRIGGERS)}"
            )
        if not math.isfinite(self.stamp_s):
            raise ValueError(f"a trigger's stamp must be a finite time, got {self.stamp_s}")


@dataclass(frozen=True)
class ClipContext:
    """Who and where, for clip.json: taken when the trigger fires."""

    robot_id: int | None
    run_id: str | None
    field_id: int | None
    row: str | None
    growth_stage: Any  # "early" | "late" | None (ClipTags checks it)
    model_version: str | None
    camera: Camera  # the intrinsics; resized to the frames' size in clip.json


@dataclass
class FinishedClip:
    meta: ClipMeta
    jpegs: list[bytes]

    def data(self) -> bytes:
        return build_clip(self.meta, self.jpegs)


@dataclass
class _Open:
    triggers: list[tuple[Trigger, ClipContext]]
    first_s: float
    end_s: float
    frames: list[ClipFrame] = field(default_factory=list)


class ClipRecorder:
    """Frames and triggers in, finished clips out (module docstring). One thread."""

    def __init__(
        self,
        before_s: float = BEFORE_S,
        after_s: float = AFTER_S,
        max_clip_s: float = MAX_CLIP_S,
        max_ring_frames: int = MAX_RING_FRAMES,
    ) -> None:
        if not (before_s >= 0 and after_s >= 0 and max_clip_s > 0):
            raise ValueError(
                f"before_s, after_s must be ≥ 0 s and max_clip_s > 0 s, got {before_s}, "
                f"{after_s}, {max_clip_s}"
            )
        if max_clip_s < before_s + after_s:
            raise ValueError(
                f"max_clip_s ({max_clip_s} s) must hold before_s + after_s ({before_s + after_s} s)"
            )
        self.before_s, self.after_s, self.max_clip_s = before_s, after_s, max_clip_s
        self._ring = FrameRing(before_s + RING_MARGIN_S, max_ring_frames)
        self._open: _Open | None = None
        self._last_kept_s = -math.inf  # the last frame of the last clip closed
        self.empty_dropped = 0  # clips closed with no frame at all (the camera was silent)

    @property
    def open(self) -> bool:
        return self._open is not None

    def add_frame(self, frame: ClipFrame) -> list[FinishedClip]:
        done = []
        self._ring.append(frame)
        clip = self._open
        if clip is not None:
            if frame.stamp_s <= clip.end_s:
                clip.frames.append(frame)
            elif self._full(clip) or frame.stamp_s > clip.end_s + self.before_s:
                done += self._close()  # no later trigger can join it
        return done

    def trigger(self, trigger: Trigger, context: ClipContext) -> list[FinishedClip]:
        done = []
        clip = self._open
        if clip is not None:
            if trigger.stamp_s - self.before_s <= clip.end_s and not self._full(clip):
                clip.triggers.append((trigger, context))
                clip.end_s = min(max(clip.end_s, trigger.stamp_s + self.after_s), self._limit(clip))
                last = clip.frames[-1].stamp_s if clip.frames else clip.first_s
                clip.frames += [f for f in self._ring.since(last, last) if f.stamp_s <= clip.end_s]
                return done
            done += self._close()
        start_s = trigger.stamp_s - self.before_s
        frames = self._ring.since(self._last_kept_s, start_s)
        first_s = frames[0].stamp_s if frames else max(start_s, self._last_kept_s)
        clip = _Open([(trigger, context)], first_s, trigger.stamp_s + self.after_s)
        clip.end_s = min(clip.end_s, self._limit(clip))
        clip.frames = [f for f in frames if f.stamp_s <= clip.end_s]
        self._open = clip
        return done

    def _limit(self, clip: _Open) -> float:
        return clip.first_s + self.max_clip_s

    def _full(self, clip: _Open) -> bool:
        return clip.end_s >= self._limit(clip) - STAMP_EPS_S

    def poll(self, now_s: float) -> list[FinishedClip]:
        clip = self._open
        if clip is None or now_s < clip.end_s + CLOSE_GRACE_S:
            return []
        if self._full(clip) or now_s >= clip.end_s + self.before_s + CLOSE_GRACE_S:
            return self._close()
        return []

    def flush(self) -> list[FinishedClip]:
        """Close the open clip now with the frames it has (a run's end)."""
        return self._close() if self._open is not None else []

    def reset(self) -> list[FinishedClip]:
        """Flush, then forget the ring: the clock may restart (a new simulated row)."""
        done = self.flush()
        self._ring.clear()
        self._last_kept_s = -math.inf
        return done

    def _close(self) -> list[FinishedClip]:
        clip, self._open = self._open, None
        assert clip is not None
        if not clip.frames:
            self.empty_dropped += 1
            return []
        self._last_kept_s = clip.frames[-1].stamp_s
        return [_finish(clip)]


def _finish(clip: _Open) -> FinishedClip:
    order = sorted(clip.triggers, key=lambda tc: tc[0].stamp_s)
    primary, ctx = min(order, key=lambda tc: TRIGGER_PRIORITY.index(tc[0].kind))
    first = clip.frames[0]
    camera = ctx.camera
    if (camera.width, camera.height) != (first.width, first.height):
        camera = camera.resized(first.width, first.height)
    meta = ClipMeta(
        robot_id=ctx.robot_id,
        run_id=ctx.run_id,
        trigger=primary.kind,
        trigger_stamp_s=primary.stamp_s,
        intervention_cause=primary.cause,
        tags=ClipTags(
            field_id=ctx.field_id,
            row=ctx.row,
            growth_stage=ctx.growth_stage,
            distance_m=max(0.0, primary.distance_m),
            model_version=ctx.model_version,
        ),
        camera=camera.to_dict(),
        triggers=[
            TriggerRecord(
                trigger=t.kind,
                stamp_s=t.stamp_s,
                intervention_cause=t.cause,
                distance_m=max(0.0, t.distance_m),
                detail=t.detail,
            )
            for t, _ in order
        ],
        frames=[f.record(i) for i, f in enumerate(clip.frames)],
    )
    return FinishedClip(meta, [f.jpeg for f in clip.frames])
