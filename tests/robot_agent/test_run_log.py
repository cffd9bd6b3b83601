"""The run log: a typed record per topic (its JSON schema stored in the file), written and
read through the same types, safe from several threads."""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest

from robot_agent.estimator import ControlInput
from robot_agent.hardware import CameraFrame
from robot_agent.records import TOPICS, Observation, RunMeta, topic_schema
from robot_agent.run_log import RunLog, read_log


def test_every_topic_has_a_real_schema_and_the_file_carries_it(tmp_path) -> None:
    from mcap.reader import make_reader

    path = tmp_path / "run.mcap"
    with RunLog(path, RunMeta(seq=0, lane_width_m=0.76, robot="r1")):
        pass
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    stored = {s.name: json.loads(s.data) for s in summary.schemas.values()}
    for topic in TOPICS:
        schema = topic_schema(topic)
        assert schema["type"] == "object" and "seq" in schema["required"]
        assert len(schema["properties"]) >= 2, topic  # not a bare {"type": "object"}
        assert stored[schema["title"]] == schema
    assert "foxglove.CompressedImage" in stored  # Foxglove shows /camera as an image


def test_records_round_trip_through_the_types(tmp_path) -> None:
    path = tmp_path / "run.mcap"
    with RunLog(path, {"lane_width_m": 0.7, "system": "lidar"}) as log:
        log.input(1.0, ControlInput(0.5, 0.1), 0.05)
        log.perception(Observation(2.0, 0.4, float("nan"), 0.02, 1.0, "test"), None, "NaN")
        log.frame(CameraFrame(np.full((8, 8, 3), 7, np.uint8), 1.0, 3))
    (t0, meta), (t1, inp), (t2, per), (t3, cam) = read_log(path)
    assert (t0, t1, t2, t3) == ("/meta", "/input", "/perception", "/camera")
    assert isinstance(meta, RunMeta) and meta.lane_width_m == 0.7 and meta.system == "lidar"
    assert [m.seq for m in (meta, inp, per, cam)] == [0, 1, 2, 3]
    assert per.sigma_heading_deg is None and per.refused == "NaN"  # non-finite → null
    assert cam.frame_seq == 3 and cam.format == "png"


def test_a_message_that_does_not_match_its_type_is_refused(tmp_path) -> None:
    from mcap.writer import Writer

    path = tmp_path / "bad.mcap"
    with path.open("wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema(name="x", encoding="jsonschema", data=b"{}")
        ch = w.register_channel(topic="/control", message_encoding="json", schema_id=sid)
        w.add_message(ch, log_time=0, publish_time=0, data=b'{"seq": 0, "speed": 1}')
        w.finish()
    with pytest.raises(ValueError, match="/control message is not a ControlLogRecord"):
        read_log(path)


def test_two_threads_write_one_consistent_log(tmp_path) -> None:
    path = tmp_path / "run.mcap"
    n = 400
    with RunLog(path, {"lane_width_m": 0.76}) as log:

        def writer(k: int) -> None:
            for i in range(n):
                log.input(float(i), ControlInput(0.1 * k, 0.0), 0.01)

        threads = [threading.Thread(target=writer, args=(k,)) for k in (1, 2)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    msgs = read_log(path)
    assert [m.seq for _, m in msgs] == list(range(2 * n + 1))  # no seq lost or repeated
