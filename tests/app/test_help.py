"""Help requests on the server: a robot's request is stored once and listed open; a person's
answer is an intervention, an audit row and an ``answer_help`` command in one transaction;
a second answer, a viewer and an answer the robot does not accept are refused; a run that
ends with a request unanswered records it as an intervention all the same."""

from __future__ import annotations

import json
from datetime import UTC, datetime, timedelta
from typing import Any

from migrations.m0006_help_requests import SQL
from tests.fleet import Fleet

API = "/api/v1"


def _run(fleet: Fleet) -> str:
    agro = fleet.auth("agronomist")
    field = fleet.client.post(
        f"{API}/fields", headers=agro, json={"name": "north", "crop": "corn", "row_spacing_m": 0.76}
    ).json()
    r = fleet.client.post(
        f"{API}/robots/{fleet.robot_id}/runs",
        headers=agro,
        json={"field_id": field["id"], "row": "4", "speed_mps": 0.5, "growth_stage": "late"},
    )
    assert r.status_code == 201, r.text
    return str(r.json()["id"])


ASKED_AGO_S = 30.0  # the robot's messages are stamped this long before the test sends them


def _send(fleet: Fleet, *bodies: tuple[int, dict[str, Any]]) -> dict[str, Any]:
    """Envelopes (seq, body) from the robot through the backlog endpoint, stamped
    ``ASKED_AGO_S`` ago (plus a millisecond a seq, to keep their order)."""
    t0 = datetime.now(UTC) - timedelta(seconds=ASKED_AGO_S)
    r = fleet.client.post(
        f"{API}/robots/{fleet.robot_id}/batch",
        headers=fleet.auth("robot"),
        json={
            "messages": [
                {
                    "seq": seq,
                    "time_utc": (t0 + timedelta(milliseconds=seq)).isoformat(),
                    "body": body,
                }
                for seq, body in bodies
            ]
        },
    )
    assert r.status_code == 200, r.text
    return dict(r.json())


def _help(run_id: str, help_id: str = "h1", **extra: Any) -> dict[str, Any]:
    return {
        "kind": "help_request",
        "run_id": run_id,
        "help_id": help_id,
        "distance_along_row_m": 12.4,
        "cause": "stalk_contact",
        "reason": "touched a stalk at 12.4 m: put it back in the lane",
        **extra,
    }


def _rows(fleet: Fleet, sql: str, *args: Any) -> list[dict[str, Any]]:
    with fleet.db.read() as conn:
        return [dict(r) for r in conn.execute(sql, args)]


def test_a_request_is_stored_once_and_listed_open(fleet: Fleet) -> None:
    run_id = _run(fleet)
    viewer = fleet.auth("viewer")
    ack = _send(fleet, (1, _help(run_id)))
    assert ack["stored"] == 1
    # the same request again in a new envelope (a resend from a new outbox): stored once
    assert _send(fleet, (2, _help(run_id)))["stored"] == 1
    assert len(_rows(fleet, "SELECT id FROM help_requests")) == 1
    page = fleet.client.get(f"{API}/help-requests?state=open", headers=viewer).json()
    assert page["total"] == 1
    (req,) = page["items"]
    assert req["state"] == "open" and req["robot_name"] == "r1" and req["run_id"] == run_id
    assert req["reason"].startswith("touched a stalk at 12.4 m")
    assert req["accepts"] == ["resume", "skip_row", "stop_run"]
    assert ASKED_AGO_S <= req["waited_s"] < ASKED_AGO_S + 10
    assert req["answer"] is None and req["command_id"] is None
    one = fleet.client.get(f"{API}/help-requests/{req['id']}", headers=viewer).json()
    assert one["waited_s"] >= req["waited_s"]  # still waiting: the clock runs on
    assert {**one, "waited_s": 0} == {**req, "waited_s": 0}
    assert (
        fleet.client.get(f"{API}/help-requests?state=answered", headers=viewer).json()["total"] == 0
    )
    other = fleet.client.get(
        f"{API}/help-requests?robot_id={fleet.other_robot_id}", headers=viewer
    ).json()
    assert other["total"] == 0
    assert fleet.client.get(f"{API}/help-requests/999", headers=viewer).status_code == 404
    bad = fleet.client.get(f"{API}/help-requests?state=waiting", headers=viewer)
    assert bad.status_code == 422
    # the robot does not count it as an intervention: only the answer (or the run's end) does
    assert _rows(fleet, "SELECT id FROM interventions") == []


def test_an_answer_is_an_intervention_an_audit_row_and_a_command(fleet: Fleet, monkeypatch) -> None:
    run_id = _run(fleet)
    broker = fleet.client.app.state.broker  # type: ignore[attr-defined]
    published: list[tuple[str, Any]] = []
    monkeypatch.setattr(broker, "publish", lambda topic, event: published.append((topic, event)))
    _send(fleet, (1, _help(run_id)))
    assert [(t, e.state) for t, e in published if t == "help"] == [("help", "open")]
    (req,) = fleet.client.get(f"{API}/help-requests", headers=fleet.auth("viewer")).json()["items"]
    r = fleet.client.post(
        f"{API}/help-requests/{req['id']}/answer",
        headers=fleet.auth("agronomist"),
        json={"answer": "resume", "note": "moved it back into the lane"},
    )
    assert r.status_code == 200, r.text
    done = r.json()
    assert done["state"] == "answered" and done["answer"] == "resume"
    assert (
        done["answered_by"] == "user:agronomist" and done["note"] == "moved it back into the lane"
    )
    assert ASKED_AGO_S <= done["waited_s"] < ASKED_AGO_S + 10 and done["answered_utc"]
    # the tablets hear of it: the command, the intervention and the answered request
    topics = [t for t, _ in published]
    assert topics[-3:] == ["commands", "interventions", "help"]
    assert published[-1][1].state == "answered" and published[-3][1].name == "answer_help"
    # answered, the wait is over: it no longer grows
    assert (
        fleet.client.get(f"{API}/help-requests/{req['id']}", headers=fleet.auth("viewer")).json()[
            "waited_s"
        ]
        == done["waited_s"]
    )
    (iv,) = _rows(fleet, "SELECT * FROM interventions")
    assert iv["id"] == done["intervention_id"] and iv["run_id"] == run_id
    assert iv["cause"] == "stalk_contact" and iv["distance_along_row_m"] == 12.4
    assert iv["note"] == "moved it back into the lane" and iv["initiated_by"] == "user:agronomist"
    (cmd,) = _rows(fleet, "SELECT * FROM commands WHERE name = 'answer_help'")
    assert cmd["id"] == done["command_id"] and cmd["robot_id"] == fleet.robot_id
    assert cmd["state"] == "queued"
    assert json.loads(cmd["args"]) == {
        "help_id": "h1",
        "answer": "resume",
        "note": "moved it back into the lane",
    }
    (audit,) = _rows(fleet, "SELECT * FROM audit WHERE action = 'help.answer'")
    assert audit["actor"] == "user:agronomist" and audit["target"] == "robot:r1"
    detail = json.loads(audit["detail"])
    assert detail["command_id"] == cmd["id"] and detail["intervention_id"] == iv["id"]
    assert detail["answer"] == "resume" and detail["help_id"] == "h1"
    # the command shows on the commands API, arguments and all (the tablet follows it there)
    shown = fleet.client.get(f"{API}/commands/{cmd['id']}", headers=fleet.auth("viewer")).json()
    assert shown["name"] == "answer_help" and shown["args"]["answer"] == "resume"
    # a second answer, by anyone, is refused and changes nothing
    again = fleet.client.post(
        f"{API}/help-requests/{req['id']}/answer",
        headers=fleet.auth("admin"),
        json={"answer": "stop_run"},
    )
    assert again.status_code == 409
    assert "answered already by user:agronomist" in again.json()["detail"]
    assert len(_rows(fleet, "SELECT id FROM interventions")) == 1
    assert len(_rows(fleet, "SELECT id FROM commands WHERE name = 'answer_help'")) == 1
    # the run's end after an answer adds nothing: the answer was the intervention
    _send(
        fleet,
        (
            2,
            {
                "kind": "run_ended",
                "run_id": run_id,
                "distance_driven_m": 20,
                "end_reason": "completed",
            },
        ),
    )
    assert len(_rows(fleet, "SELECT id FROM interventions")) == 1
    run = fleet.client.get(f"{API}/runs/{run_id}", headers=fleet.auth("viewer")).json()
    assert run["interventions"] == 1


def test_a_viewer_is_refused_and_an_answer_not_accepted_is_a_conflict(fleet: Fleet) -> None:
    run_id = _run(fleet)
    _send(fleet, (1, _help(run_id, accepts=["resume", "stop_run"])))
    (req,) = fleet.client.get(f"{API}/help-requests", headers=fleet.auth("viewer")).json()["items"]
    assert req["accepts"] == ["resume", "stop_run"]
    url = f"{API}/help-requests/{req['id']}/answer"
    r = fleet.client.post(url, headers=fleet.auth("viewer"), json={"answer": "resume"})
    assert r.status_code == 403
    assert "agronomists and admins" in r.json()["detail"]
    r = fleet.client.post(url, headers=fleet.auth("robot"), json={"answer": "resume"})
    assert r.status_code == 403
    r = fleet.client.post(url, headers=fleet.auth("agronomist"), json={"answer": "skip_row"})
    assert r.status_code == 409
    assert "does not accept 'skip_row'" in r.json()["detail"]
    assert "resume, stop_run" in r.json()["detail"]
    r = fleet.client.post(url, headers=fleet.auth("agronomist"), json={"answer": "fly"})
    assert r.status_code == 422
    r = fleet.client.post(
        f"{API}/help-requests/999/answer",
        headers=fleet.auth("agronomist"),
        json={"answer": "resume"},
    )
    assert r.status_code == 404
    assert _rows(fleet, "SELECT id FROM interventions") == []
    assert _rows(fleet, "SELECT id FROM commands WHERE name = 'answer_help'") == []
    assert _rows(fleet, "SELECT id FROM audit WHERE action = 'help.answer'") == []
    # an admin may answer
    r = fleet.client.post(url, headers=fleet.auth("admin"), json={"answer": "stop_run"})
    assert r.status_code == 200 and r.json()["answer"] == "stop_run"
    assert r.json()["note"] == ""
    (iv,) = _rows(fleet, "SELECT note FROM interventions")
    assert iv["note"] == "stop_run"  # no note given: the answer says what was done


def test_a_run_that_ends_unanswered_records_its_requests_as_interventions(fleet: Fleet) -> None:
    run_id = _run(fleet)
    _send(
        fleet,
        (1, _help(run_id, "h1")),
        (2, _help(run_id, "h2", cause="stalled", distance_along_row_m=15.0)),
    )
    first = fleet.client.get(f"{API}/help-requests?state=open", headers=fleet.auth("viewer"))
    assert first.json()["total"] == 2
    oldest = first.json()["items"][-1]  # newest first
    assert oldest["help_id"] == "h1"
    r = fleet.client.post(
        f"{API}/help-requests/{oldest['id']}/answer",
        headers=fleet.auth("agronomist"),
        json={"answer": "resume", "note": "put it back"},
    )
    assert r.status_code == 200
    _send(
        fleet,
        (
            3,
            {"kind": "run_ended", "run_id": run_id, "distance_driven_m": 15, "end_reason": "estop"},
        ),
    )
    ended = fleet.client.get(f"{API}/help-requests?state=ended", headers=fleet.auth("viewer"))
    (req,) = ended.json()["items"]
    assert req["help_id"] == "h2" and req["note"] == "unanswered: the run ended (estop)"
    assert req["ended_utc"] is not None and req["answer"] is None
    ivs = _rows(fleet, "SELECT * FROM interventions ORDER BY id")
    assert [(i["cause"], i["distance_along_row_m"], i["note"]) for i in ivs] == [
        ("stalk_contact", 12.4, "put it back"),
        ("stalled", 15.0, "unanswered: the run ended (estop)"),
    ]
    assert ivs[1]["id"] == req["intervention_id"] and ivs[1]["initiated_by"] == "robot"
    late = fleet.client.post(
        f"{API}/help-requests/{req['id']}/answer",
        headers=fleet.auth("agronomist"),
        json={"answer": "resume"},
    )
    assert late.status_code == 409 and "ended already" in late.json()["detail"]
    # a request that arrives after its run ended has nothing to wait for: ended at once
    _send(fleet, (4, _help(run_id, "h3")))
    (h3,) = [
        r for r in _rows(fleet, "SELECT help_id, state FROM help_requests") if r["help_id"] == "h3"
    ]
    assert h3["state"] == "ended"
    assert len(_rows(fleet, "SELECT id FROM interventions")) == 3
    m = fleet.client.get(
        f"{API}/metrics/m-per-intervention?group_by=run", headers=fleet.auth("viewer")
    ).json()
    assert m["groups"][0]["interventions"] == 3


def test_a_request_of_an_unknown_run_is_kept_as_an_event(fleet: Fleet) -> None:
    _send(fleet, (1, _help("no-such-run")))
    assert _rows(fleet, "SELECT id FROM help_requests") == []
    (ev,) = _rows(fleet, "SELECT name, detail FROM events")
    assert ev["name"] == "help_request_for_unknown_run"
    assert json.loads(ev["detail"])["help_id"] == "h1"


def test_the_table_has_a_column_for_each_wire_field() -> None:
    from app.services.ingest import wire_fields
    from cropfollow.messages import HelpRequestBody

    for name in wire_fields(HelpRequestBody):
        assert f"\n    {name} " in SQL, name


def test_a_request_whose_run_end_never_came_ends_when_the_robot_reports_no_run(
    fleet: Fleet,
) -> None:
    """A robot restarted mid-run never sends its run's end; its next status (no run) ends
    the open request, which is recorded as an intervention as a run's end would."""
    run_id = _run(fleet)
    waiting = {"kind": "status", "mode": "help", "run_id": run_id}
    _send(fleet, (1, _help(run_id, "h1")), (2, waiting))
    assert _rows(fleet, "SELECT state FROM help_requests") == [{"state": "open"}]  # on its run
    _send(fleet, (3, {"kind": "status", "mode": "idle", "run_id": None}))
    (req,) = _rows(fleet, "SELECT state, note, intervention_id FROM help_requests")
    assert req["state"] == "ended" and "reported idle with no run" in req["note"]
    (iv,) = _rows(fleet, "SELECT id, cause FROM interventions")
    assert iv == {"id": req["intervention_id"], "cause": "stalk_contact"}
