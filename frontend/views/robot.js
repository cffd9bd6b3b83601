// @ts-check
// Robot: live telemetry as uPlot charts of the last minutes (heading, d, their σ, speed,
// yaw rate, safety state), the camera preview with the network's row line and heading over
// it, the run's progress along the row with its interventions, pause / resume / stop with
// a reason, reset after an e-stop. The shell's dock is this robot's e-stop.
// Topics: fleet, telemetry:<id>, camera, runs, interventions, commands.

import { ApiError, can, get, getAll, post } from "../lib/api.js";
import { html, useEffect, useMemo, useState } from "../lib/preact.js";
import { currentRun, putCommand, putIntervention, putRun, robotState, useStore } from "../lib/store.js";
import { loadFleet, onCatchUp, watchTelemetry } from "../lib/stream.js";
import { Age } from "../components/age.js";
import { CommandLines, useCommands } from "../components/command.js";
import { GatedButton, roleReason } from "../components/gated.js";
import { Link } from "../components/nav.js";
import { TimeChart } from "../components/time-chart.js";

const CHART_WINDOW_S = 180; // "the last minutes"
// cropfollow/messages.py SafetyState, in order of severity (the chart's y)
const SAFETY = ["nominal", "slow", "stop", "help", "estop"];
const WATCH_RETRY_MS = 5000; // a refused or failed camera watch is tried again this often
// The default camera scaled to the 320x240 preview (cropfollow/camera.py: fx ≈ 131.8,
// cx ≈ 156.6 px): where the row's vanishing point falls for a heading φ.
const PREVIEW_FX_PX = 131.8;
const PREVIEW_CX_PX = 156.6;
const PREVIEW_W_PX = 320;

function fmt(v, digits = 1, unit = "") {
  return v === null || v === undefined ? "—" : `${Number(v).toFixed(digits)}${unit}`;
}

/** The chart arrays of the last CHART_WINDOW_S of samples. */
function chartData(samples) {
  const cutoff = Date.now() / 1000 - CHART_WINDOW_S;
  const t = [];
  const cols = { h: [], sh: [], d: [], sd: [], v: [], w: [], s: [] };
  for (const x of samples) {
    const ts = Date.parse(x.time_utc) / 1000;
    if (ts < cutoff) continue;
    t.push(ts);
    cols.h.push(x.heading_deg ?? null);
    cols.sh.push(x.sigma_heading_deg ?? null);
    cols.d.push(x.distance_ratio ?? null);
    cols.sd.push(x.sigma_ratio ?? null);
    cols.v.push(x.speed_mps ?? null);
    cols.w.push(x.yaw_rate_dps ?? null);
    const level = SAFETY.indexOf(x.safety);
    cols.s.push(level < 0 ? null : level);
  }
  return { t, ...cols };
}

function Charts({ robotId }) {
  const samples = useStore((s) => s.telemetry.get(robotId) || []);
  const d = useMemo(() => chartData(samples), [samples]);
  const last = samples[samples.length - 1];
  return html`<section class="panel" data-testid="telemetry">
    <h2>Telemetry, last ${CHART_WINDOW_S / 60} minutes</h2>
    ${last
      ? html`<p class="muted">
          latest: φ ${fmt(last.heading_deg)}° ± ${fmt(last.sigma_heading_deg)}, d ${fmt(last.distance_ratio, 2)} ±
          ${fmt(last.sigma_ratio, 2)}, ${fmt(last.speed_mps, 2)} m/s, ${last.safety ?? "—"}${" "}
          <${Age} utc=${last.time_utc} />
        </p>`
      : html`<p class="muted" data-testid="no-telemetry">No telemetry in the last minutes.</p>`}
    <div class="charts">
      <${TimeChart}
        title="Heading (°):"
        testid="chart-heading"
        yMinSpan=${10}
        series=${[
          { label: "φ", stroke: "#0a3d91" },
          { label: "σφ", stroke: "#c2410c", dash: [6, 4] },
        ]}
        data=${[d.t, d.h, d.sh]}
      />
      <${TimeChart}
        title="Lane position (0 left row, 0.5 centre, 1 right row):"
        series=${[
          { label: "d", stroke: "#0b5d1e" },
          { label: "σd", stroke: "#c2410c", dash: [6, 4] },
        ]}
        data=${[d.t, d.d, d.sd]}
        yRange=${[0, 1]}
      />
      <${TimeChart} title="Speed:" series=${[{ label: "m/s", stroke: "#000" }]} data=${[d.t, d.v]} yRange=${[0, 1.5]} />
      <${TimeChart} title="Yaw rate:" series=${[{ label: "°/s", stroke: "#6b21a8" }]} data=${[d.t, d.w]} yMinSpan=${5} />
      <${TimeChart}
        title="Safety state:"
        series=${[{ label: "state", stroke: "#b00000", stepped: true }]}
        data=${[d.t, d.s]}
        yRange=${[-0.3, SAFETY.length - 0.7]}
        ySplits=${SAFETY.map((_s, i) => i)}
        ySize=${72}
        yValues=${(v) => SAFETY[Math.round(v)] ?? ""}
      />
    </div>
  </section>`;
}

/** The network's row line over the preview: lane centre at the bottom, vanishing point up top. */
function Overlay({ width, height, sample }) {
  if (!sample || sample.heading_deg === null || sample.heading_deg === undefined) return null;
  const k = width / PREVIEW_W_PX;
  const phi = (sample.heading_deg * Math.PI) / 180;
  const vx = (PREVIEW_CX_PX + PREVIEW_FX_PX * Math.tan(phi)) * k; // right of centre when φ > 0
  const vy = height * 0.12;
  const d = sample.distance_ratio ?? 0.5;
  const bx = width / 2 + (0.5 - d) * width; // d < 0.5: nearer the left row, the centre is to the right
  return html`<svg viewBox=${`0 0 ${width} ${height}`} preserveAspectRatio="none" aria-hidden="true">
    <line x1=${bx} y1=${height} x2=${vx} y2=${vy} stroke="#ffd400" stroke-width=${3 * k} />
    <line x1=${width / 2} y1=${height} x2=${width / 2} y2=${height * 0.8} stroke="#fff" stroke-width=${2 * k} stroke-dasharray="4 3" />
    <circle cx=${vx} cy=${vy} r=${5 * k} fill="#ffd400" stroke="#000" />
    <rect x="4" y="4" width=${150 * k} height=${20 * k} fill="rgba(0,0,0,0.7)" />
    <text x=${8} y=${19 * k} fill="#fff" font-size=${13 * k} font-weight="700">
      φ ${fmt(sample.heading_deg)}° d ${fmt(sample.distance_ratio, 2)}
    </text>
  </svg>`;
}

function Camera({ robotId, connected }) {
  const [watch, setWatch] = useState(/** @type {any} */ (null));
  const [error, setError] = useState("");
  const live = useStore((s) => s.camera.get(robotId));
  const samples = useStore((s) => s.telemetry.get(robotId));
  const frame = live && (!watch?.latest || live.seq >= watch.latest.seq) ? live : watch?.latest;
  const sample = samples?.[samples.length - 1];

  useEffect(() => {
    let timer = 0;
    let stopped = false;
    async function renew() {
      try {
        const w = await post(`/robots/${robotId}/camera/watch`);
        if (stopped) return;
        setWatch(w);
        setError("");
        timer = setTimeout(renew, w.renew_after_s * 1000);
      } catch (err) {
        if (stopped) return;
        setError(err instanceof ApiError ? err.message : String(err));
        timer = setTimeout(renew, WATCH_RETRY_MS);
      }
    }
    if (connected) renew();
    else setError("the robot is not connected: no camera preview until it is back online");
    return () => {
      stopped = true;
      clearTimeout(timer);
    };
  }, [robotId, connected]);

  const src = frame && watch ? `${frame.url}?ticket=${encodeURIComponent(watch.ticket)}` : null;
  return html`<section class="panel">
    <h2>Camera ${frame && html`<${Age} utc=${frame.time_utc} always />`}</h2>
    <div class="camera" data-testid="camera">
      ${src && html`<img src=${src} alt=${`camera frame ${frame.seq} of the robot`} data-testid="camera-frame" />`}
      ${src && html`<${Overlay} width=${frame.width} height=${frame.height} sample=${sample} />`}
      ${!src && html`<div class="none">${error || "waiting for the robot's first frame…"}</div>`}
    </div>
    ${src && error && html`<p class="notice">${error}</p>`}
    <p class="muted small">Yellow: the network's row line (lane centre → vanishing point); dashed: the camera's centre.</p>
  </section>`;
}

/** Progress along the row with intervention marks. */
function RunTrack({ run, distance, length, interventions }) {
  const total = Math.max(length ?? 0, distance ?? 0, ...interventions.map((i) => i.distance_along_row_m), 1);
  const x = (m) => 20 + (560 * m) / total;
  return html`<svg class="row-track" viewBox="0 0 600 70" role="img" aria-label="progress along the row" data-testid="run-track">
    <rect x="20" y="28" width="560" height="14" fill="#fff" stroke="#000" stroke-width="2" />
    ${distance !== null && html`<rect x="20" y="28" width=${x(distance) - 20} height="14" fill="#0b5d1e" />`}
    ${interventions.map(
      (i) => html`<g key=${i.id}>
        <line x1=${x(i.distance_along_row_m)} x2=${x(i.distance_along_row_m)} y1="18" y2="52" stroke="#b00000" stroke-width="4" />
        <title>${i.cause} at ${fmt(i.distance_along_row_m)} m${i.note ? `: ${i.note}` : ""}</title>
      </g>`,
    )}
    ${distance !== null && html`<polygon points=${`${x(distance)},24 ${x(distance) - 8},8 ${x(distance) + 8},8`} fill="#000" />`}
    <text x="20" y="66" font-size="14">0 m</text>
    <text x="580" y="66" font-size="14" text-anchor="end">${fmt(total, 0)} m${length ? "" : " (so far)"}</text>
  </svg>`;
}

function RunPanel({ robot }) {
  const run = useStore((s) => currentRun(s, robot));
  const live = useStore((s) => s.interventions.filter((i) => run && i.run_id === run.id));
  const [loaded, setLoaded] = useState(/** @type {any[]} */ ([]));
  const [length, setLength] = useState(/** @type {number | null} */ (null));
  const runId = run?.id;

  useEffect(() => {
    if (!runId) return;
    const load = () =>
      Promise.all([
        getAll("/interventions", { run_id: runId }).then((items) => {
          setLoaded(items);
          items.forEach(putIntervention);
        }),
        get(`/runs/${runId}`).then(putRun),
      ]).catch((err) => {
        if (!(err instanceof ApiError)) throw err;
      });
    load();
    return onCatchUp(load);
  }, [runId]);
  useEffect(() => {
    if (!run?.field_id) return;
    get(`/fields/${run.field_id}/rows`)
      .then((f) => setLength(f.rows.find((r) => r.name === run.row)?.length_m ?? null))
      .catch(() => setLength(null));
  }, [run?.field_id, run?.row]);

  if (!run) {
    return html`<section class="panel">
      <h2>Run</h2>
      <p>Not on a run. <${Link} href=${`/start?robot=${robot.id}`}>Start a row with ${robot.name}</${Link}>
        · <${Link} href=${`/clips?robot_id=${robot.id}`} data-testid="robot-clips">${robot.name}'s clips</${Link}></p>
    </section>`;
  }
  const byId = new Map([...loaded, ...live].map((i) => [i.id, i]));
  const marks = [...byId.values()];
  return html`<section class="panel" data-testid="run-panel">
    <h2>Run: ${run.field_name ?? `field ${run.field_id}`}, row ${run.row}</h2>
    <p>
      <strong data-testid="run-distance">${fmt(robot.distance_along_row_m)} m</strong>
      ${length ? ` of ${fmt(length, 0)} m` : ""}${` at ${fmt(run.speed_mps, 1)} m/s, ${run.growth_stage} season · `}
      ${`${marks.length} intervention${marks.length === 1 ? "" : "s"} · started `}
      <${Age} utc=${run.started_utc} always live=${false} />
      · <${Link} href=${`/clips?run_id=${encodeURIComponent(run.id)}`} data-testid="run-clips">this run's clips</${Link}>
    </p>
    <${RunTrack} run=${run} distance=${robot.distance_along_row_m ?? null} length=${length} interventions=${marks} />
  </section>`;
}

function Controls({ robot }) {
  const { sent, send } = useCommands();
  const [reason, setReason] = useState("");
  const word = robotState(robot);
  const path = `/robots/${robot.id}/commands`;
  const cmd = (label, name) => send(label, path, { name, reason: reason.trim() });
  const onRun = !!(robot.run_id || robot.run);
  return html`<section class="panel" data-testid="controls">
    <h2>Control</h2>
    <label for="command-reason">Reason (kept in the audit log)</label>
    <input id="command-reason" value=${reason} maxlength="2000" placeholder="e.g. a fallen stalk across the row"
      disabled=${!can("agronomist")}
      onInput=${(e) => setReason(e.currentTarget.value)} />
    <div class="buttons" style=${{ marginTop: "0.6rem" }}>
      <${GatedButton} quiet role="agronomist" what="pause robots" testid="pause"
        disabled=${!onRun || word === "paused"} onClick=${() => cmd("Pause", "pause")}>Pause</${GatedButton}>
      <${GatedButton} quiet role="agronomist" what="resume robots" testid="resume"
        disabled=${word !== "paused"} onClick=${() => cmd("Resume", "resume")}>Resume</${GatedButton}>
      <${GatedButton} quiet role="agronomist" what="stop runs" testid="stop" class="danger"
        disabled=${!onRun} onClick=${() => cmd("Stop the run", "stop")}>Stop the run</${GatedButton}>
      <${GatedButton} quiet role="agronomist" what="reset an e-stop" testid="reset-estop"
        disabled=${!robot.estop} onClick=${() => cmd("Reset e-stop", "reset_estop")}>Reset e-stop</${GatedButton}>
      <${GatedButton} quiet role="agronomist" what="keep clips" testid="capture" class="secondary"
        disabled=${!robot.connected}
        onClick=${() => send("Keep a clip of the last seconds", `/robots/${robot.id}/capture`, {})}>Keep a clip now</${GatedButton}>
    </div>
    ${!can("agronomist") &&
    html`<p class="reason" data-testid="controls-reason">
      ${roleReason("agronomist", "pause, resume and stop runs and reset an e-stop")}
    </p>`}
    ${robot.estop && html`<p class="notice error" data-testid="estopped">E-stopped. Check the robot and the row before resetting.</p>`}
    <${CommandLines} sent=${sent} send=${send} />
  </section>`;
}

function RecentCommands({ robotId }) {
  const cmds = useStore((s) =>
    [...s.commands.values()]
      .filter((c) => c.robot_id === robotId)
      .sort((a, b) => (a.created_utc < b.created_utc ? 1 : -1))
      .slice(0, 8),
  );
  useEffect(() => {
    const load = () =>
      get("/commands", { robot_id: robotId, limit: 8 })
        .then((p) => p.items.forEach(putCommand))
        .catch((err) => {
          if (!(err instanceof ApiError)) throw err;
        });
    load();
    return onCatchUp(load);
  }, [robotId]);
  if (!cmds.length) return null;
  return html`<section class="panel">
    <h2>Recent commands</h2>
    <div class="table-scroll"><table>
      <thead><tr><th>command</th><th>state</th><th>by</th><th>when</th></tr></thead>
      <tbody>
        ${cmds.map(
          (c) => html`<tr key=${c.id} data-testid="recent-command" data-name=${c.name} data-state=${c.state}>
            <td>${c.name}</td>
            <td>${c.state}${c.detail ? html` <small class="muted">${c.detail}</small>` : ""}</td>
            <td>${c.issued_by}</td>
            <td><${Age} utc=${c.created_utc} always live=${false} /></td>
          </tr>`,
        )}
      </tbody>
    </table></div>
  </section>`;
}

export default function Robot({ params }) {
  const id = Number(params.id);
  const robot = useStore((s) => s.robots.get(id));
  const [error, setError] = useState("");

  useEffect(() => {
    loadFleet().catch((err) => setError(err.message));
    return watchTelemetry(id);
  }, [id]);

  if (!robot) {
    return html`<main class="page">
      <h1>Robot ${params.id}</h1>
      <p class=${error ? "notice error" : "muted"}>${error || "Loading…"}</p>
      ${!error && html`<p class="muted">If it does not appear, no robot has this id: <${Link} href="/">back to the fleet</${Link}>.</p>`}
    </main>`;
  }
  const word = robotState(robot);
  return html`<main class="page">
    <div class="fleet-head">
      <h1>${robot.name} <span class=${"state " + word} data-testid="robot-state">${word}</span></h1>
      <span>
        ${robot.connected ? "online" : html`<strong class="bad">link down</strong>`}${" · "}
        <${Age} ms=${robot.heard_ms} prefix="last heard " always never="never heard" /> ·
        battery ${fmt(robot.battery_pct, 0, " %")} · model ${robot.model_version ?? "—"}${robot.target_model_version &&
        robot.target_model_version !== robot.model_version
          ? ` → ${robot.target_model_version}`
          : ""}
      </span>
    </div>
    ${!robot.connected &&
    html`<p class="notice error" data-testid="link-down-notice">
      ${robot.name}'s link is down: commands wait until it reconnects. To stop it now, use its
      physical stop button.
    </p>`}
    <div class="robot-grid">
      <div>
        <${RunPanel} robot=${robot} />
        <${Controls} robot=${robot} />
        <${RecentCommands} robotId=${id} />
      </div>
      <div>
        <${Camera} robotId=${id} connected=${robot.connected} />
        <${Charts} robotId=${id} />
      </div>
    </div>
  </main>`;
}
