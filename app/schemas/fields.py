"""Fields: name, crop, row spacing and (optionally) the rows as GeoJSON."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, Field, field_validator

from app.schemas.base import GeoJsonObject, RequestBody
from app.services.fields import row_lines

GEOJSON_TYPES = ("FeatureCollection", "Feature", "LineString", "MultiLineString")
Crop = Literal["corn", "soybean", "sorghum", "other"]


class FieldCreate(RequestBody):
    name: str = Field(min_length=1, max_length=200)
    crop: Crop
    row_spacing_m: float = Field(gt=0.2, le=2.0, description="distance between row centres")
    rows_geojson: GeoJsonObject | None = Field(
        default=None, description="the rows as a GeoJSON FeatureCollection of LineStrings"
    )

    @field_validator("rows_geojson")
    @classmethod
    def _geojson(cls, v: dict[str, Any] | None) -> dict[str, Any] | None:
        if v is not None and v.get("type") not in GEOJSON_TYPES:
            raise ValueError(f"rows_geojson must be GeoJSON of type {' or '.join(GEOJSON_TYPES)}")
        if v is not None:
            row_lines(v)  # GeometryError (a ValueError) says which part is not a row
        return v


class FieldPublic(BaseModel):
    id: int
    name: str
    crop: Crop
    row_spacing_m: float
    rows_geojson: dict[str, Any] | None
    created_utc: str


class RowIntervention(BaseModel):
    id: int
    run_id: str
    distance_along_row_m: float
    cause: str
    time_utc: str


class FieldRow(BaseModel):
    """One row of a field and its season."""

    index: int = Field(description="position across the field, from 0 (the schematic's y)")
    name: str = Field(description="what a run's ``row`` names it")
    length_m: float | None = Field(description="measured from the GeoJSON; null if not given")
    from_geojson: bool = Field(description="false: known only because a run named it")
    runs: int = Field(description="runs of this row started in the season")
    distance_m: float
    done: bool = Field(description="a run of it in the season completed")
    interventions: list[RowIntervention]


class RobotOnRow(BaseModel):
    """A robot on a run in this field now, where it last said it was."""

    robot_id: int
    name: str
    mode: str | None
    run_id: str
    row: str
    distance_along_row_m: float | None


class FieldRows(BaseModel):
    field_id: int
    name: str
    row_spacing_m: float
    since_utc: str = Field(description="the season: runs started at or after this")
    rows: list[FieldRow]
    robots: list[RobotOnRow]
    warnings: list[str] = Field(description="why some of the GeoJSON could not be used")
