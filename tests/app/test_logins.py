"""Logins cannot delay e-stops: password hashing has its own bounded gate (429 when full),
failed logins are throttled and locked out, audited without the password, and an unknown
user costs a hash as a real one does. Logout revokes the token presented."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable

import httpx
import pytest

from app.services.logins import LoginRefusedError, LoginThrottle, PasswordGate
from cropfollow.messages import PROTOCOL
from tests.fleet import PASSWORD, Fleet
from tests.waiting import until

TOKEN_URL = "/api/v1/auth/token"


def _gate(fleet: Fleet) -> PasswordGate:
    return fleet.client.app.state.logins.gate  # type: ignore[attr-defined]


def _throttle(fleet: Fleet) -> LoginThrottle:
    return fleet.client.app.state.logins.throttle  # type: ignore[attr-defined]


def _login(fleet: Fleet, name: str, password: str) -> httpx.Response:
    return fleet.client.post(TOKEN_URL, data={"username": name, "password": password})


def _fast_verify(calls: list[str]) -> Callable[[str, str], bool]:
    """A stand-in for argon2 that records the stored hash it was given: the right password
    is PASSWORD (the hash is not read, so tests need not spend 0.3 s per login)."""

    def verify(stored_hash: str, password: str) -> bool:
        calls.append(stored_hash)
        return password == PASSWORD

    return verify


def test_an_estop_reaches_the_link_while_the_password_gate_is_full(fleet: Fleet) -> None:
    gate = _gate(fleet)
    gate.wait_s = 0.05
    release = threading.Event()

    threads: list[str] = []

    def slow_verify(stored_hash: str, password: str) -> bool:  # a hash that takes until told
        threads.append(threading.current_thread().name)
        release.wait(30)
        return False

    gate.verify = slow_verify
    answers: list[int] = []
    holders = [
        threading.Thread(
            target=lambda: answers.append(_login(fleet, "viewer", "wrong password!").status_code)
        )
        for _ in range(gate.slots)
    ]
    c = fleet.client
    try:
        with c.websocket_connect(
            f"/api/v1/robots/{fleet.robot_id}/link",
            headers={"Authorization": f"Bearer {fleet.robot_key}"},
        ) as ws:
            ws.send_json({"type": "hello", "protocol": PROTOCOL, "agent_version": "test"})
            assert ws.receive_json()["type"] == "welcome"
            for t in holders:
                t.start()
            until(lambda: gate.busy == gate.slots, timeout_s=10, what="the gate to fill")
            late = _login(fleet, "admin", "another wrong one")
            assert late.status_code == 429, late.text
            assert int(late.headers["Retry-After"]) >= 1 and "try again in" in late.text
            r = c.post(f"/api/v1/robots/{fleet.robot_id}/estop", headers=fleet.auth("agronomist"))
            assert r.status_code == 201, r.text
            pushed = ws.receive_json()  # while both hashes are still held
            assert pushed["type"] == "command" and pushed["name"] == "estop"
            assert pushed["id"] == r.json()["id"] and gate.busy == gate.slots
    finally:
        release.set()
        for t in holders:
            t.join(10)
    assert answers == [401] * gate.slots
    assert all(name.startswith("password-hash") for name in threads), threads  # own threads


def test_an_unknown_user_costs_a_password_check_as_a_real_one_does(fleet: Fleet) -> None:
    gate = _gate(fleet)
    calls: list[str] = []
    gate.verify = _fast_verify(calls)
    assert _login(fleet, "viewer", "wrong password!").status_code == 401
    assert _login(fleet, "nobody-of-that-name", "wrong password!").status_code == 401
    assert _login(fleet, "nobody-of-that-name", PASSWORD).status_code == 401
    assert len(calls) == 3 and calls[1] == calls[2] == gate.dummy_hash()
    assert calls[0].startswith("$argon2id$") and calls[0] != calls[1]


def test_the_real_hashes_cost_alike_for_a_real_and_an_unknown_user(fleet: Fleet) -> None:
    import time

    from app.security import verify_password

    dummy = _gate(fleet).dummy_hash()
    costs = []
    for _ in range(3):  # the quickest of three: a busy machine only makes logins slower
        t = time.perf_counter()
        verify_password(dummy, "x")
        costs.append(time.perf_counter() - t)
    one = min(costs)
    spent = {}
    for name in ("viewer", "nobody-of-that-name"):
        t = time.perf_counter()
        assert _login(fleet, name, "wrong password!").status_code == 401
        spent[name] = time.perf_counter() - t
    assert min(spent.values()) > 0.5 * one, (spent, one)  # both paid a whole argon2 verify


def test_repeated_failures_lock_the_account_out_from_that_address(fleet: Fleet) -> None:
    calls: list[str] = []
    _gate(fleet).verify = _fast_verify(calls)
    throttle = _throttle(fleet)
    throttle.max_failures = 3
    now = [1000.0]
    throttle.clock = lambda: now[0]
    for _ in range(3):
        assert _login(fleet, "viewer", "guess number n").status_code == 401
    hold_s = fleet.client.app.state.settings.login_refused_hold_s  # type: ignore[attr-defined]
    asked = time.monotonic()
    refused = _login(fleet, "Viewer", PASSWORD)  # even the right password, in any case
    assert refused.status_code == 429 and len(calls) == 3  # refused before any hash
    assert hold_s >= 1.0 and time.monotonic() - asked >= hold_s  # answered only after the hold
    retry = int(refused.headers["Retry-After"])
    assert 590 <= retry <= 600 and f"try again in {retry} s" in refused.json()["detail"]
    assert _login(fleet, "admin", PASSWORD).status_code == 200  # other accounts: unaffected
    now[0] += throttle.lockout_s + 1
    assert _login(fleet, "viewer", PASSWORD).status_code == 200  # the lockout ends
    audit = fleet.client.get("/api/v1/audit?limit=50", headers=fleet.auth("admin")).json()
    actions = [(a["action"], a["target"], a["actor"]) for a in audit["items"]]
    assert actions.count(("auth.failure", "user:viewer", "address:testclient")) == 3
    assert ("auth.lockout", "user:viewer", "address:testclient") in actions
    assert "guess number" not in json.dumps(audit)  # the passwords tried are never kept


def test_the_throttle_per_pair_address_and_account() -> None:
    now = [0.0]
    t = LoginThrottle(
        max_failures=3,
        lockout_s=600,
        account_max_failures=5,
        address_max_failures=8,
        clock=lambda: now[0],
    )
    t.succeeded("ann", "10.0.0.2")  # ann's own tablet
    for _ in range(3):
        t.check("ann", "10.0.0.9")
        t.failed("ann", "10.0.0.9")
    with pytest.raises(LoginRefusedError, match="locked out"):
        t.check("ANN", "10.0.0.9")
    t.check("ann", "10.0.0.3")  # the pair is locked, not the account
    for address in ("10.0.0.3", "10.0.0.4"):  # 5 failures for ann from all addresses
        t.failed("ann", address)
    with pytest.raises(LoginRefusedError, match="failed logins for this account"):
        t.check("ann", "10.0.0.5")  # a new address is refused for ann…
    t.check("ann", "10.0.0.2")  # …but her own tablet still gets in
    for name in ("bob", "cy", "dee"):  # 10.0.0.3: ann ×1 plus 3 names ×1… then more
        t.failed(name, "10.0.0.3")
    for name in ("eve", "fay", "gus", "hal"):
        t.failed(name, "10.0.0.3")
    with pytest.raises(LoginRefusedError, match=r"from 10\.0\.0\.3") as exc:
        t.check("zed", "10.0.0.3")
    assert 1 <= exc.value.retry_after_s <= 600
    now[0] += 601  # the window passes: every limit lifts by itself
    for address in ("10.0.0.9", "10.0.0.5", "10.0.0.3"):
        t.check("ann", address)


def test_logout_revokes_the_token_presented(fleet: Fleet) -> None:
    c = fleet.client
    second = _login(fleet, "viewer", PASSWORD).json()["access_token"]
    r = c.post("/api/v1/auth/logout", headers=fleet.auth("viewer"))
    assert r.status_code == 204
    assert c.get("/api/v1/me", headers=fleet.auth("viewer")).status_code == 401
    assert c.post("/api/v1/auth/logout", headers=fleet.auth("viewer")).status_code == 401
    other = {"Authorization": f"Bearer {second}"}  # the user's other session stays
    assert c.get("/api/v1/me", headers=other).json()["name"] == "viewer"


def test_login_is_case_insensitive_and_names_are_unique_in_any_case(fleet: Fleet) -> None:
    calls: list[str] = []
    _gate(fleet).verify = _fast_verify(calls)
    r = _login(fleet, "VieWer", PASSWORD)
    assert r.status_code == 200
    me = fleet.client.get(
        "/api/v1/me", headers={"Authorization": f"Bearer {r.json()['access_token']}"}
    )
    assert me.json()["name"] == "viewer"
    r = fleet.client.post(
        "/api/v1/users",
        json={"name": "Viewer", "role": "viewer", "password": "barn tractor lemon seven"},
        headers=fleet.auth("admin"),
    )
    assert r.status_code == 409 and "case-insensitive" in r.text
