"""The updater's state machine (DESIGN.md, "Model packages and OTA"; docs/ota.md).

``Updater.step()`` is called by the agent's loop; it never blocks: downloading, verifying,
staging and the self-test run on one worker thread the updater owns, and ``step()`` picks
up their results. Every change of state is journalled before it is reported, so a process
killed anywhere resumes: a download continues with Range, a verify or a stage is done again
from the file, and a robot rebooted after activation but before commit comes back on the
previous model (``rolled_back``, "rebooted before commit").
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import httpx
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

from cropfollow.modelpack import Package, PackageError, open_package, sha256_hex
from robot_agent.ota_types import FINAL_STATES, Verdict
from robot_agent.updater.download import DownloadCancelledError, Fetch, download
from robot_agent.updater.journal import Deploy, Journal, Record, utc_now
from robot_agent.updater.selftest import run_self_test
from robot_agent.updater.store import ModelRef, Store, StoreError, file_sha256, is_disk_full
from robot_agent.updater.verify import Verified, order_refusal, verify_package

REBOOTED = "rebooted before commit"
REMEMBERED_VERSIONS = 100  # replaced and rolled-back versions the journal keeps, newest last


class Check(Protocol):
    """The shadow check or the probation watch, fed by the agent on live frames."""

    def verdict(self) -> Verdict: ...


@dataclass(frozen=True)
class Candidate:
    """A verified, stored model: what the shadow check runs and what ``on_activate`` loads."""

    ref: ModelRef
    path: Path
    package: Package


@dataclass(frozen=True)
class UpdateReport:
    """One state change of one deploy, for the link to send (``report``)."""

    version: str
    sha256: str
    rollout_id: int | None
    generation: int | None
    state: str
    detail: str
    bytes_done: int
    bytes_total: int
    previous_version: str | None = None  # the model active when the deploy began
    rollback: bool = False
    command_id: str | None = None


@dataclass(frozen=True)
class UpdaterConfig:
    keep_extra: int = 2  # stored versions kept beyond the active and the previous one
    download_attempts: int = 5  # tries that could help (link dropped, 5xx) before failed
    retry_backoff_s: float = 0.5  # doubled each try, at most 10 s
    progress_every_s: float = 1.0  # how often a download's progress is journalled and reported
    timeout_s: float = 10.0  # connect and per-read timeout of a download


@dataclass
class _Job:
    kind: str  # "download" | "verify" | "self_test"
    deploy: Deploy
    thread: threading.Thread
    cancel: threading.Event = field(default_factory=threading.Event)
    result: object = None
    error: BaseException | None = None
    bytes_done: int = 0


class Updater:
    """The robot's model updater (module docstring; the constructor's callbacks are how the
    agent wires it: ``report`` to the link, ``run_active`` and ``can_activate`` from the
    robot's state, ``start_shadow`` / ``start_probation`` to the checks it feeds on live
    frames, ``on_activate`` to swap the perception)."""

    def __init__(
        self,
        root: Path,
        *,
        base_url: str,
        robot_key: str,
        trusted_keys: list[Ed25519PublicKey],
        report: Callable[[UpdateReport], None],
        run_active: Callable[[], bool],
        can_activate: Callable[[], bool],
        start_shadow: Callable[[Candidate], Check],
        start_probation: Callable[[Candidate], Check],
        on_activate: Callable[[Candidate], None],
        config: UpdaterConfig | None = None,
        transport: httpx.BaseTransport | None = None,
    ) -> None:
        self.root = root
        root.mkdir(parents=True, exist_ok=True)
        self.store = Store(root)
        self.journal = Journal(root)
        self.config = config or UpdaterConfig()
        self._base_url = base_url
        self._robot_key = robot_key
        self._trusted = trusted_keys
        self._report_fn = report
        self._run_active = run_active
        self._can_activate = can_activate
        self._start_shadow = start_shadow
        self._start_probation = start_probation
        self._on_activate = on_activate
        self._transport = transport
        self._lock = threading.RLock()
        self._offers: list[Deploy] = []
        self._job: _Job | None = None
        self._verified: Verified | None = None
        self._candidate: Candidate | None = None
        self._check: Check | None = None
        self._abort: str | None = None
        self._shadow_passed = ""
        self._last_progress_s = 0.0
        self._outbox: list[UpdateReport] = []
        self._client: httpx.Client | None = None
        self.record = self.journal.load()
        self._recover()

    # -- the agent's verbs -----------------------------------------------------------------

    def offer(self, deploy: Deploy) -> None:
        """A deploy command arrived (any thread); ``step()`` takes it up."""
        with self._lock:
            self._offers.append(deploy)

    def offered_report(self, deploy: Deploy) -> UpdateReport | None:
        """The ``offered`` report of a deploy just ``offer``-ed, for the link to send before
        the command's ack (``FleetUpdater.offer``); None when the updater already holds this
        deploy (a command delivered twice: ``step`` reports where it stands). ``step``'s own
        ``offered`` follows with the same fields, which the server keeps once."""
        with self._lock:
            cur = self.record.deploy
            if cur is not None and cur.same_deploy(deploy):
                return None
        # the record ``_accept`` will make of it, reported as ``_set`` reports it
        return self._as_report(
            Record(deploy=deploy, state="offered", previous=self.store.current())
        )

    def step(self) -> str | None:
        """Take at most one transition, without blocking; the state (None: no deploy yet).
        The agent calls it from its loop (every frame or so); a test steps it one state at a
        time."""
        with self._lock:
            offers, self._offers = self._offers, []
            for d in offers:
                self._accept(d)
            self._advance_once()
            outbox, self._outbox = self._outbox, []
        for r in outbox:
            self._report_fn(r)
        return self.record.state

    def rereport(self) -> None:
        """Send the current deploy's state again (after the link reconnects)."""
        with self._lock:
            r = self._as_report(self.record)
        if r is not None:
            self._report_fn(r)

    def abort_activation(self, reason: str) -> bool:
        """An e-stop (or anything that makes the robot busy) during activation: the active
        model stays; the candidate waits until the robot is idle again. True if there was an
        activation to abort. Takes no lock, so the e-stop's thread never waits on ``step()``."""
        if self.record.state != "activating":
            return False
        self._abort = reason
        return True

    def active(self) -> Candidate | None:
        """The model ``current`` points at, checked by sha256 and opened (None: none yet)."""
        ref = self.store.current()
        return None if ref is None else self._open_stored(ref)

    def adopt(self, package_path: Path) -> ModelRef:
        """Store a package the robot was set up with and make it current if none is (the
        first model, or tests' starting point); verified as a download would be."""
        data = package_path.read_bytes()
        package = open_package(data, self._trusted)
        ref = ModelRef(package.manifest.version, sha256_hex(data))
        verified = verify_package(
            package_path,
            Deploy(ref.version, ref.sha256, len(data), f"/adopted/{ref.version}"),
            self._trusted,
        )
        self.store.stage(ref, package_path, verified.manifest_json)
        if self.store.current() is None:
            self.store.set_current(ref, None)
        return ref

    def close(self) -> None:
        """Stop the worker (a download stops within one chunk; it resumes at the next start)
        and close the HTTP client."""
        job = self._job
        if job is not None:
            job.cancel.set()
            job.thread.join()
        if self._client is not None:
            self._client.close()
            self._client = None

    def wait_worker(self, timeout_s: float = 30.0) -> None:
        """Block until the worker's job ends (tests and scripts that drive ``step()``)."""
        job = self._job
        if job is not None:
            job.thread.join(timeout_s)

    @property
    def journal_problem(self) -> str:
        """Why the journal was unreadable at start ('' if it was fine): the updater started
        afresh on the active model; the agent logs this (there is no deploy to report it for)."""
        return self.journal.recovered_from

    @property
    def state(self) -> str | None:
        return self.record.state

    @property
    def busy(self) -> bool:
        """A deploy is in progress (not final)."""
        return self.record.state is not None and self.record.state not in FINAL_STATES

    # -- journal and reports ----------------------------------------------------------------

    def _set(self, state: str, detail: str = "", **changes: object) -> None:
        self.record = self.record.with_(state=state, detail=detail, **changes)
        try:
            self.journal.save(self.record)
        except OSError as exc:
            # a full disk must not stop the report; a restart redoes the step the journal
            # last holds, which is safe for every state (docs/ota.md, "Restarts")
            self.record = self.record.with_(detail=f"{detail} (journal not written: {exc})")
        r = self._as_report(self.record)
        if r is not None:
            self._outbox.append(r)

    def _as_report(self, rec: Record) -> UpdateReport | None:
        d = rec.deploy
        if d is None or rec.state is None:
            return None
        in_download = rec.state in ("offered", "deferred", "downloading", "failed", "cancelled")
        done = rec.bytes_done if in_download else d.bytes
        return UpdateReport(
            d.version,
            d.sha256,
            d.rollout_id,
            d.generation,
            rec.state,
            rec.detail,
            done,
            d.bytes,
            previous_version=None if rec.previous is None else rec.previous.version,
            rollback=d.rollback,
            command_id=d.command_id,
        )

    def _report_other(self, d: Deploy, state: str, detail: str) -> None:
        self._outbox.append(
            UpdateReport(
                d.version,
                d.sha256,
                d.rollout_id,
                d.generation,
                state,
                detail,
                0,
                d.bytes,
                rollback=d.rollback,
                command_id=d.command_id,
            )
        )

    # -- restart -------------------------------------------------------------------------------

    def _recover(self) -> None:
        rec = self.record
        if rec.deploy is None or rec.state is None or rec.state in FINAL_STATES:
            return
        if rec.state in ("activating", "probation"):
            # not marked as rolled back: a reboot is not the model's fault, and the rollout
            # may deploy it again
            self._restore_previous()
            self._set("rolled_back", REBOOTED)
            return
        if rec.state in ("downloaded", "verifying", "staged", "self_test", "shadow"):
            self._set("downloaded", f"re-verifying after a restart in {rec.state}")

    def _restore_previous(self) -> None:
        prev = self.record.previous
        cur = self.store.current()
        if prev is not None and cur != prev:
            self.store.set_current(prev, None)

    # -- deploys arriving ------------------------------------------------------------------------

    def _accept(self, d: Deploy) -> None:
        rec = self.record
        cur = rec.deploy
        if cur is not None and cur.same_deploy(d):
            r = self._as_report(rec)  # delivered twice: one deploy; say where it stands
            if r is not None:
                self._outbox.append(r)
            return
        # a deploy without a generation (an older server) is ordered by arrival: newest
        generation = rec.max_generation + 1 if d.generation is None else d.generation
        if generation <= rec.max_generation:
            newest = f"{cur.version} (generation {cur.generation})" if cur else "a newer deploy"
            self._report_other(
                d, "cancelled", f"generation {d.generation} is not newer than {newest}; ignored"
            )
            return
        if cur is not None and rec.state not in FINAL_STATES:
            if cur.same_package(d):  # the same package re-issued by a newer rollout: carry on
                self.record = rec.with_(deploy=d, max_generation=generation)
                self.journal.save(self.record)
                self._outbox.append(self._as_report(self.record))  # type: ignore[arg-type]
                return
            self._cancel_in_progress(f"superseded by {d.version} (generation {d.generation})")
        active = self.store.current()
        self.record = Record(
            deploy=d,
            previous=active,
            max_generation=generation,
            replaced=self.record.replaced[-REMEMBERED_VERSIONS:],
            rolled_back=self.record.rolled_back[-REMEMBERED_VERSIONS:],
            started_utc=utc_now(),
        )
        if active is not None and active == d.ref:
            self._set("committed", f"{d.version} is already the active model")
            return
        stored = self.store.package_path(d.version)
        if stored.is_file() and not self.store.holds(d.ref):
            self._set(
                "failed",
                f"version {d.version} is stored here with another sha256; a version is "
                "immutable: publish the changed package under a new version",
            )
            return
        refusal = order_refusal(d, active, self.record)
        if refusal is not None:
            self._set("failed", refusal)
            return
        self._set("offered")

    def _cancel_in_progress(self, why: str) -> None:
        job = self._job
        if job is not None:
            job.cancel.set()
            job.thread.join()  # a download stops within one chunk; a verify takes < 1 s
            self._job = None
        detail = why
        if self.record.state in ("activating", "probation"):
            self._restore_previous_and_notify()
            detail += "; the previous model is active again"
        self._drop_candidate()
        self._set("cancelled", detail)

    def _drop_candidate(self) -> None:
        self._verified = self._candidate = self._check = None
        self._abort = None
        self._shadow_passed = ""

    # -- the machine --------------------------------------------------------------------------

    def _advance_once(self) -> None:
        rec = self.record
        d, state = rec.deploy, rec.state
        if d is None or state is None or state in FINAL_STATES:
            return
        job = self._job
        if job is not None and job.thread.is_alive():
            if job.kind == "download":
                self._download_progress(job)
            return
        if job is not None:
            self._job = None
            self._finish(job)
            return
        if state in ("offered", "deferred"):
            if self._run_active():
                if state != "deferred":
                    self._set("deferred", "a run is active: the download waits for it to end")
                return
            if self.store.holds(d.ref):  # kept from before (a rollback target, a retry)
                self._set("downloaded", f"models/{d.version}/ already holds it", bytes_done=d.bytes)
                return
            self._set("downloading", "", bytes_done=self._staging_bytes(d))
            self._start("download", d, self._download_job)
        elif state == "downloading":
            self._start("download", d, self._download_job)  # resumed after a restart
        elif state == "downloaded":
            self._set("verifying")
            self._start("verify", d, self._verify_job)
        elif state == "staged":
            self._set("self_test")
            self._start("self_test", d, self._self_test_job)
        elif state == "shadow":
            self._shadow_step()
        elif state == "activating":
            self._activate_step()
        elif state == "probation":
            self._probation_step()

    def _start(self, kind: str, d: Deploy, target: Callable[[_Job], object]) -> None:
        job = _Job(kind, d, threading.Thread(target=lambda: None))

        def run() -> None:
            try:
                job.result = target(job)
            except BaseException as exc:  # handed to step(), which reports it
                job.error = exc

        job.thread = threading.Thread(target=run, name=f"updater-{kind}", daemon=True)
        self._job = job
        job.thread.start()

    def _finish(self, job: _Job) -> None:
        err = job.error
        if job.kind == "download":
            if err is None:
                self.store.remove_staging(keep=self._staging(job.deploy))
                self._set(
                    "downloaded", "size and sha256 match the deploy", bytes_done=job.deploy.bytes
                )
            elif isinstance(err, DownloadCancelledError):
                pass  # _cancel_in_progress reports it
            elif is_disk_full(err):
                self._fail_disk_full("downloading", err)
            else:
                self._set("failed", f"download: {err}", bytes_done=job.bytes_done)
        elif job.kind == "verify":
            if err is None:
                assert isinstance(job.result, tuple)
                verified, candidate = job.result
                self._verified, self._candidate = verified, candidate
                self.store.remove_staging()
                self._set("staged", f"stored as models/{job.deploy.version}/")
            elif is_disk_full(err):
                self._fail_disk_full("staging", err)
            elif isinstance(err, (PackageError, StoreError, OSError)):
                self._set("failed", f"verify: {err}")
            else:
                self._set("failed", f"verify: {type(err).__name__}: {err}")
        elif job.kind == "self_test":
            if err is None:
                assert self._candidate is not None
                try:
                    self._check = self._start_shadow(self._candidate)
                except Exception as exc:  # the shadow check could not start: say why
                    self._set("failed", f"shadow: cannot start: {exc}")
                    return
                self._set("shadow", f"self-test passed: {job.result}")
            else:
                self._set("failed", f"self-test: {err}")

    def _fail_disk_full(self, doing: str, err: BaseException) -> None:
        # free what this deploy took; the active and previous models stay
        self.store.remove_staging()
        d = self.record.deploy
        pointer = self.store.pointer()
        kept = set() if pointer is None else {pointer.current, pointer.previous}
        if d is not None and d.version not in {r.version for r in kept if r is not None}:
            self.store.remove_version(d.version)
        self._drop_candidate()
        self._set("failed", f"disk full while {doing}: {err}; the active model is untouched")

    # -- jobs (worker thread) ----------------------------------------------------------------------

    def _staging(self, d: Deploy) -> Path:
        return self.store.staging_path(d.version, d.sha256)

    def _staging_bytes(self, d: Deploy) -> int:
        p = self._staging(d)
        return p.stat().st_size if p.exists() else 0

    def _download_job(self, job: _Job) -> object:
        d = job.deploy

        def on_etag(etag: str | None) -> None:
            # step() may hold the lock while it cancels this job and waits for it: give up
            # then rather than wait for ever
            while not self._lock.acquire(timeout=0.05):
                if job.cancel.is_set():
                    raise DownloadCancelledError("cancelled")
            try:
                if self.record.deploy == d:
                    self.record = self.record.with_(etag=etag, bytes_done=0)
                    self.journal.save(self.record)
            finally:
                self._lock.release()

        def progress(done: int, total: int) -> None:
            job.bytes_done = done

        if self._client is None:  # one client: a TLS one loads the CA bundle (~0.2 s)
            self._client = httpx.Client(
                base_url=self._base_url,
                timeout=httpx.Timeout(self.config.timeout_s),
                transport=self._transport,
                # plain http needs no CA bundle (redirects are not followed, so it stays http)
                verify=self._base_url.startswith("https:"),
            )
        return download(
            self._client,
            Fetch(d.url, self._staging(d), d.bytes, d.sha256, self._robot_key),
            self.record.etag,
            on_etag=on_etag,
            progress=progress,
            cancelled=job.cancel.is_set,
            attempts=self.config.download_attempts,
            backoff_s=self.config.retry_backoff_s,
        )

    def _verify_job(self, job: _Job) -> object:
        d = job.deploy
        stored = self.store.package_path(d.version)
        source = stored if self.store.holds(d.ref) else self._staging(d)
        verified = verify_package(source, d, self._trusted)
        path = self.store.stage(d.ref, source, verified.manifest_json)
        return verified, Candidate(d.ref, path, verified.package)

    def _self_test_job(self, job: _Job) -> object:
        v = self._verified
        assert v is not None
        d = job.deploy
        if v.package.manifest.test_vectors is None and d.rollback and self._steered_here(d):
            # a package from before test vectors (sim-0.2, shipped until sim-0.4) can still be
            # returned to: it steered this robot, which is the evidence its vectors would give
            return f"no test vectors; {d.version} steered this robot before, a rollback needs none"
        return run_self_test(v.package, v.session, v.one_row_session)

    def _steered_here(self, d: Deploy) -> bool:
        """Whether the deploy's package is the active or the previous model (by sha256)."""
        p = self.store.pointer()
        refs = [] if p is None else [p.current, p.previous]
        return any(r is not None and r.version == d.version and r.sha256 == d.sha256 for r in refs)

    def _download_progress(self, job: _Job) -> None:
        now = time.monotonic()
        if now - self._last_progress_s < self.config.progress_every_s:
            return
        self._last_progress_s = now
        if job.bytes_done != self.record.bytes_done:
            self._set("downloading", "", bytes_done=job.bytes_done)

    # -- shadow, activation, probation (agent's thread) -----------------------------------------

    def _shadow_step(self) -> None:
        if self._check is None:  # restarted in shadow: _recover re-verifies; never here
            self._set("downloaded", "re-verifying: the shadow check was lost")
            return
        if not self._shadow_passed:
            v = self._check.verdict()
            if v.state == "pending":
                return
            if v.state == "fail":
                self._drop_candidate()
                self._set("failed", f"shadow: {v.reason}")
                return
            self._shadow_passed = v.reason or "passed"
            self._set("shadow", f"passed: {self._shadow_passed}; activates when the robot is idle")
        if self._can_activate():
            self._abort = None
            self._set("activating", "", previous=self.store.current())

    def _activate_step(self) -> None:
        """Hand the candidate to the agent, then move ``current``: an abort (e-stop) that
        arrives while the agent loads it swaps the old model back, the pointer unmoved."""
        cand = self._candidate
        if cand is None:
            self._set("downloaded", "re-verifying: the candidate was lost")
            return
        why = self._abort or ("" if self._can_activate() else "the robot is no longer idle")
        if not why:
            try:
                self._on_activate(cand)
            except Exception as exc:  # the perception refused it: the old one stays
                self._drop_candidate()
                self._restore_previous_and_notify()
                self._set("failed", f"activation: the perception refused the model: {exc}")
                return
            why = self._abort or ("" if self._can_activate() else "the robot is no longer idle")
            if why:
                self._restore_previous_and_notify()
        if why:
            self._abort = None
            self._set(
                "shadow",
                f"activation aborted ({why}); the active model is untouched, "
                "it activates when the robot is idle again",
            )
            return
        self.store.set_current(cand.ref, self.record.previous)
        try:
            self._check = self._start_probation(cand)
        except Exception as exc:  # nothing may steer unwatched
            self._rollback(f"probation: cannot start: {exc}")
            return
        self._set("probation", "the new model steers; watched before commit")

    def _probation_step(self) -> None:
        if self._check is None:
            self._rollback(REBOOTED)
            return
        v = self._check.verdict()
        if v.state == "pending":
            return
        if v.state == "fail":
            self._rollback(f"probation: {v.reason}")
            return
        d = self.record.deploy
        assert d is not None
        prev = self.record.previous
        replaced = self.record.replaced
        if prev is not None and prev.version != d.version:
            replaced = (*[r for r in replaced if r != prev.version], prev.version)
        self._drop_candidate()
        self._set("committed", v.reason or "probation passed", replaced=replaced)
        self.store.collect_garbage({d.version}, self.config.keep_extra)

    def _restore_previous_and_notify(self) -> str:
        """Point back at the previous model and hand it to the agent; '' or why it failed."""
        self._restore_previous()
        prev = self.record.previous
        if prev is None:
            return ""
        try:
            cand = self._open_stored(prev)
            self._on_activate(cand)
            return ""
        except Exception as exc:  # reported with the rollback; the pointer is back regardless
            return f"; loading the previous model failed: {exc}"

    def _rollback(self, reason: str) -> None:
        d = self.record.deploy
        assert d is not None
        extra = self._restore_previous_and_notify()
        self._drop_candidate()
        prev = self.record.previous
        back = f"; back on {prev.version}" if prev else ""
        self._set(
            "rolled_back", reason + back + extra, rolled_back=(*self.record.rolled_back, d.version)
        )

    def _open_stored(self, ref: ModelRef) -> Candidate:
        path = self.store.package_path(ref.version)
        if not path.is_file() or file_sha256(path) != ref.sha256:
            raise StoreError(f"the stored {ref.version} does not hash to its sha256")
        return Candidate(ref, path, open_package(path, self._trusted))
