"""`cropfollow dataset export`: labelled clip frames from a live server become a dataset
that training reads, with the labels the server computed and the frames' own pixels."""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import cv2
import numpy as np
import pytest

from cropfollow.preprocess import InputSpec
from tests.app.test_clips import frame_jpeg, make_clip, upload
from tests.app.test_labels import drawn, put
from tests.fleet import PASSWORD, Fleet, LiveServer
from training.cli import _cmd_dataset_export
from training.data import load_frames, read_labels, split_by_run
from training.dataset_export import ExportError, ExportFilter, export_dataset


@pytest.fixture
def labelled(fleet: Fleet) -> dict[str, object]:
    """Two clips of two runs; frames 0 and 2 of the first and 1 of the second labelled, and
    a third clip with no label (not exported)."""
    field = fleet.client.post(
        "/api/v1/fields",
        json={"name": "north", "crop": "soybean", "row_spacing_m": 0.76},
        headers=fleet.auth("agronomist"),
    ).json()
    first = upload(fleet, make_clip(fleet.robot_id, frames=3, run_id="run-a", field_id=field["id"]))
    second = upload(fleet, make_clip(fleet.robot_id, frames=2, run_id="run-b"))
    upload(fleet, make_clip(fleet.robot_id, frames=2, run_id="run-c"))
    stored = {}
    for digest, index, ratio in ((first, 0, 0.35), (first, 2, 0.6), (second, 1, 0.45)):
        r = put(fleet, digest, index, drawn(ratio=ratio))
        assert r.status_code == 200, r.text
        stored[(digest, index)] = r.json()
    # the first frame relabelled: only the current label is exported
    r = put(fleet, first, 0, drawn(ratio=0.4))
    stored[(first, 0)] = r.json()
    return {"first": first, "second": second, "labels": stored}


def test_the_labelled_frames_export_as_a_dataset_training_reads(
    fleet: Fleet, labelled: dict, tmp_path: Path
) -> None:
    out = tmp_path / "ds"
    with LiveServer(fleet.settings) as server:
        r = export_dataset(server.http, out, user="viewer", password=PASSWORD)
    assert (r.frames, r.clips, r.runs, r.skipped) == (3, 2, 2, 0)
    rows = read_labels(out)
    with (out / "labels.csv").open() as f:
        extra = {row["image"]: row for row in csv.DictReader(f)}
    for row in rows:
        src = extra[row.image]
        want = labelled["labels"][(src["clip"], int(src["frame"]))]
        assert row.heading_deg == pytest.approx(want["heading_deg"], abs=1e-4)
        assert row.distance_ratio == pytest.approx(want["distance_ratio"], abs=1e-5)
        assert src["labelled_by"] == "user:agronomist" and src["trigger"]
        # the frame's own pixels, byte for byte
        assert (out / row.image).read_bytes() == frame_jpeg(int(src["frame"]))
    by_clip = {(extra[r.image]["clip"], int(extra[r.image]["frame"])): r for r in rows}
    assert by_clip[(labelled["first"], 0)].distance_ratio == pytest.approx(0.4, abs=0.002)
    assert by_clip[(labelled["first"], 0)].crop == "soybean"
    assert {r.run for r in rows} == {"run-a", "run-b"}
    train, val = split_by_run(rows, seed=0)  # whole runs on one side
    assert {r.run for r in train}.isdisjoint({r.run for r in val})
    frames = load_frames(out, rows, InputSpec(160, 120))
    assert frames.images.shape == (3, 120, 160, 3) and np.isfinite(frames.heading_deg).all()
    assert cv2.imread(str(out / rows[0].image)) is not None


def test_filters_and_refusals(fleet: Fleet, labelled: dict, tmp_path: Path) -> None:
    with LiveServer(fleet.settings) as server:
        with pytest.raises(ExportError, match="no labelled frames"):
            export_dataset(
                server.http,
                tmp_path / "none",
                user="viewer",
                password=PASSWORD,
                only=ExportFilter(model_version="no-such-model"),
            )
        with pytest.raises(ExportError, match="refused the sign-in"):
            export_dataset(server.http, tmp_path / "x", user="viewer", password="wrong-one")
        with pytest.raises(ExportError, match="sign in"):
            export_dataset(server.http, tmp_path / "y")
        out = tmp_path / "ok"
        export_dataset(server.http, out, user="viewer", password=PASSWORD)
        before = (out / "labels.csv").read_bytes()
        with pytest.raises(ExportError, match="already holds a dataset"):
            export_dataset(server.http, out, user="viewer", password=PASSWORD)
        assert (out / "labels.csv").read_bytes() == before  # nothing overwritten
        # the command: the password from the environment, never the command line
        monkey = pytest.MonkeyPatch()
        monkey.setenv("CROPFOLLOW_PASSWORD", PASSWORD)
        try:
            args = argparse.Namespace(
                server=server.http,
                user="viewer",
                out=tmp_path / "cmd",
                robot=[fleet.robot_id],
                model_version=None,
                reason=None,
            )
            assert _cmd_dataset_export(args) == 0
            assert len(read_labels(tmp_path / "cmd")) == 3
            args.out, args.robot = tmp_path / "cmd2", [fleet.robot_id + 1000]
            assert _cmd_dataset_export(args) == 2
        finally:
            monkey.undo()
