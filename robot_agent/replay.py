"""Process replay (after openpilot's): feed a recorded run back through one stage and diff.

Estimation: every logged estimator input and every perception result the agent gave the
estimator (with the σ it gave: widened for one followed row), in the order the agent produced
them, go through a fresh ``EstimateTrack`` (the agent's own: the EKF, the row memory and the
copies a rewind needs), which rewinds where the agent's did (a row lost: ``rewound``) and
coasts where it coasted; the state after each control step is compared with the logged one.
With the same code the difference is zero, coasts and one-row following included; a change to
the estimator or the rewind shows up as a non-zero diff and a changed accept/reject count.
A log from before the agent recorded what it gave the estimator (no ``given``) is replayed as
then: every result with an outcome fused with its own σ, no rewinds.

Perception (optional): each logged frame (PNG, lossless) goes through a perceiver — the
shipped model or a new one — and its output is compared with the logged result for that frame.
"""

from __future__ import annotations

import base64
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from robot_agent.estimate_track import EstimateTrack
from robot_agent.estimator import ControlInput, EstimatorConfig, Measurement
from robot_agent.hardware import CameraFrame
from robot_agent.records import (
    CameraRecord,
    ControlLogRecord,
    InputRecord,
    PerceptionRecord,
    RunMeta,
    SafetyRecord,
)
from robot_agent.run_log import read_log


@dataclass
class ReplayReport:
    control_steps: int = 0
    fused: int = 0
    rewinds: int = 0
    outcome_changes: int = 0
    max_heading_diff_deg: float = 0.0
    max_ratio_diff: float = 0.0
    frames: int = 0
    perception_heading_diff_deg: list[float] = field(default_factory=list)
    perception_ratio_diff: list[float] = field(default_factory=list)

    def lines(self) -> list[str]:
        out = [
            f"estimation: {self.control_steps} control steps, {self.fused} perception results "
            f"re-fused, {self.rewinds} rewind(s); max |Δheading| {self.max_heading_diff_deg:.3g}°, max |Δd| "
            f"{self.max_ratio_diff:.3g}; {self.outcome_changes} accept/reject decisions changed",
        ]
        if self.frames:
            h = np.abs(self.perception_heading_diff_deg)
            d = np.abs(self.perception_ratio_diff)
            out.append(
                f"perception: {self.frames} logged frames re-run; |Δheading| mean {h.mean():.3g}° "
                f"max {h.max():.3g}°, |Δd| mean {d.mean():.3g} max {d.max():.3g}"
            )
        return out

    @property
    def identical(self) -> bool:
        return (
            self.outcome_changes == 0
            and self.max_heading_diff_deg < 1e-9
            and self.max_ratio_diff < 1e-9
        )


def _decode(rec: CameraRecord) -> CameraFrame:
    import cv2

    png = np.frombuffer(base64.b64decode(rec.data), np.uint8)
    image = cv2.imdecode(png, cv2.IMREAD_COLOR)
    if image is None:
        raise ValueError("a logged frame does not decode as PNG")
    return CameraFrame(image, rec.stamp_s, rec.frame_seq)


def replay(
    path: Path, perceiver: Any | None = None, config: EstimatorConfig | None = None
) -> ReplayReport:
    """Replay a run log; ``config`` replaces the estimator's configuration (default: the
    shipped one at the logged lane width), to see what a change would have done."""
    msgs = read_log(path)
    if not msgs or not isinstance(msgs[0][1], RunMeta):
        raise ValueError(f"{path} has no /meta record: not a CropFollow run log")
    config = config or EstimatorConfig(lane_width_m=msgs[0][1].lane_width_m)
    track: EstimateTrack | None = None
    report = ReplayReport()
    perception_at: dict[float, PerceptionRecord] = {}
    frames: list[CameraRecord] = []

    for _, m in msgs:
        if isinstance(m, InputRecord):
            if track is None:
                track = EstimateTrack(config, m.stamp_s - m.dt_s)
            track.predict(
                m.stamp_s, ControlInput(m.speed_mps, m.yaw_rate_radps), m.dt_s, m.coasting
            )
        elif isinstance(m, PerceptionRecord):
            perception_at[m.stamp_s] = m
            if m.given is None:  # a log from before `given`: every result with an outcome
                given = not (m.outcome is None or m.heading_deg is None or m.distance_ratio is None)
                sigmas = (m.sigma_heading_deg, m.sigma_ratio)
            else:
                given = m.given and m.heading_deg is not None and m.distance_ratio is not None
                sigmas = (m.given_sigma_heading_deg, m.given_sigma_ratio)
            if given:
                assert m.heading_deg is not None and m.distance_ratio is not None
                if track is None:
                    track = EstimateTrack(config, m.stamp_s)
                r = track.update(Measurement(m.heading_deg, m.distance_ratio, *sigmas), m.stamp_s)
                report.fused += 1
                report.outcome_changes += int(r.outcome != m.outcome)
            if m.rewound and track is not None:
                track.rewind()
                report.rewinds += 1
        elif isinstance(m, ControlLogRecord) and track is not None:
            st = track.state
            report.control_steps += 1
            report.max_heading_diff_deg = max(
                report.max_heading_diff_deg, abs(st.heading_deg - m.heading_deg)
            )
            report.max_ratio_diff = max(
                report.max_ratio_diff, abs(st.distance_ratio - m.distance_ratio)
            )
        elif isinstance(m, SafetyRecord) and m.state == "reset":
            if track is None:
                track = EstimateTrack(config, m.stamp_s)
            else:
                track.reset(m.stamp_s)
        elif isinstance(m, CameraRecord):
            frames.append(m)
    if perceiver is not None:
        for f in frames:
            logged = perception_at.get(f.stamp_s)
            if logged is None or logged.heading_deg is None or logged.distance_ratio is None:
                continue
            obs = perceiver(_decode(f))
            if obs is None:
                continue
            report.frames += 1
            report.perception_heading_diff_deg.append(obs.heading_deg - logged.heading_deg)
            report.perception_ratio_diff.append(obs.distance_ratio - logged.distance_ratio)
    return report
