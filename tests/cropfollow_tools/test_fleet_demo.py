"""The served fleet demo's pieces that need no server: its field's rows and its options."""

from __future__ import annotations

import pytest

from app.services.fields import row_lines
from cropfollow_tools.fleet_demo import ServeOptions, rows_geojson


def test_the_demo_field_s_rows_read_back_as_rows_of_their_length() -> None:
    rows, warnings = row_lines(rows_geojson(12, 40.0, spacing_m=0.76))
    assert warnings == []
    assert [r.name for r in rows] == [str(i) for i in range(1, 13)]
    # measured on the earth by the server (haversine) against our flat metres per degree
    assert all(r.length_m == pytest.approx(40.0, rel=0.005) for r in rows)
    first, second = rows[0].points[0], rows[1].points[0]
    assert first[1] == second[1] and second[0] > first[0]  # side by side, west to east


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"robots": 0}, "--robots must be at least 1"),
        ({"robots": 5, "rows": 4}, "a row per robot"),
        ({"port": 70000}, "--port must lie in 0–65535"),
    ],
)
def test_serve_options_refuse_what_cannot_run(kwargs: dict[str, int], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        ServeOptions(**kwargs)  # type: ignore[arg-type]
