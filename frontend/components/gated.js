// @ts-check
// Role-aware controls: a control the person may not use is shown disabled, with the
// reason, never hidden (docs/app.md, Roles). The server refuses it anyway; this only says so first.
import { can } from "../lib/api.js";
import { html } from "../lib/preact.js";

/** @typedef {import("../lib/api.js").Role} Role */

/** Why the person may not do what needs `role` ("" when they may). @param {Role} role */
export function roleReason(role, what = "do this") {
  if (can(role)) return "";
  return role === "admin" ? `only admins can ${what}` : `agronomists and admins can ${what}`;
}

/**
 * A button that needs `role`: disabled with the reason otherwise (also shown as text, since
 * a tablet has no hover for a title).
 * @param {{role: Role, what: string, onClick: () => unknown, children: any, class?: string,
 *   disabled?: boolean, busy?: boolean, testid?: string, quiet?: boolean}} props
 *   quiet: the reason only as the title, for a group of buttons that says it once
 */
export function GatedButton({ role, what, onClick, children, disabled, busy, testid, quiet, ...rest }) {
  const reason = roleReason(role, what);
  return html`<span class="gated">
    <button
      type="button"
      class=${"btn " + (rest.class || "")}
      disabled=${!!reason || disabled || busy}
      aria-disabled=${!!reason}
      title=${reason}
      data-testid=${testid}
      onClick=${onClick}
    >
      ${children}
    </button>
    ${reason && !quiet && html`<small class="reason" data-testid="reason">${reason}</small>`}
  </span>`;
}
