"""`cropfollow bench closed-loop`: how fast the closed loop runs on this machine.

Two parts. (1) The real-time factor of one run per mode — the kinematic loop with the
model's error model (``noise``), the network on rendered frames (``model``), perfect
perception (``oracle``), the LiDAR baseline (``lidar``) — run one after the other in this
process, median and spread over repeats: simulated seconds per wall second, and per CPU
second of this process (onnxruntime's threads included), the figure that says what one core
gives. (2) A sweep of RUNS runs timed on 1, 2, … workers against the serial run of the same
command: its wall time, how many times faster than serial, per worker, and whether every
run's simulated metrics equal the serial run's.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sim.closed_loop import DEFAULT_KEY, DEFAULT_METRICS, DEFAULT_MODEL, LoopSpec, run_loop
from sim.scenario import Scenario
from sim.sweep import local_cores, run_sweep, simulated_metrics

MODES = ("noise", "model", "oracle", "lidar")
DEFAULT_MODES = ("noise", "model", "oracle")
# [x real time per CPU second, 20 FPS] the product's targets for evaluation sweeps: the error
# model's kinematic loop ≥ 100x, the network on rendered frames ≥ 5x (measured against them by
# this command: docs/cli.md, "Measured here")
TARGET_REALTIME_PER_CORE = {"noise": 100.0, "model": 5.0}


def mode_spec(
    scenario: Scenario,
    mode: str,
    distance_m: float,
    fps: float,
    speed_mps: float,
    seed: int = 0,
    model_path: Path = DEFAULT_MODEL,
    key_paths: tuple[Path, ...] = (DEFAULT_KEY,),
    metrics_path: Path = DEFAULT_METRICS,
    inference_threads: int | None = None,
) -> LoopSpec:
    """One closed-loop run of a bench mode."""
    if mode not in MODES:
        raise ValueError(f"--mode must be one of {', '.join(MODES)}, got {mode!r}")
    system = mode if mode in ("oracle", "lidar") else "cropfollow"
    return LoopSpec(
        scenario,
        system=system,  # type: ignore[arg-type]
        fps=fps,
        speed_mps=speed_mps,
        distance_m=distance_m,
        seed=seed,
        perception="model" if mode == "model" else "noise",
        model_path=model_path,
        key_paths=key_paths,
        metrics_path=metrics_path,
        inference_threads=inference_threads if mode == "model" else None,
    )


def spread(values: list[float]) -> dict[str, float]:
    return {
        "median": float(np.median(values)),
        "min": float(np.min(values)),
        "max": float(np.max(values)),
    }


@dataclass(frozen=True)
class ModeBench:
    mode: str
    sim_s: list[float]  # each repeat's simulated time
    wall_s: list[float]
    cpu_s: list[float]  # this process's CPU time, all its threads
    distance_m: float
    # the network's onnxruntime threads (model mode; None: the robot's own)
    inference_threads: int | None = None

    @property
    def label(self) -> str:
        if self.inference_threads is None:
            return self.mode
        return f"{self.mode}/{self.inference_threads}t"

    @property
    def realtime(self) -> dict[str, float]:
        """Simulated seconds per wall second."""
        return spread([s / w for s, w in zip(self.sim_s, self.wall_s, strict=True)])

    @property
    def realtime_per_cpu(self) -> dict[str, float]:
        """Simulated seconds per CPU second: real-time factor per core."""
        return spread([s / max(c, 1e-9) for s, c in zip(self.sim_s, self.cpu_s, strict=True)])

    def line(self) -> str:
        rt, cpu = self.realtime, self.realtime_per_cpu
        target = TARGET_REALTIME_PER_CORE.get(self.mode)
        verdict = (
            f"; target ≥ {target:.0f}x per core: {'met' if cpu['median'] >= target else 'MISSED'}"
            if target
            else ""
        )
        return (
            f"{self.label:9} {rt['median']:6.1f}x real time (min {rt['min']:.1f}, max "
            f"{rt['max']:.1f}); per CPU second {cpu['median']:6.1f}x (min {cpu['min']:.1f}, "
            f"max {cpu['max']:.1f}){verdict}"
        )


@dataclass(frozen=True)
class SweepTiming:
    workers: int  # local processes (0: on Ray)
    wall_s: list[float]  # each repeat
    same_results: bool  # every run's simulated metrics equal the serial run's
    ray_address: str | None = None  # on Ray: the address it was given (its start included)
    run_wall_s: list[float] = field(default_factory=list)  # each run's own, the last repeat

    @property
    def median_s(self) -> float:
        return float(np.median(self.wall_s))

    @property
    def concurrency(self) -> float:
        """Runs going at once on average: the runs' own wall time over the sweep's. Below
        the worker count: starting the workers, the last runs' tail, or too few runs."""
        return sum(self.run_wall_s) / self.wall_s[-1] if self.run_wall_s else 0.0


@dataclass(frozen=True)
class ClosedLoopBench:
    scenario: str
    distance_m: float
    fps: float
    speed_mps: float
    repeats: int
    cores: int
    modes: list[ModeBench]
    sweep_mode: str
    sweep_runs: int
    sweeps: list[SweepTiming] = field(default_factory=list)
    # the 1-minute load average as the bench began (None where the OS has none): other work
    # on the cores slows a sweep's workers as much as it helps them
    load_average: float | None = None

    @property
    def serial_s(self) -> float | None:
        serial = [t for t in self.sweeps if t.workers == 1]
        return serial[0].median_s if serial else None

    def speedup(self, t: SweepTiming) -> float | None:
        return None if self.serial_s is None else self.serial_s / t.median_s

    def run_slowdown(self, t: SweepTiming) -> float | None:
        """A run's median wall time in this sweep over the serial sweep's: above 1 when the
        runs compete for the cores (the machine's other work, or more workers than cores)."""
        serial = [s for s in self.sweeps if s.workers == 1 and s.run_wall_s]
        if not serial or not t.run_wall_s:
            return None
        return float(np.median(t.run_wall_s) / np.median(serial[0].run_wall_s))

    def lines(self) -> list[str]:
        out = [
            f"bench closed-loop: {self.scenario}, {self.distance_m:g} m a run at "
            f"{self.speed_mps:g} m/s and {self.fps:g} FPS, {self.repeats} "
            f"repeat{'s' if self.repeats != 1 else ''} each, one "
            f"after the other in this process; this machine has {self.cores} cores"
            + (
                f" (load average {self.load_average:.1f} when it began)"
                if self.load_average is not None
                else ""
            ),
            *(m.line() for m in self.modes),
        ]
        if self.sweeps:
            out.append(
                f"sweep: {self.sweep_runs} runs ({self.sweep_mode}, seeds 0–"
                f"{self.sweep_runs - 1}) on 1 worker (in this process) and on worker "
                "processes (their start included); median wall time over repeats"
            )
            for t in self.sweeps:
                ratio = self.speedup(t)
                cmp = (
                    ""
                    if ratio is None or t.workers == 1
                    else f", {ratio:.2f}x the serial speed"
                    + (f" ({ratio / t.workers:.0%} per worker)" if t.workers else "")
                )
                where = f"ray {t.ray_address}" if t.ray_address else f"workers {t.workers:3}"
                slower = self.run_slowdown(t)
                load = (
                    ""
                    if slower is None or t.workers == 1
                    else f"; {t.concurrency:.1f} runs at once on average, each run "
                    f"{slower:.2f}x its serial time"
                )
                out.append(
                    f"  {where}: {t.median_s:7.1f} s (min {min(t.wall_s):.1f}, max "
                    f"{max(t.wall_s):.1f}){cmp}{load}; the serial results: "
                    f"{'identical' if t.same_results else 'DIFFERENT'}"
                )
        return out

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        for m, row in zip(self.modes, d["modes"], strict=True):
            row["realtime"] = m.realtime
            row["realtime_per_cpu"] = m.realtime_per_cpu
        for t, row in zip(self.sweeps, d["sweeps"], strict=True):
            row["median_s"] = t.median_s
            row["speedup"] = self.speedup(t)
            row["concurrency"] = t.concurrency
            row["run_slowdown"] = self.run_slowdown(t)
        return d


def worker_counts(cores: int) -> list[int]:
    """1, 2, 4, … and the core count itself."""
    counts, n = [], 1
    while n < cores:
        counts.append(n)
        n *= 2
    return [*counts, cores]


def bench_closed_loop(
    scenario: Scenario,
    distance_m: float = 20.0,
    repeats: int = 3,
    modes: tuple[str, ...] = DEFAULT_MODES,
    fps: float = 20.0,
    speed_mps: float = 0.6,
    workers: list[int] | None = None,
    sweep_runs: int | None = None,
    sweep_mode: str = "noise",
    sweep_repeats: int = 1,
    ray_address: str | None = None,
    model_path: Path = DEFAULT_MODEL,
    key_paths: tuple[Path, ...] = (DEFAULT_KEY,),
    metrics_path: Path = DEFAULT_METRICS,
    inference_threads: tuple[int, ...] | None = None,
) -> ClosedLoopBench:
    """Time each mode's run REPEATS times, then a sweep on each worker count (1 first: the
    serial run the others are compared with). ``workers``: None: 1, 2, 4, … up to the cores;
    [] skips the sweep. ``sweep_runs``: None: twice the largest worker count.
    ``ray_address``: the sweep also on Ray (``sim.sweep.run_sweep``'s addresses), after the
    serial run. ``inference_threads``: the model mode is timed at each of these onnxruntime
    thread counts (None: the robot's own), the variants taking turns within each repeat so
    that the machine's changing load falls on them alike."""
    if repeats < 1 or sweep_repeats < 1:
        raise ValueError("--repeats and --sweep-repeats must be at least 1")
    if inference_threads is not None and (
        not inference_threads or any(n < 1 for n in inference_threads)
    ):
        raise ValueError(
            f"--inference-threads must be thread counts of at least 1, got {inference_threads}"
        )
    cores = local_cores()
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    counts = worker_counts(cores) if workers is None else sorted(set(workers))
    if any(n < 1 for n in counts):
        raise ValueError(f"--workers must be at least 1 each, got {counts}")
    if (counts or ray_address) and (not counts or counts[0] != 1):
        counts = [1, *counts]  # the serial run every ratio is against
    runs = sweep_runs if sweep_runs is not None else 2 * max(counts, default=1)
    if counts and runs < 1:
        raise ValueError(f"--sweep-runs must be at least 1, got {runs}")

    def spec(mode: str, seed: int = 0, threads: int | None = None) -> LoopSpec:
        return mode_spec(
            scenario,
            mode,
            distance_m,
            fps,
            speed_mps,
            seed,
            model_path,
            key_paths,
            metrics_path,
            threads,
        )

    variants = [
        (mode, threads)
        for mode in modes
        for threads in (inference_threads or (None,) if mode == "model" else (None,))
    ]
    timed: dict[tuple[str, int | None], tuple[list[float], list[float], list[float]]] = {
        v: ([], [], []) for v in variants
    }
    for _ in range(repeats):
        for mode, threads in variants:
            sims, walls, cpus = timed[(mode, threads)]
            wall0, cpu0 = time.perf_counter(), time.process_time()
            r = run_loop(spec(mode, 0, threads))
            walls.append(time.perf_counter() - wall0)
            cpus.append(time.process_time() - cpu0)
            sims.append(r.sim_time_s)
    mode_benches = [
        ModeBench(mode, *timed[(mode, threads)], distance_m, threads) for mode, threads in variants
    ]
    sweeps: list[SweepTiming] = []
    if counts:
        specs = [spec(sweep_mode, seed) for seed in range(runs)]
        serial: list[str] | None = None
        places: list[tuple[int | None, str | None]] = [(n, None) for n in counts]
        if ray_address is not None:
            places.append((None, ray_address))
        for n, address in places:
            walls, same, run_walls = [], True, []
            for _ in range(sweep_repeats):
                wall0 = time.perf_counter()
                metrics = run_sweep(specs, workers=n, ray_address=address)
                walls.append(time.perf_counter() - wall0)
                # as JSON text: a NaN (a run that could not drive has no RMSE) equals itself
                got = [json.dumps(simulated_metrics(m), sort_keys=True) for m in metrics]
                serial = got if serial is None else serial
                same = same and got == serial
                run_walls = [m["wall_s"] for m in metrics]
            sweeps.append(SweepTiming(n or 0, walls, same, address, run_walls))
    return ClosedLoopBench(
        scenario.name,
        distance_m,
        fps,
        speed_mps,
        repeats,
        cores,
        mode_benches,
        sweep_mode,
        runs,
        sweeps,
        load,
    )
