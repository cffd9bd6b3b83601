"""Many closed-loop runs at once: on every local core, or as tasks on a Ray cluster.

A run is fully determined by its ``LoopSpec``: its fields come from the scenario's seed, the
spec's seed and the row (``sim.closed_loop._scenario_for``), and its perception noise from
``np.random.default_rng([spec.seed, 17])``. Nothing a run draws depends on the process it
runs in or on what ran before it there, so a sweep's results are the serial run's whatever
the number of workers or where they run; ``run_sweep`` returns them in the specs' order.

Local workers are processes forked from a fresh single-threaded "forkserver" ("spawn" where
there is none), never forked from the caller: a parent holding threads, a server or a Ray
driver must not be copied mid-flight. Each takes one spec at a time. On Ray each run is one
task using one CPU. The cluster's nodes need this package installed and the specs' files
(model package, key, error-model metrics) at the same paths, as on a shared file system.
"""

from __future__ import annotations

import os
import socket
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, replace
from typing import Any

from sim.closed_loop import LoopResult, LoopSpec, run_loop

RAY_EXTRA = "pip install 'cropfollow[ray]'"  # pyproject.toml's optional extra
RAY_CONNECT_TIMEOUT_S = 5.0  # a reachable head answers a TCP connect well within this
LOCAL_RAY = "local"  # start a Ray instance on this machine for the sweep, and stop it after
RAY_CLIENT_PREFIX = "ray://"

# The metrics measured on the wall clock (sim.closed_loop.loop_metrics): the only ones that
# may differ between two runs of one spec, whoever runs them.
WALL_CLOCK_METRICS = frozenset({"wall_s", "realtime_factor", "control_p50_ms", "control_p99_ms"})

OnResult = Callable[[int, LoopResult], None]


def simulated_metrics(metrics: dict[str, Any]) -> dict[str, Any]:
    """A run's metrics less those measured on the wall clock: what a sweep reproduces."""
    return {k: v for k, v in metrics.items() if k not in WALL_CLOCK_METRICS}


def local_cores() -> int:
    """The cores this process may run on (its affinity mask where the OS has one)."""
    count = getattr(os, "process_cpu_count", None)  # Python ≥ 3.13
    if count is not None:
        return count() or 1
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0)) or 1
    return os.cpu_count() or 1


@dataclass(frozen=True)
class SweepPlan:
    """Where a sweep's runs go: ``ray_address`` (Ray) or ``workers`` local processes."""

    workers: int | None = None  # None: every local core; 1: in this process, one by one
    ray_address: str | None = None

    def __post_init__(self) -> None:
        if self.workers is not None and self.ray_address is not None:
            raise ValueError(
                "give local workers or a Ray address, not both: Ray places the runs on its "
                "cluster's CPUs itself"
            )
        if self.workers is not None and self.workers < 1:
            raise ValueError(
                f"workers must be at least 1 (1 runs in this process), got {self.workers}"
            )
        if self.ray_address is not None and not self.ray_address.strip():
            raise ValueError(
                "the Ray address is empty: give 'auto' (a running cluster), 'local' (start "
                "one here) or host:port / ray://host:port"
            )

    def local_workers(self, runs: int) -> int:
        """The processes a local sweep of ``runs`` uses: never more than it has runs."""
        return max(1, min(self.workers or local_cores(), runs))


def run_sweep(
    specs: Sequence[LoopSpec],
    workers: int | None = None,
    ray_address: str | None = None,
    on_result: OnResult | None = None,
) -> list[dict[str, Any]]:
    """Run every spec; return each run's ``metrics`` in the specs' order.

    ``workers``: local processes (None: every core; 1: in this process, one after the
    other). ``ray_address``: run on Ray instead: "auto" (the cluster this machine is part
    of), "local" (a Ray instance started here for the sweep), "host:port" (a cluster's head)
    or "ray://host:port" (Ray Client); when Ray is already initialised in this process it is
    used as it is. ``on_result(index, result)`` is called in this process as each run
    finishes (in the order they finish) with the whole ``LoopResult``: its trace, for a
    plot, and its interventions. A run that fails raises its own error, with a note naming
    the run, and the runs not yet started are cancelled."""
    plan = SweepPlan(workers, ray_address)
    specs = list(specs)
    if not specs:
        return []
    results: list[dict[str, Any] | None] = [None] * len(specs)

    def done(i: int, r: LoopResult) -> None:
        results[i] = r.metrics
        if on_result is not None:
            on_result(i, r)

    if plan.ray_address is not None:
        _run_on_ray(specs, plan.ray_address, done)
    elif plan.local_workers(len(specs)) == 1:
        for i, spec in enumerate(specs):
            done(i, _run_one(i, spec))
    else:
        _run_in_processes(specs, plan.local_workers(len(specs)), done)
    assert all(m is not None for m in results)
    return results  # type: ignore[return-value]


def describe(spec: LoopSpec) -> str:
    """A run, in words: for errors and progress."""
    imu = "" if spec.use_imu else " without IMU"
    return f"{spec.scenario.name} / {spec.system}{imu} / seed {spec.seed}"


def _run_one(index: int, spec: LoopSpec) -> LoopResult:
    try:
        return run_loop(spec)
    except Exception as exc:
        exc.add_note(f"(in sweep run {index}: {describe(spec)})")
        raise


def _one_core(spec: LoopSpec) -> LoopSpec:
    """A run on a worker of its own: one core's work. The network then runs on one
    onnxruntime thread unless the spec says otherwise: two workers of two threads each would
    oversubscribe the cores, and one thread does a frame in less CPU time than two (the same
    answers: threads only split the work)."""
    if (
        spec.system == "cropfollow"
        and spec.perception == "model"
        and spec.inference_threads is None
    ):
        return replace(spec, inference_threads=1)
    return spec


def _worker_init() -> None:
    # One run per process at a time: OpenCV's own thread pool would only fight the other
    # workers for the cores (results do not depend on it).
    import cv2

    cv2.setNumThreads(1)


def _run_on_ray_worker(index: int, spec: LoopSpec) -> LoopResult:
    _worker_init()  # a Ray worker runs one task at a time, as a local worker does
    return _run_one(index, spec)


def _run_in_processes(specs: list[LoopSpec], workers: int, done: Callable) -> None:
    import multiprocessing

    if "forkserver" in multiprocessing.get_all_start_methods():
        # workers fork from a fresh single-threaded server that has imported the simulator
        # once, instead of each importing it anew (seconds each)
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(["sim.closed_loop"])
    else:
        ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_worker_init) as pool:
        pending = {pool.submit(_run_one, i, _one_core(s)): i for i, s in enumerate(specs)}
        try:
            while pending:
                finished, _ = wait(pending, return_when=FIRST_COMPLETED)
                for fut in finished:
                    i = pending.pop(fut)
                    try:
                        result = fut.result()
                    except BrokenProcessPool as exc:
                        raise RuntimeError(
                            f"a sweep worker process died during run {i} ({describe(specs[i])}): "
                            "killed, out of memory (give fewer workers), or started from a "
                            'script without an `if __name__ == "__main__":` guard (new '
                            "processes import the main module)"
                        ) from exc
                    done(i, result)
        except BaseException:
            pool.shutdown(wait=True, cancel_futures=True)
            raise


def _import_ray() -> Any:
    try:
        import ray
    except ImportError as exc:
        raise ValueError(
            f"running a sweep on Ray needs the ray package, which is not installed: {RAY_EXTRA}"
        ) from exc
    return ray


def _check_reachable(address: str) -> None:
    """Fail fast on a head nobody answers at (Ray itself retries for minutes)."""
    if address in ("auto", LOCAL_RAY):
        return  # "auto" finds the running cluster itself, or says there is none
    hostport = address.removeprefix(RAY_CLIENT_PREFIX)
    host, sep, port = hostport.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise ValueError(
            f"the Ray address {address!r} is not host:port or ray://host:port (or 'auto', 'local')"
        )
    try:
        with socket.create_connection((host, int(port)), timeout=RAY_CONNECT_TIMEOUT_S):
            pass
    except OSError as exc:
        raise ValueError(
            f"no Ray cluster answers at {address} ({exc}): start one there (`ray start --head`) "
            "or give its head's address; 'local' starts one on this machine"
        ) from exc


def _run_on_ray(specs: list[LoopSpec], address: str, done: Callable) -> None:
    ray = _import_ray()
    started = False
    if not ray.is_initialized():
        _check_reachable(address)
        try:
            # "local" starts a new instance even where RAY_ADDRESS names a cluster
            kwargs = {"include_dashboard": False} if address == LOCAL_RAY else {}
            ray.init(address=address, **kwargs)
        except ConnectionError as exc:
            raise ValueError(
                f"could not connect to a Ray cluster at {address!r}: {exc} (start one with "
                "`ray start --head`, or give 'local' to start one here)"
            ) from exc
        started = True
    try:
        task = ray.remote(num_cpus=1)(_run_on_ray_worker)
        pending = {task.remote(i, _one_core(s)): i for i, s in enumerate(specs)}  # 1 CPU a task
        while pending:
            finished, _ = ray.wait(list(pending), num_returns=1)
            for ref in finished:
                i = pending.pop(ref)
                try:
                    result = ray.get(ref)
                except ray.exceptions.RayTaskError as exc:
                    for left in pending:
                        ray.cancel(left)
                    cause = exc.cause if isinstance(exc.cause, Exception) else exc
                    raise cause from exc
                done(i, result)
    finally:
        if started:
            ray.shutdown()
