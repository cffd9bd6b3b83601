// @ts-check
// Sending an operator command (pause, resume, stop, reset_estop, …) and showing its life:
// sending → sent → received by the robot → done (from the commands stream), or NOT SENT
// with a retry button when the request never got through or was refused. Nothing is
// queued in the browser: a retry is the person's tap.

import { ApiError, post } from "../lib/api.js";
import { html, useState } from "../lib/preact.js";
import { putCommand, useStore } from "../lib/store.js";

const FINAL_OK = "done";
const FAILED = new Set(["failed", "rejected", "cancelled"]);

/**
 * @typedef {{key: number, label: string, path: string, body: any, phase: "sending" | "not_sent" | "issued",
 *   command_id?: string, error?: string}} Sent
 */

/** A list of this screen's commands and a `send` that adds to it. */
export function useCommands() {
  const [sent, setSent] = useState(/** @type {Sent[]} */ ([]));
  /**
   * @param {string} label what the person sees ("Pause")
   * @param {string} path e.g. /robots/3/commands
   * @param {any} body
   * @param {number} [key] to replace an earlier line (a retry)
   */
  async function send(label, path, body, key = Date.now() + Math.random()) {
    const line = { key, label, path, body, phase: /** @type {const} */ ("sending") };
    setSent((old) => [line, ...old.filter((s) => s.key !== key)].slice(0, 6));
    /** @type {Sent} */
    let done;
    try {
      const cmd = await post(path, body);
      putCommand(cmd);
      done = { ...line, phase: "issued", command_id: cmd.id };
    } catch (err) {
      const msg = err instanceof ApiError && err.notSent ? "no answer from the server" : err.message;
      done = { ...line, phase: "not_sent", error: msg };
    }
    setSent((old) => old.map((s) => (s.key === key ? done : s)));
  }
  return { sent, send };
}

/** @param {{s: Sent, onRetry: () => void}} props */
export function CommandLine({ s, onRetry }) {
  const cmd = useStore((st) => (s.command_id ? st.commands.get(s.command_id) : null));
  if (s.phase === "sending") return html`<li data-state="sending">${s.label}: sending…</li>`;
  if (s.phase === "not_sent") {
    return html`<li class="bad" data-state="not_sent" data-testid="command-not-sent">
      ${s.label}: NOT SENT (${s.error})
      <button type="button" class="btn small" onClick=${onRetry}>Retry</button>
    </li>`;
  }
  const state = cmd?.state ?? "queued";
  const word =
    state === "queued" || state === "sent"
      ? "sent"
      : state === "received"
        ? "received by the robot"
        : state;
  return html`<li data-state=${state} data-testid="command-line">
    ${s.label}:
    <strong class=${state === FINAL_OK ? "ok" : FAILED.has(state) ? "bad" : ""}>${word}</strong>
    ${FAILED.has(state) && cmd?.detail ? ` — ${cmd.detail}` : ""}
  </li>`;
}

/** @param {{sent: Sent[], send: (label: string, path: string, body: any, key?: number) => void}} props */
export function CommandLines({ sent, send }) {
  if (!sent.length) return null;
  return html`<ul class="command-lines" aria-live="polite">
    ${sent.map(
      (s) => html`<${CommandLine} key=${s.key} s=${s} onRetry=${() => send(s.label, s.path, s.body, s.key)} />`,
    )}
  </ul>`;
}
