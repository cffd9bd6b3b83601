"""The robot's side of a help request: asking holds it like a pause (mode "help") and sends
a HelpRequestBody, never an intervention; ``answer_help`` resume / skip_row / stop_run do what
they say; an answer to a request that is not open is rejected; a stop or an e-stop ends the
wait; the camera preview hook reaches the feed only when there is one."""

from __future__ import annotations

import threading
from datetime import UTC, datetime
from typing import Any

import numpy as np
import pytest

from cropfollow.messages import Command, HelpRequestBody, StatusBody
from robot_agent.fleet import FleetReporter
from robot_agent.link import Outbox
from robot_agent.robot import fleet_step


class _Agent:
    """What the reporter touches of the agent: its last record, resets and e-stops."""

    def __init__(self) -> None:
        self.last_record = None
        self.held = False
        self.resets: list[str] = []
        self.estops: list[str] = []

    def reset_safety(self, reason: str) -> None:
        self.resets.append(reason)

    def estop(self, reason: str) -> None:
        self.estops.append(reason)


def _command(name: str, args: dict[str, Any] | None = None, cid: str = "c") -> Command:
    return Command(id=cid, name=name, args=args or {}, issued_utc=datetime.now(UTC))  # type: ignore[arg-type]


def _started(tmp_path) -> tuple[FleetReporter, Outbox]:  # type: ignore[no-untyped-def]
    tmp_path.mkdir(parents=True, exist_ok=True)
    outbox = Outbox(tmp_path / "outbox.db")
    fleet = FleetReporter(outbox, "m1", "test")
    args = {"run_id": "r1", "field_id": 1, "row": "3", "speed_mps": 0.5, "growth_stage": "late"}
    assert fleet.handle(_command("start_run", args, "start")).state == "done"
    assert fleet.take_run() is not None
    return fleet, outbox


def _answer(fleet: FleetReporter, help_id: str, answer: str, note: str = "") -> Any:
    args = {"help_id": help_id, "answer": answer, "note": note}
    return fleet.handle(_command("answer_help", args, f"a-{answer}"))


def _kinds(outbox: Outbox) -> list[str]:
    return [e.body.kind for e in outbox.pending()]


def test_asking_sends_the_request_and_holds_the_robot(tmp_path) -> None:
    fleet, outbox = _started(tmp_path)
    agent = _Agent()
    assert not fleet.paused() and not fleet.waiting_for_help()
    help_id = fleet.ask_help(12.4, "stalk_contact", "touched a stalk at 12.4 m: put it back")
    assert fleet.paused() and fleet.waiting_for_help() and fleet.mode == "help"
    (req,) = [e.body for e in outbox.pending() if isinstance(e.body, HelpRequestBody)]
    assert req.help_id == help_id and req.run_id == "r1" and req.cause == "stalk_contact"
    assert req.distance_along_row_m == 12.4 and req.accepts == ["resume", "skip_row", "stop_run"]
    assert req.reason == "touched a stalk at 12.4 m: put it back"
    assert fleet.step(1.0, agent, 12.4) is None and fleet.mode == "help"
    fleet.status(12.4)
    assert [e.body for e in outbox.pending() if isinstance(e.body, StatusBody)][-1].mode == "help"
    with pytest.raises(ValueError, match="already waiting on help request"):
        fleet.ask_help(12.4, "stalled", "again")
    assert fleet.help_answer(help_id) is None
    assert "intervention" not in _kinds(outbox)  # the server records it from the answer


def test_resume_clears_the_hold_and_the_safety_latch(tmp_path) -> None:
    fleet, outbox = _started(tmp_path)
    agent = _Agent()
    help_id = fleet.ask_help(3.0, "lane_departure", "left the lane at 3.0 m")
    ack = _answer(fleet, help_id, "resume", "moved it back into the lane")
    assert ack.state == "done" and ack.detail == "resuming: back in the lane"
    assert not fleet.paused() and not fleet.waiting_for_help()
    assert fleet.step(1.0, agent, 3.0) is None  # the run goes on
    assert agent.resets == ["help answered: resume (moved it back into the lane)"]
    assert fleet.mode == "running"
    answer = fleet.help_answer(help_id)
    assert answer is not None and answer.answer == "resume"
    # answered once: the same request cannot be answered again
    again = _answer(fleet, help_id, "stop_run")
    assert again.state == "rejected" and f"no open help request {help_id}" in again.detail
    assert fleet.step(1.1, agent, 3.0) is None and len(agent.resets) == 1
    assert "intervention" not in _kinds(outbox)


@pytest.mark.parametrize(("answer", "end"), [("skip_row", "completed"), ("stop_run", "stopped")])
def test_skip_row_and_stop_run_end_the_run(tmp_path, answer: str, end: str) -> None:
    fleet, outbox = _started(tmp_path)
    agent = _Agent()
    help_id = fleet.ask_help(7.5, "stalled", "stopped 5 s at 7.5 m")
    assert _answer(fleet, help_id, answer).state == "done"
    assert not fleet.paused()
    assert fleet.step(2.0, agent, 7.5) == end and agent.resets == []
    fleet.end_run(7.5, end)
    ended = [e.body for e in outbox.pending() if e.body.kind == "run_ended"]
    assert [(b.end_reason, b.distance_driven_m) for b in ended] == [(end, 7.5)]  # type: ignore[union-attr]
    assert fleet.run_id is None and fleet.mode == "idle"


def test_an_answer_to_no_open_request_is_rejected(tmp_path) -> None:
    fleet, _ = _started(tmp_path)
    none_open = _answer(fleet, "nope", "resume")
    assert none_open.state == "rejected" and "none is open" in none_open.detail
    help_id = fleet.ask_help(1.0, "stalled", "stuck", accepts=("resume", "stop_run"))
    wrong = _answer(fleet, "nope", "resume")
    assert wrong.state == "rejected" and f"the open one is {help_id}" in wrong.detail
    refused = _answer(fleet, help_id, "skip_row")
    assert refused.state == "rejected" and "one of resume, stop_run" in refused.detail
    bad = fleet.handle(_command("answer_help", {"help_id": help_id, "answer": "fly"}, "bad"))
    assert bad.state == "rejected" and "bad answer_help arguments" in bad.detail
    assert fleet.waiting_for_help()  # none of these answered it


def test_a_stop_or_an_estop_ends_the_wait_without_an_answer(tmp_path) -> None:
    fleet, _ = _started(tmp_path)
    agent = _Agent()
    help_id = fleet.ask_help(1.0, "stalled", "stuck")
    # a pause's resume is not an answer: the robot keeps waiting
    resumed = fleet.handle(_command("resume", cid="r"))
    assert "still waiting on help request" in resumed.detail and fleet.paused()
    assert fleet.handle(_command("estop", cid="e")).state == "done"
    assert not fleet.paused() and fleet.help_answer(help_id) is None
    assert fleet.step(1.0, agent, 1.0) == "estop" and agent.estops
    late = _answer(fleet, help_id, "resume")
    assert late.state == "rejected"
    fleet2, _ = _started(tmp_path / "2")
    fleet2.ask_help(1.0, "stalled", "stuck")
    assert fleet2.handle(_command("stop", cid="s")).state == "done"
    assert not fleet2.paused() and fleet2.step(1.0, agent, 1.0) == "stopped"


def test_asking_needs_a_run_and_a_wire_cause(tmp_path) -> None:
    fleet = FleetReporter(Outbox(tmp_path / "outbox.db"), "m1", "test")
    with pytest.raises(ValueError, match="no run in progress"):
        fleet.ask_help(1.0, "stalled", "stuck")
    fleet, _ = _started(tmp_path / "2")
    with pytest.raises(ValueError, match="unknown help cause"):
        fleet.ask_help(1.0, "fell over", "stuck")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="accepts must be some of"):
        fleet.ask_help(1.0, "stalled", "stuck", accepts=())
    assert not fleet.waiting_for_help()


def test_fleet_step_holds_until_the_answer_comes_from_the_link_thread(tmp_path) -> None:
    fleet, _ = _started(tmp_path)
    agent = _Agent()
    help_id = fleet.ask_help(2.0, "stalk_contact", "touched a stalk at 2.0 m")
    answered = threading.Event()

    def answer_later() -> None:
        assert agent.held  # the loop is holding the robot still
        _answer(fleet, help_id, "skip_row")
        answered.set()

    timer = threading.Timer(0.3, answer_later)
    timer.start()
    assert fleet_step(fleet, agent, 5.0, 2.0) == "completed"  # type: ignore[arg-type]
    timer.join()
    assert answered.is_set() and not agent.held


class _Feed:
    def __init__(self, wanted: bool) -> None:
        self._wanted = wanted
        self.offered: list[tuple[tuple[int, ...], float]] = []

    def wanted(self, now_s: float) -> bool:
        return self._wanted

    def offer(self, frame_bgr: np.ndarray, now_s: float) -> bool:
        self.offered.append((frame_bgr.shape, now_s))
        return True


def test_the_preview_hook_reaches_the_feed_only_when_there_is_one(tmp_path) -> None:
    fleet = FleetReporter(Outbox(tmp_path / "outbox.db"), "m1", "test")
    frame = np.zeros((240, 320, 3), np.uint8)
    assert fleet.preview is None and not fleet.preview_wanted(1.0)
    fleet.offer_frame(frame, 1.0)  # no feed: nothing to do, no error
    feed = _Feed(wanted=True)
    fleet.preview = feed
    assert fleet.preview_wanted(2.0)
    fleet.offer_frame(frame, 2.0)
    assert feed.offered == [((240, 320, 3), 2.0)]
    fleet.preview = _Feed(wanted=False)
    assert not fleet.preview_wanted(3.0)
