"""After a commit, from a request: wake robots' links (a new command goes down at once) and
tell the tablets (the app's ``Links`` and ``Broker``)."""

from __future__ import annotations

from collections.abc import Iterable

from fastapi import Request
from pydantic import BaseModel


def send(request: Request, robots: Iterable[int], *published: tuple[str, BaseModel]) -> None:
    for robot_id in robots:
        request.app.state.links.wake(robot_id)
    for topic, event in published:
        request.app.state.broker.publish(topic, event)
