"""Logins over the in-flight caps are refused before the application sees them: no body read,
no routing, a 429 with Retry-After; other routes and other addresses are not held up."""

from __future__ import annotations

import asyncio

from app.admission import LOGIN_PATH, LoginAdmissionMiddleware


def _scope(path: str = LOGIN_PATH, address: str = "10.0.0.9") -> dict:
    return {"type": "http", "method": "POST", "path": path, "client": (address, 5000)}


def test_logins_over_the_caps_are_refused_before_the_app() -> None:
    async def scenario() -> tuple[list[int], int, list[tuple[bytes, bytes]]]:
        release = asyncio.Event()
        reached = 0

        async def app(scope, receive, send) -> None:  # type: ignore[no-untyped-def]
            nonlocal reached
            reached += 1
            await release.wait()  # a login holding its slot (a hash in progress)
            await send({"type": "http.response.start", "status": 401, "headers": []})
            await send({"type": "http.response.body", "body": b""})

        gate = LoginAdmissionMiddleware(app, per_address=2, in_all=3, hold_s=0)
        statuses: list[int] = []
        headers: list[tuple[bytes, bytes]] = []

        async def call(scope: dict) -> None:
            async def receive() -> dict:
                raise AssertionError("a refused login's body must not be read")

            async def send(message: dict) -> None:
                if message["type"] == "http.response.start":
                    statuses.append(message["status"])
                    if message["status"] == 429:
                        headers.extend(message["headers"])

            await gate(scope, receive, send)

        held = [asyncio.create_task(call(_scope())) for _ in range(2)]
        await asyncio.sleep(0)
        await call(_scope())  # a third from the same address: refused at once
        other = asyncio.create_task(call(_scope(address="10.0.0.7")))  # another address: let in
        await asyncio.sleep(0)
        await call(_scope(address="10.0.0.8"))  # a fourth in all: refused
        release.set()
        await asyncio.gather(*held, other)
        await call(_scope())  # slots free again: let in
        return statuses, reached, headers

    statuses, reached, headers = asyncio.run(scenario())
    assert statuses.count(429) == 2 and reached == 4
    assert statuses[-1] == 401  # admitted once the others ended
    assert (b"retry-after", b"1") in headers


def test_other_routes_pass_whatever_the_logins() -> None:
    async def scenario() -> int:
        seen = 0

        async def app(scope, receive, send) -> None:  # type: ignore[no-untyped-def]
            nonlocal seen
            seen += 1

        gate = LoginAdmissionMiddleware(app, per_address=0, in_all=0, hold_s=0)  # none admitted

        async def nothing() -> dict:
            return {}

        async def drop(message: dict) -> None:
            return None

        await gate(_scope("/api/v1/robots/1/commands"), nothing, drop)
        await gate({"type": "websocket", "path": LOGIN_PATH}, nothing, drop)
        await gate(_scope(), nothing, drop)  # refused: never reaches the app
        return seen

    assert asyncio.run(scenario()) == 2


def test_a_refused_login_is_answered_after_its_hold_and_the_holds_are_bounded() -> None:
    """A tarpit: the 429 comes only once the hold has passed, so a client that retries on the
    answer asks once a hold; past ``held_max`` held, refusals are answered at once."""

    async def scenario() -> tuple[list[str], list[str]]:
        async def app(scope, receive, send) -> None:  # type: ignore[no-untyped-def]
            raise AssertionError("no login is admitted here")

        gate = LoginAdmissionMiddleware(app, per_address=0, in_all=0, hold_s=0.2, held_max=2)
        order: list[str] = []

        def caller(name: str):  # type: ignore[no-untyped-def]
            async def nothing() -> dict:
                return {}

            async def send(message: dict) -> None:
                if message["type"] == "http.response.start":
                    assert message["status"] == 429
                    order.append(name)

            return gate(_scope(), nothing, send)

        held = [asyncio.create_task(caller(f"held {i}")) for i in range(2)]
        await asyncio.sleep(0.01)
        before = list(order)  # both still held
        await caller("over the cap")  # a third while two are held: answered at once
        await asyncio.gather(*held)
        return before, order

    before, order = asyncio.run(scenario())
    assert before == []
    assert order == ["over the cap", "held 0", "held 1"]
