// @ts-check
// Help requests: each robot that stopped and asks, with its reason, its last camera frame
// (the screen watches the robot's camera while the request is shown), how long it has
// waited, and the answers it accepts with a note. An answer is logged by the server as an
// intervention and in the audit log; the screen then shows the answer_help command's life
// (sent → received → done) from the commands stream, never success it has not seen.

import { ApiError, get, getAll, post } from "../lib/api.js";
import { html, useEffect, useState } from "../lib/preact.js";
import { putCamera, putHelp, useStore } from "../lib/store.js";
import { onCatchUp } from "../lib/stream.js";
import { formatAge, useTick } from "../components/age.js";
import { GatedButton } from "../components/gated.js";
import { Link } from "../components/nav.js";

// cropfollow/messages.py HelpAnswer → what the person taps (docs/app.md, Screens)
export const ANSWER_TEXT = {
  resume: "Moved it back into the lane: resume",
  skip_row: "Skip the rest of the row",
  stop_run: "Stop the run",
};
const COMMAND_STEPS = ["sent", "received", "done"];
const FAILED = new Set(["failed", "rejected", "cancelled"]);
const RECENT_ANSWERED = 10;
const WATCH_RETRY_MS = 10_000; // a refused camera watch is asked again this often // answered or ended requests listed under the open ones

/** Watch a robot's camera while mounted and its link is up: renews the lease, keeps the
 * frame ticket. (A robot whose link is down cannot send previews: it is not asked.) */
function useCameraWatch(robotId, linked) {
  const [watch, setWatch] = useState(/** @type {any} */ (null));
  const [error, setError] = useState("");
  useEffect(() => {
    if (!linked) return;
    let live = true;
    /** @type {ReturnType<typeof setTimeout> | undefined} */
    let timer;
    const renew = async () => {
      try {
        const w = await post(`/robots/${robotId}/camera/watch`);
        if (!live) return;
        setWatch(w);
        setError("");
        if (w.latest) putCamera(w.latest);
        timer = setTimeout(renew, Math.max(1, w.renew_after_s) * 1000);
      } catch (err) {
        if (!live) return;
        setError(err instanceof Error ? err.message : String(err));
        // 409: not linked now (heard through a backlog, say); it may link again soon
        timer = setTimeout(renew, WATCH_RETRY_MS);
      }
    };
    renew();
    return () => {
      live = false;
      clearTimeout(timer);
    };
  }, [robotId, linked]);
  return { watch, error: linked ? error : "the robot's link is down: no camera frame" };
}

function CameraFrame({ robotId }) {
  const linked = useStore((s) => !!s.robots.get(robotId)?.connected);
  const { watch, error } = useCameraWatch(robotId, linked);
  const frame = useStore((s) => s.camera.get(robotId));
  const now = useTick();
  const age = frame ? (now - Date.parse(frame.time_utc)) / 1000 : null;
  return html`<figure class="help-camera">
    <div class="camera">
      ${frame && watch
        ? html`<img data-testid="help-frame" alt="the robot's last camera frame"
            src=${`${frame.url}?ticket=${encodeURIComponent(watch.ticket)}`} />`
        : html`<div class="none">${error || "waiting for the robot's camera…"}</div>`}
    </div>
    <figcaption class="muted">
      ${frame ? `camera frame ${formatAge(Math.max(0, age ?? 0))}` : "no frame yet"}
      ${frame && error ? html` · <span class="bad">${error}</span>` : ""}
    </figcaption>
  </figure>`;
}

/** The answer's command: sent → received → done, or failed with the robot's reason. */
function CommandLife({ commandId }) {
  const cmd = useStore((s) => s.commands.get(commandId));
  const st = cmd?.state ?? "queued";
  const reached = st === "queued" ? 0 : COMMAND_STEPS.indexOf(st);
  return html`<div class="command-life" data-testid="answer-command" data-state=${st}>
    <strong>Answer sent to the robot:</strong>
    <ol class="steps">
      ${COMMAND_STEPS.map(
        (s, i) => html`<li class=${i <= reached && !FAILED.has(st) ? "on" : ""}>${s}</li>`,
      )}
    </ol>
    ${st === "queued" && html`<span class="muted"> waiting for the robot's link</span>`}
    ${FAILED.has(st) && html`<span class="bad"> ${st}: ${cmd?.detail || "no reason given"}</span>`}
  </div>`;
}

function HelpCard({ h }) {
  const robot = useStore((s) => s.robots.get(h.robot_id));
  const now = useTick();
  const [note, setNote] = useState("");
  const [sending, setSending] = useState(/** @type {string | null} */ (null));
  const [failed, setFailed] = useState(/** @type {{answer: string, message: string} | null} */ (null));
  const waited = h.waited_s + (h.state === "open" ? (now - (h.seen_ms ?? now)) / 1000 : 0);
  const answer = async (a) => {
    setSending(a);
    setFailed(null);
    try {
      putHelp(await post(`/help-requests/${h.id}/answer`, { answer: a, note }));
    } catch (err) {
      const message = err instanceof ApiError && err.notSent
        ? "not sent: no answer from the fleet server"
        : `not sent: ${err instanceof Error ? err.message : err}`;
      setFailed({ answer: a, message });
    } finally {
      setSending(null);
    }
  };
  return html`<article class="panel help-card" data-testid="help-card" data-id=${h.id}
    data-state=${h.state}>
    <div class="help-head">
      <h2><${Link} href=${`/robots/${h.robot_id}`}>${h.robot_name}</${Link}></h2>
      <span class=${"state " + (h.state === "open" ? "help" : "idle")}>${h.state}</span>
      <span class="waited" data-testid="waited">
        ${h.state === "open" ? "waiting " : "waited "}${formatAge(waited).replace(" ago", "")}
      </span>
      ${robot && !robot.connected && html`<span class="bad">link down</span>`}
    </div>
    <div class="help-body">
      ${h.state === "open" && html`<${CameraFrame} robotId=${h.robot_id} />`}
      <div class="help-detail">
        <p class="reason-text" data-testid="help-reason">${h.reason}</p>
        <dl class="summary">
          <dt>Cause</dt><dd>${h.cause.replace(/_/g, " ")}</dd>
          <dt>Where</dt><dd>${h.distance_along_row_m.toFixed(1)} m along the row</dd>
          <dt>Run</dt><dd><code>${h.run_id.slice(0, 8)}</code></dd>
        </dl>
        ${h.state === "open"
          ? html`<label for=${`note-${h.id}`}>Note (what you did or saw)</label>
              <textarea id=${`note-${h.id}`} data-testid="help-note" value=${note}
                onInput=${(e) => setNote(e.currentTarget.value)}></textarea>
              <div class="buttons help-answers">
                ${h.accepts.map(
                  (a) => html`<${GatedButton} role="agronomist" what="answer help requests"
                    class=${a === "resume" ? "primary" : a === "stop_run" ? "danger" : ""}
                    testid=${`answer-${a}`} busy=${sending !== null}
                    onClick=${() => answer(a)}>${sending === a ? "Sending…" : ANSWER_TEXT[a] ?? a}</${GatedButton}>`,
                )}
              </div>
              ${failed &&
              html`<p class="notice error" data-testid="answer-not-sent">${failed.message}
                <button type="button" class="btn small" onClick=${() => answer(failed.answer)}>
                  Retry</button></p>`}`
          : html`<p data-testid="help-answered">
              ${h.state === "answered"
                ? html`<strong>${ANSWER_TEXT[h.answer] ?? h.answer}</strong> — ${h.answered_by}`
                : html`<strong>Ended unanswered</strong>`}
              ${h.note && html`<br /><span class="muted">“${h.note}”</span>`}
            </p>`}
        ${h.command_id && html`<${CommandLife} commandId=${h.command_id} />`}
      </div>
    </div>
  </article>`;
}

export default function Help() {
  const [error, setError] = useState("");
  const [loaded, setLoaded] = useState(false);
  const open = useStore((s) =>
    [...s.help.values()].filter((h) => h.state === "open").sort((a, b) => (a.asked_utc < b.asked_utc ? -1 : 1)),
  );
  const recent = useStore((s) =>
    [...s.help.values()]
      .filter((h) => h.state !== "open")
      .sort((a, b) => ((a.answered_utc ?? a.ended_utc ?? "") < (b.answered_utc ?? b.ended_utc ?? "") ? 1 : -1))
      .slice(0, RECENT_ANSWERED),
  );
  useEffect(() => {
    const load = () =>
      Promise.all([
        getAll("/help-requests", { state: "open" }),
        get("/help-requests", { limit: RECENT_ANSWERED }).then((p) => p.items).catch(() => []),
      ])
        .then(([openItems, latest]) => {
          for (const h of [...latest, ...openItems]) putHelp(h);
          setError("");
          setLoaded(true);
        })
        .catch((e) => setError(e.message));
    load();
    return onCatchUp(load); // events missed while the stream was down are not replayed
  }, []);
  return html`<main class="page help-page">
    <h1>Help requests</h1>
    ${error && html`<p class="notice error">${error}</p>`}
    ${open.length === 0 && loaded &&
    html`<p class="panel ok" data-testid="no-help">No robot is waiting for help.</p>`}
    ${open.map((h) => html`<${HelpCard} key=${h.id} h=${h} />`)}
    ${recent.length > 0 && html`<h2>Answered recently</h2>`}
    ${recent.map((h) => html`<${HelpCard} key=${h.id} h=${h} />`)}
  </main>`;
}
