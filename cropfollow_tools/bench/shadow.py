"""`cropfollow bench shadow`: what the shadow check's thresholds rest on — two model packages
on the same live frames, one steering, the other in shadow, as on a robot.

For each scenario of a suite, the real agent drives a fresh simulated row with the ACTIVE
package steering; on every frame it perceives, the CANDIDATE package runs on the same pixels
(timed), and the bench keeps both outputs, the simulator's truth at the capture time and the
EKF's state at that time before the frame was fused (its prediction). Then the other way
round (the candidate steering, the active one in shadow). It prints the distribution of
|Δφ| and |Δd| between the models, of each against the truth and against the EKF's
prediction (median / p95 / p99), their correlation and spread, σ, latency, the EKF's
rejection share, and the thresholds this implies (measured × ``MARGIN``). Last, it feeds
each recorded sequence through ``robot_agent.shadow.ShadowJudge`` — the real candidate, and
made-bad versions of it (mirrored φ, constant, NaN, 10× slow) — and prints each verdict.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from robot_agent.agent import Agent, AgentConfig, Hardware
from robot_agent.estimator import GATED, RESET
from robot_agent.hardware import CameraFrame
from robot_agent.perception import Perception
from robot_agent.records import Observation, PerceptionResult
from robot_agent.safety import output_problem
from robot_agent.shadow import ShadowJudge, ShadowThresholds
from sim.scenario import Scenario
from sim.world import SimWorld

MARGIN = 2.0  # thresholds = worst measured model-to-model figure × this, rounded up
SLOW_FACTOR = 10.0  # the "10× slow" model
CONSTANT_OUTPUT = (0.0, 0.5, 2.0, 0.03)  # φ°, d, σ_φ°, σ_d: "the lane centre, straight on"
PERCENTILES = (50, 95, 99)


@dataclass
class ShadowFrame:
    active: PerceptionResult
    candidate: PerceptionResult
    truth_heading_deg: float
    truth_ratio: float
    predicted_heading_deg: float | None
    predicted_ratio: float | None
    active_ms: float
    candidate_ms: float
    odometer_m: float


@dataclass
class Direction:
    """One pass: ``steering`` drives, ``shadow`` watches."""

    steering: str
    shadow: str
    frames: list[ShadowFrame] = field(default_factory=list)
    distance_m: float = 0.0
    outcomes: dict[str, int] = field(default_factory=dict)  # the EKF's, on the steering model

    @property
    def rejection_share(self) -> float:
        n = sum(self.outcomes.values())
        return (self.outcomes.get(GATED, 0) + self.outcomes.get(RESET, 0)) / max(n, 1)


class _ShadowedPerceiver:
    """The agent's perceiver: the steering model's observation, and the shadow model on the
    same frame, recorded with the truth and the EKF's prediction."""

    def __init__(
        self,
        steering: Perception,
        shadow: Perception,
        world: SimWorld,
        direction: Direction,
        odometer0_m: float,
    ) -> None:
        self.steering, self.shadow, self.world = steering, shadow, world
        self.direction, self.odometer0_m = direction, odometer0_m
        self.agent: Agent | None = None

    def __call__(self, frame: CameraFrame) -> Observation:
        assert self.agent is not None
        t0 = time.perf_counter()
        active = self.steering.predict(frame)
        t1 = time.perf_counter()
        candidate = self.shadow.predict(frame)
        t2 = time.perf_counter()
        state = self.agent.estimator.state  # at the capture time, before this frame is fused
        truth = self.world.truth(annotation=False)
        self.direction.frames.append(
            ShadowFrame(
                active,
                candidate,
                truth.heading_deg,
                truth.distance_ratio,
                state.heading_deg if state.initialised else None,
                state.distance_ratio if state.initialised else None,
                (t1 - t0) * 1e3,
                (t2 - t1) * 1e3,
                self.odometer0_m + self.world.distance_m,
            )
        )
        return active.observation()


def drive(
    steering: Perception,
    shadow: Perception,
    scenarios: list[Scenario],
    frames_per_scenario: int,
) -> Direction:
    """The agent drives each scenario's row with ``steering`` until it has perceived
    ``frames_per_scenario`` frames (or the row ends); ``shadow`` sees every frame too."""
    d = Direction(steering.version, shadow.version)
    for sc in scenarios:
        world = SimWorld(sc, render_frames=True)
        perceiver = _ShadowedPerceiver(steering, shadow, world, d, d.distance_m)
        hw = Hardware(world.camera, world.imu, world.odometry, world.drive, world.clock)
        agent = Agent(
            hw,
            perceiver,
            AgentConfig(cruise_speed_mps=sc.robot.speed_mps, lane_width_m=sc.crop.row_spacing_m),
        )
        perceiver.agent = agent
        seen = 0
        while agent.frames_perceived < frames_per_scenario and not world.done:
            world.step()
            agent.tick()
            if len(world.interventions) > seen:  # put back in the lane, as closed_loop does
                seen = len(world.interventions)
                agent.reset_safety("intervention: put back in the lane")
        for u in agent.updates:
            d.outcomes[u.outcome] = d.outcomes.get(u.outcome, 0) + 1
        d.distance_m += world.distance_m
    return d


# ---- figures ---------------------------------------------------------------------------


def percentiles(values: np.ndarray) -> tuple[float, ...]:
    if len(values) == 0:
        return tuple(math.nan for _ in PERCENTILES)
    return tuple(float(np.percentile(values, p)) for p in PERCENTILES)


def implied_threshold(measured: float, margin: float = MARGIN, step: float = 0.5) -> float:
    """``measured × margin`` rounded up to a multiple of ``step``."""
    if not math.isfinite(measured) or measured < 0:
        raise ValueError(f"a measured figure must be finite and ≥ 0, got {measured}")
    return math.ceil(measured * margin / step - 1e-9) * step


@dataclass(frozen=True)
class Pair:
    """|a − b| of φ (°) and d over one direction's frames (p50, p95, p99), and Pearson r."""

    what: str
    heading_deg: tuple[float, ...]
    ratio: tuple[float, ...]
    heading_r: float
    ratio_r: float

    @classmethod
    def of(cls, what: str, a: np.ndarray, b: np.ndarray) -> Pair:
        from robot_agent.shadow import correlation

        return cls(
            what,
            percentiles(np.abs(a[:, 0] - b[:, 0])),
            percentiles(np.abs(a[:, 1] - b[:, 1])),
            correlation(a[:, 0], b[:, 0]),
            correlation(a[:, 1], b[:, 1]),
        )

    def line(self) -> str:
        h, d = self.heading_deg, self.ratio
        return (
            f"  {self.what:<34} |Δφ| {h[0]:5.2f} / {h[1]:5.2f} / {h[2]:5.2f}°   "
            f"|Δd| {d[0]:.3f} / {d[1]:.3f} / {d[2]:.3f}   r(φ) {self.heading_r:5.2f}  "
            f"r(d) {self.ratio_r:5.2f}"
        )


def direction_pairs(d: Direction) -> list[Pair]:
    act = np.array([(f.active.heading_deg, f.active.distance_ratio) for f in d.frames])
    cand = np.array([(f.candidate.heading_deg, f.candidate.distance_ratio) for f in d.frames])
    truth = np.array([(f.truth_heading_deg, f.truth_ratio) for f in d.frames])
    has = [i for i, f in enumerate(d.frames) if f.predicted_heading_deg is not None]
    pred = np.array(
        [(d.frames[i].predicted_heading_deg, d.frames[i].predicted_ratio) for i in has]
    ).reshape(-1, 2)
    return [
        Pair.of(f"shadow {d.shadow} vs steering {d.steering}", cand, act),
        Pair.of(f"steering {d.steering} vs truth", act, truth),
        Pair.of(f"shadow {d.shadow} vs truth", cand, truth),
        Pair.of(f"shadow {d.shadow} vs EKF prediction", cand[has], pred),
        Pair.of(f"steering {d.steering} vs EKF prediction", act[has], pred),
    ]


def _values(r: PerceptionResult) -> tuple[float, float, float | None, float | None]:
    return r.heading_deg, r.distance_ratio, r.sigma_heading_deg, r.sigma_ratio


# ---- made-bad candidates ---------------------------------------------------------------

Fault = Callable[[ShadowFrame], tuple[PerceptionResult, float]]


def _mirrored(f: ShadowFrame) -> tuple[PerceptionResult, float]:
    r = f.candidate
    return replace(r, heading_deg=-r.heading_deg, model_version=r.model_version + "-mirrored"), (
        f.candidate_ms
    )


def _constant(f: ShadowFrame) -> tuple[PerceptionResult, float]:
    h, d, sh, sd = CONSTANT_OUTPUT
    r = f.candidate
    return replace(
        r,
        heading_deg=h,
        distance_ratio=d,
        sigma_heading_deg=sh,
        sigma_ratio=sd,
        model_version=r.model_version + "-constant",
    ), f.candidate_ms


def _nan(f: ShadowFrame) -> tuple[PerceptionResult, float]:
    r = f.candidate
    return replace(
        r, heading_deg=math.nan, distance_ratio=math.nan, model_version=r.model_version + "-nan"
    ), f.candidate_ms


def _slow(f: ShadowFrame) -> tuple[PerceptionResult, float]:
    return replace(f.candidate, model_version=f.candidate.model_version + "-slow"), (
        f.candidate_ms * SLOW_FACTOR
    )


def _perfect(f: ShadowFrame) -> tuple[PerceptionResult, float]:
    """The truth itself, with the candidate's σ and time: as much better as a model can be."""
    r = f.candidate
    return replace(
        r,
        heading_deg=f.truth_heading_deg,
        distance_ratio=f.truth_ratio,
        model_version=r.model_version + "-perfect",
    ), f.candidate_ms


FAULTS: dict[str, Fault | None] = {
    "as is": None,
    "perfect (the truth)": _perfect,
    "mirrored φ": _mirrored,
    "constant": _constant,
    "NaN": _nan,
    f"{SLOW_FACTOR:.0f}x slow": _slow,
}


def judge(d: Direction, fault: Fault | None, thresholds: ShadowThresholds) -> ShadowJudge:
    """Replay one direction's frames through the shadow check, the shadow model's outputs
    (and time) passed through ``fault`` first."""
    j = ShadowJudge(thresholds)
    for f in d.frames:
        cand, ms = (f.candidate, f.candidate_ms) if fault is None else fault(f)
        j.observe(
            f.active,
            cand,
            f.predicted_heading_deg,
            f.predicted_ratio,
            ms,
            f.odometer_m,
            active_latency_ms=f.active_ms,
        )
    return j


@dataclass
class ShadowBench:
    directions: list[Direction]
    scenarios: list[str]
    frames_per_scenario: int
    wall_s: float
    verdicts: dict[tuple[int, str], str] = field(default_factory=dict)  # (direction, fault)

    def worst_model_pair(self) -> Pair:
        """The worst model-to-model figures over both directions (per entry)."""
        pairs = [direction_pairs(d)[0] for d in self.directions]
        return Pair(
            "worst of both directions",
            tuple(max(p.heading_deg[k] for p in pairs) for k in range(len(PERCENTILES))),
            tuple(max(p.ratio[k] for p in pairs) for k in range(len(PERCENTILES))),
            min(p.heading_r for p in pairs),
            min(p.ratio_r for p in pairs),
        )

    def lines(self) -> list[str]:
        n = sum(len(d.frames) for d in self.directions)
        out = [
            f"bench shadow: {len(self.scenarios)} scenarios ({', '.join(self.scenarios)}), up to "
            f"{self.frames_per_scenario} frames each, both directions: {n} frames in "
            f"{self.wall_s:.0f} s; figures are p50 / p95 / p99"
        ]
        for d in self.directions:
            out.append(
                f"{d.steering} steering, {d.shadow} in shadow: {len(d.frames)} frames, "
                f"{d.distance_m:.1f} m; EKF rejected {d.rejection_share:.1%} of "
                f"{sum(d.outcomes.values())} results ({d.outcomes})"
            )
            out += [p.line() for p in direction_pairs(d)]
            act = np.array([(f.active.heading_deg, f.active.distance_ratio) for f in d.frames])
            cand = np.array(
                [(f.candidate.heading_deg, f.candidate.distance_ratio) for f in d.frames]
            )
            truth = np.array([(f.truth_heading_deg, f.truth_ratio) for f in d.frames])
            sa, sc, st = act.std(axis=0), cand.std(axis=0), truth.std(axis=0)
            out.append(
                f"  spread (std): truth φ {st[0]:.2f}°, d {st[1]:.3f}; steering φ {sa[0]:.2f}°, "
                f"d {sa[1]:.3f}; shadow φ {sc[0]:.2f}°, d {sc[1]:.3f}"
            )
            refused = [
                sum(output_problem(*_values(g)) is not None for g in group)
                for group in ([f.active for f in d.frames], [f.candidate for f in d.frames])
            ]
            out.append(
                f"  outputs safety would refuse (non-finite, beyond ±60° or d −0.2–1.2): "
                f"steering {refused[0]}, shadow {refused[1]}"
            )
            for who, get in (("steering", lambda f: f.active), ("shadow", lambda f: f.candidate)):
                sig = np.array(
                    [
                        (get(f).sigma_heading_deg, get(f).sigma_ratio)
                        for f in d.frames
                        if get(f).sigma_heading_deg is not None
                    ]
                ).reshape(-1, 2)
                if len(sig):
                    h, r = percentiles(sig[:, 0]), percentiles(sig[:, 1])
                    out.append(
                        f"  σ {who}: σ_φ {h[0]:.2f} / {h[1]:.2f} / {h[2]:.2f}°, σ_d {r[0]:.3f} / "
                        f"{r[1]:.3f} / {r[2]:.3f}; 5th pct σ_φ "
                        f"{np.percentile(sig[:, 0], 5):.2f}°, σ_d {np.percentile(sig[:, 1], 5):.4f}"
                    )
            for who, ms in (
                ("steering", [f.active_ms for f in d.frames]),
                ("shadow", [f.candidate_ms for f in d.frames]),
            ):
                p = percentiles(np.asarray(ms))
                out.append(f"  latency {who}: {p[0]:.1f} / {p[1]:.1f} / {p[2]:.1f} ms")
        w = self.worst_model_pair()
        out.append(
            f"worst model-to-model over both directions: |Δφ| median {w.heading_deg[0]:.2f}°, "
            f"p95 {w.heading_deg[1]:.2f}°; |Δd| median {w.ratio[0]:.3f}, p95 {w.ratio[1]:.3f}; "
            f"r(φ) ≥ {w.heading_r:.2f}, r(d) ≥ {w.ratio_r:.2f}"
        )
        out.append(
            f"implied thresholds (× {MARGIN:g}, rounded up): |Δφ| median "
            f"{implied_threshold(w.heading_deg[0])}°, p95 {implied_threshold(w.heading_deg[1])}°; "
            f"|Δd| median {implied_threshold(w.ratio[0], step=0.01):.2f}, p95 "
            f"{implied_threshold(w.ratio[1], step=0.01):.2f}"
        )
        for (k, name), v in self.verdicts.items():
            d = self.directions[k]
            out.append(f"shadow check, {d.shadow} {name} beside {d.steering}: {v}")
        return out


def bench_shadow(
    active_path: Path,
    candidate_path: Path,
    keys: list[Path],
    scenarios: list[Scenario],
    frames_per_scenario: int = 30,
    thresholds: ShadowThresholds | None = None,
) -> ShadowBench:
    if frames_per_scenario < 2:
        raise ValueError(f"--frames must be at least 2 per scenario, got {frames_per_scenario}")
    if not scenarios:
        raise ValueError("give at least one scenario (--suite NAME or --scenario NAME)")
    t0 = time.perf_counter()
    a = Perception.from_file(active_path, keys)
    c = Perception.from_file(candidate_path, keys)
    directions = [
        drive(a, c, scenarios, frames_per_scenario),
        drive(c, a, scenarios, frames_per_scenario),
    ]
    result = ShadowBench(
        directions, [s.name for s in scenarios], frames_per_scenario, time.perf_counter() - t0
    )
    # the bench's window is what it measured: judge it whole (the robot's default is longer)
    frames = min(len(d.frames) for d in directions)
    metres = min(d.distance_m for d in directions)
    th = thresholds or ShadowThresholds(min_frames=frames, min_distance_m=math.floor(metres))
    for k, d in enumerate(directions):
        for name, fault in FAULTS.items():
            v = judge(d, fault, th).verdict()
            result.verdicts[(k, name)] = f"{v.state.upper()} — {v.reason}"
    return result
