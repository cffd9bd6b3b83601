// @ts-check
// ONE EventSource per tab, every topic multiplexed (browsers allow ~6 connections per
// origin: never a stream per robot). It opens with a single-use ticket (POST
// /stream/ticket with the bearer header; an EventSource cannot send one), so on any error it
// is closed and reopened with a new ticket, backing off; after every (re)open the state is
// caught up from REST, since events sent while it was down are gone.

import { ApiError, getAll, post, session, toLogin } from "./api.js";
import * as store from "./store.js";

// app/services/broker.py TOPICS; "telemetry" is every robot's (events named telemetry:<id>)
export const TOPICS = [
  "fleet",
  "commands",
  "runs",
  "interventions",
  "rollouts",
  "help",
  "camera",
  "telemetry",
];
const BACKOFF_MS = [500, 1000, 2000, 4000, 8000]; // then 8 s between tries
const REFETCH_DELAY_MS = 500; // a burst of events that each want GET /robots makes one
const TELEMETRY_HISTORY_S = 120; // how far back a (re)connect reloads a watched robot's samples

/** @type {EventSource | null} */
let source = null;
let attempt = 0;
/** @type {ReturnType<typeof setTimeout> | null} */
let retryTimer = null;
let running = false;
const telemetryListeners = new Set(); // robot ids with a telemetry:<id> listener on `source`
const watchedTelemetry = new Set(); // robot ids whose history is reloaded on reconnect
/** @type {Set<() => Promise<unknown> | void>} */
const catchUps = new Set();

/** Start the stream (after login); safe to call again. */
export function start() {
  if (running) return;
  running = true;
  attempt = 0;
  open();
}

/** Close the stream (logout). */
export function stop() {
  running = false;
  if (retryTimer) clearTimeout(retryTimer);
  retryTimer = null;
  source?.close();
  source = null;
  telemetryListeners.clear();
  store.setStream({ state: "connecting", since_ms: Date.now(), error: "" });
}

/**
 * Run `fn` after every (re)connect, to refetch what a page shows (events missed while the
 * stream was down are not replayed). Returns the unregister function.
 * @param {() => Promise<unknown> | void} fn
 */
export function onCatchUp(fn) {
  catchUps.add(fn);
  return () => catchUps.delete(fn);
}

/** Keep a robot's telemetry history (REST) loaded across reconnects while a page shows it. */
export function watchTelemetry(robotId) {
  watchedTelemetry.add(robotId);
  store.chartTelemetry(robotId, true);
  loadTelemetry(robotId);
  return () => {
    watchedTelemetry.delete(robotId);
    store.chartTelemetry(robotId, false);
  };
}

async function loadTelemetry(robotId) {
  const since = new Date(Date.now() - TELEMETRY_HISTORY_S * 1000).toISOString();
  try {
    const page = await getAll(`/robots/${robotId}/telemetry`, { since });
    store.putTelemetry(robotId, page);
  } catch (err) {
    if (!(err instanceof ApiError)) throw err;
  }
}

function down(error) {
  if (store.state.stream.state !== "down") {
    store.setStream({ state: "down", since_ms: Date.now(), error });
  } else {
    store.setStream({ error });
  }
}

async function open() {
  retryTimer = null;
  if (!running) return;
  if (!session()) return; // api.js has sent the person to log in
  let ticket;
  try {
    ticket = await post("/stream/ticket", { topics: TOPICS.join(",") });
  } catch (err) {
    down(err instanceof Error ? err.message : String(err));
    if (err instanceof ApiError && err.status === 401) return; // gone to the login page
    return retry();
  }
  if (!running) return;
  const url = `/api/v1/stream?ticket=${encodeURIComponent(ticket.ticket)}&topics=${TOPICS.join(",")}`;
  const es = new EventSource(url);
  source = es;
  telemetryListeners.clear();
  es.onopen = () => {
    attempt = 0;
    store.setStream({ state: "open", since_ms: Date.now(), error: "" });
    catchUp();
  };
  es.onerror = () => {
    // a ticket is single-use: EventSource's own reconnect would be refused, so close it
    es.close();
    if (source !== es) return;
    source = null;
    down("the live connection to the fleet server dropped");
    retry();
  };
  const on = (name, fn) =>
    es.addEventListener(name, (ev) => {
      store.state.stream.last_event_ms = Date.now();
      fn(JSON.parse(/** @type {MessageEvent} */ (ev).data));
    });
  on("fleet", (e) => {
    if (!store.fleetEvent(e)) return refetchFleet(); // a robot this tab has not seen
    const r = store.state.robots.get(e.robot_id);
    // on a run this tab knows nothing of (started from another tablet): its field and row
    if (r?.run_id && !store.state.runs.has(r.run_id) && r.run?.id !== r.run_id) refetchFleet();
  });
  on("commands", store.putCommand);
  on("runs", store.putRun);
  on("interventions", store.putIntervention);
  on("rollouts", store.putRollout);
  on("help", store.putHelp);
  on("camera", store.putCamera);
  on("lagged", () => catchUp()); // this tab fell behind and lost updates: refetch
  on("closed", (e) => {
    // the sign-in behind the stream ended (expired, revoked): log in again
    es.close();
    source = null;
    running = false;
    toLogin(e.reason);
  });
  for (const id of store.state.robots.keys()) listenTelemetry(id);
}

/** Named events cannot be caught by a wildcard: one listener per robot's telemetry:<id>. */
function listenTelemetry(robotId) {
  if (!source || telemetryListeners.has(robotId)) return;
  telemetryListeners.add(robotId);
  source.addEventListener(`telemetry:${robotId}`, (ev) => {
    store.state.stream.last_event_ms = Date.now();
    store.putTelemetry(robotId, [JSON.parse(/** @type {MessageEvent} */ (ev).data)]);
  });
}
store.subscribe(() => {
  for (const id of store.state.robots.keys()) listenTelemetry(id);
});

function retry() {
  if (!running || retryTimer) return;
  const wait = BACKOFF_MS[Math.min(attempt, BACKOFF_MS.length - 1)];
  attempt++;
  retryTimer = setTimeout(open, wait);
}

let refetchTimer = /** @type {ReturnType<typeof setTimeout> | null} */ (null);
/** GET /robots again soon, once for a burst of events that each asked for it. */
function refetchFleet() {
  if (refetchTimer) return;
  refetchTimer = setTimeout(() => {
    refetchTimer = null;
    loadFleet().catch((err) => {
      if (!(err instanceof ApiError)) throw err;
    });
  }, REFETCH_DELAY_MS);
}

/** Every robot with its run (GET /robots). */
export async function loadFleet() {
  const robots = await getAll("/robots");
  store.setRobots(robots);
  return robots;
}

async function catchUp() {
  const jobs = [loadFleet(), ...[...watchedTelemetry].map(loadTelemetry)];
  for (const fn of catchUps) jobs.push(Promise.resolve().then(fn));
  const results = await Promise.allSettled(jobs);
  for (const r of results) {
    if (r.status === "rejected" && !(r.reason instanceof ApiError)) console.warn(r.reason);
  }
}
