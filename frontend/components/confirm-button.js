// @ts-check
// A destructive action that is not a safety action (abort a rollout, disable a user): the
// first tap arms it, the second within a few seconds does it. E-stop never uses this.
import { html, useEffect, useState } from "../lib/preact.js";

const ARMED_MS = 4000;

/**
 * @param {{onConfirm: () => unknown, children: any, confirmText?: string,
 *   disabled?: boolean, reason?: string, class?: string}} props
 */
export function ConfirmButton({ onConfirm, children, confirmText, disabled, reason, ...rest }) {
  const [armed, setArmed] = useState(false);
  useEffect(() => {
    if (!armed) return;
    const t = setTimeout(() => setArmed(false), ARMED_MS);
    return () => clearTimeout(t);
  }, [armed]);
  const cls = "btn danger " + (rest.class || "") + (armed ? " armed" : "");
  return html`<button
    type="button"
    class=${cls}
    disabled=${disabled}
    title=${disabled ? reason : ""}
    onClick=${() => {
      if (!armed) return setArmed(true);
      setArmed(false);
      onConfirm();
    }}
  >
    ${armed ? confirmText || "Tap again to confirm" : children}
  </button>`;
}
