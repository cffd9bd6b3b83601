"""The .cfclip file: a stored ZIP named by its sha256, clip.json first and valid, every frame
a JPEG that decodes to the frame kept; the same clip makes the same bytes; a broken or
renamed file is refused with what is wrong."""

from __future__ import annotations

import hashlib
import json
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pytest

from cropfollow.camera import Camera
from robot_agent.clips.clipfile import (
    CLIP_JSON,
    ClipFileError,
    ClipMeta,
    read_clip,
    write_atomic,
)
from robot_agent.clips.recorder import ClipRecorder
from tests.robot_agent.clips.clip_helpers import clip_bytes, drive, image


def test_a_clip_round_trips_through_its_file(tmp_path: Path) -> None:
    (clip,) = drive(ClipRecorder(), 28.0, {12.0: "help_request"})
    data = clip.data()
    path = write_atomic(tmp_path, data)
    assert path.name == hashlib.sha256(path.read_bytes()).hexdigest() + ".cfclip"
    assert [p.name for p in tmp_path.iterdir()] == [path.name]  # no part file left

    with zipfile.ZipFile(path) as zf:
        infos = zf.infolist()
        assert infos[0].filename == CLIP_JSON
        assert all(i.compress_type == zipfile.ZIP_STORED for i in infos)
        raw = json.loads(zf.read(CLIP_JSON))
        meta = ClipMeta.model_validate(raw)
        assert raw["format_version"] == 1 and raw["robot_id"] == 7 and raw["run_id"] == "run-1"
        assert set(raw["tags"]) == {
            "field_id",
            "row",
            "growth_stage",
            "distance_m",
            "model_version",
        }
        assert Camera.from_dict(raw["camera"]) == Camera.default().resized(64, 48)
        first = raw["frames"][0]
        assert set(first) == {
            "index", "stamp_s", "image", "width", "height", "perception", "estimate",
            "command", "odometry", "safety", "model_version",
        }  # fmt: skip
        assert first["image"] == "frames/000000.jpg" and (first["width"], first["height"]) == (
            64,
            48,
        )
        for rec in meta.frames:
            decoded = cv2.imdecode(np.frombuffer(zf.read(rec.image), np.uint8), cv2.IMREAD_COLOR)
            assert decoded.shape == (48, 64, 3)
            # the JPEG is the frame of that stamp (quality 85: within a few levels)
            assert abs(int(decoded[2, 2, 0]) - int(image(rec.stamp_s)[2, 2, 0])) <= 3

    back, jpegs = read_clip(path)
    assert back == clip.meta and jpegs == clip.jpegs
    assert back.without_frames() == {k: v for k, v in raw.items() if k != "frames"}


def test_the_same_clip_makes_the_same_bytes_and_one_file(tmp_path: Path) -> None:
    a, _ = clip_bytes()
    b, _ = clip_bytes()
    assert a == b
    assert write_atomic(tmp_path, a) == write_atomic(tmp_path, b)
    assert len(list(tmp_path.iterdir())) == 1
    c, _ = clip_bytes(start_s=1.0)
    assert c != a


def test_a_renamed_or_broken_clip_is_refused_saying_what_is_wrong(tmp_path: Path) -> None:
    data, _ = clip_bytes()
    path = write_atomic(tmp_path, data)
    wrong = tmp_path / ("0" * 64 + ".cfclip")
    wrong.write_bytes(data)
    with pytest.raises(ClipFileError, match="hash to"):
        read_clip(wrong)
    junk = b"not a zip"
    junk_path = tmp_path / (hashlib.sha256(junk).hexdigest() + ".cfclip")
    junk_path.write_bytes(junk)
    with pytest.raises(ClipFileError, match="not a ZIP"):
        read_clip(junk_path)
    # a ZIP whose clip.json lists a frame it lacks
    with zipfile.ZipFile(path) as zf:
        meta = json.loads(zf.read(CLIP_JSON))
    lacking = tmp_path / "lacking.zip"
    with zipfile.ZipFile(lacking, "w") as zf:
        zf.writestr(CLIP_JSON, json.dumps(meta))
    named = tmp_path / (hashlib.sha256(lacking.read_bytes()).hexdigest() + ".cfclip")
    lacking.rename(named)
    with pytest.raises(ClipFileError, match="frames listed but not in the ZIP"):
        read_clip(named)
