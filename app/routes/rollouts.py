"""Staged rollouts: create, watch, pause, resume, abort, roll back (admins act, viewers read)."""

from __future__ import annotations

from typing import Any, Literal

from fastapi import APIRouter, HTTPException, Request
from pydantic import BaseModel, ConfigDict, Field

from app.deps import Admin, Db, Viewer, audit, not_found
from app.pagination import Paging, page
from app.routes.robots import liveness
from app.services import rollouts

router = APIRouter(tags=["rollouts"])


class RolloutCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    version: str
    stages: list[list[int]] = Field(
        min_length=1, description="robot ids per stage: the canary robots first, then groups"
    )
    max_failures: int = Field(default=0, ge=0, description="failures tolerated before halting")


def _wake(request: Request, robots: list[int], rollout: dict[str, Any] | None) -> None:
    for rid in robots:
        request.app.state.links.wake(rid)
    if rollout is not None:
        request.app.state.broker.publish("rollouts", rollout)


@router.get("/rollouts")
def list_rollouts(db: Db, who: Viewer, paging: Paging) -> dict[str, Any]:
    with db.read() as conn:
        return page(conn, "rollouts", [], [], "id DESC", paging)


@router.post("/rollouts", status_code=201)
def create_rollout(body: RolloutCreate, request: Request, db: Db, who: Admin) -> dict[str, Any]:
    with db.write() as conn:
        try:
            rid = rollouts.create(conn, body.version, body.stages, body.max_failures, who.label)
        except rollouts.RolloutError as exc:
            raise HTTPException(422, str(exc)) from exc
        woken = rollouts.step(conn, rid)
        audit(
            conn,
            who,
            "rollout.create",
            f"rollout:{rid}",
            version=body.version,
            stages=body.stages,
            max_failures=body.max_failures,
        )
        out = rollouts.get(conn, rid)
    _wake(request, woken, out)
    return out  # type: ignore[return-value]


@router.get("/rollouts/{rollout_id}")
def get_rollout(rollout_id: int, request: Request, db: Db, who: Viewer) -> dict[str, Any]:
    """The rollout and each robot's state in it, with its link: a robot ``deploying`` while
    not online is ``waiting`` (offline robots wait; they do not fail)."""
    with db.read() as conn:
        out = rollouts.get(conn, rollout_id)
        if out is None:
            raise not_found(f"rollout {rollout_id}")
        seen = dict(conn.execute("SELECT id, last_seen_utc FROM robots").fetchall())
    for r in out["robots"]:
        r["link"] = liveness(
            {"last_seen_utc": seen.get(r["robot_id"])},
            request.app.state.settings,
            request.app.state.links.connected(r["robot_id"]),
        )
        r["waiting"] = r["state"] in ("deploying", "rolling_back") and r["link"] != "online"
    return out


@router.post("/rollouts/{rollout_id}/{action}")
def rollout_action(
    rollout_id: int,
    action: Literal["pause", "resume", "abort", "rollback"],
    request: Request,
    db: Db,
    who: Admin,
) -> dict[str, Any]:
    with db.write() as conn:
        if rollouts.get(conn, rollout_id) is None:
            raise not_found(f"rollout {rollout_id}")
        try:
            woken = rollouts.act(conn, rollout_id, action)
        except rollouts.RolloutError as exc:
            raise HTTPException(409, str(exc)) from exc
        audit(conn, who, f"rollout.{action}", f"rollout:{rollout_id}")
        out = rollouts.get(conn, rollout_id)
    _wake(request, woken, out)
    return out  # type: ignore[return-value]
