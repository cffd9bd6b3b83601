// @ts-check
// The e-stop: a large button fixed on every screen (never scrolled away), no confirmation.
// One tap sends POST /robots/{id}/estop for each target robot and the button shows each
// command's life from the commands stream: sent → received by the robot → done. A robot
// whose link is down is said so at once, with the physical stop to use instead; nothing is
// shown as done before the robot has said so.

import { ApiError, post } from "../lib/api.js";
import { html, useState } from "../lib/preact.js";
import { putCommand, state, useStore } from "../lib/store.js";
import { roleReason } from "./gated.js";

/**
 * @typedef {object} Attempt  one robot's e-stop from this tab
 * @property {number} robot_id
 * @property {"sending" | "not_sent" | "issued"} phase
 * @property {string} [command_id]
 * @property {string} [error]
 * @property {boolean} link_down  the robot's link was down when the person tapped
 */

// command states (app/schemas/robots.py CommandState) → the step shown
const STEP = {
  queued: "sent",
  sent: "sent",
  received: "received",
  done: "done",
  failed: "failed",
  rejected: "failed",
  cancelled: "failed",
};

/** @param {number} robotId @returns {Promise<Attempt>} */
async function sendEstop(robotId) {
  const robot = state.robots.get(robotId);
  const linkDown = !robot || !robot.connected;
  try {
    const cmd = await post(`/robots/${robotId}/estop`);
    putCommand(cmd); // the stream may have told of it already: the newer state stays
    return { robot_id: robotId, phase: "issued", command_id: cmd.id, link_down: linkDown };
  } catch (err) {
    // no answer, or the server refused it (its reason is shown): either way not sent
    const msg = err instanceof ApiError && err.notSent ? "no answer from the server" : String(
      err instanceof Error ? err.message : err,
    );
    return { robot_id: robotId, phase: "not_sent", error: msg, link_down: linkDown };
  }
}

/** One robot's line under the button. @param {{a: Attempt, onRetry: () => void}} props */
function AttemptLine({ a, onRetry }) {
  const robot = useStore((s) => s.robots.get(a.robot_id));
  const cmd = useStore((s) => (a.command_id ? s.commands.get(a.command_id) : null));
  const name = robot?.name ?? `robot ${a.robot_id}`;
  const linkDown = a.link_down || (robot && !robot.connected);
  if (a.phase === "sending") {
    return html`<li class="estop-line sending" data-state="sending">${name}: sending…</li>`;
  }
  if (a.phase === "not_sent") {
    return html`<li class="estop-line not-sent" data-state="not_sent">
      <strong>${name}: NOT SENT</strong> (${a.error})
      <button type="button" class="btn small" onClick=${onRetry}>Retry</button>
      <div class="physical">Use the robot's physical stop button now.</div>
    </li>`;
  }
  const step = cmd ? STEP[cmd.state] ?? "sent" : "sent";
  const steps = ["sent", "received", "done"];
  const reached = steps.indexOf(step);
  return html`<li class=${"estop-line step-" + step} data-state=${step} data-testid="estop-line">
    <strong>${name}</strong>
    ${step === "failed"
      ? html`<span class="bad">${cmd.state}: ${cmd.detail || "no reason given"}</span>`
      : html`<ol class="steps">
          ${steps.map(
            (s, i) =>
              html`<li class=${i <= reached ? "on" : ""}>
                ${s === "received" ? "received by robot" : s}
              </li>`,
          )}
        </ol>`}
    ${linkDown &&
    step !== "done" &&
    html`<div class="physical" data-testid="link-down">
      ${name}'s link is down: the stop is queued until it reconnects. Use the robot's
      physical stop button now.
    </div>`}
  </li>`;
}

/**
 * @param {{robotIds: number[], label?: string}} props  the robots this button stops
 */
export function EStopButton({ robotIds, label }) {
  const [attempts, setAttempts] = useState(/** @type {Attempt[]} */ ([]));
  const reason = roleReason("agronomist", "send an e-stop");
  const many = robotIds.length !== 1;
  const text = label ?? (many ? "STOP ALL" : "E-STOP");

  async function fire(ids) {
    // every robot at once: a stop must not wait for another robot's answer
    /** @type {Attempt[]} */
    const pending = ids.map((id) => ({ robot_id: id, phase: "sending", link_down: false }));
    const others = (/** @type {Attempt[]} */ list) => list.filter((a) => !ids.includes(a.robot_id));
    setAttempts((old) => [...others(old), ...pending]);
    const results = await Promise.all(ids.map(sendEstop));
    setAttempts((old) => [...others(old), ...results]);
  }

  return html`<div class="estop-dock" data-testid="estop-dock">
    <div class="estop-status" aria-live="assertive">
      ${robotIds.length === 0 && html`<span class="muted">no robots to stop</span>`}
      ${reason && html`<span class="reason">${reason}</span>`}
      ${attempts.length > 0 &&
      html`<ul class="estop-lines">
        ${attempts.map(
          (a) => html`<${AttemptLine} key=${a.robot_id} a=${a} onRetry=${() => fire([a.robot_id])} />`,
        )}
      </ul>`}
    </div>
    <button
      type="button"
      class="estop"
      data-testid="estop"
      disabled=${!!reason || robotIds.length === 0}
      title=${reason}
      onClick=${() => fire(robotIds)}
    >
      ${text}
    </button>
  </div>`;
}
