// @ts-check
// "12 s ago": how old a live value is, re-rendered every second.
import { html, useEffect, useState } from "../lib/preact.js";

const FRESH_S = 3; // younger than this a live value shows no age (status comes at 1 Hz: older than a few of them is worth saying)
const STALE_S = 10; // older than this it is marked (app/config.py stale_after_s: 10 s)

/** @param {number} s seconds */
export function formatAge(s) {
  if (s < 60) return `${Math.max(0, Math.round(s))} s ago`;
  if (s < 3600) return `${Math.floor(s / 60)} min ago`;
  if (s < 86400) return `${Math.floor(s / 3600)} h ago`;
  return `${Math.floor(s / 86400)} d ago`;
}

/** Re-render the caller every `ms`. */
export function useTick(ms = 1000) {
  const [now, setNow] = useState(Date.now());
  useEffect(() => {
    const t = setInterval(() => setNow(Date.now()), ms);
    return () => clearInterval(t);
  }, [ms]);
  return now;
}

/**
 * The age of a value measured at `ms` (browser clock) or `utc` (an ISO time).
 * @param {{ms?: number | null, utc?: string | null, prefix?: string, always?: boolean,
 *   never?: string, live?: boolean}} props  live=false: a time, not a live value's age (never
 *   marked stale)
 */
export function Age({ ms, utc, prefix = "", always = false, never = "never", live = true }) {
  const now = useTick();
  const t = ms ?? (utc ? Date.parse(utc) : null);
  if (t === null || t === undefined || Number.isNaN(t)) {
    return html`<span class="age">${never}</span>`;
  }
  const s = (now - t) / 1000;
  if (!always && s < FRESH_S) return null;
  const stale = live && s >= STALE_S;
  return html`<span class=${"age" + (stale ? " stale" : "")} title=${new Date(t).toLocaleString()}
    >${prefix}${formatAge(s)}</span
  >`;
}
