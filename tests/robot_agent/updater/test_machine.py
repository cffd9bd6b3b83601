"""The updater's state machine against a local package server: the happy path, deferral,
shadow and probation verdicts, e-stop during activation, races, restarts, refused packages."""

from __future__ import annotations

import errno
import io
import zipfile
from pathlib import Path

import pytest

from cropfollow.modelpack import SelfTestVectors
from robot_agent.ota_types import Verdict
from robot_agent.updater import Updater, store
from robot_agent.updater.store import file_sha256
from tests.fleet import tiny_network
from tests.robot_agent.updater.ota_fixtures import (
    Keys,
    PackageServer,
    Robot,
    ScriptedCheck,
    broken_network,
    deploy_for,
    drive,
    keypair,
    make_package,
    make_updater,
    vectors_for,
)

URL = "/api/v1/models/{}/download"


@pytest.fixture(scope="module")
def keys(tmp_path_factory) -> Keys:
    return keypair(tmp_path_factory.mktemp("keys"))


@pytest.fixture(scope="module")
def packages(keys: Keys) -> dict[str, bytes]:
    return {v: make_package(keys.private, v) for v in ("v1", "v2", "v3")}


@pytest.fixture
def server(packages: dict[str, bytes]):
    s = PackageServer({URL.format(v): b for v, b in packages.items()})
    yield s
    s.close()


def on_v1(tmp_path: Path, server: PackageServer, keys: Keys, packages, robot: Robot) -> Updater:
    """An updater whose robot runs v1."""
    src = tmp_path / "v1.cfpkg"
    src.write_bytes(packages["v1"])
    u = make_updater(tmp_path / "robot", server, keys, robot)
    u.adopt(src)
    return u


def active_bytes(u: Updater) -> bytes:
    cur = u.store.current()
    assert cur is not None
    return u.store.package_path(cur.version).read_bytes()


def test_a_deploy_goes_through_every_state_to_committed(tmp_path, server, keys, packages) -> None:
    robot = Robot()
    u = on_v1(tmp_path, server, keys, packages, robot)
    u.offer(deploy_for(packages["v2"], "v2"))
    assert drive(u) == "committed"
    states = [s for i, s in enumerate(robot.states()) if i == 0 or robot.states()[i - 1] != s]
    assert states == [
        "offered",
        "downloading",
        "downloaded",
        "verifying",
        "staged",
        "self_test",
        "shadow",
        "activating",
        "probation",
        "committed",
    ]
    assert u.store.current().version == "v2"
    assert u.store.pointer().previous.version == "v1"
    assert file_sha256(u.store.package_path("v2")) == deploy_for(packages["v2"], "v2").sha256
    assert robot.activated == ["v2"]
    assert robot.reports[-1].bytes_done == robot.reports[-1].bytes_total == len(packages["v2"])
    assert "test vectors reproduce" in next(r.detail for r in robot.reports if r.state == "shadow")
    assert not list(u.store.staging.iterdir())  # the staging file is gone once stored
    # the journal says the same after a restart, and the reconnect re-report repeats it
    again = Robot()
    u2 = make_updater(tmp_path / "robot", server, keys, again)
    assert u2.state == "committed"
    u2.rereport()
    assert [(r.state, r.version, r.rollout_id) for r in again.reports] == [("committed", "v2", 7)]


def test_deferred_while_a_run_is_active(tmp_path, server, keys, packages) -> None:
    robot = Robot(run_active=True)
    u = on_v1(tmp_path, server, keys, packages, robot)
    u.offer(deploy_for(packages["v2"], "v2"))
    for _ in range(5):
        u.step()
    assert u.state == "deferred" and not server.requests  # nothing downloaded during the run
    robot.run_active = False
    assert drive(u) == "committed"
    assert robot.states()[:3] == ["offered", "deferred", "downloading"]


def test_activation_waits_for_idle_and_an_estop_during_it_aborts(tmp_path, server, keys, packages):
    robot = Robot(idle=False)
    u = on_v1(tmp_path, server, keys, packages, robot)
    u.offer(deploy_for(packages["v2"], "v2"))
    drive(u, until=lambda: "passed" in u.record.detail)
    for _ in range(3):
        u.step()
    assert u.state == "shadow" and u.store.current().version == "v1"  # mid-row: waits
    before = active_bytes(u)
    robot.idle = True
    robot.during_activation = lambda c: u.abort_activation("e-stop pressed")
    assert u.step() == "activating"
    u.step()
    assert u.state == "shadow" and "activation aborted (e-stop pressed)" in u.record.detail
    assert u.store.current().version == "v1" and active_bytes(u) == before
    assert robot.activated == ["v2", "v1"]  # the agent got the old model back
    robot.during_activation = None
    assert drive(u) == "committed" and u.store.current().version == "v2"


def test_shadow_failure_never_activates(tmp_path, server, keys, packages) -> None:
    robot = Robot(shadow=lambda c: ScriptedCheck(Verdict("fail", "σ 9° > 3°"), pending_for=3))
    u = on_v1(tmp_path, server, keys, packages, robot)
    before = active_bytes(u)
    u.offer(deploy_for(packages["v2"], "v2"))
    assert drive(u) == "failed"
    assert u.record.detail == "shadow: σ 9° > 3°"
    assert robot.activated == [] and active_bytes(u) == before


def test_probation_breach_rolls_back_to_the_previous_model(tmp_path, server, keys, packages):
    robot = Robot(probation=lambda c: ScriptedCheck(Verdict("fail", "2 safety stops"), 2))
    u = on_v1(tmp_path, server, keys, packages, robot)
    v1_sha = u.store.current().sha256
    u.offer(deploy_for(packages["v2"], "v2"))
    assert drive(u) == "rolled_back"
    assert u.record.detail.startswith("probation: 2 safety stops; back on v1")
    assert u.store.current().version == "v1"
    assert file_sha256(u.store.package_path("v1")) == v1_sha
    assert robot.activated == ["v2", "v1"]
    # the rolled-back version is not re-activated by a plain deploy, only by a rollback
    u.offer(deploy_for(packages["v2"], "v2", generation=2))
    assert drive(u) == "failed" and "was rolled back on this robot" in u.record.detail
    robot.probation = lambda c: ScriptedCheck(Verdict("pass"))
    u.offer(deploy_for(packages["v2"], "v2", generation=3, rollback=True))
    assert drive(u) == "committed"


def test_an_older_version_only_as_an_explicit_rollback(tmp_path, server, keys, packages) -> None:
    robot = Robot()
    u = on_v1(tmp_path, server, keys, packages, robot)
    u.offer(deploy_for(packages["v2"], "v2", generation=1))
    assert drive(u) == "committed"
    u.offer(deploy_for(packages["v1"], "v1", generation=2))
    assert drive(u) == "failed" and "older than the active v2" in u.record.detail
    assert u.store.current().version == "v2"
    u.offer(deploy_for(packages["v1"], "v1", generation=3, rollback=True))
    assert drive(u) == "committed" and u.store.current().version == "v1"


def test_a_rollback_to_a_model_without_test_vectors_that_steered_here_needs_none(
    tmp_path, keys, packages
) -> None:
    """The shipped sim-0.2 predates test vectors: a robot that started on it must still be
    able to go back to it; a package without vectors that never steered here stays refused."""
    old = make_package(keys.private, "v1", vectors=None)
    files = {URL.format("v1"): old, URL.format("v2"): packages["v2"]}
    other = make_package(keys.private, "v3", vectors=None)
    files[URL.format("v3")] = other
    server = PackageServer(files)
    try:
        robot = Robot()
        src = tmp_path / "v1.cfpkg"
        src.write_bytes(old)
        u = make_updater(tmp_path / "robot", server, keys, robot)
        u.adopt(src)
        u.offer(deploy_for(packages["v2"], "v2", generation=1))
        assert drive(u) == "committed"
        u.offer(deploy_for(old, "v1", generation=2, rollback=True))
        assert drive(u) == "committed", u.record.detail
        assert u.store.current().version == "v1"
        u.offer(deploy_for(other, "v3", generation=3))
        assert drive(u) == "failed" and "no test vectors" in u.record.detail
        # nor as a rollback: it never steered this robot
        u.offer(deploy_for(other, "v3", generation=4, rollback=True))
        assert drive(u) == "failed" and "no test vectors" in u.record.detail
    finally:
        server.close()


def test_reboot_during_probation_comes_back_on_the_previous_model(tmp_path, server, keys, packages):
    robot = Robot(probation=lambda c: ScriptedCheck(Verdict("pass"), pending_for=10**6))
    u = on_v1(tmp_path, server, keys, packages, robot)
    u.offer(deploy_for(packages["v2"], "v2"))
    drive(u, until=lambda: u.state == "probation")
    assert u.store.current().version == "v2"
    after = Robot()
    u2 = make_updater(tmp_path / "robot", server, keys, after)  # the reboot
    assert u2.store.current().version == "v1"
    assert u2.active().ref.version == "v1"
    u2.step()
    assert [(r.state, r.detail) for r in after.reports] == [
        ("rolled_back", "rebooted before commit")
    ]


def test_restart_mid_verify_verifies_again(tmp_path, server, keys, packages) -> None:
    robot = Robot()
    u = on_v1(tmp_path, server, keys, packages, robot)
    u.offer(deploy_for(packages["v2"], "v2"))
    drive(u, until=lambda: u.state == "staged")
    u.wait_worker()
    again = Robot()
    u2 = make_updater(tmp_path / "robot", server, keys, again)
    assert u2.state == "downloaded"  # verifying, staging and the self-test are done again
    assert drive(u2) == "committed"
    assert "verifying" in again.states() and "downloading" not in again.states()
    assert len(server.requests) == 1


def test_a_newer_generation_cancels_an_older_deploy(tmp_path, server, keys, packages) -> None:
    robot = Robot(shadow=lambda c: ScriptedCheck(Verdict("pass"), pending_for=10**6))
    u = on_v1(tmp_path, server, keys, packages, robot)
    u.offer(deploy_for(packages["v2"], "v2", generation=5))
    drive(u, until=lambda: u.state == "shadow")
    u.offer(deploy_for(packages["v3"], "v3", generation=6))
    u.step()
    cancelled = [r for r in robot.reports if r.state == "cancelled"]
    assert [(r.version, r.generation) for r in cancelled] == [("v2", 5)]
    assert "superseded by v3 (generation 6)" in cancelled[0].detail
    robot.shadow = lambda c: ScriptedCheck(Verdict("pass"))
    assert drive(u) == "committed" and u.store.current().version == "v3"
    # an older one arriving late is ignored and reported cancelled; v3 stays
    u.offer(deploy_for(packages["v2"], "v2", generation=5))
    u.step()
    assert robot.reports[-1].state == "cancelled" and robot.reports[-1].version == "v2"
    assert "not newer" in robot.reports[-1].detail
    assert u.store.current().version == "v3" and u.state == "committed"


def test_the_same_deploy_delivered_twice_is_one(tmp_path, server, keys, packages) -> None:
    robot = Robot()
    u = on_v1(tmp_path, server, keys, packages, robot)
    d = deploy_for(packages["v2"], "v2", generation=4)
    u.offer(d)
    u.offer(d)
    u.step()
    u.offer(d)
    assert drive(u) == "committed"
    u.offer(d)
    u.step()
    assert len(server.requests) == 1  # one download
    assert robot.states().count("committed") == 2  # the repeat after commit re-reports it
    assert robot.activated == ["v2"]


def test_a_deploy_of_the_active_version_is_committed_at_once(tmp_path, server, keys, packages):
    robot = Robot()
    u = on_v1(tmp_path, server, keys, packages, robot)
    u.offer(deploy_for(packages["v1"], "v1"))
    assert drive(u) == "committed" and not server.requests


def _rezip(data: bytes, change) -> bytes:
    src = zipfile.ZipFile(io.BytesIO(data))
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w") as z:
        for info in src.infolist():
            z.writestr(info.filename, change(info.filename, src.read(info)))
    return out.getvalue()


def _flip(data: bytes) -> bytes:
    b = bytearray(data)
    b[len(b) // 2] ^= 0x01
    return bytes(b)


def _tamper_manifest(data: bytes) -> bytes:
    return _rezip(data, lambda n, b: b.replace(b'"fp32"', b'"int8"') if n == "manifest.json" else b)


def _swap_network(data: bytes) -> bytes:
    other = broken_network("mirrored")
    return _rezip(data, lambda n, b: other if n == "model.onnx" else b)


@pytest.mark.parametrize(
    ("name", "make", "reason"),
    [
        (
            "flipped byte",
            lambda k, good: _flip(good),
            "not a model package|checksum|damaged|signature|does not list|missing from",
        ),
        (
            "wrong signer",
            lambda k, good: make_package(keypair(k.public.parent.parent / "other").private, "v2"),
            "signature does not verify with any trusted key",
        ),
        ("tampered manifest", lambda k, good: _tamper_manifest(good), "signature does not verify"),
        ("swapped network", lambda k, good: _swap_network(good), "checksum of model.onnx is wrong"),
        (
            "truncated",
            lambda k, good: good[: len(good) * 2 // 3],
            "not a model package, or truncated",
        ),
        (
            "no test vectors",
            lambda k, good: make_package(k.private, "v2", vectors=None),
            "self-test: no test vectors: re-pack with `cropfollow model pack`",
        ),
        (
            "constant output",
            lambda k, good: make_package(k.private, "v2", broken_network("constant"), _good(good)),
            r"self-test: test vector \d: heading_deg is 0.5, expected",
        ),
        (
            "NaN output",
            lambda k, good: make_package(k.private, "v2", broken_network("nan"), _good(good)),
            r"self-test: test vector \d: heading_deg is nan",
        ),
        (
            "mirrored heading",
            lambda k, good: make_package(k.private, "v2", broken_network("mirrored"), _good(good)),
            r"self-test: test vector \d: heading_deg is [\d.]+, expected -[\d.]+",
        ),
        (
            "another version inside",
            lambda k, good: make_package(k.private, "v9"),
            "the package is version 'v9'; the deploy says 'v2'",
        ),
    ],
)
def test_a_bad_package_is_refused_and_the_active_model_is_untouched(
    tmp_path, keys, packages, name, make, reason
) -> None:
    bad = make(keys, packages["v2"])
    server = PackageServer({URL.format("v2"): bad, URL.format("v1"): packages["v1"]})
    try:
        robot = Robot()
        u = on_v1(tmp_path, server, keys, packages, robot)
        before = active_bytes(u)
        u.offer(deploy_for(bad, "v2"))  # the server's command matches what it serves
        assert drive(u) == "failed", name
        import re

        assert re.search(reason, u.record.detail), u.record.detail
        assert active_bytes(u) == before and u.store.current().version == "v1"
        assert robot.activated == []
    finally:
        server.close()


def _good(_: bytes) -> SelfTestVectors:
    return vectors_for(tiny_network())


def test_a_package_that_differs_from_the_deploy_fails_before_it_is_opened(
    tmp_path, server, keys, packages
) -> None:
    import dataclasses

    robot = Robot()
    u = on_v1(tmp_path, server, keys, packages, robot)
    good = deploy_for(packages["v2"], "v2", generation=1)
    u.offer(dataclasses.replace(good, sha256="0" * 64))  # the server's file hashes otherwise
    assert drive(u) == "failed"
    assert u.record.detail.startswith("download: the downloaded ") and "not the deploy's" in (
        u.record.detail
    )
    u.offer(dataclasses.replace(good, bytes=good.bytes - 1, generation=2))
    assert drive(u) == "failed"
    assert f"more than the deploy's {good.bytes - 1} bytes" in u.record.detail
    assert u.store.versions() == ["v1"] and robot.activated == []


@pytest.mark.parametrize("where", ["downloading", "staging"])
def test_disk_full_fails_and_leaves_the_active_model(
    tmp_path, server, keys, packages, monkeypatch, where
):
    robot = Robot()
    u = on_v1(tmp_path, server, keys, packages, robot)
    before = active_bytes(u)
    real = store.write_chunk
    import robot_agent.updater.download as download_module

    def full(f, data):
        # the package's bytes; in staging not the ~1 KB journal, which fits once the
        # updater has removed the deploy's files
        if where == "downloading" or len(data) > 2000:
            raise OSError(errno.ENOSPC, "No space left on device")
        real(f, data)

    if where == "downloading":
        monkeypatch.setattr(download_module, "write_chunk", full)
    else:
        monkeypatch.setattr(store, "write_chunk", full)
    u.offer(deploy_for(packages["v2"], "v2"))
    assert drive(u) == "failed"
    assert u.record.detail.startswith(f"disk full while {where}: ")
    assert "the active model is untouched" in u.record.detail
    monkeypatch.setattr(store, "write_chunk", real)
    assert active_bytes(u) == before and u.store.current().version == "v1"
    assert u.store.versions() == ["v1"] and not list(u.store.staging.iterdir())


def test_old_versions_are_garbage_collected_beyond_keep_extra(tmp_path, keys) -> None:
    versions = [f"v{i}" for i in range(1, 7)]
    pk = {v: make_package(keys.private, v) for v in versions}
    server = PackageServer({URL.format(v): b for v, b in pk.items()})
    try:
        robot = Robot()
        src = tmp_path / "v1.cfpkg"
        src.write_bytes(pk["v1"])
        u = make_updater(tmp_path / "robot", server, keys, robot, keep_extra=1)
        u.adopt(src)
        for g, v in enumerate(versions[1:], start=1):
            u.offer(deploy_for(pk[v], v, generation=g))
            assert drive(u) == "committed"
        # active v6, previous v5, one extra (v4); v1..v3 collected
        assert u.store.versions() == ["v4", "v5", "v6"]
    finally:
        server.close()


def test_a_newer_deploy_cancels_a_download_in_progress(tmp_path, keys, packages) -> None:
    from tests.robot_agent.updater.ota_fixtures import ServerMode

    slow = PackageServer(
        {URL.format(v): b for v, b in packages.items()},
        ServerMode(chunk_bytes=256, chunk_delay_s=0.02),  # v2 takes ~0.4 s
    )
    try:
        robot = Robot()
        u = on_v1(tmp_path, slow, keys, packages, robot)
        u.offer(deploy_for(packages["v2"], "v2", generation=1))
        drive(u, until=lambda: u.state == "downloading" and u.record.bytes_done > 0)
        u.offer(deploy_for(packages["v3"], "v3", generation=2))
        assert drive(u) == "committed" and u.store.current().version == "v3"
        assert [(r.version, r.state) for r in robot.reports if r.state == "cancelled"] == [
            ("v2", "cancelled")
        ]
        assert "v2" not in u.store.versions() and not list(u.store.staging.iterdir())
    finally:
        slow.close()


def test_a_dropped_link_mid_download_resumes_with_range(tmp_path, keys, packages) -> None:
    from tests.robot_agent.updater.ota_fixtures import ServerMode

    flaky = PackageServer({URL.format("v2"): packages["v2"]}, ServerMode(drop_after_bytes=2048))
    try:
        robot = Robot()
        u = on_v1(tmp_path, flaky, keys, packages, robot)
        u.offer(deploy_for(packages["v2"], "v2"))
        assert drive(u) == "committed"
        assert [r.status for r in flaky.requests] == [200, 206]
        assert flaky.requests[1].headers["range"] == "bytes=2048-"
    finally:
        flaky.close()


def test_after_a_reboot_before_commit_the_version_may_be_deployed_again(
    tmp_path, server, keys, packages
) -> None:
    robot = Robot(probation=lambda c: ScriptedCheck(Verdict("pass"), pending_for=10**6))
    u = on_v1(tmp_path, server, keys, packages, robot)
    u.offer(deploy_for(packages["v2"], "v2", generation=1))
    drive(u, until=lambda: u.state == "probation")
    again = Robot()
    u2 = make_updater(tmp_path / "robot", server, keys, again)
    assert u2.state == "rolled_back"
    u2.offer(deploy_for(packages["v2"], "v2", generation=2))  # the rollout tries again
    assert drive(u2) == "committed" and u2.store.current().version == "v2"
    assert len(server.requests) == 1  # v2 was still stored: nothing downloaded again


def test_deploys_without_a_generation_are_ordered_by_arrival(tmp_path, server, keys, packages):
    robot = Robot(shadow=lambda c: ScriptedCheck(Verdict("pass"), pending_for=10**6))
    u = on_v1(tmp_path, server, keys, packages, robot)
    u.offer(deploy_for(packages["v2"], "v2", generation=None, command_id="c-11"))
    drive(u, until=lambda: u.state == "shadow")
    u.offer(deploy_for(packages["v3"], "v3", generation=None, command_id="c-12"))
    robot.shadow = lambda c: ScriptedCheck(Verdict("pass"))
    assert drive(u) == "committed" and u.store.current().version == "v3"
    by_state = {(r.version, r.state): r for r in robot.reports}
    cancelled = by_state[("v2", "cancelled")]
    assert (cancelled.generation, cancelled.command_id) == (None, "c-11")
    done = by_state[("v3", "committed")]
    assert (done.previous_version, done.command_id, done.rollback) == ("v1", "c-12", False)


def test_killed_after_the_pointer_moved_but_before_probation_was_journalled(
    tmp_path, server, keys, packages
) -> None:
    """The narrowest window of activation: ``current`` names v2, the journal still says
    activating. The restart comes back on v1."""
    import json

    robot = Robot(probation=lambda c: ScriptedCheck(Verdict("pass"), pending_for=10**6))
    u = on_v1(tmp_path, server, keys, packages, robot)
    u.offer(deploy_for(packages["v2"], "v2"))
    drive(u, until=lambda: u.state == "probation")
    path = tmp_path / "robot" / "journal.json"
    path.write_text(json.dumps({**json.loads(path.read_text()), "state": "activating"}))
    assert u.store.current().version == "v2"
    u2 = make_updater(tmp_path / "robot", server, keys, Robot())
    assert u2.store.current().version == "v1"
    assert (u2.state, u2.record.detail) == ("rolled_back", "rebooted before commit")


def test_an_unreadable_journal_starts_afresh_on_the_active_model(tmp_path, server, keys, packages):
    robot = Robot()
    u = on_v1(tmp_path, server, keys, packages, robot)
    (tmp_path / "robot" / "journal.json").write_text("{damaged")
    again = Robot()
    u2 = make_updater(tmp_path / "robot", server, keys, again)
    assert "unreadable" in u2.journal_problem and u2.state is None
    assert u2.active().ref == u.store.current()
    u2.offer(deploy_for(packages["v2"], "v2"))
    assert drive(u2) == "committed"
