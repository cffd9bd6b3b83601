"""The closed loop asking for help: against a live fleet server the robot stops at each
intervention, asks, and stands still until a person answers through the API; a resume goes
on, a skip ends the row; the server counts each intervention once (from the answers, none
from the robot). Without a server: a stalk contact's request and a stop; the camera preview
is offered rendered frames only while a feed wants them; the default sends interventions as
before."""

from __future__ import annotations

import json
import threading
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

import sim.closed_loop as closed_loop
from cropfollow.messages import Command, HelpRequestBody, InterventionBody
from robot_agent.fleet import FleetReporter
from robot_agent.link import Outbox
from robot_agent.robot import FleetLink
from sim.closed_loop import LoopResult, LoopSpec, run_loop
from sim.noise_perception import ErrorComponent
from sim.scenario import load_scenario
from sim.world import Intervention, SimWorld
from tests.fleet import Fleet, LiveServer
from tests.waiting import until

RUN_S = 90.0  # the blind robot's 2.5 m (two stalls, 4.4 s simulated) take ~3 s here, loaded


def _blind_metrics(tmp_path: Path) -> Path:
    """Perception errors of ~30° and half a lane: the robot's safety stops it, again and
    again (a stall: a person must come), as in test_closed_loop's blind robot."""
    h, d = ErrorComponent(30.0, 0.3), ErrorComponent(0.4, 0.3)
    path = tmp_path / "metrics.json"
    l1 = {
        name: {"median": c.sigma * 0.6745, "p95": c.sigma * 2.2}
        for name, c in (("heading_deg", h), ("distance_ratio", d))
    }
    path.write_text(json.dumps({"model_l1": l1}))
    return path


def _started(fleet: FleetReporter, run_id: str = "r1") -> None:
    args = {"run_id": run_id, "field_id": 1, "row": "3", "speed_mps": 0.5, "growth_stage": "late"}
    cmd = Command(id="start", name="start_run", args=args, issued_utc=datetime.now(UTC))
    assert fleet.handle(cmd).state == "done" and fleet.take_run() is not None


def _answering(
    outbox: Outbox,
    fleet: FleetReporter,
    answer: str,
    note: str,
    asked: list[HelpRequestBody],
    ready: Callable[[], bool] = lambda: True,
) -> Callable[[], bool]:
    """A person answering the robot's request from the link's side, as the server's command
    would, once ``ready()``: the predicate to wait on (True once answered; the requests
    seen go into ``asked``)."""

    def person() -> bool:
        reqs = [e.body for e in outbox.pending() if isinstance(e.body, HelpRequestBody)]
        if not reqs or not fleet.waiting_for_help() or not ready():
            return False
        asked.extend(reqs)
        args = {"help_id": reqs[0].help_id, "answer": answer, "note": note}
        cmd = Command(id="a1", name="answer_help", args=args, issued_utc=datetime.now(UTC))
        return fleet.handle(cmd).state == "done"

    return person


def test_a_person_answers_each_request_through_the_api_and_the_run_goes_on(
    fleet: Fleet, tmp_path: Path, monkeypatch
) -> None:
    # a stall after 1 s standing rather than 5: the same two stalls, 4 s of simulation, not 12
    monkeypatch.setattr(closed_loop, "STALL_S", 1.0)
    spec = LoopSpec(
        load_scenario("late-straight"), distance_m=2.5, metrics_path=_blind_metrics(tmp_path)
    )
    agro, viewer = fleet.auth("agronomist"), fleet.auth("viewer")
    with (
        LiveServer(fleet.settings) as server,
        FleetLink(
            server.http, fleet.robot_id, fleet.robot_key, tmp_path / "outbox.db", "m1", "test"
        ) as link,
    ):
        api = f"{server.http}/api/v1"
        field = httpx.post(
            f"{api}/fields", headers=agro, json={"name": "f", "crop": "corn", "row_spacing_m": 0.76}
        ).json()
        run = httpx.post(
            f"{api}/robots/{fleet.robot_id}/runs",
            headers=agro,
            json={"field_id": field["id"], "row": "2", "speed_mps": 0.5, "growth_stage": "late"},
        ).json()
        until(link.reporter.take_run, timeout_s=RUN_S, what="the start_run command")
        done: dict[str, LoopResult] = {}
        loop = threading.Thread(
            target=lambda: done.update(r=run_loop(spec, fleet=link.reporter, ask_for_help=True)),
            daemon=True,
        )
        loop.start()
        answered: list[dict[str, Any]] = []
        modes: list[str] = []

        def answer_open() -> bool:
            """The person at the field edge: answer each open request (resume the first,
            skip the rest of the row at the second); True once the loop has ended."""
            items = httpx.get(
                f"{api}/help-requests?state=open&robot_id={fleet.robot_id}", headers=viewer
            ).json()["items"]
            for req in items:
                modes.append(
                    httpx.get(f"{api}/robots/{fleet.robot_id}", headers=viewer).json()["mode"]
                )
                reply = "resume" if not answered else "skip_row"
                r = httpx.post(
                    f"{api}/help-requests/{req['id']}/answer",
                    headers=agro,
                    json={"answer": reply, "note": f"{reply} #{len(answered) + 1}"},
                )
                assert r.status_code == 200, r.text
                answered.append(r.json())
            return not loop.is_alive()

        until(answer_open, timeout_s=RUN_S, what="the run to end with its requests answered")
        result = done["r"]
        print(
            "LOOP", result.wall_s, result.sim_time_s, answered and [a["waited_s"] for a in answered]
        )
        link.reporter.end_run(result.distance_m, result.end_reason)  # as serve_runs does
        ended = until(
            lambda: (
                (r := httpx.get(f"{api}/runs/{run['id']}", headers=viewer).json())["end_reason"]
                and r
            ),
            timeout_s=RUN_S,
            what="the run's end on the server",
        )
        acks = until(
            lambda: all(
                httpx.get(f"{api}/commands/{a['command_id']}", headers=viewer).json()["state"]
                == "done"
                for a in answered
            ),
            timeout_s=RUN_S,
            what="the robot's acks of the answers",
        )
        ivs = httpx.get(f"{api}/interventions?run_id={run['id']}", headers=viewer).json()
        reqs = httpx.get(f"{api}/help-requests?robot_id={fleet.robot_id}", headers=viewer).json()
    assert acks
    assert [a["answer"] for a in answered] == ["resume", "skip_row"]
    assert [iv.get("answer") for iv in result.interventions] == ["resume", "skip_row"]
    # the skip ended the row where it stood (where it asked), completed, short of the
    # distance asked for
    assert result.end_reason == "completed" and result.distance_m < spec.distance_m
    assert result.distance_m == pytest.approx(result.interventions[1]["s_m"], abs=0.05)
    assert ended["end_reason"] == "completed"
    assert ended["distance_m"] == pytest.approx(result.distance_m)
    # counted once: the robot's two stalls are the server's two interventions, both answers
    assert ivs["total"] == len(result.interventions) == 2
    assert sorted(iv["note"] for iv in ivs["items"]) == ["resume #1", "skip_row #2"]
    assert {iv["initiated_by"] for iv in ivs["items"]} == {"user:agronomist"}
    assert {iv["cause"] for iv in ivs["items"]} == {"stalled"}
    assert reqs["total"] == 2 and {r["state"] for r in reqs["items"]} == {"answered"}
    assert all(r["reason"].startswith("stood still 1 s at ") for r in reqs["items"])
    assert "help" in modes  # the fleet saw the robot waiting for help


class _Feed:
    """A preview feed that wants a frame every ``every`` steps it is asked, or whenever
    ``when()`` says so."""

    def __init__(self, every: int = 0, when: Callable[[], bool] | None = None) -> None:
        self.every, self.when, self.asked = every, when, 0
        self.frames: list[np.ndarray] = []

    def wanted(self, now_s: float) -> bool:
        self.asked += 1
        if self.when is not None:
            return self.when()
        return self.asked % self.every == 0

    def offer(self, frame_bgr: np.ndarray, now_s: float) -> bool:
        self.frames.append(frame_bgr)
        return True


class _OneContactWorld(SimWorld):
    """A world whose robot touches a stalk once, at 1.5 m along the row."""

    def _check_intervention(self, s: float, e: float) -> None:
        if s >= 1.5 and not self.interventions:
            st = self.body.state
            self.interventions.append(Intervention(self.t_s, s, "stalk_contact", st.x_m, st.y_m))
            self.place_in_lane(s)


def test_a_stalk_contact_asks_and_a_stop_ends_the_run(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setattr(closed_loop, "SimWorld", _OneContactWorld)
    outbox = Outbox(tmp_path / "outbox.db")
    fleet = FleetReporter(outbox, "m1", "test")
    _started(fleet)
    asked: list[HelpRequestBody] = []
    # a tablet watching the waiting robot: it is sent the view where the robot stopped
    feed = _Feed(when=fleet.waiting_for_help)
    fleet.preview = feed

    # once the watching tablet has had the robot's picture
    person = _answering(outbox, fleet, "stop_run", "end it", asked, lambda: len(feed.frames) >= 2)
    answering = threading.Thread(target=lambda: until(person, timeout_s=RUN_S), daemon=True)
    answering.start()
    spec = LoopSpec(load_scenario("late-straight"), system="oracle", distance_m=4.0)
    result = run_loop(spec, fleet=fleet, ask_for_help=True)
    answering.join(RUN_S)
    (req,) = asked
    # 1.5 m of the row is 1.0 m of the run (it starts at sim.world.START_S_M, 0.5 m)
    assert req.cause == "stalk_contact" and req.distance_along_row_m == pytest.approx(1.0, abs=0.05)
    assert (
        req.reason
        == f"touched a stalk at {req.distance_along_row_m:.1f} m: put it back in the lane"
    )
    assert result.end_reason == "stopped" and result.distance_m < 2.0
    assert [iv["answer"] for iv in result.interventions] == ["stop_run"]
    assert not [e for e in outbox.pending() if isinstance(e.body, InterventionBody)]
    # the picture while it waited: one render of where it stood, offered again and again
    assert feed.frames[0].shape == (240, 320, 3) and feed.frames[0].std() > 5
    assert all(f is feed.frames[0] for f in feed.frames)


def test_without_help_the_robot_reports_interventions_as_before(
    tmp_path: Path, monkeypatch
) -> None:
    monkeypatch.setattr(closed_loop, "SimWorld", _OneContactWorld)
    outbox = Outbox(tmp_path / "outbox.db")
    fleet = FleetReporter(outbox, "m1", "test")
    _started(fleet)
    result = run_loop(
        LoopSpec(load_scenario("late-straight"), system="oracle", distance_m=2.0), fleet
    )
    assert result.end_reason == "completed" and len(result.interventions) == 1
    assert "answer" not in result.interventions[0]
    kinds = [e.body.kind for e in outbox.pending()]
    assert kinds.count("intervention") == 1 and "help_request" not in kinds
    with pytest.raises(ValueError, match="ask_for_help needs a fleet"):
        run_loop(LoopSpec(load_scenario("late-straight"), distance_m=1.0), ask_for_help=True)


def test_the_preview_is_offered_rendered_frames_only_when_wanted(tmp_path: Path) -> None:
    fleet = FleetReporter(Outbox(tmp_path / "outbox.db"), "m1", "test")
    _started(fleet)
    spec = LoopSpec(load_scenario("late-straight"), system="oracle", distance_m=1.0, seed=2)
    plain = run_loop(spec)
    feed = _Feed(every=50)
    fleet.preview = feed
    watched = run_loop(spec, fleet=fleet)
    steps = feed.asked  # asked once a step
    assert steps > 100 and len(feed.frames) == steps // 50
    frame = feed.frames[0]
    assert frame.shape == (240, 320, 3) and frame.dtype == np.uint8 and frame.std() > 5
    assert not np.array_equal(feed.frames[0], feed.frames[-1])  # the view moves on
    # a preview changes nothing the run measures (it renders apart from the world's frames)
    assert watched.trace == plain.trace


@pytest.mark.parametrize(("flag", "asks"), [([], False), (["--ask-for-help"], True)])
def test_sim_robot_takes_ask_for_help(
    monkeypatch, tmp_path: Path, flag: list[str], asks: bool
) -> None:
    import sim.fleet_robot
    from cropfollow_tools.cli import main

    specs: list[Any] = []
    monkeypatch.setattr(sim.fleet_robot, "serve", lambda spec, log: specs.append(spec) or 0)
    monkeypatch.setenv("CROPFOLLOW_ROBOT_KEY", "cfr_1_test")
    argv = ["sim", "robot", "--server", "http://127.0.0.1:1", "--robot-id", "1"]
    assert main([*argv, "--outbox", str(tmp_path / "o.db"), *flag]) == 0
    (spec,) = specs
    assert spec.ask_for_help is asks


def test_a_scripted_obstacle_asks_once_and_a_resume_goes_on(tmp_path: Path) -> None:
    """The demo's fallen stalk: the robot stops at it and asks; resumed, it drives the rest
    of the run and never asks about it again."""
    outbox = Outbox(tmp_path / "outbox.db")
    fleet = FleetReporter(outbox, "m1", "test")
    _started(fleet)
    asked: list[HelpRequestBody] = []

    person = _answering(outbox, fleet, "resume", "lifted it", asked)
    answering = threading.Thread(target=lambda: until(person, timeout_s=RUN_S), daemon=True)
    answering.start()
    spec = LoopSpec(load_scenario("late-straight"), system="oracle", distance_m=2.0)
    result = run_loop(spec, fleet=fleet, ask_for_help=True, obstacle_at_m=0.5)
    answering.join(RUN_S)
    (req,) = asked
    assert req.cause == "other" and req.distance_along_row_m == pytest.approx(0.5, abs=0.05)
    assert req.reason.startswith("a fallen stalk lies across the row at 0.5 m")
    assert result.end_reason == "completed" and result.distance_m >= 2.0
    assert [iv["answer"] for iv in result.interventions] == ["resume"]
    with pytest.raises(ValueError, match="obstacle_at_m needs ask_for_help"):
        run_loop(spec, fleet=fleet, obstacle_at_m=0.5)
