// @ts-check
// The tab's live state: filled from REST when a page loads (and after every reconnect of the
// stream) and kept current by the stream's events. Views read it with useStore(select)
// and re-render when what they selected changes; notifications are batched per frame so a
// burst of telemetry costs one render.

import { useEffect, useReducer, useRef } from "./preact.js";

const TELEMETRY_KEEP_MS = 5 * 60 * 1000; // the robot screen's charts show the last minutes
const TELEMETRY_MAX = 6000; // samples kept at most of a robot a screen charts (20 Hz × 5 min)
// Of every other robot only the latest is kept (the fleet card's speed): a tab gets every
// robot's telemetry, and copying minutes of it per sample for 100 robots would not keep up.
const TELEMETRY_UNWATCHED = 1;
/** @type {Map<number, number>} robot id → how many screens chart it */
const charted = new Map();
const INTERVENTIONS_KEEP = 500;

/**
 * @typedef {object} Robot  RobotPublic (GET /robots) kept current by fleet events.
 * @property {number} id
 * @property {string} name
 * @property {"online"|"stale"|"offline"} link
 * @property {boolean} connected  the robot's link to the server is up now
 * @property {number | null} heard_ms  when the server last heard from it (browser clock)
 * @property {string | null} mode
 * @property {boolean} estop
 * @property {string | null} run_id
 * @property {any} [run]  the run it is on (field, row, speed), from REST or the runs topic
 */

/** @typedef {{state: "connecting"|"open"|"down", since_ms: number, last_event_ms: number | null, error: string}} StreamState */

function emptyState() {
  return {
    /** @type {Map<number, Robot>} */ robots: new Map(),
    /** @type {Map<string, any>} CommandPublic by id */ commands: new Map(),
    /** @type {Map<string, any>} RunPublic by id */ runs: new Map(),
    /** @type {Map<number, any>} HelpRequestPublic by id */ help: new Map(),
    /** @type {Map<number, any>} Rollout by id */ rollouts: new Map(),
    /** @type {Map<number, any[]>} telemetry samples by robot id, oldest first */
    telemetry: new Map(),
    /** @type {Map<number, any>} the latest camera preview event by robot id */ camera: new Map(),
    /** @type {any[]} InterventionPublic, newest first */ interventions: [],
    /** @type {Map<number, any>} FieldPublic by id */ fields: new Map(),
    /** @type {StreamState} */
    stream: { state: "connecting", since_ms: Date.now(), last_event_ms: null, error: "" },
    version: 0,
  };
}

export const state = emptyState();
const subscribers = new Set();
let scheduled = false;

/** Tell every subscriber (once per animation frame however many changes came). */
export function notify() {
  state.version++;
  if (scheduled) return;
  scheduled = true;
  const run = () => {
    scheduled = false;
    for (const fn of [...subscribers]) fn();
  };
  // a hidden tab gets no animation frames: fall back to a timer so state stays current
  if (document.hidden) setTimeout(run, 50);
  else requestAnimationFrame(run);
}

/** @param {() => void} fn @returns {() => void} */
export function subscribe(fn) {
  subscribers.add(fn);
  return () => subscribers.delete(fn);
}

/** Forget everything (log out: the next person must not see the last one's state). */
export function reset() {
  const fresh = emptyState();
  for (const key of Object.keys(fresh)) {
    if (key !== "version") state[key] = fresh[key];
  }
  notify();
}

function shallowEqual(a, b) {
  if (Object.is(a, b)) return true;
  if (!a || !b || typeof a !== "object" || typeof b !== "object") return false;
  if (Array.isArray(a) !== Array.isArray(b)) return false;
  if (a instanceof Map || b instanceof Map) {
    if (!(a instanceof Map && b instanceof Map) || a.size !== b.size) return false;
    for (const [k, v] of a) if (!b.has(k) || !shallowEqual(v, b.get(k))) return false;
    return true;
  }
  const ka = Object.keys(a);
  if (ka.length !== Object.keys(b).length) return false;
  return ka.every((k) => Object.is(a[k], b[k]));
}

/**
 * Re-render when `select(state)` changes (shallowly). Without `select`, on every change.
 * @template T
 * @param {(s: typeof state) => T} [select]
 * @returns {T}
 */
export function useStore(select = (s) => /** @type {any} */ (s.version)) {
  const [, force] = useReducer((n) => n + 1, 0);
  const current = select(state);
  const latest = useRef({ select, selected: current });
  latest.current = { select, selected: current }; // the selector of this render (often inline)
  useEffect(
    () =>
      subscribe(() => {
        const next = latest.current.select(state);
        if (!shallowEqual(next, latest.current.selected)) force(1);
      }),
    [],
  );
  return current;
}

// ---- updates: the REST loaders and the stream both call these ----

/** @param {any} r a RobotPublic */
export function putRobot(r) {
  const old = state.robots.get(r.id);
  const heard = r.last_seen_utc ? Date.parse(r.last_seen_utc) : null;
  state.robots.set(r.id, {
    ...old,
    ...r,
    connected: r.link === "online",
    heard_ms: Math.max(heard ?? 0, old?.heard_ms ?? 0) || null,
  });
  if (r.run) state.runs.set(r.run.id, { ...state.runs.get(r.run.id), ...r.run });
  notify();
}

/** @param {any[]} robots every robot (GET /robots): ones no longer listed are dropped */
export function setRobots(robots) {
  const ids = new Set(robots.map((r) => r.id));
  for (const id of [...state.robots.keys()]) if (!ids.has(id)) state.robots.delete(id);
  for (const r of robots) putRobot(r);
}

/** A fleet event: a status (RobotStatusEvent) or a link change (RobotLinkEvent). */
export function fleetEvent(e) {
  const old = state.robots.get(e.robot_id);
  if (!old) return false; // a robot this tab has not loaded: the caller refetches the fleet
  const now = Date.now();
  if ("link" in e && !("mode" in e)) {
    const up = e.link === "online";
    state.robots.set(e.robot_id, {
      ...old,
      connected: up,
      link: up ? "online" : old.link === "online" ? "stale" : old.link,
      heard_ms: now,
    });
  } else {
    const { robot_id, time_utc, ...status } = e;
    // The run shown: the one it reports; with none reported, a run just started for it is
    // kept until the robot picks it up, and one it was on is over.
    let run = old.run ?? null;
    if (status.run_id) run = run?.id === status.run_id ? run : state.runs.get(status.run_id) ?? null;
    else if (run && old.run_id === run.id) run = null;
    state.robots.set(robot_id, {
      ...old,
      ...status,
      run,
      link: "online",
      connected: true,
      heard_ms: now,
      status_utc: time_utc,
    });
  }
  notify();
  return true;
}

/** @param {any} c a CommandPublic; a stale update (older than what is known) is ignored */
export function putCommand(c) {
  const old = state.commands.get(c.id);
  if (old && old.updated_utc > c.updated_utc) return;
  state.commands.set(c.id, c);
  notify();
}

/** @param {any} run a RunPublic */
export function putRun(run) {
  const merged = { ...state.runs.get(run.id), ...run };
  state.runs.set(run.id, merged);
  const robot = state.robots.get(run.robot_id);
  if (robot && !run.ended_utc && robot.run?.id !== run.id) {
    // started just now: the card shows it before the robot's next status says so
    state.robots.set(robot.id, { ...robot, run: merged });
  } else if (robot && run.ended_utc && robot.run?.id === run.id) {
    state.robots.set(robot.id, { ...robot, run: null });
  }
  notify();
}

/** @param {any} h a HelpRequestPublic */
export function putHelp(h) {
  state.help.set(h.id, { ...state.help.get(h.id), ...h, seen_ms: Date.now() });
  notify();
}

/** @param {any} r a Rollout */
export function putRollout(r) {
  state.rollouts.set(r.id, r);
  notify();
}

/** @param {any} i an InterventionPublic */
export function putIntervention(i) {
  if (state.interventions.some((x) => x.id === i.id)) return;
  state.interventions = [i, ...state.interventions].slice(0, INTERVENTIONS_KEEP);
  notify();
}

/** @param {any} f a FieldPublic */
export function putField(f) {
  state.fields.set(f.id, f);
  notify();
}

/** Keep minutes of a robot's telemetry while a screen charts it (`on`), else only its latest. */
export function chartTelemetry(robotId, on) {
  const n = (charted.get(robotId) ?? 0) + (on ? 1 : -1);
  if (n > 0) charted.set(robotId, n);
  else charted.delete(robotId);
}

/** Telemetry samples of one robot (TelemetrySample, any order), merged by seq. */
export function putTelemetry(robotId, samples) {
  const have = state.telemetry.get(robotId) || [];
  const last = have[have.length - 1];
  if (samples.length === 1 && last && samples[0].time_utc > last.time_utc) {
    // the stream's case (every sample of every robot): append, drop what is too old; a new
    // array so that views holding the old one see the change
    const next = charted.has(robotId) ? have.concat(samples) : samples;
    const cutoff = Date.now() - TELEMETRY_KEEP_MS;
    let drop = Math.max(0, next.length - TELEMETRY_MAX);
    while (drop < next.length - 1 && Date.parse(next[drop].time_utc) < cutoff) drop++;
    state.telemetry.set(robotId, drop ? next.slice(drop) : next);
    heard(robotId);
    return;
  }
  const seen = new Set(have.map((s) => s.seq));
  const merged = have.concat(samples.filter((s) => !seen.has(s.seq)));
  merged.sort((a, b) => (a.time_utc < b.time_utc ? -1 : a.time_utc > b.time_utc ? 1 : a.seq - b.seq));
  const cutoff = Date.now() - TELEMETRY_KEEP_MS;
  let start = merged.findIndex((s) => Date.parse(s.time_utc) >= cutoff);
  if (start < 0) start = merged.length;
  start = Math.max(start, merged.length - (charted.has(robotId) ? TELEMETRY_MAX : TELEMETRY_UNWATCHED));
  state.telemetry.set(robotId, merged.slice(start));
  if (samples.length) heard(robotId);
  else notify();
}

function heard(robotId) {
  const robot = state.robots.get(robotId);
  if (robot) state.robots.set(robotId, { ...robot, heard_ms: Date.now() });
  notify();
}

/** @param {any} e a camera preview event */
export function putCamera(e) {
  const old = state.camera.get(e.robot_id);
  if (old && old.seq > e.seq && old.epoch === e.epoch) return;
  state.camera.set(e.robot_id, { ...e, received_ms: Date.now() });
  notify();
}

/** @param {Partial<StreamState>} s */
export function setStream(s) {
  state.stream = { ...state.stream, ...s };
  notify();
}

/** The robot's state as the fleet screen names it (docs/app.md, Screens). */
export function robotState(r) {
  if (!r) return "offline";
  if (r.link === "offline" && !r.connected) return "offline";
  if (r.estop) return "e-stopped";
  if (r.mode === "estop") return "e-stopped";
  if (r.mode === "stopped") return "idle";
  return r.mode || "idle";
}

/** The run a robot is on: the one it reports, else one just started for it (not yet
 * reported), else none. */
export function currentRun(s, robot) {
  if (!robot) return null;
  if (robot.run_id) return s.runs.get(robot.run_id) ?? (robot.run?.id === robot.run_id ? robot.run : null) ?? { id: robot.run_id };
  return robot.run ? s.runs.get(robot.run.id) ?? robot.run : null;
}

/** Open help requests of a robot (none answered or ended). */
export function openHelp(robotId) {
  return [...state.help.values()].filter((h) => h.robot_id === robotId && h.state === "open");
}
