// @ts-check
// "reconnecting… last update 9 s ago" whenever the tab's live stream is down.
import { html } from "../lib/preact.js";
import { useStore } from "../lib/store.js";
import { formatAge, useTick } from "./age.js";

const SHOW_AFTER_MS = 1500; // a reconnect quicker than this is not worth alarming anyone

export function StreamBanner() {
  const stream = useStore((s) => s.stream);
  const now = useTick();
  if (stream.state === "open") return null;
  if (stream.state === "connecting" && stream.last_event_ms === null) return null;
  if (now - stream.since_ms < SHOW_AFTER_MS) return null;
  const last = stream.last_event_ms;
  return html`<div class="stream-banner" role="status" aria-live="polite" data-testid="stream-banner">
    <strong>Reconnecting…</strong>
    <span>last update ${last ? formatAge((now - last) / 1000) : "never"}</span>
    <span class="muted">live values below may be out of date</span>
  </div>`;
}
