"""`cropfollow train`, `evaluate`, `study`, `merge-datasets` and `model export|pack`: the
perception model's training side.

argparse only at import time; each handler imports torch only when it runs.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from cropfollow.cli import Groups, Subparsers, parse_size


def register(sub: Subparsers, groups: Groups) -> None:
    p = sub.add_parser(
        "merge-datasets",
        help="one training folder from several, keeping the first one's validation runs",
        description=(
            "Write OUT/labels.csv listing the frames of BASE and of each --add folder, with a "
            "split column: BASE's frames split as `cropfollow train --seed SEED` would split "
            "them, every added frame in training. A model trained on OUT is therefore scored on "
            "the same validation frames as one trained on BASE. Images are linked, not copied."
        ),
    )
    p.add_argument("base", type=Path, metavar="BASE")
    p.add_argument(
        "--add",
        type=Path,
        action="append",
        required=True,
        metavar="DIR",
        help="a dataset folder to add to training (repeatable)",
    )
    p.add_argument("--out", type=Path, required=True, metavar="OUT")
    p.add_argument("--seed", type=int, default=0, help="the training seed whose split to keep")
    p.set_defaults(handler=_cmd_merge_datasets)

    p = sub.add_parser(
        "train",
        help="train the perception model on a labelled folder",
        description=(
            "Train the paper's ResNet-18 perception model on DATA (images + labels.csv), split "
            "by run 83/17. Defaults are the paper's recipe: L2 loss, Adam at 1e-4, ×0.1 at "
            "epochs 40 and 45 of 50 (scaled with --epochs). Writes RUN/checkpoint.pt (resumable), "
            "RUN/best.pt, RUN/history.jsonl. Runs under torchrun with DistributedDataParallel."
        ),
    )
    p.add_argument("--data", type=Path, required=True, metavar="DIR")
    p.add_argument("--out", type=Path, required=True, metavar="RUN")
    p.add_argument(
        "--model",
        choices=("separate", "combined"),
        default="separate",
        help="default: separate (the paper's best)",
    )
    p.add_argument("--epochs", type=int, default=50, help="default 50 (the paper)")
    p.add_argument("--batch-size", type=int, default=32, help="default 32")
    p.add_argument(
        "--lr", type=float, default=1e-4, help="Adam learning rate (default 1e-4, the paper)"
    )
    p.add_argument(
        "--init",
        type=Path,
        metavar="PATH",
        help="torchvision ResNet-18 ImageNet weights (resnet18-f37072fd.pth)",
    )
    p.add_argument("--seed", type=int, default=0, help="default 0")
    p.add_argument(
        "--input-size", default="320x240", metavar="WxH", help="network input (default 320x240)"
    )
    p.add_argument(
        "--sigma", action="store_true", help="also predict σ per output (Gaussian NLL loss)"
    )
    p.add_argument(
        "--max-images", type=int, help="train on a random subset of this many training frames"
    )
    p.add_argument(
        "--no-augment", action="store_true", help="turn the field-camera augmentations off"
    )
    p.add_argument(
        "--init-checkpoint",
        type=Path,
        metavar="CKPT",
        help="fine-tune: start from the weights of a CropFollow checkpoint of the same model",
    )
    _training_precision_arg(p)
    p.add_argument(
        "--freeze-batch-norm",
        action="store_true",
        help="keep the batch norms' statistics as they start (fine-tuning on few frames)",
    )
    p.add_argument(
        "--family",
        choices=("regression", "keypoints"),
        default="regression",
        help="regression (default): the paper's network predicts φ and d; keypoints: it "
        "predicts the rows' vanishing point and bottom crossings, φ and d come from geometry "
        "with each camera's calibration (docs/perception.md). Keypoints ignore --model and "
        "--sigma (one network, σ always); --init-checkpoint may be a combined regression "
        "checkpoint of the same input size, whose trunk and head start it",
    )
    p.add_argument("--resume", action="store_true", help="continue RUN from its checkpoint")
    p.set_defaults(handler=_cmd_train)

    p = sub.add_parser(
        "evaluate",
        help="the paper's L1 table for a model against the median baseline",
        description=(
            "Evaluate a checkpoint or a model package on DATA: mean, median and p95 L1 error in "
            "heading and d for the median baseline and the model, by growth stage and crop, σ "
            "calibration, and plots; writes REPORT/report.md, metrics.json and PNGs."
        ),
    )
    p.add_argument("--model", type=Path, required=True, metavar="PACKAGE_OR_CHECKPOINT")
    p.add_argument("--data", type=Path, required=True, metavar="DIR")
    p.add_argument("--report", type=Path, required=True, metavar="DIR")
    p.add_argument(
        "--key", type=Path, action="append", metavar="NAME.pub", help="trusted key for a package"
    )
    p.add_argument(
        "--split",
        choices=("auto", "val", "all"),
        default="auto",
        help="auto: the model's validation runs when DATA holds them, else all frames",
    )
    p.set_defaults(handler=_cmd_evaluate)

    study = sub.add_parser(
        "study",
        help="the paper's studies: data efficiency, growth stage, crop transfer",
        description=(
            "Train and evaluate the models of one of the paper's studies on DATA and write "
            "OUT/table.md, OUT/study.json and OUT/study.png (models and reports in OUT/models). "
            "Models already trained in OUT are reused, so an interrupted study picks up again."
        ),
    )
    study_sub = study.add_subparsers(dest="study_command", metavar="STUDY", required=True)
    for name, text in (
        ("data-efficiency", "train on 100, 1000 and all images, thinned by frames and by runs"),
        ("growth-stage", "train on early, late and both; test on early and late"),
        ("crop-transfer", "corn → soybean: zero-shot, fine-tuned with k images, and from scratch"),
    ):
        p = study_sub.add_parser(name, help=text, description=f"Study: {text}.")
        p.add_argument("--data", type=Path, required=True, metavar="DIR")
        p.add_argument("--out", type=Path, required=True, metavar="DIR")
        p.add_argument("--model", choices=("separate", "combined"), default="separate")
        p.add_argument("--epochs", type=int, default=50)
        p.add_argument("--batch-size", type=int, default=32)
        p.add_argument("--lr", type=float, default=1e-4)
        p.add_argument("--input-size", default="320x240", metavar="WxH")
        p.add_argument("--sigma", action="store_true")
        p.add_argument("--seed", type=int, default=0)
        p.add_argument("--init", type=Path, metavar="PATH", help="ImageNet ResNet-18 weights")
        p.add_argument(
            "--budget-images",
            type=int,
            metavar="N",
            help="train every model on N frames in all (several passes over a small training "
            "set, at most --epochs validated epochs), so each costs about the same compute",
        )
        p.add_argument(
            "--eval-data",
            type=Path,
            metavar="DIR",
            help="also measure every model on all frames of DIR (e.g. the held-out suite)",
        )
        p.add_argument("--threads", type=int, metavar="N", help="torch threads (default: all)")
        _training_precision_arg(p)
        if name == "data-efficiency":
            p.add_argument(
                "--sizes", default="100,1000,all", help="training-set sizes (default 100,1000,all)"
            )
        if name == "crop-transfer":
            p.add_argument(
                "--k", default="100,1000", help="soybean images for fine-tuning (default 100,1000)"
            )
        p.set_defaults(handler=_cmd_study, study=name)

    p = groups["dataset"].add_parser(
        "export",
        help="the fleet server's labelled clip frames as a dataset folder",
        description=(
            "Write OUT/labels.csv and OUT/images/ from every stored clip on SERVER with a "
            "labelled frame (each frame's current label: φ, d, roll, pitch as the server "
            "computed them with the robot's camera calibration), split by run for `cropfollow "
            "train`. Sign in with --user and the password in CROPFOLLOW_PASSWORD, or a token in "
            "CROPFOLLOW_TOKEN; a viewer's account is enough."
        ),
    )
    p.add_argument("--server", required=True, metavar="URL", help="e.g. http://127.0.0.1:8000")
    p.add_argument("--user", metavar="NAME", help="the account (password: CROPFOLLOW_PASSWORD)")
    p.add_argument("--out", type=Path, required=True, metavar="DIR")
    p.add_argument("--robot", type=int, action="append", default=[], metavar="ID")
    p.add_argument("--model-version", metavar="V", help="only clips recorded on this model")
    p.add_argument("--reason", metavar="R", help="only clips a person gave this reason")
    p.set_defaults(handler=_cmd_dataset_export)

    p = groups["dataset"].add_parser(
        "import",
        help="a farm's own annotated frames, from any camera, as a dataset folder",
        description=(
            "Label DIR/annotations.jsonl (one annotation a line, its 'image' the image's path "
            "inside DIR) through the ground-truthing geometry with --camera's calibration, and "
            "write OUT/labels.csv and OUT/images/ for `cropfollow train` and `merge-datasets`. "
            "A frame's run is its image's folder inside DIR (or --run). Refused annotations "
            "are reported with their line and skipped."
        ),
    )
    p.add_argument("folder", type=Path, metavar="DIR")
    p.add_argument("--camera", type=Path, required=True, metavar="camera.json")
    p.add_argument("--out", type=Path, required=True, metavar="OUT")
    p.add_argument("--run", help="one run name for every frame (default: each image's folder)")
    p.add_argument("--crop", default="", help="e.g. corn or soybean")
    p.add_argument("--growth-stage", default="", help="e.g. early or late")
    p.set_defaults(handler=_cmd_dataset_import)

    model_sub = groups["model"]
    p = model_sub.add_parser(
        "export",
        help="export a checkpoint to ONNX FP32 and INT8, with self-checks",
        description=(
            "Export CHECKPOINT to OUT/model.fp32.onnx and OUT/model.int8.onnx (static QDQ, "
            "per-channel, calibrated on training frames of DATA) and check: torch vs "
            "onnxruntime, and INT8 vs FP32 on validation frames (≤ 0.1° and ≤ 0.005 mean L1)."
        ),
    )
    p.add_argument("--checkpoint", type=Path, required=True)
    p.add_argument(
        "--data", type=Path, required=True, metavar="DIR", help="the training data folder"
    )
    p.add_argument("--out", type=Path, required=True, metavar="DIR")
    p.add_argument(
        "--frames", type=int, default=300, help="validation frames for the checks (default 300)"
    )
    p.add_argument(
        "--int8-optional",
        action="store_true",
        help="an INT8 network off its accuracy target is reported, not an error (pack FP32)",
    )
    p.set_defaults(handler=_cmd_model_export)
    p = model_sub.add_parser(
        "recover",
        help="turn a package's network back into a checkpoint to fine-tune",
        description=(
            "Recover a training checkpoint from PACKAGE (verified against --key): the network's "
            "weights dequantised into the training model, a batch norm behind each convolution "
            "set from DATA's frames so that it changes nothing, the σ calibration read back; "
            "checked against the package on those frames. Fine-tune it with `cropfollow train "
            "--init-checkpoint OUT`."
        ),
    )
    p.add_argument("package", type=Path, metavar="PACKAGE")
    p.add_argument(
        "--key",
        type=Path,
        action="append",
        required=True,
        metavar="NAME.pub",
        help="a trusted signer's public key (repeatable)",
    )
    p.add_argument(
        "--data",
        type=Path,
        required=True,
        metavar="DIR",
        help="a dataset folder like the one to fine-tune on (its frames set the batch norms)",
    )
    p.add_argument("--out", type=Path, required=True, metavar="CHECKPOINT.pt")
    p.set_defaults(handler=_cmd_model_recover)
    p = model_sub.add_parser(
        "pack",
        help="sign an export into one package file",
        description=(
            "Pack OUT of an export folder: the network, manifest.json with test vectors (a few "
            "validation frames of --data and the outputs the network gives on them) and an "
            "Ed25519 signature."
        ),
    )
    p.add_argument("--export", type=Path, required=True, metavar="DIR")
    p.add_argument("--key", type=Path, required=True, metavar="NAME.key")
    p.add_argument("--version", required=True, help="the package version, e.g. 2026.12.13-1")
    p.add_argument("--name", default="cropfollow-perception")
    p.add_argument(
        "--precision",
        choices=("int8", "fp32", "auto"),
        default="int8",
        help="auto: INT8 where the export met its accuracy target, else FP32 (said so)",
    )
    p.add_argument("--metrics", type=Path, help="evaluation metrics JSON to record in the manifest")
    p.add_argument(
        "--data",
        type=Path,
        metavar="DIR",
        help="dataset whose validation frames become the test vectors (default: the export's training data)",
    )
    p.add_argument(
        "--one-row",
        action="store_true",
        help="declare that the network was trained on frames with a row missing and its "
        "answers from one row were measured: the agent then follows the row that is there "
        "instead of coasting (docs/perception.md, 'Following one row')",
    )
    p.add_argument(
        "--one-row-from",
        type=Path,
        metavar="PACKAGE",
        help="carry PACKAGE's one-row network (and its test vectors) into the new package, "
        "e.g. the shipped one's beside a fine-tuned network (needs --one-row-key)",
    )
    p.add_argument(
        "--one-row-key",
        type=Path,
        action="append",
        metavar="NAME.pub",
        help="a key --one-row-from's signature verifies with (repeatable)",
    )
    p.add_argument("--out", type=Path, required=True, metavar="MODEL.cfpkg")
    p.set_defaults(handler=_cmd_model_pack)
    p = model_sub.add_parser(
        "add-one-row",
        help="a package with a second network for the frames where the first sees one row",
        description=(
            "Write OUT: PACKAGE's network, manifest and test vectors, and the export's network "
            "as its one-row network, run only on frames where PACKAGE's network sees one row "
            "with the canopy open (docs/perception.md, 'Following one row'), signed with --key. "
            "The export must take PACKAGE's input and give its outputs; its own test vectors "
            "come from validation frames of --data."
        ),
    )
    p.add_argument("package", type=Path, metavar="PACKAGE")
    p.add_argument(
        "--trusted-key",
        type=Path,
        action="append",
        required=True,
        metavar="NAME.pub",
        help="a key PACKAGE's signature verifies with (repeatable)",
    )
    p.add_argument(
        "--export", type=Path, required=True, metavar="DIR", help="the one-row network's export"
    )
    p.add_argument(
        "--key", type=Path, required=True, metavar="NAME.key", help="the key to sign OUT with"
    )
    p.add_argument("--version", required=True, help="OUT's version (not PACKAGE's)")
    p.add_argument("--precision", choices=("int8", "fp32"), default="int8")
    p.add_argument(
        "--data",
        type=Path,
        metavar="DIR",
        help="dataset whose validation frames become the one-row test vectors (default: the export's training data)",
    )
    p.add_argument("--out", type=Path, required=True, metavar="MODEL.cfpkg")
    p.set_defaults(handler=_cmd_model_add_one_row)


def _training_precision_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--precision",
        choices=("auto", "fp32", "bf16"),
        default="auto",
        help="auto (default): bf16 autocast where the CPU runs bf16 natively, else fp32",
    )


def _cmd_dataset_import(args: argparse.Namespace) -> int:
    from cropfollow.cli import load_camera
    from training.dataset_import import DatasetImportError, import_dataset

    try:
        r = import_dataset(
            args.folder,
            args.out,
            load_camera(args.camera),
            sys.stderr,
            run=args.run,
            crop=args.crop,
            growth_stage=args.growth_stage,
        )
    except DatasetImportError as exc:
        print(f"cropfollow dataset import: {exc}", file=sys.stderr)
        return 2
    print(
        f"wrote {args.out / 'labels.csv'}: {r.imported} frames of {r.runs} run(s); "
        f"{r.refused} refused (see above)"
    )
    return 1 if r.refused else 0


def _cmd_dataset_export(args: argparse.Namespace) -> int:
    import os

    from training.dataset_export import ExportError, ExportFilter, export_dataset

    try:
        r = export_dataset(
            args.server,
            args.out,
            token=os.environ.get("CROPFOLLOW_TOKEN"),
            user=args.user,
            password=os.environ.get("CROPFOLLOW_PASSWORD"),
            only=ExportFilter(tuple(args.robot), args.model_version, args.reason),
            log=lambda m: print(m, file=sys.stderr),
        )
    except ExportError as exc:
        print(f"cropfollow dataset export: {exc}", file=sys.stderr)
        return 2
    print(
        f"wrote {args.out / 'labels.csv'}: {r.frames} labelled frames of {r.clips} clips, "
        f"{r.runs} runs" + (f"; {r.skipped} frames skipped (see above)" if r.skipped else "")
    )
    return 0


def _cmd_merge_datasets(args: argparse.Namespace) -> int:
    from training.data import merge_datasets

    n_train, n_val = merge_datasets(args.base, args.add, args.out, args.seed)
    print(f"{args.out}: {n_train} training and {n_val} validation frames (from {args.base})")
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    from training.model import ModelConfig
    from training.train import TrainConfig, train

    w, h = parse_size(args.input_size)
    if args.family == "keypoints":
        return _train_keypoints(args, w, h)
    config = TrainConfig(
        data=str(args.data),
        out=str(args.out),
        model=ModelConfig(args.model, w, h, args.sigma),
        epochs=args.epochs,
        batch_size=args.batch_size,
        lr=args.lr,
        seed=args.seed,
        init=str(args.init) if args.init else None,
        max_images=args.max_images,
        augment=not args.no_augment,
        init_checkpoint=str(args.init_checkpoint) if args.init_checkpoint else None,
        freeze_batch_norm=args.freeze_batch_norm,
        precision=args.precision,
    )

    def log(m: dict) -> None:
        print(
            f"epoch {m['epoch']}: loss {m['train_loss']:.4f}, val heading L1 {m['val_heading_l1_deg']:.2f}°, "
            f"d L1 {m['val_distance_l1']:.4f} ({m['seconds']:.0f} s)",
            file=sys.stderr,
            flush=True,
        )

    train(config, resume=args.resume, log=log)
    return 0


def _train_keypoints(args: argparse.Namespace, w: int, h: int) -> int:
    from training.keypoint_model import KeypointConfig
    from training.keypoint_train import KeypointTrainConfig, train_keypoints

    if args.init or args.freeze_batch_norm:
        raise SystemExit(
            "--init and --freeze-batch-norm are for the regression family; start keypoints "
            "from a regression checkpoint with --init-checkpoint"
        )
    config = KeypointTrainConfig(
        data=str(args.data),
        out=str(args.out),
        model=KeypointConfig(w, h),
        epochs=args.epochs,
        batch_size=args.batch_size,
        lr=args.lr,
        seed=args.seed,
        init_checkpoint=str(args.init_checkpoint) if args.init_checkpoint else None,
        max_images=args.max_images,
        augment=not args.no_augment,
        precision=args.precision,
    )

    def log(m: dict) -> None:
        print(
            f"epoch {m['epoch']}: loss {m['train_loss']:.4f}, val heading L1 "
            f"{m['val_heading_l1_deg']:.2f}°, d L1 {m['val_distance_l1']:.4f}, keypoints "
            f"{m['val_keypoint_l1_px']:.2f} px, {m['val_decode_failures']} not decoded "
            f"({m['seconds']:.0f} s)",
            file=sys.stderr,
            flush=True,
        )

    train_keypoints(config, resume=args.resume, log=log)
    return 0


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from training.evaluate import evaluate

    m = evaluate(args.model, args.data, args.report, keys=args.key, split=args.split)
    r = m["baseline_over_model_mean_l1"]
    h, d = m["model_l1"]["heading_deg"], m["model_l1"]["distance_ratio"]
    print(
        f"{m['frames']} frames ({m['split']}): heading L1 mean {h['mean']:.2f}°, d L1 mean {d['mean']:.4f}; "
        f"baseline/model {r['heading_deg']:.1f}x and {r['distance_ratio']:.1f}x; report in {args.report / 'report.md'}"
    )
    return 0


def _cmd_study(args: argparse.Namespace) -> int:
    from training import studies
    from training.model import ModelConfig
    from training.train import TrainConfig

    w, h = parse_size(args.input_size)
    base = TrainConfig(
        data=str(args.data),
        out="",
        model=ModelConfig(args.model, w, h, args.sigma),
        epochs=args.epochs,
        batch_size=args.batch_size,
        lr=args.lr,
        seed=args.seed,
        init=str(args.init) if args.init else None,
        threads=args.threads,
        precision=args.precision,
    )
    if args.budget_images is not None and args.budget_images < 1:
        raise SystemExit(f"--budget-images must be at least 1, got {args.budget_images}")
    if args.eval_data is not None and not (args.eval_data / "labels.csv").is_file():
        raise SystemExit(f"--eval-data {args.eval_data} holds no labels.csv (a dataset folder)")
    opts = studies.StudyOptions(args.budget_images, args.eval_data)
    if args.study == "data-efficiency":
        sizes = [None if v.strip() == "all" else int(v) for v in args.sizes.split(",")]
        rows = studies.data_efficiency(base, args.out, sizes, opts)
    elif args.study == "growth-stage":
        rows = studies.growth_stage(base, args.out, opts)
    else:
        rows = studies.crop_transfer(base, args.out, [int(v) for v in args.k.split(",")], opts)
    print((args.out / "table.md").read_text())
    return 0 if rows else 1


def _cmd_model_export(args: argparse.Namespace) -> int:
    from training.export import export
    from training.keypoint_export import export_keypoints
    from training.keypoint_train import is_keypoint_checkpoint

    r = (export_keypoints if is_keypoint_checkpoint(args.checkpoint) else export)(
        args.checkpoint,
        args.data,
        args.out,
        frames=args.frames,
        int8_required=not args.int8_optional,
    )
    d = r.report["int8_vs_fp32_mean_l1"]
    print(
        f"exported {r.fp32} ({r.report['fp32_bytes'] / 1e6:.1f} MB) and {r.int8} ({r.report['int8_bytes'] / 1e6:.1f} MB); "
        f"torch vs onnxruntime max |Δ| {max(r.report['torch_vs_onnxruntime_max_abs'].values()):.1e}; "
        f"INT8 vs FP32 mean L1 {d['heading_deg']:.3f}° and {d['distance_ratio']:.4f}"
    )
    if not r.report["int8_within_target"]:
        print(
            "INT8 misses its target against FP32 (≤ 0.1° and ≤ 0.005): pack the FP32 network "
            "(`cropfollow model pack --precision fp32` or `auto`)",
            file=sys.stderr,
        )
    return 0


def _cmd_model_recover(args: argparse.Namespace) -> int:
    import torch

    from cropfollow.modelpack import PackageError, load_public_key, open_package
    from training.data import DataError
    from training.recover import RecoveryError, recover

    try:
        package = open_package(args.package, [load_public_key(k) for k in args.key])
        r = recover(package, args.data)
    except (PackageError, RecoveryError, DataError) as e:
        print(f"cropfollow model recover: {e}", file=sys.stderr)
        return 2
    tmp = args.out.with_name(args.out.name + ".partial")
    torch.save(r.checkpoint(package), tmp)
    tmp.replace(args.out)
    m = package.manifest
    print(
        f"wrote {args.out}: {m.name} {m.version} as a {m.variant} training checkpoint; on "
        f"{r.frames} frames of {args.data} it gives the package's outputs within "
        f"{r.heading_l1_deg:.3f}° and {r.ratio_l1:.4f} mean L1 (with batch statistics, as "
        f"training starts: {r.train_mode_heading_l1_deg:.2f}°)"
    )
    return 0


def _write_whole(path: Path, data: bytes) -> None:
    """Write under a temporary name, then rename: never half a package under the real one."""
    tmp = path.with_name(path.name + ".partial")
    tmp.write_bytes(data)
    tmp.replace(path)


def _cmd_model_add_one_row(args: argparse.Namespace) -> int:
    from cropfollow.modelpack import PackageError, load_public_key, open_package
    from training.packaging import add_one_row_network

    try:
        base = open_package(args.package, [load_public_key(k) for k in args.trusted_key])
        if base.manifest.version == args.version:
            raise PackageError(
                f"--version {args.version} is PACKAGE's own: a package with a one-row network "
                "is a new version"
            )
        data = add_one_row_network(
            base,
            args.export,
            args.key,
            version=args.version,
            precision=args.precision,
            data=args.data,
        )
    except (PackageError, OSError) as e:
        print(f"cropfollow model add-one-row: {e}", file=sys.stderr)
        return 2
    _write_whole(args.out, data)
    print(
        f"wrote {args.out} ({len(data) / 1e6:.1f} MB): {base.manifest.version}'s network with "
        f"{args.export}'s as its one-row network"
    )
    return 0


def _cmd_model_pack(args: argparse.Namespace) -> int:
    import json

    from training.packaging import pack_export

    precision = args.precision
    if precision == "auto":
        report = args.export / "export.json"
        within = report.is_file() and json.loads(report.read_text()).get("int8_within_target")
        precision = "int8" if within else "fp32"
        print(
            f"precision auto: {precision}"
            + ("" if within else " (the INT8 export missed its accuracy target)"),
            file=sys.stderr,
        )
    from cropfollow.modelpack import PackageError, load_public_key, open_package

    try:
        one_row_from = None
        if args.one_row_from is not None:
            if not args.one_row_key:
                raise PackageError(
                    "--one-row-from needs --one-row-key: the public key that signed it"
                )
            keys = [load_public_key(k) for k in args.one_row_key]
            one_row_from = open_package(args.one_row_from, keys)
        data = pack_export(
            args.export,
            args.key,
            name=args.name,
            version=args.version,
            precision=precision,
            metrics_path=args.metrics,
            data=args.data,
            one_row=args.one_row,
            one_row_from=one_row_from,
        )
    except (PackageError, OSError) as e:
        print(f"cropfollow model pack: {e}", file=sys.stderr)
        return 2
    _write_whole(args.out, data)
    print(f"wrote {args.out} ({len(data) / 1e6:.1f} MB)")
    return 0
