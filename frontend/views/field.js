// @ts-check
// Field schematic: the field's rows (row index × metres along the row, from its GeoJSON
// where given), the robots on it where they are now (live from the fleet stream), this
// season's interventions as dots and the rows done this season shaded.

import { get, getAll } from "../lib/api.js";
import { html, useEffect, useState } from "../lib/preact.js";
import { navigate } from "../lib/router.js";
import { state, useStore } from "../lib/store.js";
import { onCatchUp } from "../lib/stream.js";
import { Age } from "../components/age.js";
import { FieldSchematic } from "../components/schematic.js";
import { Link } from "../components/nav.js";

const REFRESH_MS = 15_000; // the season's rows and dots (new interventions come live too)

/** The robots on a run in field `fieldId` now, from the live store (else the REST list). */
function liveRobots(fieldId, fallback) {
  const out = new Map(
    // the REST list, less runs the runs topic has since said ended
    fallback.filter((b) => !state.runs.get(b.run_id)?.ended_utc).map((b) => [b.robot_id, b]),
  );
  for (const r of state.robots.values()) {
    const run = r.run_id ? state.runs.get(r.run_id) ?? r.run : null;
    if (run && run.field_id === fieldId && !run.ended_utc) {
      out.set(r.id, {
        robot_id: r.id,
        name: r.name,
        row: run.row,
        distance_along_row_m: r.distance_along_row_m ?? out.get(r.id)?.distance_along_row_m ?? 0,
        mode: r.mode,
      });
    }
  }
  return [...out.values()];
}

export default function Field({ params }) {
  const id = Number(params.id);
  const [field, setField] = useState(/** @type {any} */ (null));
  const [fields, setFields] = useState(/** @type {any[]} */ ([]));
  const [error, setError] = useState("");
  const [loadedMs, setLoadedMs] = useState(/** @type {number | null} */ (null));
  // redraw when a robot moves or changes run (not on every telemetry sample)
  useStore((s) =>
    [...s.robots.values()].map((r) => `${r.id}:${r.run_id}:${r.distance_along_row_m}:${r.mode}`).join("|") +
    `#${s.runs.size}`,
  );
  const newest = useStore((s) => s.interventions[0]?.id ?? null);

  useEffect(() => {
    getAll("/fields").then(setFields).catch(() => {});
  }, []);
  useEffect(() => {
    let live = true;
    const load = () =>
      get(`/fields/${id}/rows`)
        .then((f) => {
          if (!live) return;
          setField(f);
          setError("");
          setLoadedMs(Date.now());
        })
        .catch((e) => live && setError(e.message));
    load();
    const t = setInterval(load, REFRESH_MS);
    const off = onCatchUp(load);
    return () => {
      live = false;
      clearInterval(t);
      off();
    };
  }, [id, newest]);

  const robots = field ? liveRobots(id, field.robots) : [];
  const done = field ? field.rows.filter((r) => r.done).length : 0;
  return html`<main class="page field-page">
    <div class="fleet-head">
      <h1>${field ? field.name : "Field"}</h1>
      ${fields.length > 1 &&
      html`<select aria-label="another field" value=${id}
        onChange=${(e) => navigate(`/fields/${e.currentTarget.value}`)}>
        ${fields.map((f) => html`<option value=${f.id}>${f.name}</option>`)}
      </select>`}
    </div>
    ${error && html`<p class="notice error">${error}</p>`}
    ${field &&
    html`<p class="muted" data-testid="field-summary">
        ${field.rows.length} rows, ${field.row_spacing_m} m apart · ${done} done since
        ${field.since_utc.slice(0, 10)} · ${robots.length} robots on it now ·
        updated <${Age} ms=${loadedMs} always />
      </p>
      ${field.warnings.map((w) => html`<p class="notice">${w}</p>`)}
      <section class="panel">
        <${FieldSchematic} field=${field} robots=${robots} maxHeightPx=${560} />
      </section>
      <p><${Link} href=${`/dashboard?group_by=robot&field_id=${id}`}>
        Metres per intervention in this field</${Link}> ·
        <${Link} href="/start">Start a row</${Link}></p>`}
  </main>`;
}
