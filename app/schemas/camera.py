"""The camera preview's answers: a robot's frame as the tablet sees it (the watch's answer and
the stream's ``camera`` event) and what a watch grants."""

from __future__ import annotations

from pydantic import BaseModel, Field


class CameraFrame(BaseModel):
    """A robot's camera preview (topic camera, and the watch's latest). Load it from ``url``
    with the bearer header, or in an ``<img src>`` as ``url + "?ticket=" + ticket`` (the
    ticket of a watch of this robot): a frame's URL never names another picture."""

    robot_id: int
    seq: int = Field(description="the server's number of this frame: the URL's, never reused")
    time_utc: str = Field(description="when the robot took it")
    width: int
    height: int
    url: str = Field(description="/api/v1/robots/{id}/camera/{seq}.jpg")


class CameraWatch(BaseModel):
    """A watch of a robot's camera: the robot sends previews until ``expires_in_s``; renew
    after ``renew_after_s`` while the screen is open."""

    robot_id: int
    expires_in_s: float
    expires_utc: str
    renew_after_s: float
    max_hz: float = Field(description="the most previews a second the robot is asked for")
    ticket: str = Field(
        description="for ?ticket= on this robot's frame URLs (an <img> cannot send a header): "
        "many uses, for ticket_expires_in_s; never the access token"
    )
    ticket_expires_in_s: float
    latest: CameraFrame | None = Field(
        description="the robot's latest frame, if the server has one (previews are kept in "
        "memory only)"
    )
