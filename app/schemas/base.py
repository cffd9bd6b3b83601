"""What every request body shares: unknown fields refused, numbers finite, objects bounded.

Python's JSON parser reads ``NaN`` and ``Infinity`` (JSON itself, RFC 8259 §6, has no such
numbers), so the body models refuse them: a 422 saying which field, never a stored
infinity that turns a metric null or a 500 while answering.
"""

from __future__ import annotations

from typing import Annotated, Any

from pydantic import AfterValidator, BaseModel, ConfigDict

from cropfollow.messages import json_object_within

# A field's rows as GeoJSON: 1,000 rows of 10 points each is ~250 KB of JSON; 1 MiB is also
# the JSON routes' body limit (app.limits), so this is the body limit made explicit.
MAX_GEOJSON_BYTES = 1024 * 1024
MAX_STAGES = 100  # a rollout's stages: canary, then groups; a fleet has tens of groups at most
MAX_STAGE_ROBOTS = 10_000  # robots in one stage: a whole farm's fleet, many times over


class RequestBody(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


def _geojson_size(value: dict[str, Any] | None) -> dict[str, Any] | None:
    return None if value is None else json_object_within(value, MAX_GEOJSON_BYTES)


GeoJsonObject = Annotated[dict[str, Any], AfterValidator(_geojson_size)]
