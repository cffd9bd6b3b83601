"""Help requests: robots that stopped and asked, and the answers people give from the tablet."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, HTTPException, Query, Request, status

from app.deps import Db, Principal, Viewer, audit, not_found
from app.live import send
from app.pagination import Page, Paging, filters, page
from app.schemas.help import HelpAnswerCreate, HelpRequestPublic, HelpState
from app.services import help as help_requests

router = APIRouter(tags=["help"])

ANSWERING_ROLES = ("agronomist", "admin")


async def answerer(who: Viewer) -> Principal:
    """A person who may answer a robot (checked before the body is read, as roles are)."""
    if who.role not in ANSWERING_ROLES:
        raise HTTPException(
            status.HTTP_403_FORBIDDEN,
            f"agronomists and admins can answer help requests; {who.label} has {who.role}",
        )
    return who


Answerer = Annotated[Principal, Depends(answerer)]


@router.get("/help-requests")
def list_help_requests(
    db: Db,
    who: Viewer,
    paging: Paging,
    state: Annotated[HelpState | None, Query(description="open, answered or ended")] = None,
    robot_id: int | None = None,
) -> Page[HelpRequestPublic]:
    """Help requests, newest first; ``state=open`` is what robots are waiting on now."""
    with db.read() as conn:
        where, args = filters(("h.state = ?", state), ("h.robot_id = ?", robot_id))
        return page(
            conn,
            help_requests.TABLE_SQL,
            where,
            args,
            "h.asked_utc DESC, h.id DESC",
            paging,
            HelpRequestPublic,
            columns=help_requests.COLUMNS,
            convert=help_requests.public,
        )


@router.get("/help-requests/{request_id}")
def get_help_request(request_id: int, db: Db, who: Viewer) -> HelpRequestPublic:
    with db.read() as conn:
        req = help_requests.get(conn, request_id)
    if req is None:
        raise not_found(f"help request {request_id}")
    return req


@router.post("/help-requests/{request_id}/answer")
def answer_help_request(
    request_id: int, body: HelpAnswerCreate, request: Request, db: Db, who: Answerer
) -> HelpRequestPublic:
    """Answer a robot that waits: recorded as an intervention with the note and in the
    audit log, and sent to the robot as an ``answer_help`` command (``command_id``; follow
    it on the commands stream). Agronomists and admins; 409 once answered or ended, or for
    an answer the robot does not accept."""
    with db.write() as conn:
        try:
            done = help_requests.answer(conn, request_id, body.answer, body.note, who.label)
        except help_requests.HelpConflictError as exc:
            raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from exc
        if done is None:
            raise not_found(f"help request {request_id}")
        req = done.request
        audit(
            conn,
            who,
            "help.answer",
            f"robot:{req.robot_name}",
            help_request_id=req.id,
            help_id=req.help_id,
            run_id=req.run_id,
            answer=body.answer,
            note=body.note,
            intervention_id=done.intervention.id,
            command_id=done.command.id,
        )
    send(
        request,
        [req.robot_id],
        ("commands", done.command),
        ("interventions", done.intervention),
        ("help", req),
    )
    return req
