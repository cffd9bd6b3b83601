// @ts-check
// Client-side routes on the History API. The server answers any app path with index.html
// (app/frontend.py), so a reload or a shared link lands on the same screen.

import { useEffect, useState } from "./preact.js";

/**
 * The routes: a pattern (":name" is a parameter) → the module under views/ whose default
 * export is a Preact component taking {params, query}.
 * @type {[string, string][]}
 */
export const ROUTES = [
  ["/login", "login"],
  ["/", "fleet"],
  ["/start", "start"],
  ["/robots/:id", "robot"],
  ["/help", "help"],
  ["/dashboard", "dashboard"],
  ["/fields/:id", "field"],
  ["/models", "models"],
  ["/clips", "clips"],
  ["/clips/:sha256", "clip"],
  ["/admin", "admin"],
];

/**
 * @param {string} path
 * @returns {{view: string, params: Record<string, string>} | null}
 */
export function match(path) {
  const parts = path.replace(/\/+$/, "").split("/").slice(1);
  for (const [pattern, view] of ROUTES) {
    const want = pattern === "/" ? [] : pattern.split("/").slice(1);
    if (want.length !== parts.length) continue;
    /** @type {Record<string, string>} */
    const params = {};
    const ok = want.every((w, i) => {
      if (w.startsWith(":")) {
        params[w.slice(1)] = decodeURIComponent(parts[i]);
        return parts[i] !== "";
      }
      return w === parts[i];
    });
    if (ok) return { view, params };
  }
  return null;
}

/** Go to `href` inside the app (pushes history; `replace` to replace it). */
export function navigate(href, replace = false) {
  if (replace) history.replaceState(null, "", href);
  else history.pushState(null, "", href);
  dispatchEvent(new PopStateEvent("popstate"));
  window.scrollTo(0, 0);
}

/** The location now, re-rendering on every navigation. */
export function useLocation() {
  const read = () => ({ path: location.pathname, search: location.search });
  const [loc, setLoc] = useState(read);
  useEffect(() => {
    const on = () => setLoc(read());
    addEventListener("popstate", on);
    return () => removeEventListener("popstate", on);
  }, []);
  return loc;
}

/** A query string as a plain object. @param {string} search */
export function parseQuery(search) {
  return Object.fromEntries(new URLSearchParams(search));
}
