"""Fields: name, crop, row spacing and (optionally) the rows as GeoJSON."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, Field, field_validator

from app.schemas.base import GeoJsonObject, RequestBody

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
        return v


class FieldPublic(BaseModel):
    id: int
    name: str
    crop: Crop
    row_spacing_m: float
    rows_geojson: dict[str, Any] | None
    created_utc: str
