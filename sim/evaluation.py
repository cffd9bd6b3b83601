"""The paper's field evaluation, in simulation: paired seeds across systems, four tables.

(i) interventions by growth stage × system (LiDAR, CropFollow) × with/without IMU;
(ii) CropFollow at 22, 10, 5 and 2.3 frames/s, with and without IMU;
(iii) CropFollow at 0.6, 1.0 and 1.4 m/s;
(iv) gap crossing (the suite's gap scenarios) for every system.
Every cell sums paired runs — the same seeds and therefore the same fields for every system —
and reports distance, interventions, metres per intervention with its 95% Poisson interval,
and cross-track RMSE. The markdown report names the perception mode: "noise" cells use the
model's error model, "model" cells the shipped network on rendered frames.
Every run is planned first and the lot goes to every local core or to a Ray cluster
(``sim.sweep``); the report is the same wherever they ran.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cropfollow.stats import per_intervention, poisson_interval
from sim.closed_loop import (
    DEFAULT_KEY,
    DEFAULT_METRICS,
    DEFAULT_MODEL,
    LoopResult,
    LoopSpec,
    trajectory_plot,
    write_json,
)
from sim.orderings import (
    fps_ordering_lines,
    fps_orderings,
    systems_ordering_lines,
    systems_orderings,
)
from sim.scenario import Scenario
from sim.sweep import SweepPlan, run_sweep

PAPER_FPS = (22.0, 10.0, 5.0, 2.3)  # paper: frame-rate study
PAPER_SPEEDS_MPS = (0.6, 1.0, 1.4)  # paper: speed study
TARGET_M_PER_INTERVENTION = 2000.0  # product target: ≥ 2 km per intervention at 0.6 m/s, 20 FPS


@dataclass(frozen=True)
class EvalConfig:
    scenarios: tuple[Scenario, ...]
    seeds: tuple[int, ...] = (0, 1)
    distance_m: float = 100.0
    perception: str = "noise"
    fps: float = 20.0  # the paper ran at about 20 FPS
    speed_mps: float = 0.6
    studies: tuple[str, ...] = ("systems", "fps", "speed", "gaps")
    # the distance per intervention the headline is judged against (m): the product's
    target_m: float = TARGET_M_PER_INTERVENTION
    metrics_path: Path = DEFAULT_METRICS  # the error model's source (noise perception)
    model_path: Path = DEFAULT_MODEL  # the network (model perception)
    key_paths: tuple[Path, ...] = (DEFAULT_KEY,)
    # Where the runs go (sim.sweep): local processes (None: every core; 1: in this process,
    # one by one) or, with ray_address ("auto", "local", "host:port", "ray://host:port"),
    # one Ray task per run; the report is the same either way.
    workers: int | None = None
    ray_address: str | None = None


@dataclass(frozen=True)
class _PlannedRun:
    study: str  # the table it counts in: systems, fps, speed, gaps
    label: dict[str, Any]  # its cell
    spec: LoopSpec
    plot: Path | None  # where its trajectory plot goes (the first seed of a cell's scenario)


@dataclass
class Cell:
    label: dict[str, Any]
    runs: list[dict[str, Any]]

    def summary(self) -> dict[str, Any]:
        dist = sum(r["distance_m"] for r in self.runs)  # driven by the robot itself
        pushed = sum(r.get("pushed_m", 0.0) for r in self.runs)
        n = sum(r["interventions"] for r in self.runs)
        per = per_intervention(dist, n)
        # runs that could not drive have no RMSE (sim.closed_loop.loop_metrics): the cell's
        # is over those that could, weighted by the metres each drove
        ran = [r for r in self.runs if r.get("could_run", True)]
        ran_m = sum(r["distance_m"] for r in ran)
        rmse = (
            math.sqrt(sum(r["cross_track_rmse_m"] ** 2 * r["distance_m"] for r in ran) / ran_m)
            if ran_m > 0
            else math.nan
        )
        speed = (
            sum(r.get("driven_speed_mps", 0.0) * r["distance_m"] for r in self.runs) / dist
            if dist > 0
            else 0.0
        )
        causes: dict[str, int] = {}
        for r in self.runs:
            for k, v in r["interventions_by_cause"].items():
                causes[k] = causes.get(k, 0) + v
        lane = [r.get("lane_obstacles") or {} for r in self.runs]
        return {
            **self.label,
            "runs": len(self.runs),
            "distance_m": dist,
            "interventions": n,
            "m_per_intervention": per.point_or_inf_m(),
            "m_per_intervention_95": list(per.interval_or_inf_m()),
            "causes": causes,
            # interventions at lane obstacles no line of the body passes (sim.passability),
            # and the lane obstacles its runs covered: all, and those that block the lane
            "blocked_interventions": sum(r.get("blocked_interventions", 0) for r in self.runs),
            "lane_obstacles": sum(x.get("total", 0) for x in lane),
            "blocking_obstacles": sum(x.get("blocking", 0) for x in lane),
            # the fields its runs drove: the same for every system of a paired study
            "fields": sorted({f for r in self.runs for f in r["field_seeds"]}),
            "cross_track_rmse_m": rmse,
            "pushed_m": pushed,
            # people moved it further than it drove: no autonomy to score
            "could_run": dist > pushed,
            "driven_speed_mps": round(speed, 2),
            "completed": all(r["completed"] for r in self.runs),
        }


def _fmt_m(v: float) -> str:
    return "∞" if not math.isfinite(v) else f"{v:,.0f}"


def _row(s: dict[str, Any], keys: list[str]) -> str:
    lo, hi = s["m_per_intervention_95"]
    causes = ", ".join(f"{k} {v}" for k, v in sorted(s["causes"].items())) or "—"
    if s.get("lane_obstacles"):
        causes += (
            f"; lane obstacles {s['lane_obstacles']}, {s['blocking_obstacles']} blocking, "
            f"{s['blocked_interventions']} interventions at those"
        )
    could_run = s.get("could_run", True)
    per = (
        f"{_fmt_m(s['m_per_intervention'])} ({_fmt_m(lo)}–{_fmt_m(hi)})"
        if could_run
        else "could not run"
    )
    rmse = s["cross_track_rmse_m"]
    cells = [str(s[k]) for k in keys] + [
        f"{s['distance_m']:,.0f}",
        f"{s.get('pushed_m', 0.0):,.0f}",
        str(s["interventions"]),
        per,
        f"{rmse * 100:.1f}" if could_run and math.isfinite(rmse) else "—",
        causes,
    ]
    return "| " + " | ".join(cells) + " |"


def _table(title: str, keys: list[str], summaries: list[dict[str, Any]]) -> list[str]:
    head = [
        *keys,
        "driven (m)",
        "pushed by people (m)",
        "interventions",
        "m / intervention (95%)",
        "cross-track RMSE (cm)",
        "causes",
    ]
    return (
        [f"### {title}", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        + [_row(s, keys) for s in summaries]
        + [""]
    )


def _perception_words(config: EvalConfig) -> str:
    """Which perception produced the tables, in words."""
    if config.perception == "noise":
        from sim.noise_perception import ErrorModel

        return "an error model of " + ErrorModel.from_metrics(config.metrics_path).describe()
    return f"the network {config.model_path} on rendered frames"


def run_eval(
    config: EvalConfig, report: Path, progress: Callable[[str], None] | None = None
) -> dict[str, Any]:
    """Run every study's paired runs (``config.workers`` local processes, or on Ray at
    ``config.ray_address``) and write ``report``/report.md, metrics.json and a trajectory
    plot of each cell's first seed per scenario. The report is the same whatever runs it:
    every run is determined by its spec (``sim.sweep``)."""
    # the runs' placement is checked before any run starts
    SweepPlan(config.workers, config.ray_address)
    report.mkdir(parents=True, exist_ok=True)
    say = progress or (lambda _m: None)
    results: dict[str, list[dict[str, Any]]] = {}
    planned: list[_PlannedRun] = []

    def plan(name: str, specs: Iterable[tuple[dict[str, Any], Scenario, dict[str, Any]]]) -> str:
        for label, sc, kw in specs:
            for seed in config.seeds:
                spec = LoopSpec(
                    sc,
                    distance_m=config.distance_m,
                    seed=seed,
                    perception=config.perception,
                    fps=kw.get("fps", config.fps),
                    speed_mps=kw.get("speed_mps", config.speed_mps),
                    system=kw.get("system", "cropfollow"),
                    use_imu=kw.get("use_imu", True),
                    metrics_path=config.metrics_path,
                    model_path=config.model_path,
                    key_paths=config.key_paths,
                )
                tag = "_".join(str(v) for v in label.values()).replace(" ", "-").replace("/", "-")
                plot = (
                    report / "trajectories" / f"{name}_{tag}_{sc.name}.png"
                    if seed == config.seeds[0]
                    else None
                )
                planned.append(_PlannedRun(name, label, spec, plot))
        return name

    tables: list[tuple[str, list[str], str]] = []  # (title, label keys, study) in report order
    if "headline" in config.studies:
        # CropFollow as it ships (IMU, the evaluation's speed and rate), one row a scenario:
        # the runs the headline is measured on, without the other systems' cost
        specs = [({"scenario": sc.name}, sc, {}) for sc in config.scenarios]
        tables.append(
            (
                "CropFollow with IMU, by scenario",
                ["scenario", "driven_speed_mps"],
                plan("headline", specs),
            )
        )
    if "systems" in config.studies:
        specs = []
        for sc in config.scenarios:
            for system in ("lidar", "cropfollow"):
                for imu in (True, False):
                    label = {
                        "stage": sc.crop.growth_stage,
                        "system": system,
                        "IMU": "with" if imu else "without",
                    }
                    specs.append((label, sc, {"system": system, "use_imu": imu}))
        tables.append(
            (
                "(i) Interventions by growth stage, system and IMU",
                ["stage", "system", "IMU"],
                plan("systems", specs),
            )
        )
    if "fps" in config.studies:
        specs = [
            ({"fps": fps, "IMU": "with" if imu else "without"}, sc, {"fps": fps, "use_imu": imu})
            for sc in config.scenarios
            for fps in PAPER_FPS
            for imu in (True, False)
        ]
        tables.append(("(ii) CropFollow across frame rates", ["fps", "IMU"], plan("fps", specs)))
    if "speed" in config.studies:
        specs = [
            ({"speed_mps": v}, sc, {"speed_mps": v})
            for sc in config.scenarios
            for v in PAPER_SPEEDS_MPS
        ]
        tables.append(
            (
                "(iii) CropFollow across speeds (commanded, and driven: metres over the time moving)",
                ["speed_mps", "driven_speed_mps"],
                plan("speed", specs),
            )
        )
    if "gaps" in config.studies:
        gap_scenarios = [s for s in config.scenarios if s.gaps.long_rate_per_m > 0] or list(
            config.scenarios
        )
        specs = [
            ({"scenario": sc.name, "system": system}, sc, {"system": system})
            for sc in gap_scenarios
            for system in ("lidar", "cropfollow", "oracle")
        ]
        tables.append(("(iv) Gap crossing", ["scenario", "system"], plan("gaps", specs)))

    # a plot's path is one cell's scenario: drawn from the last run planned for it, as when
    # the runs wrote it one after the other (a scenario listed twice has two such runs)
    plot_by = {p.plot: i for i, p in enumerate(planned) if p.plot is not None}
    finished = 0

    def on_result(i: int, r: LoopResult) -> None:
        nonlocal finished
        finished += 1
        run = planned[i]
        if run.plot is not None and plot_by[run.plot] == i:
            trajectory_plot(r, run.plot)
        say(
            f"[{finished}/{len(planned)}] {run.study} {run.label} {run.spec.scenario.name} "
            f"seed {run.spec.seed}: {r.metrics['distance_m']:.0f} m, "
            f"{r.metrics['interventions']} interventions ({r.wall_s:.0f} s)"
        )

    run_metrics = run_sweep(
        [p.spec for p in planned], config.workers, config.ray_address, on_result
    )
    # the cells, filled in the order the serial evaluation ran them
    grouped: dict[str, dict[tuple, Cell]] = {}
    for run, m in zip(planned, run_metrics, strict=True):
        key = tuple(sorted(run.label.items()))
        grouped.setdefault(run.study, {}).setdefault(key, Cell(run.label, [])).runs.append(m)
    for _title, _keys, study in tables:
        results[study] = [c.summary() for c in grouped.get(study, {}).values()]

    lines = [
        "# Closed-loop evaluation in simulation",
        "",
        f"Scenarios: {', '.join(s.name for s in config.scenarios)}; seeds {list(config.seeds)} "
        f"(paired: every system drives the same fields); {config.distance_m:.0f} m per run; "
        f"CropFollow perception: **{config.perception}**, {_perception_words(config)}; "
        f"{config.fps:g} FPS and "
        f"{config.speed_mps:g} m/s unless a table varies them. Intervals are exact 95% Poisson "
        "intervals on the intervention rate. Everything here is measured in the simulator.",
        "",
    ]
    orderings: dict[str, Any] = {}
    for title, keys, study in tables:
        lines += _table(title, keys, results[study])
        if study == "fps" and results[study]:
            orderings["fps"] = fps_orderings(results[study])
            lines += fps_ordering_lines(orderings["fps"])
        if study == "systems" and results[study]:
            orderings["systems"] = systems_orderings(results[study])
            lines += systems_ordering_lines(orderings["systems"])
    headline = None
    target = config.target_m
    if "headline" in results or "systems" in results:
        cf = results.get("headline") or [
            s for s in results["systems"] if s["system"] == "cropfollow" and s["IMU"] == "with"
        ]
        if cf:
            dist = sum(s["distance_m"] for s in cf)
            n = sum(s["interventions"] for s in cf)
            per = per_intervention(dist, n)
            headline = {
                "distance_m": dist,
                "interventions": n,
                "m_per_intervention": per.point_or_inf_m(),
                "m_per_intervention_95": list(per.interval_or_inf_m()),
                "target_m": target,
            }
            low = headline["m_per_intervention_95"][0]
            if low >= target:
                verdict = "**shown**: the interval's lower bound is above it"
            elif headline["m_per_intervention"] >= target:
                verdict = (
                    "**not yet shown**: the point estimate meets it but the lower bound does not "
                    f"(it would take ≥ {target * poisson_interval(0)[1]:,.0f} m without an "
                    "intervention)"
                )
            else:
                verdict = "**missed**"
            headline["verdict"] = verdict.replace("*", "")
            lines += [
                "## Headline",
                "",
                f"CropFollow with IMU over all scenarios: {dist:,.0f} m, {n} interventions: "
                f"{_fmt_m(headline['m_per_intervention'])} m per intervention "
                f"(95%: {_fmt_m(headline['m_per_intervention_95'][0])}–"
                f"{_fmt_m(headline['m_per_intervention_95'][1])}); target ≥ "
                f"{target:,.0f} m: {verdict}.",
                "",
            ]
            floor = sum(s.get("blocking_obstacles", 0) for s in cf)
            if floor:
                blocked = sum(s.get("blocked_interventions", 0) for s in cf)
                rest = per_intervention(dist, n - blocked)
                rest_lo, rest_hi = rest.interval_or_inf_m()
                ceiling = dist / floor
                headline |= {
                    "blocking_obstacles": floor,
                    "blocked_interventions": blocked,
                    "ceiling_m_per_intervention": ceiling,
                    "m_per_other_intervention": rest.point_or_inf_m(),
                    "m_per_other_intervention_95": [rest_lo, rest_hi],
                }
                reach = (
                    ", under the target: it is out of reach on these fields for any robot "
                    "of this footprint"
                    if ceiling < target
                    else ""
                )
                lines += [
                    f"The runs covered {floor} lane obstacles that block every line the "
                    f"robot's body can take (`sim.passability`: a person clears them for any "
                    f"robot of this footprint), so no robot of it drives these fields better "
                    f"than {_fmt_m(ceiling)} m per intervention{reach}. {blocked} of the "
                    f"{n} interventions were at them; the other {n - blocked}: "
                    f"{_fmt_m(rest.point_or_inf_m())} m per intervention (95%: "
                    f"{_fmt_m(rest_lo)}–{_fmt_m(rest_hi)}).",
                    "",
                ]
    plots = sorted((report / "trajectories").glob("*.png"))
    if plots:
        lines += ["## Trajectories (first seed of each cell)", ""]
        lines += [f"![{p.stem}](trajectories/{p.name})" for p in plots]
        lines.append("")
    (report / "report.md").write_text("\n".join(lines) + "\n")
    metrics = {
        "config": {
            "scenarios": [s.name for s in config.scenarios],
            "seeds": list(config.seeds),
            "distance_m": config.distance_m,
            "perception": config.perception,
            "fps": config.fps,
            "speed_mps": config.speed_mps,
        },
        "tables": results,
        "headline": headline,
    }
    if orderings:
        metrics["orderings"] = orderings
    write_json(metrics, report / "metrics.json")
    return metrics
