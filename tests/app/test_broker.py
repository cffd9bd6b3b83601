"""The broker: all robots' telemetry conflated to each robot's latest per period, a robot's
own telemetry topic and the other topics delivered whole."""

from __future__ import annotations

import asyncio

from pydantic import BaseModel

from app.services.broker import Broker


class Sample(BaseModel):
    n: int


def _drain(sub) -> list[tuple[str, int]]:  # type: ignore[no-untyped-def]
    out = []
    while not sub.queue.empty():
        topic, event = sub.queue.get_nowait()
        out.append((topic, event.n))
    return out


def test_all_robots_telemetry_is_conflated_and_one_robots_is_not() -> None:
    async def scenario() -> tuple[list, list, list, int]:
        broker = Broker()
        fleet = broker.subscribe({"telemetry", "fleet"})
        fleet.conflate_s = 0.2
        one = broker.subscribe({"telemetry:1"})
        built = 0

        def lazy(n: int):  # type: ignore[no-untyped-def]
            def make() -> Sample:
                nonlocal built
                built += 1
                return Sample(n=n)

            return make

        for n in range(10):  # a 20 Hz robot's burst, and another robot's one sample
            broker.publish("telemetry:1", lazy(n))
        broker.publish("telemetry:2", Sample(n=100))
        broker.publish("fleet", Sample(n=7))  # other topics: never held
        await asyncio.sleep(0.05)
        early = _drain(fleet)
        await asyncio.sleep(0.3)  # past the period: the latest held sample follows
        late = _drain(fleet)
        return early, late, _drain(one), built

    early, late, whole, built = asyncio.run(scenario())
    assert early == [("telemetry:1", 0), ("telemetry:2", 100), ("fleet", 7)]
    assert late == [("telemetry:1", 9)]  # the latest of the held ones, once
    assert whole == [("telemetry:1", n) for n in range(10)]  # its own topic: every sample
    assert built == 10  # each sample built once (for the robot's own subscriber), none twice
