"""A run recorded as MCAP (JSON messages with JSON schemas; opens in Foxglove).

Each topic's messages are one record type of ``robot_agent.records`` (pydantic): the writer
builds them, the file stores their JSON schemas, and ``read_log`` validates through them.
Topics: ``/meta`` (the run: lane width, system, …), ``/camera`` (every Nth frame as foxglove.CompressedImage, PNG — lossless, so that a
replay sees the pixels the model saw), ``/perception`` (each result, what the estimator made of
it), ``/input`` (each estimator prediction's u and Δt), ``/control`` (EKF state, safety
decision, curvature and commands per control step), ``/safety`` (state changes). Every
message carries ``seq``, the order the agent produced them in, so a replay can feed them back
exactly; log times are the measurement stamps in nanoseconds.
"""

from __future__ import annotations

import base64
import json
import math
import threading
from pathlib import Path
from typing import TYPE_CHECKING, Any, BinaryIO

from pydantic import ValidationError

from robot_agent.records import (
    TOPICS,
    LogRecord,
    RunMeta,
    Timestamp,
    state_sigmas,
    topic_schema,
)

if TYPE_CHECKING:
    from robot_agent.estimator import ControlInput, Measurement, UpdateResult
    from robot_agent.hardware import CameraFrame
    from robot_agent.records import ControlRecord, Observation


def _ns(stamp_s: float) -> int:
    return max(0, round(stamp_s * 1e9))


def _num(v: float | None) -> float | None:
    return None if v is None or not math.isfinite(v) else float(v)


class RunLog:
    """Writes one run. Use as a context manager, or call ``close()``.

    Safe to call from several threads (real-time mode writes frames from the perception
    thread and control steps from the control thread): one lock orders ``seq`` and the file.
    """

    def __init__(self, path: Path, meta: RunMeta | dict[str, Any] | None = None) -> None:
        from mcap.writer import Writer

        if not isinstance(meta, RunMeta):
            meta = RunMeta.model_validate({"seq": 0, **(meta or {})})
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._file: BinaryIO = self.path.open("wb")
        self._writer = Writer(self._file)
        self._writer.start(profile="", library="cropfollow")
        self._channels: dict[str, int] = {}
        for topic in TOPICS:
            schema = topic_schema(topic)
            sid = self._writer.register_schema(
                name=schema["title"], encoding="jsonschema", data=json.dumps(schema).encode()
            )
            self._channels[topic] = self._writer.register_channel(
                topic=topic, message_encoding="json", schema_id=sid
            )
        self._seq = 0
        self.meta = meta
        self._write("/meta", 0.0, meta.model_dump(exclude={"seq"}))

    def _write(self, topic: str, stamp_s: float, fields: dict[str, Any]) -> None:
        t = _ns(stamp_s)
        with self._lock:
            if self._file.closed:
                return  # a thread that outlived the run: its late messages are dropped
            record = TOPICS[topic](seq=self._seq, **fields)
            self._seq += 1
            self._writer.add_message(
                channel_id=self._channels[topic],
                log_time=t,
                publish_time=t,
                data=record.model_dump_json().encode(),
            )

    def frame(self, frame: CameraFrame) -> None:
        if frame.image.size == 0:
            return
        import cv2

        ok, png = cv2.imencode(".png", frame.image)
        if not ok:
            return
        ns = _ns(frame.stamp_s)
        self._write(
            "/camera",
            frame.stamp_s,
            {
                "timestamp": Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000),
                "frame_id": "camera",
                "format": "png",
                "data": base64.b64encode(png.tobytes()).decode(),
                "stamp_s": frame.stamp_s,
                "frame_seq": frame.seq,
            },
        )

    def perception(
        self,
        obs: Observation,
        result: UpdateResult | None,
        problem: str | None,
        given: Measurement | None = None,
        *,
        rewound: bool = False,
        row_alone: bool = False,
    ) -> None:
        """``given``: the measurement the estimator was given (None: not given); ``rewound``:
        a coast began after it; ``row_alone``: fused from the one row it sees."""
        self._write(
            "/perception",
            obs.stamp_s,
            {
                "stamp_s": obs.stamp_s,
                "source": obs.source,
                "heading_deg": _num(obs.heading_deg),
                "distance_ratio": _num(obs.distance_ratio),
                "sigma_heading_deg": _num(obs.sigma_heading_deg),
                "sigma_ratio": _num(obs.sigma_ratio),
                "outcome": None if result is None else result.outcome,
                "nis": None if result is None else _num(result.nis),
                "refused": problem,
                "given": given is not None,
                "given_sigma_heading_deg": None if given is None else _num(given.sigma_heading_deg),
                "given_sigma_ratio": None if given is None else _num(given.sigma_ratio),
                "rewound": rewound,
                "row_visibility": None if obs.row_visibility is None else list(obs.row_visibility),
                "canopy_closed": obs.canopy_closed,
                "one_row": obs.one_row,
                "row_alone": row_alone,
            },
        )

    def input(self, stamp_s: float, u: ControlInput, dt_s: float, coasting: bool = False) -> None:
        self._write(
            "/input",
            stamp_s,
            {
                "stamp_s": stamp_s,
                "speed_mps": u.speed_mps,
                "yaw_rate_radps": u.yaw_rate_radps,
                "dt_s": dt_s,
                "coasting": coasting,
            },
        )

    def control(self, rec: ControlRecord) -> None:
        st = rec.state
        self._write(
            "/control",
            rec.stamp_s,
            {
                "stamp_s": rec.stamp_s,
                "d_left_m": st.d_left_m,
                "d_right_m": st.d_right_m,
                "heading_deg": st.heading_deg,
                "distance_ratio": st.distance_ratio,
                "yaw_rate_radps": st.yaw_rate_radps,
                "sigma_heading_deg": state_sigmas(st)[0],
                "initialised": st.initialised,
                "safety": rec.decision.state,
                "reasons": list(rec.decision.reasons),
                "rho_per_m": rec.rho_per_m,
                "yaw_rate_ref_radps": rec.yaw_rate_ref_radps,
                "speed_mps": rec.speed_mps,
                "mpc_ms": rec.mpc_ms,
                "measured_yaw_rate_radps": _num(rec.measured_yaw_rate_radps),
            },
        )

    def safety_event(
        self, stamp_s: float, previous: str, state: str, reasons: tuple[str, ...]
    ) -> None:
        self._write(
            "/safety",
            stamp_s,
            {"stamp_s": stamp_s, "previous": previous, "state": state, "reasons": list(reasons)},
        )

    def close(self) -> None:
        with self._lock:
            if self._file.closed:
                return
            self._writer.finish()
            self._file.close()

    def __enter__(self) -> RunLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_log(path: Path) -> list[tuple[str, LogRecord]]:
    """Every message of a run log as (topic, typed record), in the order the agent wrote
    them; a message that does not match its topic's record type is refused, naming both."""
    from mcap.reader import make_reader

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such run log")
    out: list[tuple[str, LogRecord]] = []
    with path.open("rb") as f:
        try:
            messages = list(make_reader(f).iter_messages())
        except Exception as exc:  # mcap raises several types for a damaged file
            raise ValueError(f"{path} is not a readable MCAP run log: {exc}") from exc
    for _, channel, message in messages:
        kind = TOPICS.get(channel.topic)
        if kind is None:
            raise ValueError(
                f"{path}: unknown topic {channel.topic!r}; a run log has {', '.join(TOPICS)}"
            )
        try:
            out.append((channel.topic, kind.model_validate_json(message.data)))
        except ValidationError as exc:
            raise ValueError(
                f"{path}: a {channel.topic} message is not a {kind.__name__}: {exc}"
            ) from exc
    out.sort(key=lambda tm: tm[1].seq)
    return out
