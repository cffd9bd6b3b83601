"""Regenerate tests/data/reference-run.mcap, the run log that process replay checks.

    .venv/bin/python tests/data/make_reference_run.py

A lock-step closed-loop run (late-season straight row, noise-model perception, seed 7) of
a few metres: every estimator input, perception result and control step the agent logged.
Regenerate it only when a change to the estimator is intended, and say so in the commit.
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

from sim.closed_loop import LoopSpec, run_loop
from sim.scenario import load_scenario

HERE = Path(__file__).resolve().parent
REFERENCE = HERE / "reference-run.mcap"
DISTANCE_M = 3.0  # a few seconds at cruise speed: keeps the file small
SEED = 7
# the error model of perception (median and p95 of |error|), as `cropfollow evaluate` writes
ERRORS = {
    "model_l1": {
        "heading_deg": {"median": 1.5, "p95": 5.0},
        "distance_ratio": {"median": 0.02, "p95": 0.07},
    }
}


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        metrics = Path(tmp) / "metrics.json"
        metrics.write_text(json.dumps(ERRORS))
        r = run_loop(
            LoopSpec(
                load_scenario("late-straight"),
                distance_m=DISTANCE_M,
                seed=SEED,
                metrics_path=metrics,
                log_path=REFERENCE,
            )
        )
    print(f"{REFERENCE}: {r.distance_m:.1f} m, {REFERENCE.stat().st_size / 1e3:.0f} kB")


if __name__ == "__main__":
    main()
