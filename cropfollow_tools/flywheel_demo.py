"""`cropfollow sim flywheel-demo`: the data flywheel, whole, on one machine.

1. A fleet server and simulated robots that steer with the shipped model on hard rows
   (weeds and occlusion, gaps, mid-season soybean), keep clips (an intervention, a help
   request, high σ, and a person's capture once a row) and upload them between rows.
2. The clips are labelled through the same labelling API a person uses in the tablet, from
   the simulator's ground truth (``sim.truth_log``): this script stands in for the person.
3. `cropfollow dataset export` of the labelled frames, split by run into training and
   held-out runs; the shipped network recovered from its package and fine-tuned briefly on
   CPU; exported, signed, evaluated against the shipped model on the held-out field frames.
4. The new version uploaded and rolled out to a canary robot through the API; every robot
   drives more rows; the server's metres per intervention by model version, with intervals.

Whether the fine-tuned model is better is reported as measured: with CPU-minutes of training
on a few hundred frames it may well not be; the loop is whole either way.
"""

from __future__ import annotations

import contextlib
import csv
import json
import shutil
import threading
import time
import urllib.error
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cropfollow.modelpack import write_keypair
from cropfollow_tools import demo_rollout
from cropfollow_tools.fleet_demo import (
    ADMIN,
    ADMIN_PASSWORD,
    DEMO_ACCOUNTS,
    Api,
    _fmt,
    _Rows,
    seed,
    wait_for_robots,
)
from cropfollow_tools.local_server import LocalServer
from sim.closed_loop import DEFAULT_KEY, DEFAULT_MODEL
from sim.fleet_robot import SimRobotSpec, serve
from sim.truth_log import read_truth

# The hard rows: where the shipped model does worst (models/README.md: mid-season soybean)
# and the shipped scenarios with weeds, occlusion and gaps.
HARD_SCENARIOS = (("early", "soybean-mid"), ("late", "late-weeds-occlusion"))
LABEL_EVERY = 3  # label every third frame of a clip: neighbours at 15 FPS are near copies
HOLDOUT_SHARE = 0.25  # of the labelled runs, held out to judge the models on field frames
# A person captures a clip this far into a row (the run's distance, from its telemetry: about
# 4 s of approach in the clip at 0.8 m/s), or this long after first seeing it run if the
# telemetry has not said so by then (it waits behind a clip's upload). A fixed 2 s alone
# missed whole rows once the simulated rows ran faster than that.
CAPTURE_AFTER_M = 3.0
CAPTURE_AFTER_S = 0.5
SETTLE_S = 5.0  # clips counted and none uploading for this long: the robots are done
UPLOAD_TIMEOUT_S = 300.0
SIM_FRAMES = 640  # simulator frames of the hard rows trained beside the field's
SIM_SEED = 31  # fields none of the shipped model's data came from (seeds 0, 1, 7, 11, 21)
BOOTSTRAP_RESAMPLES = 2000
FINE_TUNE_LR = 1e-5  # models/README.md "Fine-tuning it": what did least harm on few frames
LABELLER = DEMO_ACCOUNTS["agronomist"]


@dataclass(frozen=True)
class FlywheelOptions:
    robots: int = 2
    rows_before: int = 3
    rows_after: int = 2
    row_length_m: float = 40.0
    epochs: int = 2
    speed_mps: float = 0.8
    version: str = "sim-0.4-fw1"
    scenarios: tuple[tuple[str, str], ...] = HARD_SCENARIOS
    shadow: Any = field(default_factory=lambda: demo_rollout.DEMO_SHADOW)
    probation: Any = field(default_factory=lambda: demo_rollout.DEMO_PROBATION)

    def __post_init__(self) -> None:
        if self.robots < 1 or self.rows_before < 1 or self.rows_after < 1:
            raise ValueError("--robots, --rows-before and --rows-after must be at least 1")
        if self.epochs < 1:
            raise ValueError(f"--epochs must be at least 1, got {self.epochs}")


def _capture_once_a_row(api: Api, rows: _Rows, seen: dict[str, float]) -> None:
    """A person on the tablet captures a clip a few metres into each running row. ``seen``:
    when each row was first seen running (-1 once captured)."""
    now = time.monotonic()
    for robot_id, run_id in rows.current.items():
        if run_id is None or seen.get(run_id) == -1.0:
            continue
        first = seen.setdefault(run_id, now)
        record = rows.record[robot_id]  # as the rows' step just read it
        far = record is not None and record["distance_m"] >= CAPTURE_AFTER_M
        if not far and now - first < CAPTURE_AFTER_S:
            continue
        seen[run_id] = -1.0
        # a 409 (the robot went offline) or the row ending meanwhile: nothing to capture
        with contextlib.suppress(urllib.error.HTTPError):
            api.post(f"/robots/{robot_id}/capture")


def _wait_for_uploads(api: Api, log) -> list[dict[str, Any]]:  # type: ignore[no-untyped-def]
    """The robots upload their clips between rows: wait until none is uploading and the
    count has not changed for SETTLE_S; the stored clips."""
    deadline = time.monotonic() + UPLOAD_TIMEOUT_S
    last, since = -1, time.monotonic()
    while True:
        every = _all_clips(api)
        uploading = sum(c["state"] == "uploading" for c in every)
        if len(every) != last:
            last, since = len(every), time.monotonic()
        if not uploading and time.monotonic() - since >= SETTLE_S:
            stored = [c for c in every if c["state"] == "stored"]
            log(f"{len(stored)} clip(s) stored on the server")
            return stored
        if time.monotonic() > deadline:
            raise RuntimeError(f"clips still uploading after {UPLOAD_TIMEOUT_S:.0f} s")
        time.sleep(1.0)


def _all_clips(api: Api) -> list[dict[str, Any]]:
    items: list[dict[str, Any]] = []
    while True:
        page = api.get(f"/clips?limit=100&offset={len(items)}")
        items += page["items"]
        if not page["items"] or len(items) >= page["total"]:
            return items


def label_from_truth(api: Api, clips: list[dict[str, Any]], truth_dir: Path, log) -> dict[str, Any]:  # type: ignore[no-untyped-def]
    """Label every LABEL_EVERY-th frame of each clip through the labelling API with the
    annotation the simulator's truth gives for it; how close the server's φ and d came."""
    frames = worst_h = worst_d = 0.0
    for clip in clips:
        detail = api.get(f"/clips/{clip['sha256']}")
        path = truth_dir / f"{detail['run_id']}.jsonl"
        if detail["run_id"] is None or not path.is_file():
            continue
        by_stamp = {r["stamp_s"]: r for r in read_truth(path)}
        for f in detail["frames"][::LABEL_EVERY]:
            truth = by_stamp.get(f["stamp_s"])
            if truth is None or truth["annotation"] is None:
                continue
            annotation = {k: v for k, v in truth["annotation"].items() if k != "image"}
            saved = api.put(
                f"/clips/{clip['sha256']}/frames/{f['index']}/label", {"annotation": annotation}
            )
            worst_h = max(worst_h, abs(saved["heading_deg"] - truth["heading_deg"]))
            worst_d = max(worst_d, abs(saved["distance_ratio"] - truth["distance_ratio"]))
            frames += 1
    log(
        f"labelled {frames:.0f} frame(s) through the labelling API from the simulator's truth; "
        f"the server's φ and d within {worst_h:.3f}° and {worst_d:.4f} of it"
    )
    return {"frames": int(frames), "max_heading_err_deg": worst_h, "max_ratio_err": worst_d}


def split_held_out(data: Path, held_out: Path, share: float = HOLDOUT_SHARE) -> tuple[int, int]:
    """Give DATA's labels.csv a split column (whole runs: about SHARE of them ``val``) and
    write HELD_OUT, a dataset of the ``val`` frames only (its images linked to DATA's)."""
    with (data / "labels.csv").open(newline="", encoding="utf-8") as f:
        reader = csv.DictReader(f)
        columns = list(reader.fieldnames or [])
        rows = list(reader)
    runs = sorted({r["run"] for r in rows})
    if len(runs) < 2:
        raise RuntimeError(
            f"{len(runs)} labelled run(s): at least 2 are needed to hold one out (more --robots "
            "or --rows-before)"
        )
    n_val = max(1, round(share * len(runs)))
    val = set(runs[-n_val:])  # the last runs: the fields driven most recently
    for r in rows:
        r["split"] = "val" if r["run"] in val else "train"
    for path, keep in ((data, rows), (held_out, [r for r in rows if r["split"] == "val"])):
        path.mkdir(parents=True, exist_ok=True)
        with (path / "labels.csv").open("w", newline="", encoding="utf-8") as f:
            w = csv.DictWriter(f, fieldnames=[*columns, "split"], lineterminator="\n")
            w.writeheader()
            w.writerows(keep)
    link = held_out / "images"
    if not link.exists():
        link.symlink_to((data / "images").resolve(), target_is_directory=True)
    return len(rows) - sum(r["split"] == "val" for r in rows), sum(
        r["split"] == "val" for r in rows
    )


def fine_tune(
    out: Path, data: Path, held_out: Path, key: Path, o: FlywheelOptions, log
) -> dict[str, Any]:  # type: ignore[no-untyped-def]
    """Recover the shipped network and fine-tune it on DATA's training runs with SIM_FRAMES
    simulator frames of the same rows beside them (a few hundred field frames alone would
    pull it away from everything else it learned, and give the INT8 calibration too few
    frames); export and sign it; both models' L1 on HELD_OUT. Returns the comparison."""
    import torch

    from cropfollow.modelpack import load_public_key, open_package
    from sim.dataset import write_dataset
    from sim.scenario import load_scenario
    from training.data import merge_datasets
    from training.evaluate import evaluate
    from training.export import ExportError, export
    from training.packaging import pack_export
    from training.recover import recover
    from training.train import TrainConfig, train

    sim_data, merged, run = out / "sim-data", out / "merged", out / "finetune"
    for old in (sim_data, merged, run):
        shutil.rmtree(old, ignore_errors=True)
    scenarios = [load_scenario(name) for _stage, name in o.scenarios]
    write_dataset(scenarios, SIM_FRAMES, sim_data, seed=SIM_SEED, workers=1, frames_per_run=40)
    # DATA's split (held-out field runs as validation) is kept; every simulator frame trains
    merge_datasets(data, [sim_data], merged)
    shipped = open_package(DEFAULT_MODEL, [load_public_key(DEFAULT_KEY)])
    recovered = recover(shipped, merged)
    torch.save(recovered.checkpoint(shipped), out / "recovered.pt")
    config = TrainConfig(
        str(merged),
        str(run),
        recovered.config.model,
        epochs=o.epochs,
        batch_size=32,
        lr=FINE_TUNE_LR,
        seed=0,
        init_checkpoint=str(out / "recovered.pt"),
        freeze_batch_norm=True,
        precision="fp32",
    )
    started = time.monotonic()
    metrics = train(config)
    log(
        f"fine-tuned {o.epochs} epoch(s) on {metrics['train_images']} frames (the field's "
        f"training runs and {SIM_FRAMES} simulator frames) in {time.monotonic() - started:.0f} s"
    )
    # the last epoch's weights, not the best on the held-out runs: they judge it below
    precision = "int8"
    try:
        export(run / "checkpoint.pt", merged, out / "export")
    except ExportError as exc:
        if "INT8 differs" not in str(exc):
            raise
        # the project's rule (cropfollow model pack): an INT8 network off its float one by
        # more than DESIGN.md allows is not shipped; the checked FP32 one is
        precision = "fp32"
        log(f"{exc}: packed FP32 instead")
    package = out / f"{o.version}.cfpkg"
    package.write_bytes(
        pack_export(
            out / "export",
            key,
            name="cropfollow-perception",
            version=o.version,
            precision=precision,
            # the shipped package's one-row network stays beside the fine-tuned one
            one_row_from=shipped if shipped.manifest.one_row_network is not None else None,
        )
    )
    old = evaluate(DEFAULT_MODEL, held_out, out / "eval-shipped", keys=[DEFAULT_KEY], split="all")
    new = evaluate(package, held_out, out / "eval-new", keys=[key.with_suffix(".pub")], split="all")
    diff = paired_difference(held_out, package, key.with_suffix(".pub"))
    result = {
        "held_out_frames": old["frames"],
        "shipped": {k: old["model_l1"][k]["mean"] for k in ("heading_deg", "distance_ratio")},
        "fine_tuned": {k: new["model_l1"][k]["mean"] for k in ("heading_deg", "distance_ratio")},
        "fine_tuned_minus_shipped": diff,
        "package": str(package),
        "precision": precision,
    }
    s, n = result["shipped"], result["fine_tuned"]
    log(
        f"on {old['frames']} held-out field frames, mean L1: shipped {s['heading_deg']:.2f}° / "
        f"{s['distance_ratio']:.4f}, fine-tuned {n['heading_deg']:.2f}° / {n['distance_ratio']:.4f}"
    )
    for name, unit in (("heading_deg", "°"), ("distance_ratio", "")):
        d = diff[name]
        log(
            f"  {name}: fine-tuned − shipped {d['mean']:+.3f}{unit} (95% {d['low']:+.3f} – "
            f"{d['high']:+.3f}, frame bootstrap): {d['verdict']}"
        )
    return result


def paired_difference(held_out: Path, package: Path, key: Path) -> dict[str, dict[str, Any]]:
    """The fine-tuned model's L1 error minus the shipped one's on each held-out frame: the
    mean and a 95% bootstrap interval over frames (frames of one run are not independent, so
    the interval is, if anything, too narrow), and what it says."""
    import numpy as np

    from training.data import load_frames, read_labels
    from training.evaluate import Predictor

    shipped, tuned = Predictor(DEFAULT_MODEL, [DEFAULT_KEY]), Predictor(package, [key])
    frames = load_frames(held_out, read_labels(held_out), shipped.spec)
    a, b = shipped(frames), tuned(frames)
    rng = np.random.default_rng(0)
    picks = rng.integers(0, len(frames), (BOOTSTRAP_RESAMPLES, len(frames)))
    out: dict[str, dict[str, Any]] = {}
    for name in ("heading_deg", "distance_ratio"):
        truth = getattr(frames, name)
        d = np.abs(b[name] - truth) - np.abs(a[name] - truth)
        means = d[picks].mean(axis=1)
        low, high = (float(v) for v in np.quantile(means, [0.025, 0.975]))
        verdict = (
            "better" if high < 0 else "worse" if low > 0 else "no different within the interval"
        )
        out[name] = {"mean": float(d.mean()), "low": low, "high": high, "verdict": verdict}
    return out


def flywheel_demo(out: Path, o: FlywheelOptions, log=print) -> dict[str, Any]:  # type: ignore[no-untyped-def]
    """The whole loop (the module's steps); its figures, also in OUT/flywheel.json."""
    if out.exists():
        for name in ("fleet.db", "fleet.db-wal", "fleet.db-shm"):
            (out / name).unlink(missing_ok=True)
        for pattern in ("outbox-*", "clips-*", "updater-*", "truth", "clips", "signer",
                        "field-data", "field-held-out", "export", "eval-*", "sim-data",
                        "merged", "finetune"):  # fmt: skip
            for old in out.glob(pattern):
                shutil.rmtree(old) if old.is_dir() else old.unlink()
    out.mkdir(parents=True, exist_ok=True)
    private, public = write_keypair(out / "signer", "flywheel")
    server = LocalServer(
        out / "fleet.db",
        env={
            "CROPFOLLOW_TRUSTED_KEYS": json.dumps(
                [str(DEFAULT_KEY.resolve()), str(public.resolve())]
            )
        },
    )
    server.cli(
        "add-user", ADMIN, "--role", "admin", env={"CROPFOLLOW_NEW_PASSWORD": ADMIN_PASSWORD}
    )
    server.start()
    stop = threading.Event()
    threads: list[threading.Thread] = []
    figures: dict[str, Any] = {}
    try:
        admin = Api(server.http)
        admin.login(ADMIN, ADMIN_PASSWORD)
        names = [f"sim-rover-{i + 1}" for i in range(o.robots)]
        seeded = seed(admin, DEMO_ACCOUNTS, names, rows=10 * o.robots, row_length_m=o.row_length_m)
        for i, name in enumerate(names):
            robot_id, key = seeded.robots[name]
            spec = SimRobotSpec(
                server.http,
                robot_id,
                key,
                out / f"outbox-{i + 1}.db",
                perception="model",
                key_paths=(DEFAULT_KEY, public),
                row_length_m=o.row_length_m,
                updater_dir=out / f"updater-{i + 1}",
                shadow=o.shadow,
                probation=o.probation,
                clips_dir=out / f"clips-{i + 1}",
                truth_dir=out / "truth",
                stage_scenarios=o.scenarios,
            )
            t = threading.Thread(
                target=serve, args=(spec, stop, lambda m: None), name=name, daemon=True
            )
            t.start()
            threads.append(t)
        ids = [seeded.robots[n][0] for n in names]
        wait_for_robots(admin, ids)
        log(f"1. {o.robots} robot(s) drive {o.rows_before} hard row(s) each on the shipped model")
        rows = _Rows(admin, seeded.field_id, ids, o.speed_mps, log)
        captured: dict[str, float] = {}  # run → when first seen running (-1: captured)
        _drive(rows, admin, captured, lambda i: rows.started[i] >= o.rows_before)
        clips = _wait_for_uploads(admin, log)
        log("2. label the clips' frames through the labelling API (standing in for a person)")
        labeller = Api(server.http)
        labeller.login(*LABELLER)
        figures["labelling"] = label_from_truth(labeller, clips, out / "truth", log)
        log("3. export, fine-tune on CPU, evaluate on held-out field frames")
        from training.dataset_export import export_dataset

        exported = export_dataset(
            server.http, out / "field-data", user=LABELLER[0], password=LABELLER[1], log=log
        )
        n_train, n_val = split_held_out(out / "field-data", out / "field-held-out")
        log(
            f"dataset: {exported.frames} labelled frames of {exported.runs} runs ({n_train} to train on, {n_val} held out)"
        )
        figures["dataset"] = {
            "frames": exported.frames,
            "runs": exported.runs,
            "train": n_train,
            "held_out": n_val,
        }
        figures["models"] = fine_tune(
            out, out / "field-data", out / "field-held-out", private, o, log
        )
        log("4. roll it out to a canary robot through the API, then drive on")
        version = admin.upload("/models", Path(figures["models"]["package"]).read_bytes())[
            "version"
        ]
        rid = int(
            admin.post("/rollouts", {"version": version, "stages": [ids[:1]], "max_failures": 0})[
                "id"
            ]
        )
        watch = demo_rollout.RolloutWatch(admin.get, log, rid)
        ended = demo_rollout.wait_until_final(
            watch, lambda may: rows.step(lambda i: not rows.current[i] and may(i))
        )
        log(
            f"rollout {rid}: {ended['state']}"
            + (f" ({ended['detail']})" if ended["detail"] else "")
        )
        after = dict(rows.started)
        _drive(rows, admin, captured, lambda i: rows.started[i] >= after[i] + o.rows_after)
        figures["rollout"] = {"state": ended["state"], "detail": ended["detail"]}
        figures["m_per_intervention"] = admin.get(
            "/metrics/m-per-intervention?group_by=model_version"
        )["groups"]
    finally:
        stop.set()
        for t in threads:
            t.join(30)
        server.stop()
    log("metres per intervention by model version, from the fleet server (simulated hard rows):")
    for g in figures.get("m_per_intervention", []):
        log(f"  {g['model_version']!s:<22} {_fmt(g)}")
    (out / "flywheel.json").write_text(json.dumps(figures, indent=2) + "\n")
    return figures


def _drive(rows: _Rows, api: Api, captured: dict[str, float], done) -> None:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + 1800.0
    while not all(done(i) and not rows.current[i] for i in rows.ids):
        if time.monotonic() > deadline:
            raise RuntimeError("the demo's rows did not finish in time")
        rows.step(lambda i: not rows.current[i] and not done(i))
        _capture_once_a_row(api, rows, captured)
        time.sleep(0.3)
