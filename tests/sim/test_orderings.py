"""The frame-rate study's orderings: exact tests on the cells, in the report's words."""

from __future__ import annotations

import pytest

from sim.orderings import fps_ordering_lines, fps_orderings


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
    text = "\n".join(fps_ordering_lines(o))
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
    text = "\n".join(fps_ordering_lines(o))
    assert "falls somewhere" in text and "**shown**" not in text


def _system_cells(late: dict, early: dict | None = None) -> list[dict]:
    out = []
    for stage, counts in (("late", late), ("early", early or {})):
        for (system, imu), (k, m, ran) in counts.items():
            out.append(
                {
                    "stage": stage,
                    "system": system,
                    "IMU": imu,
                    "interventions": k,
                    "distance_m": m,
                    "could_run": ran,
                }
            )
    return out


def test_the_papers_systems_table_shows_its_claims_and_early_lidar_cannot_run() -> None:
    from sim.orderings import systems_ordering_lines, systems_orderings

    # the paper's late season: LiDAR 13 / 72, CropFollow 7 / 8 in 3,726 m each
    late = {
        ("lidar", "with"): (13, 3726.0, True),
        ("lidar", "without"): (72, 3726.0, True),
        ("cropfollow", "with"): (7, 3726.0, True),
        ("cropfollow", "without"): (8, 3726.0, True),
    }
    early = {
        ("lidar", "with"): (30, 10.0, False),  # pushed further than it drove
        ("lidar", "without"): (30, 10.0, False),
        ("cropfollow", "with"): (3, 1120.0, True),
        ("cropfollow", "without"): (4, 1120.0, True),
    }
    o = systems_orderings(_system_cells(late, early))
    assert o["late"]["cropfollow_vs_lidar_without_imu"]["shown"]  # 72 against 8
    assert o["late"]["cropfollow_vs_lidar_without_imu"]["p_value"] < 1e-3  # as the paper says
    assert o["late"]["imu_lidar"]["shown"]  # 72 against 13
    assert not o["late"]["cropfollow_vs_lidar_with_imu"]["shown"]  # 13 against 7: p ≈ 0.13
    assert not o["late"]["imu_cropfollow"]["shown"]  # 8 against 7
    assert o["early"]["cropfollow_vs_lidar_with_imu"] == {"could_not_run": [["lidar", "with"]]}
    assert o["early"]["imu_lidar"] == {"could_not_run": [["lidar", "without"], ["lidar", "with"]]}
    assert not o["early"]["imu_cropfollow"]["shown"]
    text = "\n".join(systems_ordering_lines(o))
    assert (
        "late: the LiDAR system more often than CropFollow, both without it: 72 in 3,726 m" in text
    )
    assert (
        "early: the LiDAR system more often than CropFollow, both with the IMU: lidar with the IMU could not run"
        in text
    )
    assert text.count("**shown**") == 2
