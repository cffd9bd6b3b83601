"""The ring and the recorder: 10 s before and 5 s after a trigger, by the frames' stamps;
overlapping triggers merged into one clip listing each, never a frame in two clips."""

from __future__ import annotations

import pytest

from robot_agent.clips.clipfile import CLIP_TRIGGERS
from robot_agent.clips.recorder import (
    AFTER_S,
    BEFORE_S,
    TRIGGER_PRIORITY,
    ClipRecorder,
    Trigger,
)
from robot_agent.clips.ring import FrameRing
from tests.robot_agent.clips.clip_helpers import FPS, context, drive, frame

TOL = 0.5 / FPS


def test_a_trigger_keeps_ten_seconds_before_and_five_after_by_stamp() -> None:
    rec = ClipRecorder()
    clips = drive(rec, 41.0, {25.0: "intervention"})
    (clip,) = clips
    stamps = [f.stamp_s for f in clip.meta.frames]
    assert stamps[0] == pytest.approx(25.0 - BEFORE_S, abs=TOL)
    assert stamps[-1] == pytest.approx(25.0 + AFTER_S, abs=TOL)
    assert len(stamps) == round((BEFORE_S + AFTER_S) * FPS) + 1  # every frame, none twice
    assert stamps == sorted(stamps)
    assert [f.index for f in clip.meta.frames] == list(range(len(stamps)))
    assert clip.meta.trigger == "intervention" and clip.meta.trigger_stamp_s == 25.0
    assert clip.meta.tags.distance_m == pytest.approx(15.0)


def test_a_trigger_soon_after_the_start_keeps_what_there_is() -> None:
    (clip,) = drive(ClipRecorder(), 19.0, {3.0: "capture"})
    assert clip.meta.frames[0].stamp_s == 0.0
    assert clip.meta.frames[-1].stamp_s == pytest.approx(8.0, abs=TOL)


def test_a_clip_is_written_once_no_trigger_can_join_it() -> None:
    rec = ClipRecorder()
    # 25 s + 5 s after, + 10 s in which a trigger's before-window would still reach it
    assert drive(rec, 39.9, {25.0: "estop"}) == []
    assert rec.open
    (clip,) = drive(rec, 40.5, {}, start_s=40.0)
    assert clip.meta.frames[-1].stamp_s == pytest.approx(30.0, abs=TOL)


def test_a_trigger_in_the_after_window_extends_the_clip_and_both_are_listed() -> None:
    (clip,) = drive(ClipRecorder(), 45.0, {20.0: "capture", 23.0: "intervention"})
    stamps = [f.stamp_s for f in clip.meta.frames]
    assert stamps[0] == pytest.approx(10.0, abs=TOL)
    assert stamps[-1] == pytest.approx(28.0, abs=TOL)  # 23 + 5
    assert [t.trigger for t in clip.meta.triggers] == ["capture", "intervention"]
    # the intervention names the clip (a person had to act), with its own stamp
    assert clip.meta.trigger == "intervention" and clip.meta.trigger_stamp_s == 23.0


def test_a_trigger_soon_after_a_clip_joins_it_with_the_frames_between() -> None:
    """A high-σ clip ends at 15 s; an intervention at 22 s keeps its 10 s before by
    joining it: one clip, 0 s … 27 s, every frame once."""
    (clip,) = drive(ClipRecorder(), 60.0, {10.0: "high_sigma", 22.0: "intervention"})
    stamps = [f.stamp_s for f in clip.meta.frames]
    assert stamps[0] == 0.0 and stamps[-1] == pytest.approx(27.0, abs=TOL)
    assert len(stamps) == round(27 * FPS) + 1 and len(set(stamps)) == len(stamps)
    assert clip.meta.trigger == "intervention"
    assert [t.trigger for t in clip.meta.triggers] == ["high_sigma", "intervention"]


def test_endless_triggers_make_clips_of_at_most_max_clip_s_with_no_frame_twice() -> None:
    rec = ClipRecorder(max_clip_s=30.0)
    triggers = {float(t): "high_sigma" for t in range(12, 100, 2)}  # every 2 s
    clips = drive(rec, 120.0, triggers)
    assert len(clips) >= 3
    seen: list[float] = []
    for c in clips:
        stamps = [f.stamp_s for f in c.meta.frames]
        assert stamps[-1] - stamps[0] <= 30.0 + TOL
        seen += stamps
    assert len(seen) == len(set(seen)), "a frame is in two clips"
    listed = [t.stamp_s for c in clips for t in c.meta.triggers]
    assert listed == sorted(triggers)  # every trigger is in exactly one clip


def test_a_trigger_after_a_full_clip_starts_after_its_last_frame() -> None:
    rec = ClipRecorder(max_clip_s=20.0)
    clips = drive(rec, 60.0, {10.0: "capture", 14.0: "capture", 18.0: "capture", 22.0: "estop"})
    a, b = clips
    assert a.meta.frames[0].stamp_s == 0.0
    assert a.meta.frames[-1].stamp_s == pytest.approx(20.0, abs=TOL)  # full at 20 s
    assert [t.stamp_s for t in a.meta.triggers] == [10.0, 14.0, 18.0]
    assert b.meta.frames[0].stamp_s == pytest.approx(20.1, abs=TOL)  # not 12 s: no frame twice
    assert b.meta.trigger == "estop" and b.meta.frames[-1].stamp_s == pytest.approx(27.0, abs=TOL)


def test_flush_writes_the_open_clip_with_what_it_has_and_reset_forgets_the_ring() -> None:
    rec = ClipRecorder()
    drive(rec, 20.0, {19.0: "estop"})
    (clip,) = rec.flush()
    assert clip.meta.frames[-1].stamp_s == pytest.approx(20.0, abs=TOL)
    rec.add_frame(frame(21.0))
    rec.reset()
    rec.add_frame(frame(0.5))  # a restarted clock is fine after reset
    rec.trigger(Trigger("capture", 0.5, 0.0), context())
    (after,) = rec.flush()
    assert [f.stamp_s for f in after.meta.frames] == [0.5]


def test_a_trigger_with_no_frames_makes_no_clip() -> None:
    rec = ClipRecorder()
    rec.trigger(Trigger("capture", 5.0, 0.0), context())
    assert rec.poll(100.0) == [] and rec.empty_dropped == 1


def test_the_ring_keeps_its_window_and_refuses_stamps_that_go_back() -> None:
    ring = FrameRing(keep_s=2.0, max_frames=1000)
    for n in range(50):
        ring.append(frame(n / FPS))
    kept = ring.since(float("-inf"), float("-inf"))
    assert kept[0].stamp_s == pytest.approx(4.9 - 2.0) and kept[-1].stamp_s == pytest.approx(4.9)
    with pytest.raises(ValueError, match="frame stamps must increase"):
        ring.append(frame(1.0))
    small = FrameRing(keep_s=100.0, max_frames=5)
    for n in range(8):
        small.append(frame(float(n)))
    assert len(small) == 5


def test_bad_settings_and_triggers_are_refused() -> None:
    with pytest.raises(ValueError, match="must hold before_s"):
        ClipRecorder(before_s=10.0, after_s=5.0, max_clip_s=12.0)
    with pytest.raises(ValueError, match="unknown clip trigger"):
        Trigger("sneeze", 1.0, 0.0)  # type: ignore[arg-type]
    assert set(TRIGGER_PRIORITY) == set(CLIP_TRIGGERS)
