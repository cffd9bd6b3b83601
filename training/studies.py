"""The paper's studies ("Training Data Efficiency and Generalization"), each a table and a plot.

- Data efficiency: train on 100, 1000 and all images, thinned by frames and by runs.
- Growth-stage generalisation: train on early, late, both; test on early and late.
- Crop transfer: a corn model on soybean zero-shot, fine-tuned with k soybean images, against
  a model trained from scratch on the same k images.

Every model is trained with the same recipe (``base``) and split, and evaluated on the
validation runs of the same folder with ``training.evaluate``. Results go to
``OUT/study.json``, ``OUT/table.md`` and ``OUT/study.png``; each model's run and report stay
in ``OUT/models/``.

``StudyOptions`` adds what a CPU budget needs: a fixed number of frame-passes per model
(``budget_images``: a model on fewer frames goes through them more often, so every model of a
study costs about the same compute and the table compares what the data buys, not how long
each model trained; at most ``base.epochs`` validated epochs, each an equal share of the
budget), and a second dataset every model is also measured on (``eval_data``, e.g.
the held-out suite). Each row says how many epochs its model trained and for how many
seconds.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from training.data import read_labels, split_by_run
from training.evaluate import evaluate
from training.train import TrainConfig, select_rows, train


@dataclass(frozen=True)
class StudyOptions:
    budget_images: int | None = None  # frame-passes per model; None: every model base.epochs
    eval_data: Path | None = None  # also measure every model on all frames of this folder


@dataclass(frozen=True)
class _Trained:
    val: dict[str, Any]  # metrics on the validation runs of the training folder
    held: dict[str, Any] | None  # metrics on StudyOptions.eval_data, when given
    epochs: int
    train_images: int  # the model's training frames
    frame_passes: int  # frames trained on, summed over epochs
    train_seconds: float  # training time summed over epochs (validation not included)


def train_images_for(config: TrainConfig) -> int:
    """How many frames ``config`` trains on: its split's training runs, filtered and thinned."""
    train_rows, _ = split_by_run(read_labels(Path(config.data)), config.seed)
    return len(select_rows(train_rows, config))


def _train_eval(
    base: TrainConfig, out: Path, name: str, opts: StudyOptions, **changes: Any
) -> _Trained:
    run = out / "models" / name
    config = replace(base, out=str(run), **changes)
    if opts.budget_images is not None:
        n = train_images_for(config)
        if n == 0:
            raise ValueError(f"study model {name!r} has no training frames in {base.data}")
        # as many validated epochs as base asks for at most, each an equal share of the
        # budget: a model on few frames goes through them several times an epoch instead of
        # validating after each pass
        epochs = min(base.epochs, max(1, math.ceil(opts.budget_images / n)))
        config = replace(
            config, epochs=epochs, frames_per_epoch=math.ceil(opts.budget_images / epochs)
        )
    history_path = run / "history.jsonl"
    done = len(history_path.read_text().splitlines()) if history_path.exists() else 0
    if done < config.epochs:  # not trained yet, or interrupted: go on from its last epoch
        train(config, resume=(run / "checkpoint.pt").exists())
    history = [json.loads(x) for x in history_path.read_text().splitlines()]
    ckpt = run / "checkpoint.pt"
    val = evaluate(ckpt, Path(base.data), run / "report", split="val")
    held = None
    if opts.eval_data is not None:
        held = evaluate(ckpt, opts.eval_data, run / "report-eval-data", split="all")
    return _Trained(
        val,
        held,
        epochs=len(history),
        train_images=int(history[-1]["train_images"]),
        # runs from before epochs recorded it went through their frames once an epoch
        frame_passes=sum(h.get("frames_trained", h["train_images"]) for h in history),
        train_seconds=sum(h["seconds"] for h in history),
    )


def _cost(t: _Trained) -> dict[str, Any]:
    return {
        "epochs": t.epochs,
        "frame_passes": t.frame_passes,
        "train_seconds": round(t.train_seconds, 1),
    }


def _held(t: _Trained, key: str | None = None) -> dict[str, Any]:
    """The eval-data columns of a row: overall, or the subset ``key`` of the breakdown."""
    if t.held is None:
        return {}
    if key is None:
        l1 = t.held["model_l1"]
        h, d, n = l1["heading_deg"]["mean"], l1["distance_ratio"]["mean"], t.held["frames"]
    else:
        h, d, n = _subset(t.held, key)
    return {"eval_frames": n, "eval_heading_l1_deg": h, "eval_distance_l1": d}


_HELD_COLUMNS = ["eval_frames", "eval_heading_l1_deg", "eval_distance_l1"]
_COST_COLUMNS = ["epochs", "frame_passes", "train_seconds"]


def _columns(columns: list[str], opts: StudyOptions) -> list[str]:
    return columns + _COST_COLUMNS + (_HELD_COLUMNS if opts.eval_data is not None else [])


def _subset(metrics: dict[str, Any], key: str) -> tuple[float, float, int]:
    b = metrics["breakdown"].get(key)
    if b is None:
        return float("nan"), float("nan"), 0
    return b["heading_deg"]["mean"], b["distance_ratio"]["mean"], b["frames"]


def data_efficiency(
    base: TrainConfig, out: Path, sizes: list[int | None], opts: StudyOptions | None = None
) -> list[dict[str, Any]]:
    opts = opts or StudyOptions()
    rows = []
    trained: dict[str, _Trained] = {}  # "all" is one model, in both schemes' rows
    for scheme in ("frames", "runs"):
        for n in sizes:
            name = "all" if n is None else f"{scheme}_{n}"
            if name not in trained:
                trained[name] = _train_eval(base, out, name, opts, max_images=n, subsample=scheme)
            t = trained[name]
            rows.append(
                {
                    "subsample": scheme if n is not None else "all",
                    "images": t.train_images,
                    "heading_l1_deg": t.val["model_l1"]["heading_deg"]["mean"],
                    "distance_l1": t.val["model_l1"]["distance_ratio"]["mean"],
                    **_cost(t),
                    **_held(t),
                }
            )
    columns = ["subsample", "images", "heading_l1_deg", "distance_l1"]
    _write(out, "data-efficiency", rows, _columns(columns, opts))
    _plot_efficiency(out, rows)
    return rows


def growth_stage(
    base: TrainConfig, out: Path, opts: StudyOptions | None = None
) -> list[dict[str, Any]]:
    opts = opts or StudyOptions()
    rows = []
    for stages in (("early",), ("late",), ("early", "late")):
        t = _train_eval(base, out, "+".join(stages), opts, stages=stages)
        for test in ("early", "late"):
            h, d, n = _subset(t.val, f"growth_stage={test}")
            rows.append(
                {
                    "train": "+".join(stages),
                    "test": test,
                    "frames": n,
                    "heading_l1_deg": h,
                    "distance_l1": d,
                    **_cost(t),
                    **_held(t, f"growth_stage={test}"),
                }
            )
    columns = ["train", "test", "frames", "heading_l1_deg", "distance_l1"]
    _write(out, "growth-stage generalisation", rows, _columns(columns, opts))
    _plot_bars(out, rows, "train", "test")
    return rows


def crop_transfer(
    base: TrainConfig, out: Path, ks: list[int], opts: StudyOptions | None = None
) -> list[dict[str, Any]]:
    opts = opts or StudyOptions()
    rows = []
    corn = _train_eval(base, out, "corn", opts, crops=("corn",))
    h, d, n = _subset(corn.val, "crop=soybean")
    rows.append(
        {
            "model": "corn, zero-shot",
            "soybean_images": 0,
            "frames": n,
            "heading_l1_deg": h,
            "distance_l1": d,
            **_cost(corn),
            **_held(corn, "crop=soybean"),
        }
    )
    corn_ckpt = str(out / "models" / "corn" / "checkpoint.pt")
    for k in ks:
        for label, init in (("corn, fine-tuned", corn_ckpt), ("from scratch", None)):
            name = f"{'finetune' if init else 'scratch'}_{k}"
            t = _train_eval(
                base, out, name, opts, crops=("soybean",), max_images=k, init_checkpoint=init
            )
            h, d, n = _subset(t.val, "crop=soybean")
            rows.append(
                {
                    "model": label,
                    "soybean_images": k,
                    "frames": n,
                    "heading_l1_deg": h,
                    "distance_l1": d,
                    **_cost(t),
                    **_held(t, "crop=soybean"),
                }
            )
    columns = ["model", "soybean_images", "frames", "heading_l1_deg", "distance_l1"]
    _write(out, "crop transfer (corn → soybean)", rows, _columns(columns, opts))
    _plot_bars(out, rows, "model", "soybean_images")
    return rows


def _write(out: Path, title: str, rows: list[dict[str, Any]], columns: list[str]) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "study.json").write_text(json.dumps({"study": title, "rows": rows}, indent=2) + "\n")
    lines = [
        f"# Study: {title}",
        "",
        "Mean L1 on the validation runs"
        + (" (eval_*: on every frame of the second dataset)." if "eval_frames" in columns else "."),
        "",
        "| " + " | ".join(columns) + " |",
        "|" + "---|" * len(columns),
    ]
    for r in rows:
        cells = [_cell(c, r[c]) for c in columns]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "![study](study.png)", ""]
    (out / "table.md").write_text("\n".join(lines))


def _cell(column: str, value: Any) -> str:
    if not isinstance(value, float):
        return str(value)
    return f"{value:.0f}" if column.endswith("_seconds") else f"{value:.4f}"


def _pyplot():  # type: ignore[no-untyped-def]
    """matplotlib's pyplot on the file-only Agg backend (no display on a training box)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _plot_efficiency(out: Path, rows: list[dict[str, Any]]) -> None:
    plt = _pyplot()
    fig, ax = plt.subplots(1, 2, figsize=(9, 3.4))
    full = [r for r in rows if r["subsample"] == "all"]
    for scheme, style in (("frames", "o-"), ("runs", "s--")):
        pts = sorted(
            [r for r in rows if r["subsample"] == scheme] + full, key=lambda r: r["images"]
        )
        xs = [r["images"] for r in pts]
        ax[0].plot(xs, [r["heading_l1_deg"] for r in pts], style, label=f"by {scheme}")
        ax[1].plot(xs, [r["distance_l1"] for r in pts], style, label=f"by {scheme}")
    for a, label in zip(ax, ("heading L1 (°)", "d L1"), strict=True):
        a.set_xscale("log")
        a.set_xlabel("training images")
        a.set_ylabel(label)
        a.legend()
    fig.tight_layout()
    fig.savefig(out / "study.png", dpi=110)
    plt.close(fig)


def _plot_bars(out: Path, rows: list[dict[str, Any]], group: str, sub: str) -> None:
    plt = _pyplot()
    labels = [f"{r[group]} / {r[sub]}" for r in rows]
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.6))
    ax[0].barh(labels, [r["heading_l1_deg"] for r in rows], color="#3a7d44")
    ax[0].set_xlabel("heading L1 (°)")
    ax[1].barh(labels, [r["distance_l1"] for r in rows], color="#3a5a7d")
    ax[1].set_xlabel("d L1")
    fig.tight_layout()
    fig.savefig(out / "study.png", dpi=110)
    plt.close(fig)
