"""The updater killed with SIGKILL at 50 points spread over download, verify, stage, self-test,
shadow, activation and probation: after every kill the robot's ``current`` names a stored,
verified model (the old or the new, by sha256 and signature), and a restart ends the deploy
(committed, or rolled back when killed after activation and before commit)."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import multiprocessing
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

from cropfollow.modelpack import open_package
from robot_agent.updater import Updater
from tests.robot_agent.updater import ota_child
from tests.robot_agent.updater.ota_fixtures import (
    ROBOT_KEY,
    PackageServer,
    Robot,
    ServerMode,
    deploy_for,
    keypair,
    make_package,
    make_updater,
)

KILLS = 50
PROBATION_STEPS = 10
ORDER = [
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
# where the kills aim, in turn (each then lands a random 0-4 ms later)
TARGETS = ["offered", "downloading", "downloaded", "verifying", "staged", "shadow", "probation"]


def check_current(root: Path, allowed: dict[str, str], trusted) -> str:
    """The version ``current`` names, after checking it is whole, allowed and verified."""
    pointer = json.loads((root / "models" / "current").read_text())  # never half-written
    version, sha = pointer["current"]["version"], pointer["current"]["sha256"]
    assert allowed.get(version) == sha, pointer
    data = (root / "models" / version / "model.cfpkg").read_bytes()
    assert hashlib.sha256(data).hexdigest() == sha
    open_package(data, trusted)
    return version


def journal_state(root: Path) -> str | None:
    path = root / "journal.json"
    return json.loads(path.read_text())["state"] if path.exists() else None


def progress(state: str | None) -> int:
    """How far along ``ORDER`` a journal's state is (a final state other than committed: at
    the end)."""
    return ORDER.index(state or "offered") if (state or "offered") in ORDER else len(ORDER)


@pytest.fixture(scope="module")
def forkserver():
    ctx = multiprocessing.get_context("forkserver")
    # each child forks from a process that already imported onnxruntime and the updater
    ctx.set_forkserver_preload(["tests.robot_agent.updater.ota_preload"])
    return ctx


def test_sigkill_anywhere_leaves_a_verified_model_and_a_restart_ends_the_deploy(
    tmp_path, forkserver
) -> None:
    keys = keypair(tmp_path / "keys")
    old, new = make_package(keys.private, "v1"), make_package(keys.private, "v2")
    server = PackageServer(
        {"/api/v1/models/v2/download": new}, ServerMode(chunk_bytes=512, chunk_delay_s=0.002)
    )
    allowed = {"v1": hashlib.sha256(old).hexdigest(), "v2": hashlib.sha256(new).hexdigest()}
    template = tmp_path / "template"
    (tmp_path / "v1.cfpkg").write_bytes(old)
    make_updater(template, server, keys, Robot()).adopt(tmp_path / "v1.cfpkg")
    deploy = dataclasses.asdict(deploy_for(new, "v2"))

    def start(root: Path):
        p = forkserver.Process(
            target=ota_child.run_updater,
            args=(str(root), server.base_url, ROBOT_KEY, str(keys.public), deploy, PROBATION_STEPS),
        )
        p.start()
        return p

    try:
        warm = forkserver.Process(target=time.sleep, args=(0,))  # starts the forkserver
        warm.start()
        warm.join()
        root = tmp_path / "unkilled"
        shutil.copytree(template, root)
        p = start(root)
        p.join(20)
        assert p.exitcode == 0 and journal_state(root) == "committed"
        assert check_current(root, allowed, keys.trusted()) == "v2"

        rng = np.random.default_rng(14)
        hit: dict[str | None, int] = {}
        for i in range(KILLS):
            root = tmp_path / f"kill-{i}"
            shutil.copytree(template, root)
            p = start(root)
            # the kill's target: the phases in turn, then a random few ms into it
            aim = ORDER.index(TARGETS[i % len(TARGETS)])
            while p.is_alive() and progress(journal_state(root)) < aim:
                time.sleep(0.0005)
            time.sleep(rng.uniform(0, 0.004))
            p.kill()
            p.join()
            state = journal_state(root)
            hit[state] = hit.get(state, 0) + 1
            check_current(root, allowed, keys.trusted())
            p = start(root)
            p.join(20)
            assert p.exitcode == 0, f"restart after a kill in {state} did not end"
            final = journal_state(root)
            version = check_current(root, allowed, keys.trusted())
            # what a kill left half-written was removed, never read: the store holds only
            # whole versions and the pointer
            assert not list((root / "models").rglob(".tmp-*")), state
            assert {p.name for p in (root / "models").iterdir()} <= {"current", "v1", "v2"}
            # the last report (a report log line cut by a kill may precede it)
            reports = [json.loads((root / "reports.jsonl").read_text().splitlines()[-1])]
            assert reports[-1]["state"] == final  # reported, not only journalled
            if state in ("activating", "probation"):
                assert (final, version) == ("rolled_back", "v1"), state
                assert reports[-1]["detail"] == "rebooted before commit"
            elif state == "committed":
                assert version == "v2"
            else:
                assert (final, version) == ("committed", "v2"), (state, reports)
        # the kills landed in every phase
        phases = {
            "download": {None, "offered", "downloading"},
            "verify and stage": {"downloaded", "verifying", "staged", "self_test", "shadow"},
            "activate": {"activating", "probation"},
        }
        print(f"kills landed in {hit}")
        for phase, states in phases.items():
            assert sum(hit.get(s, 0) for s in states) >= 1, (phase, hit)
    finally:
        server.close()


def test_a_restart_mid_download_resumes_with_range(tmp_path) -> None:
    """In one process: the link drops and the process stops mid-download; the next start
    asks only for the rest."""
    keys = keypair(tmp_path / "keys")
    old, new = make_package(keys.private, "v1"), make_package(keys.private, "v2")
    server = PackageServer({"/api/v1/models/v2/download": new}, ServerMode(drop_after_bytes=2000))
    try:
        (tmp_path / "v1.cfpkg").write_bytes(old)
        robot = Robot()
        u = make_updater(tmp_path / "r", server, keys, robot, download_attempts=1)
        u.adopt(tmp_path / "v1.cfpkg")
        u.offer(deploy_for(new, "v2"))
        while u.state != "failed":
            u.step()
            u.wait_worker(0.05)
        assert (
            "link dropped at byte 2000" in u.record.detail
            or "ended at byte 2000" in u.record.detail
        )
        u.close()
        # a new process whose journal was left mid-download, as after a kill
        record = json.loads((tmp_path / "r" / "journal.json").read_text())
        record.update(state="downloading", detail="")
        (tmp_path / "r" / "journal.json").write_text(json.dumps(record))
        u2: Updater = make_updater(tmp_path / "r", server, keys, Robot())
        while u2.busy:
            u2.step()
            u2.wait_worker(0.05)
        assert u2.state == "committed"
        assert server.requests[-1].headers["range"] == "bytes=2000-"
        assert u2.store.current().version == "v2"
    finally:
        server.close()
