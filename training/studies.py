"""The paper's studies ("Training Data Efficiency and Generalization"), each a table and a plot.

- Data efficiency: train on 100, 1000 and all images, thinned by frames and by runs.
- Growth-stage generalisation: train on early, late, both; test on early and late.
- Crop transfer: a corn model on soybean zero-shot, fine-tuned with k soybean images, against
  a model trained from scratch on the same k images.

Every model is trained with the same recipe (``base``) and split, and evaluated on the
validation runs of the same folder with ``training.evaluate``. Results go to
``OUT/study.json``, ``OUT/table.md`` and ``OUT/study.png``; each model's run and report stay
in ``OUT/models/``.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

from training.evaluate import evaluate
from training.train import TrainConfig, train


def _train_eval(base: TrainConfig, out: Path, name: str, **changes: Any) -> dict[str, Any]:
    run = out / "models" / name
    config = replace(base, out=str(run), **changes)
    if not (run / "checkpoint.pt").exists():
        train(config)
    return evaluate(run / "checkpoint.pt", Path(base.data), run / "report", split="val")


def _subset(metrics: dict[str, Any], key: str) -> tuple[float, float, int]:
    b = metrics["breakdown"].get(key)
    if b is None:
        return float("nan"), float("nan"), 0
    return b["heading_deg"]["mean"], b["distance_ratio"]["mean"], b["frames"]


def data_efficiency(base: TrainConfig, out: Path, sizes: list[int | None]) -> list[dict[str, Any]]:
    rows = []
    for scheme in ("frames", "runs"):
        for n in sizes:
            name = "all" if n is None else f"{scheme}_{n}"
            m = _train_eval(base, out, name, max_images=n, subsample=scheme)
            rows.append(
                {
                    "subsample": scheme if n is not None else "all",
                    "images": _train_images(out / "models" / name),
                    "heading_l1_deg": m["model_l1"]["heading_deg"]["mean"],
                    "distance_l1": m["model_l1"]["distance_ratio"]["mean"],
                }
            )
    _write(out, "data-efficiency", rows, ["subsample", "images", "heading_l1_deg", "distance_l1"])
    _plot_efficiency(out, rows)
    return rows


def _train_images(run: Path) -> int:
    """How many frames the run at ``run`` trained on (from its history)."""
    history = (run / "history.jsonl").read_text().splitlines()
    return int(json.loads(history[-1])["train_images"])


def growth_stage(base: TrainConfig, out: Path) -> list[dict[str, Any]]:
    rows = []
    for stages in (("early",), ("late",), ("early", "late")):
        m = _train_eval(base, out, "+".join(stages), stages=stages)
        for test in ("early", "late"):
            h, d, n = _subset(m, f"growth_stage={test}")
            rows.append(
                {
                    "train": "+".join(stages),
                    "test": test,
                    "frames": n,
                    "heading_l1_deg": h,
                    "distance_l1": d,
                }
            )
    _write(
        out,
        "growth-stage generalisation",
        rows,
        ["train", "test", "frames", "heading_l1_deg", "distance_l1"],
    )
    _plot_bars(out, rows, "train", "test")
    return rows


def crop_transfer(base: TrainConfig, out: Path, ks: list[int]) -> list[dict[str, Any]]:
    rows = []
    corn = _train_eval(base, out, "corn", crops=("corn",))
    h, d, n = _subset(corn, "crop=soybean")
    rows.append(
        {
            "model": "corn, zero-shot",
            "soybean_images": 0,
            "frames": n,
            "heading_l1_deg": h,
            "distance_l1": d,
        }
    )
    corn_ckpt = str(out / "models" / "corn" / "checkpoint.pt")
    for k in ks:
        for label, init in (("corn, fine-tuned", corn_ckpt), ("from scratch", None)):
            name = f"{'finetune' if init else 'scratch'}_{k}"
            m = _train_eval(base, out, name, crops=("soybean",), max_images=k, init_checkpoint=init)
            h, d, n = _subset(m, "crop=soybean")
            rows.append(
                {
                    "model": label,
                    "soybean_images": k,
                    "frames": n,
                    "heading_l1_deg": h,
                    "distance_l1": d,
                }
            )
    _write(
        out,
        "crop transfer (corn → soybean)",
        rows,
        ["model", "soybean_images", "frames", "heading_l1_deg", "distance_l1"],
    )
    _plot_bars(out, rows, "model", "soybean_images")
    return rows


def _write(out: Path, title: str, rows: list[dict[str, Any]], columns: list[str]) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "study.json").write_text(json.dumps({"study": title, "rows": rows}, indent=2) + "\n")
    lines = [
        f"# Study: {title}",
        "",
        "Mean L1 on the validation runs.",
        "",
        "| " + " | ".join(columns) + " |",
        "|" + "---|" * len(columns),
    ]
    for r in rows:
        cells = [f"{r[c]:.4f}" if isinstance(r[c], float) else str(r[c]) for c in columns]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "![study](study.png)", ""]
    (out / "table.md").write_text("\n".join(lines))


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
