"""Staged rollouts: create, watch, pause, resume, abort, roll back (admins act, viewers read);
and each robot's model updater (its latest state, the states it reached, its generation)."""

from __future__ import annotations

from typing import Literal

from fastapi import APIRouter, HTTPException, Request

from app.deps import Admin, Db, Viewer, audit, not_found
from app.live import send
from app.pagination import Page, Paging, page
from app.schemas.rollouts import (
    RobotUpdater,
    Rollout,
    RolloutCreate,
    RolloutLive,
    RolloutRobotLive,
    RolloutSummary,
)
from app.services import rollouts, updates
from app.services.robots import liveness

router = APIRouter(tags=["rollouts"])


@router.get("/rollouts")
def list_rollouts(db: Db, who: Viewer, paging: Paging) -> Page[RolloutSummary]:
    with db.read() as conn:
        return page(conn, "rollouts", [], [], "id DESC", paging, RolloutSummary)


@router.post("/rollouts", status_code=201)
def create_rollout(body: RolloutCreate, request: Request, db: Db, who: Admin) -> Rollout:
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
    assert out is not None  # made or found above, in this transaction
    send(request, woken, ("rollouts", out))
    return out


@router.get("/rollouts/{rollout_id}")
def get_rollout(rollout_id: int, request: Request, db: Db, who: Viewer) -> RolloutLive:
    """The rollout and each robot's state in it, with its link: a robot ``deploying`` while
    not online is ``waiting`` (offline robots wait; they do not fail)."""
    with db.read() as conn:
        out = rollouts.get(conn, rollout_id)
        if out is None:
            raise not_found(f"rollout {rollout_id}")
        seen = dict(conn.execute("SELECT id, last_seen_utc FROM robots").fetchall())
    robots = []
    for r in out.robots:
        link = liveness(
            seen.get(r.robot_id),
            request.app.state.settings,
            request.app.state.links.connected(r.robot_id),
        )
        waiting = r.state in ("deploying", "rolling_back") and link != "online"
        robots.append(RolloutRobotLive(**r.model_dump(), link=link, waiting=waiting))
    return RolloutLive(**out.model_dump(exclude={"robots"}), robots=robots)


@router.post("/rollouts/{rollout_id}/{action}")
def rollout_action(
    rollout_id: int,
    action: Literal["pause", "resume", "abort", "rollback"],
    request: Request,
    db: Db,
    who: Admin,
) -> Rollout:
    with db.write() as conn:
        if rollouts.get(conn, rollout_id) is None:
            raise not_found(f"rollout {rollout_id}")
        try:
            woken = rollouts.act(conn, rollout_id, action)
        except rollouts.RolloutError as exc:
            raise HTTPException(409, str(exc)) from exc
        out = rollouts.get(conn, rollout_id)
        assert out is not None  # found above, in this transaction
        # a rollback goes on without the robots it cannot return: the audit names them
        stuck = [r.robot_id for r in out.robots if r.state == "rollback_impossible"]
        detail = {"rollback_impossible": stuck} if action == "rollback" and stuck else {}
        audit(conn, who, f"rollout.{action}", f"rollout:{rollout_id}", **detail)
    send(request, woken, ("rollouts", out))
    return out


@router.get("/robots/{robot_id}/updater")
def robot_updater(robot_id: int, db: Db, who: Viewer) -> RobotUpdater:
    """The robot's model updater: its latest reported state (what it deploys, how far, why it
    failed or rolled back), the states it reached (newest first) and the last generation the
    server gave a deploy for it."""
    with db.read() as conn:
        try:
            return updates.updater(conn, robot_id)
        except LookupError:
            raise not_found(f"robot {robot_id}") from None
