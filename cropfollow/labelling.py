"""Batch labelling: a JSONL file of annotations → a CSV of labels, bad lines reported."""

from __future__ import annotations

import csv
import json
from collections.abc import Iterable
from typing import TextIO

from cropfollow.camera import Camera
from cropfollow.rows import AnnotationError, label_from_annotation

LABEL_COLUMNS = ("image", "heading_deg", "distance_ratio", "roll_deg", "pitch_deg")


def label_lines(
    lines: Iterable[str], source: str, camera: Camera, out: TextIO, err: TextIO
) -> tuple[int, int]:
    """Label each non-blank JSONL line; write CSV rows to ``out``, problems to ``err``.

    A bad line is reported as ``SOURCE:LINE: what is wrong`` and skipped; the good lines are
    still written. Returns (labelled, failed).
    """
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(LABEL_COLUMNS)
    good = bad = 0
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            try:
                data = json.loads(line)
            except json.JSONDecodeError as exc:
                raise AnnotationError(f"not valid JSON ({exc.msg} at column {exc.colno})") from exc
            label = label_from_annotation(data, camera)
        except AnnotationError as exc:
            bad += 1
            print(f"{source}:{number}: {exc}", file=err)
            continue
        writer.writerow(
            [
                data["image"],
                f"{label.heading_deg:.4f}",
                f"{label.distance_ratio:.5f}",
                f"{label.roll_deg:.4f}",
                f"{label.pitch_deg:.4f}",
            ]
        )
        good += 1
    return good, bad
