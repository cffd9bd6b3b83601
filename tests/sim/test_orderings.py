"""The frame-rate study's orderings: exact tests on the cells, in the report's words."""

from __future__ import annotations

import pytest

from sim.orderings import fps_orderings, ordering_lines


def _cells(with_imu: list[int], without_imu: list[int], metres: float = 1200.0) -> list[dict]:
    return [
        {"fps": fps, "IMU": imu, "interventions": k, "distance_m": metres}
        for imu, counts in (("with", with_imu), ("without", without_imu))
        for fps, k in zip((22.0, 10.0, 5.0, 2.3), counts, strict=True)
    ]


def test_the_papers_table_shows_both_orderings() -> None:
    # the paper's best model: 0/0/0/0 with the IMU, 0/0/0/9 without
    o = fps_orderings(_cells([0, 0, 0, 0], [0, 0, 0, 9]))
    assert o["imu"]["count"] == [9, 0] and o["imu"]["shown"]
    assert o["imu"]["p_value"] == pytest.approx(0.5**9)
    without = o["frame_rate"]["without"]
    assert without["fps"] == [22.0, 10.0, 5.0, 2.3] and without["monotone"]
    assert without["lowest_vs_highest"]["shown"]
    assert without["per_km"][-1] == pytest.approx(7.5)
    with_imu = o["frame_rate"]["with"]
    assert with_imu["lowest_vs_highest"]["p_value"] == 1.0
    assert not with_imu["lowest_vs_highest"]["shown"]
    text = "\n".join(ordering_lines(o))
    assert "without it 9 interventions in 4,800 m, with it 0 in 4,800 m" in text
    assert "0/0/0/9 interventions at 22/10/5/2.3 FPS" in text
    assert "no interventions in either: nothing to order" in text
    assert text.count("**shown**") == 2


def test_a_reversed_or_weak_ordering_is_not_shown() -> None:
    # 240 m a cell: 13 without the IMU against 6 with it is p = 0.084, not shown
    o = fps_orderings(_cells([3, 2, 1, 0], [2, 3, 3, 5], metres=240.0))
    assert o["imu"]["count"] == [13, 6] and not o["imu"]["shown"]
    assert o["imu"]["p_value"] == pytest.approx(0.0835342, rel=1e-5)
    without = o["frame_rate"]["without"]
    assert without["monotone"]  # equal counts at 10 and 5 FPS do not break it
    # ... nor do the centimetres by which cells' driven metres differ
    cells = _cells([0, 0, 0, 0], [2, 3, 3, 8])
    # 3 in 1,199.9 m at 10 FPS, 3 in 1,200.2 m at 5 FPS (without the IMU)
    cells[5]["distance_m"], cells[6]["distance_m"] = 1199.9, 1200.2
    assert fps_orderings(cells)["frame_rate"]["without"]["monotone"]
    cells[6]["distance_m"] = 1300.0  # 3 in 1,300 m at 5 FPS: fewer per metre than at 10
    assert not fps_orderings(cells)["frame_rate"]["without"]["monotone"]
    assert not without["lowest_vs_highest"]["shown"]  # 5 against 2
    falling = o["frame_rate"]["with"]  # more at 22 than at 2.3 FPS: the reverse
    assert falling["lowest_vs_highest"]["p_value"] == 1.0 and not falling["monotone"]
    text = "\n".join(ordering_lines(o))
    assert "falls somewhere" in text and "**shown**" not in text
