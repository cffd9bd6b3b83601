"""The paper's orderings in the frame-rate and systems studies, judged with an exact test.

The paper's frame-rate table (Table "tds-field-tests", its best model) has no interventions
with the IMU at any of 22/10/5/2.3 FPS, and without it the most at the lowest rate (9 at
2.3 FPS, 0–1 at 22). Two orderings follow: interventions come more often without the IMU
than with it, and more often at a low frame rate than at a high one. Whether a table shows
them is a comparison of two Poisson rates, which overlapping intervals on each cannot
decide; `cropfollow.stats.more_often_p` is the exact conditional test for it. The systems
table's claims (Table "interventions": the LiDAR system more often than CropFollow, each
more often without its IMU) are judged the same way, per growth stage.
"""

from __future__ import annotations

from itertools import pairwise
from typing import Any

from cropfollow.stats import more_often_p

SIGNIFICANCE = 0.05  # one-sided level an ordering is called shown at
IMU_SETTINGS = ("with", "without")
MONOTONE_TOLERANCE = 0.01  # relative: rates this close count as equal


def _pool(cells: list[dict[str, Any]]) -> tuple[int, float]:
    return sum(c["interventions"] for c in cells), sum(c["distance_m"] for c in cells)


def _compare(more: tuple[int, float], fewer: tuple[int, float]) -> dict[str, Any]:
    """Whether ``more`` (count, metres) has interventions more often than ``fewer``."""
    (ka, ma), (kb, mb) = more, fewer
    if ma <= 0 or mb <= 0:
        return {"count": [ka, kb], "distance_m": [ma, mb], "p_value": None, "shown": False}
    p = more_often_p(ka, ma, kb, mb)
    return {"count": [ka, kb], "distance_m": [ma, mb], "p_value": p, "shown": p < SIGNIFICANCE}


def fps_orderings(summaries: list[dict[str, Any]]) -> dict[str, Any]:
    """The frame-rate study's cells (``{"fps", "IMU", "interventions", "distance_m"}``) →
    the IMU ordering pooled over the frame rates, and per IMU setting the counts by frame
    rate (highest first) and the lowest rate against the highest."""
    out: dict[str, Any] = {
        "imu": _compare(
            _pool([c for c in summaries if c["IMU"] == "without"]),
            _pool([c for c in summaries if c["IMU"] == "with"]),
        ),
        "frame_rate": {},
    }
    for imu in IMU_SETTINGS:
        cells = sorted((c for c in summaries if c["IMU"] == imu), key=lambda c: -c["fps"])
        if len(cells) < 2:
            continue
        high, low = cells[0], cells[-1]
        per_km = [
            1000.0 * c["interventions"] / c["distance_m"] if c["distance_m"] > 0 else None
            for c in cells
        ]
        out["frame_rate"][imu] = {
            "fps": [c["fps"] for c in cells],
            "interventions": [c["interventions"] for c in cells],
            "distance_m": [c["distance_m"] for c in cells],
            "per_km": per_km,
            # the rate never falls as the frame rate falls (within MONOTONE_TOLERANCE: equal
            # counts in cells whose driven metres differ by centimetres are equal rates)
            "monotone": all(
                a is not None and b is not None and b >= a * (1.0 - MONOTONE_TOLERANCE)
                for a, b in pairwise(per_km)
            ),
            "lowest_vs_highest": _compare(
                (low["interventions"], low["distance_m"]),
                (high["interventions"], high["distance_m"]),
            ),
        }
    return out


def systems_orderings(summaries: list[dict[str, Any]]) -> dict[str, Any]:
    """The systems study's cells (``{"stage", "system", "IMU", "interventions",
    "distance_m", "could_run"}``) → per growth stage, the paper's claims: CropFollow has
    interventions less often than the LiDAR system (with the IMU, and without), and each
    system less often with its IMU than without. A cell that could not run (people pushed it
    further than it drove) has no rate to compare: its comparisons say so."""
    out: dict[str, Any] = {}
    for stage in sorted({c["stage"] for c in summaries}):
        cells = {(c["system"], c["IMU"]): c for c in summaries if c["stage"] == stage}
        claims = {
            "cropfollow_vs_lidar_with_imu": _pair(cells, ("lidar", "with"), ("cropfollow", "with")),
            "cropfollow_vs_lidar_without_imu": _pair(
                cells, ("lidar", "without"), ("cropfollow", "without")
            ),
            "imu_cropfollow": _pair(cells, ("cropfollow", "without"), ("cropfollow", "with")),
            "imu_lidar": _pair(cells, ("lidar", "without"), ("lidar", "with")),
        }
        out[stage] = {k: v for k, v in claims.items() if v is not None}
    return out


def _pair(
    cells: dict[tuple[str, str], dict[str, Any]], more: tuple[str, str], fewer: tuple[str, str]
) -> dict[str, Any] | None:
    """Whether cell ``more`` has interventions more often than cell ``fewer``."""
    a, b = cells.get(more), cells.get(fewer)
    if a is None or b is None:
        return None
    stuck = [list(k) for k, c in ((more, a), (fewer, b)) if not c.get("could_run", True)]
    if stuck:
        return {"could_not_run": stuck}
    return _compare((a["interventions"], a["distance_m"]), (b["interventions"], b["distance_m"]))


SYSTEMS_CLAIMS = {
    "cropfollow_vs_lidar_with_imu": "the LiDAR system more often than CropFollow, both with the IMU",
    "cropfollow_vs_lidar_without_imu": "the LiDAR system more often than CropFollow, both without it",
    "imu_cropfollow": "CropFollow more often without the IMU than with it",
    "imu_lidar": "the LiDAR system more often without the IMU than with it",
}


def systems_ordering_lines(orderings: dict[str, Any]) -> list[str]:
    """The report's paragraph on the systems study's orderings."""
    lines = [
        "### The paper's orderings",
        "",
        "The paper (late season, 3,726 m): LiDAR 13 and 72 interventions with and without the "
        "IMU, CropFollow 7 and 8 (its p < 10⁻³); early season the LiDAR cannot run. Each claim "
        "below is the exact conditional test of two Poisson rates "
        "(`cropfollow.stats.more_often_p`).",
        "",
    ]
    for stage, claims in orderings.items():
        for key, c in claims.items():
            if "could_not_run" in c:
                who = ", ".join(f"{s} {imu} the IMU" for s, imu in c["could_not_run"])
                lines.append(
                    f"- {stage}: {SYSTEMS_CLAIMS[key]}: {who} could not run, nothing to compare."
                )
                continue
            (ka, kb), (ma, mb) = c["count"], c["distance_m"]
            lines.append(
                f"- {stage}: {SYSTEMS_CLAIMS[key]}: {ka} in {ma:,.0f} m against {kb} in "
                f"{mb:,.0f} m; {_p_words(c)}."
            )
    return [*lines, ""]


def _p_words(c: dict[str, Any]) -> str:
    if c["p_value"] is None:
        return "not driven"
    if sum(c["count"]) == 0:
        return "no interventions in either: nothing to order"
    verdict = "**shown**" if c["shown"] else "not shown"
    return f"one-sided exact p = {c['p_value']:.3g}: {verdict} at {SIGNIFICANCE:g}"


def fps_ordering_lines(orderings: dict[str, Any]) -> list[str]:
    """The report's paragraph on the frame-rate study's orderings."""
    imu = orderings["imu"]
    (ka, kb), (ma, mb) = imu["count"], imu["distance_m"]
    lines = [
        "### The paper's orderings",
        "",
        "The paper (its best model): no interventions with the IMU at any frame rate; without "
        "it the most at 2.3 FPS. Each ordering below is the exact conditional test of two "
        "Poisson rates (`cropfollow.stats.more_often_p`), not overlapping intervals.",
        "",
        f"- IMU, over every frame rate: without it {ka} interventions in {ma:,.0f} m, with it "
        f"{kb} in {mb:,.0f} m; more often without: {_p_words(imu)}.",
    ]
    for setting, fr in orderings["frame_rate"].items():
        counts = "/".join(str(k) for k in fr["interventions"])
        rates = "/".join(f"{f:g}" for f in fr["fps"])
        low = fr["lowest_vs_highest"]
        mono = "never falls" if fr["monotone"] else "falls somewhere"
        lines.append(
            f"- Frame rate, {setting} the IMU: {counts} interventions at {rates} FPS "
            f"({fr['distance_m'][0]:,.0f} m at the first); the rate per metre {mono} as the "
            f"frame rate falls; more often at {fr['fps'][-1]:g} than at {fr['fps'][0]:g} FPS: "
            f"{_p_words(low)}."
        )
    return [*lines, ""]
