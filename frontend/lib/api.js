// @ts-check
// The one API client: base /api/v1, the bearer token kept for this tab (sessionStorage),
// errors turned into a sentence for the person, a 401 sends them to log in and back.
// Only idempotent GETs are retried; a command is never re-sent behind the person's back.

export const API_BASE = "/api/v1";
const SESSION_KEY = "cropfollow.session";
// GET retries on a network error or a 5xx/429: flaky field Wi-Fi drops single requests
const GET_ATTEMPTS = 3;
const GET_RETRY_MS = [400, 1200]; // waits between attempts
// A request with no answer by then has failed (a dead Wi-Fi link). Generous: a busy server
// on a 2-core box answers in seconds; a login waits for its turn at password hashing.
const TIMEOUT_MS = 20000;
const LOGIN_TIMEOUT_MS = 45000;

/** @typedef {"viewer" | "agronomist" | "admin"} Role (app/security.py: each may do what the ones before it may) */
/** @typedef {{token: string, role: Role, name: string, expires_utc: string}} Session */

/** An API or network failure, with a message fit to show the person. */
export class ApiError extends Error {
  /**
   * @param {string} message
   * @param {number} status HTTP status; 0 when the request never got an answer
   * @param {unknown} [body]
   */
  constructor(message, status, body) {
    super(message);
    this.name = "ApiError";
    this.status = status;
    this.body = body;
  }
  /** True when the request may not have reached the server (nothing was answered). */
  get notSent() {
    return this.status === 0;
  }
}

/** @returns {Session | null} */
export function session() {
  try {
    const raw = sessionStorage.getItem(SESSION_KEY);
    if (!raw) return null;
    const s = JSON.parse(raw);
    if (!s.token || Date.parse(s.expires_utc) <= Date.now()) return null;
    return s;
  } catch {
    return null;
  }
}

const listeners = new Set();
/** Call `fn` whenever the person logs in or out. @param {() => void} fn */
export function onSessionChange(fn) {
  listeners.add(fn);
  return () => listeners.delete(fn);
}
function changed() {
  for (const fn of listeners) fn();
}

/** @param {Session | null} s */
function setSession(s) {
  if (s) sessionStorage.setItem(SESSION_KEY, JSON.stringify(s));
  else sessionStorage.removeItem(SESSION_KEY);
  changed();
}

const ROLE_RANK = { viewer: 0, agronomist: 1, admin: 2 };
/** Whether the person logged in has at least `role`. @param {Role} role */
export function can(role) {
  const s = session();
  return !!s && (ROLE_RANK[s.role] ?? -1) >= ROLE_RANK[role];
}

/** The path (with query) of the page now, for ?next= */
function here() {
  return location.pathname + location.search;
}

/** Send the person to the login page, to come back to this page after. */
export function toLogin(reason = "") {
  setSession(null);
  const next = here();
  if (location.pathname === "/login") return;
  const q = new URLSearchParams({ next });
  if (reason) q.set("reason", reason);
  history.pushState(null, "", "/login?" + q);
  dispatchEvent(new PopStateEvent("popstate"));
}

/** A readable sentence out of FastAPI's error body (a string, or a 422's list). */
export function describeError(status, body) {
  const detail = body && typeof body === "object" && "detail" in body ? body.detail : body;
  if (typeof detail === "string" && detail) return detail;
  if (Array.isArray(detail)) {
    return detail
      .map((e) => {
        const where = (e.loc || []).filter((p) => p !== "body" && p !== "query").join(".");
        return where ? `${where}: ${e.msg}` : e.msg;
      })
      .join("; ");
  }
  if (status === 0) return "no answer from the fleet server (check the Wi-Fi)";
  return `the server answered ${status}`;
}

/**
 * @param {string} method
 * @param {string} path under /api/v1, e.g. "/robots"
 * @param {{json?: unknown, form?: Record<string, string>, query?: Record<string, unknown>,
 *   auth?: boolean, signal?: AbortSignal, timeoutMs?: number}} [opts]
 */
export async function request(method, path, opts = {}) {
  const url = new URL(API_BASE + path, location.origin);
  for (const [k, v] of Object.entries(opts.query || {})) {
    if (v !== undefined && v !== null && v !== "") url.searchParams.set(k, String(v));
  }
  /** @type {Record<string, string>} */
  const headers = { Accept: "application/json" };
  let body;
  if (opts.json !== undefined) {
    headers["Content-Type"] = "application/json";
    body = JSON.stringify(opts.json);
  } else if (opts.form) {
    body = new URLSearchParams(opts.form);
  }
  const s = session();
  if (opts.auth !== false) {
    if (!s) {
      toLogin("Please log in.");
      throw new ApiError("please log in", 401);
    }
    headers.Authorization = `Bearer ${s.token}`;
  }
  const attempts = method === "GET" ? GET_ATTEMPTS : 1;
  for (let attempt = 0; ; attempt++) {
    let response;
    const timeout = AbortSignal.timeout(opts.timeoutMs ?? TIMEOUT_MS);
    const signal = opts.signal ? AbortSignal.any([opts.signal, timeout]) : timeout;
    try {
      response = await fetch(url, { method, headers, body, signal, cache: "no-store" });
    } catch (err) {
      if (opts.signal?.aborted) throw err;
      if (attempt + 1 < attempts) {
        await new Promise((r) => setTimeout(r, GET_RETRY_MS[attempt]));
        continue;
      }
      // a POST that timed out may still have arrived: the person checks before retrying
      const maybe = method === "GET" ? "" : " (it may still have arrived: check before retrying)";
      throw new ApiError(describeError(0, null) + maybe, 0);
    }
    if ((response.status >= 500 || response.status === 429) && attempt + 1 < attempts) {
      await new Promise((r) => setTimeout(r, GET_RETRY_MS[attempt]));
      continue;
    }
    const text = await response.text();
    let data = null;
    try {
      data = text ? JSON.parse(text) : null;
    } catch {
      data = text;
    }
    if (response.status === 401 && opts.auth !== false) {
      toLogin("Your session has ended: log in again.");
    }
    if (!response.ok) throw new ApiError(describeError(response.status, data), response.status, data);
    return data;
  }
}

export const get = (path, query, signal) => request("GET", path, { query, signal });
export const post = (path, json) => request("POST", path, { json: json ?? {} });
export const patch = (path, json) => request("PATCH", path, { json });
export const del = (path) => request("DELETE", path);

/** Every item of a paged list (the API pages at most a few hundred per request). */
export async function getAll(path, query = {}) {
  const limit = 200;
  const items = [];
  for (let offset = 0; ; offset += limit) {
    const page = await get(path, { ...query, limit, offset });
    items.push(...page.items);
    if (items.length >= page.total || page.items.length === 0) return items;
  }
}

/** Log in (the OAuth2 password flow); the token is kept for this tab only. */
export async function login(name, password) {
  const tok = await request("POST", "/auth/token", {
    form: { username: name, password, grant_type: "password" },
    auth: false,
    timeoutMs: LOGIN_TIMEOUT_MS,
  });
  const s = { token: tok.access_token, role: tok.role, name, expires_utc: tok.expires_utc };
  sessionStorage.setItem(SESSION_KEY, JSON.stringify(s));
  try {
    const me = await request("GET", "/me");
    s.name = me.name;
  } catch {
    /* the name as typed is good enough */
  }
  setSession(s);
  return s;
}

/** Log out: the server revokes the token; this tab forgets it either way. */
export async function logout() {
  try {
    if (session()) await request("POST", "/auth/logout", {});
  } finally {
    setSession(null);
  }
}
