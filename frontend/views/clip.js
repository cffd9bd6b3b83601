// @ts-check
// A clip, to watch and to label (docs/app.md, "Labelling"). The frames play in order at
// their stamps (play / pause, step, a scrubber) beside the clip's telemetry, with the
// model's rows drawn over each frame (what its φ and d imply with the robot's camera
// calibration: lib/rows.js). One tap gives the clip its reason. On a paused frame the person
// drags the endpoints of the two row lines and of the horizon (or of stalks, late in the
// season) and sees φ and d as the server computes them (POST /labels/preview, at most ~10
// a second, the newest lines winning); Save stores the label (PUT) and goes to the next
// frame; "Copy last lines" puts the lines last saved on this frame, to label a run of
// frames quickly. Keys on a laptop: KEYS below. Viewers watch; the server refuses them the
// rest, and the screen says so first.
// REST only: GET /clips/{sha256}, POST /clips/{sha256}/frame-ticket (for the frames' <img>
// URLs: never the token in a URL), POST /labels/preview, PUT /clips/{sha256}/frames/{i}/label,
// PUT /clips/{sha256}/reason.

import { ApiError, can, get, post, request } from "../lib/api.js";
import { latestOnly } from "../lib/latest.js";
import { html, useEffect, useMemo, useRef, useState } from "../lib/preact.js";
import { annotationFromPose, distortLines, modelRowPaths, resizedCamera } from "../lib/rows.js";
import { state, useStore } from "../lib/store.js";
import { loadFleet } from "../lib/stream.js";
import { ClipCharts } from "../components/clip-charts.js";
import { GatedButton, roleReason } from "../components/gated.js";
import { Link } from "../components/nav.js";
import { LINE_STYLE, RowEditor } from "../components/row-editor.js";
import { REASONS, REASON_TEXT, TRIGGER_TEXT } from "./clips.js";

// What the model's φ and d are drawn with where the frame's own label does not say: the
// simulator's camera mount (sim/scenario.py CameraSpec: 0.32 m up, pitched 10° down, level)
// and DESIGN.md's corn lane (0.76 m). A label's roll and pitch replace the mount's.
const MOUNT_HEIGHT_M = 0.32;
const MOUNT_PITCH_DEG = 10.0;
const LANE_WIDTH_M = 0.76;
// The lines a person starts from end this far ahead, so that the two rows' far endpoints
// stay apart on screen (the model's own lines run to the vanishing point).
const DRAFT_ROW_FAR_M = 3.0;
const DRAFT_STALK_DISTANCES_M = [1.6, 3.0]; // two stalks on each row
const DRAFT_RATIO_LIMITS = [0.08, 0.92]; // a model ratio outside (0, 1) still gives lines
const PREVIEW_INTERVAL_MS = 100; // at most ~10 previews a second while dragging
const PRELOAD_PARALLEL = 4; // frame images fetched at once
const TICKET_RENEW_SHARE = 0.8; // a frame ticket is renewed after this share of its life
const TICKET_RETRY_MS = 5000; // a refused image asks for a new ticket at most this often
const URL_SYNC_MS = 400; // the frame is written into the URL once the scrubbing settles
const SPEEDS = [1, 0.25];
export const KEYS = [
  ["Space", "play / pause"],
  ["← / →", "previous / next frame (with Shift: 10 frames)"],
  ["S", "save this frame's label, then the next frame"],
  ["C", "copy the last saved lines onto this frame"],
  ["M", "start again from the model's lines"],
  ["1 – 8", "the clip's reason, in the order shown"],
];

/** A person as the server names them ("user:ana") as the screen does ("ana"). */
const who = (label) => (typeof label === "string" ? label.replace(/^user:/, "") : "—");
const fmt = (v, digits = 1, unit = "") =>
  typeof v === "number" && Number.isFinite(v) ? `${v.toFixed(digits)}${unit}` : "—";
const signed = (v, digits = 1) => (typeof v === "number" ? `${v >= 0 ? "+" : "−"}${Math.abs(v).toFixed(digits)}` : "—");

/** A stored annotation (or a body) as the editor's lines. */
function linesOf(a) {
  return {
    image_size: [a.image_size[0], a.image_size[1]],
    left_row: a.left_row,
    right_row: a.right_row,
    horizon: a.horizon ?? null,
    stalks: a.stalks ?? [],
  };
}

/** The frames' images: a ticket for their URLs, fetched a few at a time from the frame on
 * screen onwards, kept decoded for playing. */
function useFrames(sha, clip, index) {
  const [ticket, setTicket] = useState(/** @type {string | null} */ (null));
  const [error, setError] = useState("");
  const [, setLoaded] = useState(0);
  const images = useRef(/** @type {Map<number, HTMLImageElement>} */ (new Map()));
  const busy = useRef(/** @type {Set<number>} */ (new Set()));
  const lastRetry = useRef(0);
  const renewRef = useRef(() => {});
  const stored = clip?.state === "stored";
  const n = clip?.frames.length ?? 0;

  useEffect(() => {
    if (!stored) return;
    let live = true;
    /** @type {ReturnType<typeof setTimeout> | undefined} */
    let timer;
    const renew = async () => {
      clearTimeout(timer);
      try {
        const t = await post(`/clips/${sha}/frame-ticket`);
        if (!live) return;
        setTicket(t.ticket);
        setError("");
        timer = setTimeout(renew, t.expires_in_s * TICKET_RENEW_SHARE * 1000);
      } catch (err) {
        if (!live) return;
        setError(`the frames cannot be shown: ${err.message}`);
        timer = setTimeout(renew, TICKET_RETRY_MS);
      }
    };
    renewRef.current = () => {
      if (performance.now() - lastRetry.current < TICKET_RETRY_MS) return;
      lastRetry.current = performance.now();
      renew();
    };
    renew();
    return () => {
      live = false;
      clearTimeout(timer);
    };
  }, [sha, stored]);

  const url = (i) => (ticket && clip ? `${clip.frames[i].url}?ticket=${encodeURIComponent(ticket)}` : null);

  useEffect(() => {
    if (!ticket || !clip) return;
    let live = true;
    const order = [];
    for (let k = 0; k < n; k++) order.push((index + k) % n); // this frame first, then on
    const next = () => {
      if (!live) return;
      const i = order.find((j) => !images.current.has(j) && !busy.current.has(j));
      if (i === undefined) return;
      busy.current.add(i);
      const img = new Image();
      img.src = /** @type {string} */ (url(i));
      img
        .decode()
        .then(() => {
          images.current.set(i, img);
          setLoaded((v) => v + 1);
        })
        .catch(() => renewRef.current()) // most likely an expired ticket: ask again
        .finally(() => {
          busy.current.delete(i);
          next();
        });
    };
    for (let k = 0; k < PRELOAD_PARALLEL; k++) next();
    return () => {
      live = false;
    };
  }, [ticket, clip, Math.floor(index / 8)]); // re-prioritised when the person jumps ahead

  return { image: (i) => images.current.get(i) ?? null, url, loaded: images.current.size, error };
}

/** Picking the clip's reason (one tap, or keys 1–8): PUT /clips/{sha256}/reason. */
function useReason(clip, onChange) {
  const [busy, setBusy] = useState(/** @type {string | null | undefined} */ (undefined));
  const [error, setError] = useState("");
  const refusal = roleReason("agronomist", "give a clip its reason");
  /** @param {string | null} value null clears it */
  const pick = async (value) => {
    if (refusal || busy !== undefined || !clip || clip.reason === value) return;
    setBusy(value);
    setError("");
    try {
      onChange(await request("PUT", `/clips/${clip.sha256}/reason`, { json: { reason: value } }));
    } catch (err) {
      setError(`not saved: ${err instanceof Error ? err.message : String(err)}`);
    } finally {
      setBusy(undefined);
    }
  };
  return { pick, busy, error, refusal };
}

function ReasonPanel({ clip, reason }) {
  const { pick, busy, error, refusal } = reason;
  return html`<section class="panel reason-panel" data-testid="reason-panel">
    <h2>Why did the robot need help?</h2>
    <div class="reasons" role="radiogroup" aria-label="the clip's reason">
      ${REASONS.map(
        ([k, text], n) => html`<button type="button" role="radio" aria-checked=${clip.reason === k}
          class=${"choice" + (clip.reason === k ? " selected" : "")} data-testid=${`reason-${k}`}
          disabled=${!!refusal || busy !== undefined} title=${refusal} onClick=${() => pick(k)}>
          <span class="key-hint">${n + 1}</span> ${text}${busy === k ? "…" : ""}
        </button>`,
      )}
    </div>
    ${clip.reason
      ? html`<p class="muted" data-testid="reason-by">${REASON_TEXT[clip.reason]}: said by ${who(clip.reason_by)}
          ${!refusal && html` · <button type="button" class="linkish" data-testid="clear-reason" onClick=${() => pick(null)}>clear it</button>`}</p>`
      : html`<p class="muted">Not given yet: one tap picks it.</p>`}
    ${refusal && html`<p class="reason">${refusal}</p>`}
    ${error && html`<p class="notice error" data-testid="reason-error">${error}</p>`}
  </section>`;
}

function FrameFacts({ frame, t0 }) {
  const p = frame.perception, e = frame.estimate;
  return html`<dl class="summary frame-facts" data-testid="frame-facts">
    <dt>Time</dt><dd>${signed(frame.stamp_s - t0, 2)} s from the trigger</dd>
    <dt>Model φ</dt><dd>${p ? html`${fmt(p.heading_deg)}° ± ${fmt(p.sigma_heading_deg)}` : "no output"}</dd>
    <dt>Model d</dt><dd>${p ? html`${fmt(p.distance_ratio, 3)} ± ${fmt(p.sigma_ratio, 3)}` : "no output"}</dd>
    <dt>EKF φ, d</dt><dd>${e ? html`${fmt(e.heading_deg)}°, ${fmt(e.distance_ratio, 3)}` : "—"}</dd>
    <dt>Speed</dt><dd>${fmt(frame.odometry?.speed_mps, 2, " m/s")}${frame.command ? ` (commanded ${fmt(frame.command.speed_mps, 2)})` : ""}</dd>
    <dt>Safety</dt><dd data-testid="frame-safety"><span class=${"state safety-" + frame.safety}>${frame.safety ?? "—"}</span></dd>
    <dt>Along the run</dt><dd>${fmt(frame.odometry?.distance_m, 2, " m")}</dd>
    <dt>Model</dt><dd>${frame.model_version ?? "—"}</dd>
  </dl>`;
}

/** The scrubber's marks: labelled frames, unsaved edits, the trigger. */
function Marks({ n, labels, drafts, triggerIndex }) {
  const x = (i) => `${n > 1 ? (100 * i) / (n - 1) : 0}%`;
  return html`<div class="scrub-marks" aria-hidden="true">
    ${[...labels.keys()].map((i) => html`<span key=${"l" + i} class="mark labelled" style=${{ left: x(i) }}></span>`)}
    ${[...drafts.keys()].map((i) => html`<span key=${"d" + i} class="mark edited" style=${{ left: x(i) }}></span>`)}
    ${triggerIndex !== null && html`<span class="mark trigger" style=${{ left: x(triggerIndex) }}></span>`}
  </div>`;
}

export default function ClipScreen({ params, query }) {
  const sha = params.sha256;
  const [clip, setClip] = useState(/** @type {any} */ (null));
  const [error, setError] = useState("");
  const [index, setIndexRaw] = useState(Math.max(0, Number(query.frame) || 0));
  const [playing, setPlaying] = useState(false);
  const [speed, setSpeed] = useState(1);
  const [labels, setLabels] = useState(/** @type {Map<number, any>} */ (new Map()));
  const [drafts, setDrafts] = useState(/** @type {Map<number, any>} */ (new Map()));
  const [copied, setCopied] = useState(/** @type {any} */ (null));
  const [preview, setPreview] = useState(/** @type {any} */ (null));
  const [saving, setSaving] = useState(/** @type {any} */ (null));
  const [buffering, setBuffering] = useState(false);
  useStore((s) => s.robots.size);
  const canLabel = can("agronomist");
  const labelReason = roleReason("agronomist", "label frames");

  useEffect(() => {
    let live = true;
    loadFleet().catch(() => {}); // the robot's name; the clip shows without it
    get(`/clips/${sha}`)
      .then((c) => {
        if (!live) return;
        setClip(c);
        setLabels(new Map(c.labels.map((l) => [l.frame_index, l])));
        if (c.frames.length) setIndexRaw((i) => Math.min(i, c.frames.length - 1));
      })
      .catch((e) => live && setError(e.message));
    return () => {
      live = false;
    };
  }, [sha]);

  const n = clip?.frames.length ?? 0;
  const frames = useFrames(sha, clip, index);
  const reason = useReason(clip, (c) => setClip((old) => ({ ...old, ...c })));
  const setIndex = (i) => setIndexRaw(Math.min(Math.max(0, i), Math.max(0, n - 1)));

  // the camera the frames are labelled with (the robot's calibration, at the frames' size)
  const cam = useMemo(() => {
    if (!clip || !n) return null;
    const c = clip.calibration.camera;
    const f = clip.frames[0];
    return c.width === f.width && c.height === f.height ? c : resizedCamera(c, f.width, f.height);
  }, [clip]);
  const frame = clip?.frames[index] ?? null;
  const t0 = clip?.trigger_stamp_s ?? clip?.frames[0]?.stamp_s ?? 0;
  const triggerIndex = useMemo(() => {
    if (!clip || !n || clip.trigger_stamp_s === null) return null;
    let best = 0;
    clip.frames.forEach((f, i) => {
      if (Math.abs(f.stamp_s - t0) < Math.abs(clip.frames[best].stamp_s - t0)) best = i;
    });
    return best;
  }, [clip]);

  // roll and pitch for drawing the model's lines: this frame's label, else the nearest one
  const attitude = useMemo(() => {
    const own = labels.get(index);
    if (own) return { roll_deg: own.roll_deg, pitch_deg: own.pitch_deg };
    let near = null;
    for (const l of labels.values()) if (!near || Math.abs(l.frame_index - index) < Math.abs(near.frame_index - index)) near = l;
    return near ? { roll_deg: near.roll_deg, pitch_deg: near.pitch_deg } : { roll_deg: 0, pitch_deg: MOUNT_PITCH_DEG };
  }, [labels, index]);

  const poseOf = (p) => ({
    height_m: MOUNT_HEIGHT_M,
    ...attitude,
    yaw_deg: p?.heading_deg ?? 0,
  });
  const ratioOf = (p) => Math.min(Math.max(p?.distance_ratio ?? 0.5, DRAFT_RATIO_LIMITS[0]), DRAFT_RATIO_LIMITS[1]);
  const model = useMemo(() => {
    const p = frame?.perception;
    if (!cam || !p || typeof p.heading_deg !== "number" || typeof p.distance_ratio !== "number") return null;
    try {
      return modelRowPaths(cam, poseOf(p), LANE_WIDTH_M, ratioOf(p)); // curved as the lens curves them
    } catch {
      return null; // a row out of view: nothing to draw
    }
  }, [cam, frame, attitude]);

  /** Lines to start from on this frame: the model's (or straight ahead, mid-lane). */
  const suggest = (stalks) => {
    if (!cam) return null;
    const p = frame?.perception;
    const opts = { rowFarM: DRAFT_ROW_FAR_M, horizonVisible: !stalks, stalkDistancesM: stalks ? DRAFT_STALK_DISTANCES_M : [] };
    for (const [pose, ratio] of [
      [poseOf(p), ratioOf(p)],
      [poseOf(null), 0.5],
    ]) {
      try {
        const lines = annotationFromPose(cam, pose, LANE_WIDTH_M, ratio, opts);
        // the person drags on the recorded frame: the endpoints go where the lens put them
        if (stalks ? lines.stalks.length >= 2 : lines.horizon) return distortLines(cam, lines);
      } catch {
        /* the next try */
      }
    }
    return null;
  };
  const late = clip?.growth_stage === "late";
  const saved = labels.get(index);
  const draft = drafts.get(index);
  const shown = useMemo(
    () => draft ?? (saved ? linesOf(saved.annotation) : canLabel ? suggest(late) : null),
    [draft, saved, cam, frame, attitude, canLabel, late],
  );
  const source = draft ? "edited" : saved ? "saved" : shown ? "suggested" : "none";
  const shownKey = shown ? `${index}:${JSON.stringify(shown)}` : "";

  // -- the live preview ---------------------------------------------------------------------
  const previewer = useMemo(
    () =>
      latestOnly(
        (body) => post("/labels/preview", body),
        PREVIEW_INTERVAL_MS,
      ),
    [],
  );
  useEffect(() => () => previewer.stop(), []);
  useEffect(() => {
    previewer.cancel();
    setPreview(null);
  }, [index]);
  useEffect(() => {
    if (!canLabel || !shown || source === "saved" || playing) return;
    const key = shownKey;
    previewer.push(
      { sha256: sha, frame_index: index, annotation: shown },
      (result) => setPreview({ key, result }),
      (err) => setPreview({ key, error: err instanceof ApiError ? err : new ApiError(String(err), 0) }),
    );
  }, [shownKey, playing]);

  const edit = (lines) => setDrafts((m) => new Map(m).set(index, lines));

  async function save() {
    if (!canLabel || !shown || saving?.state === "saving" || playing) return;
    const at = index, lines = shown;
    setSaving({ state: "saving", index: at });
    try {
      const label = await request("PUT", `/clips/${sha}/frames/${at}/label`, { json: { annotation: lines } });
      setLabels((m) => new Map(m).set(at, label));
      setDrafts((m) => {
        const next = new Map(m);
        next.delete(at);
        return next;
      });
      setCopied(lines);
      setSaving({ state: "saved", index: at, label });
      setClip((c) => c && { ...c, labelled_frames: labels.has(at) ? c.labelled_frames : c.labelled_frames + 1 });
      if (at === index && at < n - 1) setIndex(at + 1);
    } catch (err) {
      setSaving({ state: "failed", index: at, message: err instanceof Error ? err.message : String(err) });
    }
  }
  const lastLines = () => {
    if (copied) return copied;
    let near = null; // else the label of the nearest frame before this one
    for (const l of labels.values()) if (l.frame_index < index && (!near || l.frame_index > near.frame_index)) near = l;
    return near ? linesOf(near.annotation) : null;
  };
  const copyLast = () => {
    const lines = lastLines();
    if (canLabel && lines && !playing) edit(lines);
  };
  const restart = () => {
    if (!canLabel || playing) return;
    const lines = suggest(!!shown && !shown.horizon);
    if (lines) edit(lines);
  };
  const setMode = (stalks) => {
    if (!shown || stalks === !shown.horizon) return;
    const fresh = suggest(stalks);
    if (!fresh) return;
    edit(stalks ? { ...shown, horizon: null, stalks: fresh.stalks } : { ...shown, horizon: fresh.horizon, stalks: [] });
  };
  const addStalk = () => {
    if (!shown || !cam) return;
    const k = shown.stalks.length;
    const x = ((k % 6) + 1) * (cam.width / 7);
    edit({ ...shown, stalks: [...shown.stalks, [[x, cam.height * 0.85], [x, cam.height * 0.45]]] });
  };
  const removeStalk = () => shown && shown.stalks.length > 0 && edit({ ...shown, stalks: shown.stalks.slice(0, -1) });

  // -- playing ---------------------------------------------------------------------------
  const indexRef = useRef(index);
  indexRef.current = index;
  const framesRef = useRef(frames);
  framesRef.current = frames;
  useEffect(() => {
    if (!playing || !clip) return;
    const fs = clip.frames;
    let at = indexRef.current >= n - 1 ? 0 : indexRef.current; // at the end: from the start
    let clock = fs[at].stamp_s; // clip time on screen
    let last = performance.now();
    let raf = 0;
    setIndex(at);
    const tick = (now) => {
      const dt = ((now - last) / 1000) * speed;
      last = now;
      let next = at;
      while (next + 1 < n && fs[next + 1].stamp_s <= clock + dt) next++;
      if (next !== at && !framesRef.current.image(next)) {
        setBuffering(true); // wait for the frame: the clip's time stands still
      } else {
        setBuffering(false);
        clock += dt;
        if (next !== at) {
          at = next;
          setIndex(at);
        }
      }
      if (at >= n - 1) {
        setPlaying(false);
        return;
      }
      raf = requestAnimationFrame(tick);
    };
    raf = requestAnimationFrame(tick);
    return () => {
      cancelAnimationFrame(raf);
      setBuffering(false);
    };
  }, [playing, speed, clip]);

  // the frame in the URL (replaced, not pushed: a reload or a shared link lands on it)
  useEffect(() => {
    if (playing || !clip) return;
    const t = setTimeout(() => history.replaceState(null, "", `/clips/${sha}?frame=${index}`), URL_SYNC_MS);
    return () => clearTimeout(t);
  }, [index, playing, clip]);

  // -- keys ------------------------------------------------------------------------------
  const keyActions = useRef(/** @type {any} */ ({}));
  keyActions.current = {
    play: () => n > 1 && setPlaying((p) => !p),
    step: (d) => {
      setPlaying(false);
      setIndex(indexRef.current + d);
    },
    save,
    copyLast,
    restart,
    reason: (i) => reason.pick(REASONS[i][0]),
  };
  useEffect(() => {
    const onKey = (e) => {
      if (e.ctrlKey || e.metaKey || e.altKey) return;
      const t = /** @type {HTMLElement} */ (e.target);
      const typing = t.closest?.("textarea, select, input:not([type=range])");
      if (typing) return;
      // a focused button would also take Space as a click: the key means play / pause here
      if (e.key === " " && t.closest?.("button")) t.blur();
      const a = keyActions.current;
      const k = e.key;
      if (k === " ") a.play();
      else if (k === "ArrowLeft" || k === "ArrowRight") a.step((k === "ArrowLeft" ? -1 : 1) * (e.shiftKey ? 10 : 1));
      else if (k === "s" || k === "S") a.save();
      else if (k === "c" || k === "C") a.copyLast();
      else if (k === "m" || k === "M") a.restart();
      else if (/^[1-8]$/.test(k)) a.reason(Number(k) - 1);
      else return;
      e.preventDefault();
    };
    addEventListener("keydown", onKey);
    return () => removeEventListener("keydown", onKey);
  }, []);

  // -- what is on screen -------------------------------------------------------------------
  if (error) {
    return html`<main class="page"><h1>Clip</h1><p class="notice error">${error}</p>
      <p><${Link} href="/clips">All clips</${Link}></p></main>`;
  }
  if (!clip) return html`<main class="page"><h1>Clip</h1><p class="muted">Loading…</p></main>`;
  const robot = state.robots.get(clip.robot_id)?.name ?? `robot ${clip.robot_id}`;
  const title = html`<div class="fleet-head">
    <h1>${robot}: ${TRIGGER_TEXT[clip.trigger] ?? clip.trigger}${clip.intervention_cause ? ` (${clip.intervention_cause.replace(/_/g, " ")})` : ""}</h1>
    <${Link} href=${`/clips?robot_id=${clip.robot_id}`} class="btn small secondary">${robot}'s clips</${Link}>
  </div>`;
  if (clip.state !== "stored" || !frame || !cam) {
    return html`<main class="page">${title}
      <p class="notice" data-testid="clip-not-here">This clip is still on the robot: ${Math.floor((100 * clip.bytes_received) / Math.max(1, clip.bytes))} %
        of it has arrived. Robots send clips between rows, or at once when a person asks for one
        (on the clips list).</p></main>`;
  }

  const w = frame.width, h = frame.height;
  const editable = canLabel && !playing && !!shown;
  const current = preview && preview.key === shownKey ? preview : null;
  const refused = current?.error && current.error.status === 422 ? current.error.message : "";
  const failed = current?.error && current.error.status !== 422 ? current.error.message : "";
  // while the newest lines are on their way, the last answer stays, greyed
  const values = source === "saved" ? saved : current ? current.result ?? null : preview?.result ?? null;
  const savedHere = saving && saving.index === index ? saving : null;
  const sawSaved = saving?.state === "saved" && saving.index !== index ? saving : null;
  const stalksMode = !!shown && !shown.horizon;
  const note = buffering ? "loading frames…" : !frames.image(index) ? (frames.error || "loading the frame…") : "";

  return html`<main class="page clip-page">
    ${title}
    <p class="muted clip-summary">
      ${[
        clip.row ? `Row ${clip.row}${clip.distance_m !== null ? ` at ${fmt(clip.distance_m)} m` : ""}` : null,
        clip.growth_stage ? `${clip.growth_stage} season` : null,
        `model ${clip.model_version ?? "—"}`,
        `${n} frames, ${clip.labelled_frames} labelled`,
      ]
        .filter(Boolean)
        .join(" · ")}
      ${clip.run_id && html` · <${Link} href=${`/clips?run_id=${encodeURIComponent(clip.run_id)}`}>clips of this run</${Link}>`}
      ${" · "}<a href=${clip.download_url} download data-testid="download">download</a>
    </p>
    <div class="clip-grid">
      <div class="clip-main">
        <${RowEditor} width=${w} height=${h} image=${frames.image(index)} imageUrl=${frames.url(index)}
          lines=${playing && source !== "saved" ? null : shown} model=${model} editable=${editable}
          onChange=${(lines) => edit(lines)} note=${note} />
        <div class="transport" data-testid="transport">
          <button type="button" class="btn play" data-testid="play" aria-label=${playing ? "pause" : "play"}
            disabled=${n < 2} onClick=${() => setPlaying((p) => !p)}>${playing ? "❚❚ Pause" : "▶ Play"}</button>
          <button type="button" class="btn secondary" aria-label="previous frame" data-testid="prev"
            disabled=${index === 0} onClick=${() => keyActions.current.step(-1)}>◀</button>
          <button type="button" class="btn secondary" aria-label="next frame" data-testid="next"
            disabled=${index >= n - 1} onClick=${() => keyActions.current.step(1)}>▶</button>
          <div class="scrubber">
            <input type="range" min="0" max=${n - 1} step="1" value=${index} aria-label="frame" data-testid="scrubber"
              onInput=${(e) => {
                setPlaying(false);
                setIndex(Number(e.currentTarget.value));
              }} />
            <${Marks} n=${n} labels=${labels} drafts=${drafts} triggerIndex=${triggerIndex} />
          </div>
          <button type="button" class="btn secondary small" data-testid="speed"
            onClick=${() => setSpeed((s) => SPEEDS[(SPEEDS.indexOf(s) + 1) % SPEEDS.length])}>${speed === 1 ? "1×" : "¼×"}</button>
        </div>
        <p class="frame-pos" data-testid="frame-pos">
          Frame <strong>${index + 1}</strong> of ${n} · <strong>${signed(frame.stamp_s - t0, 2)} s</strong> from the trigger
          ${saved ? html` · <span class="ok">labelled</span>` : ""}${draft ? html` · <span class="edited-word">edited, not saved</span>` : ""}
        </p>
        <p class="legend line-legend">
          <span><span class="swatch" style=${{ background: LINE_STYLE.left_row.color }}></span>L left row</span>
          <span><span class="swatch" style=${{ background: LINE_STYLE.right_row.color }}></span>R right row</span>
          <span><span class="swatch" style=${{ background: LINE_STYLE.horizon.color }}></span>H horizon</span>
          <span><span class="swatch" style=${{ background: LINE_STYLE.stalks.color }}></span>S stalks</span>
          <span><span class="swatch dashed"></span>the model's rows${frame.perception ? "" : " (no output on this frame)"}</span>
        </p>
      </div>
      <aside class="clip-side">
        <section class="panel label-panel" data-testid="label-panel">
          <h2>Label frame ${index + 1}</h2>
          ${playing
            ? html`<p class="muted">Pause to label a frame.</p>`
            : html`
              <p class="muted" data-testid="lines-source">${
                source === "saved"
                  ? `Saved by ${who(saved.labelled_by)}${canLabel ? ": drag a point to change it." : "."}`
                  : source === "edited"
                    ? "Your lines, not saved yet."
                    : source === "suggested"
                      ? "Started from the model's φ and d: drag the points onto the rows where they meet the ground, and the horizon."
                      : "No label on this frame."
              }</p>
              ${!canLabel &&
              html`<p class="notice" data-testid="viewer-notice">You can watch this clip and see its labels.
                ${" " + labelReason[0].toUpperCase() + labelReason.slice(1)} and give clips their reason.</p>`}
              <div class=${"readout" + (current || source === "saved" ? "" : " stale")} data-testid="readout"
                data-state=${refused ? "refused" : source === "saved" ? "saved" : current ? "current" : shown ? "pending" : "none"}>
                <div><span>φ</span><strong data-testid="readout-heading">${fmt(values?.heading_deg, 2, "°")}</strong></div>
                <div><span>d</span><strong data-testid="readout-ratio">${fmt(values?.distance_ratio, 3)}</strong></div>
                <div class="small-values"><span>roll ${fmt(values?.roll_deg, 1, "°")}</span><span>pitch ${fmt(values?.pitch_deg, 1, "°")}</span></div>
              </div>
              ${refused && html`<p class="notice error refusal" data-testid="refusal">${refused}</p>`}
              ${failed && html`<p class="notice error" data-testid="preview-failed">φ and d could not be computed: ${failed}</p>`}
              <div class="buttons label-buttons">
                <${GatedButton} role="agronomist" what="label frames" class="primary" testid="save"
                  disabled=${!shown || savedHere?.state === "saving"} onClick=${save}>Save <span class="key-hint">S</span></${GatedButton}>
                <${GatedButton} role="agronomist" what="label frames" quiet class="secondary" testid="copy-last"
                  disabled=${!lastLines()} onClick=${copyLast}>Copy last lines <span class="key-hint">C</span></${GatedButton}>
                <${GatedButton} role="agronomist" what="label frames" quiet class="secondary" testid="from-model"
                  disabled=${!shown} onClick=${restart}>From the model <span class="key-hint">M</span></${GatedButton}>
                <button type="button" class="btn secondary" data-testid="next-frame" disabled=${index >= n - 1}
                  onClick=${() => keyActions.current.step(1)}>Next frame <span class="key-hint">→</span></button>
              </div>
              ${savedHere?.state === "saving" && html`<p class="muted">Saving…</p>`}
              ${savedHere?.state === "failed" &&
              html`<p class="notice error" data-testid="save-failed"><strong>Not saved:</strong> ${savedHere.message}
                <button type="button" class="btn small" onClick=${save}>Retry</button></p>`}
              ${sawSaved &&
              html`<p class="notice saved-note" data-testid="saved">Saved frame ${sawSaved.index + 1}: φ ${fmt(sawSaved.label.heading_deg, 2)}°,
                d ${fmt(sawSaved.label.distance_ratio, 3)}.</p>`}
              ${canLabel &&
              html`<div class="choices mode" role="radiogroup" aria-label="what fixes the camera's tilt">
                <button type="button" role="radio" aria-checked=${!stalksMode} class=${"choice" + (!stalksMode ? " selected" : "")}
                  data-testid="mode-horizon" onClick=${() => setMode(false)}>Horizon</button>
                <button type="button" role="radio" aria-checked=${stalksMode} class=${"choice" + (stalksMode ? " selected" : "")}
                  data-testid="mode-stalks" onClick=${() => setMode(true)}>Stalks (horizon hidden)</button>
                ${stalksMode &&
                html`<button type="button" class="btn small secondary" data-testid="add-stalk" onClick=${addStalk}>+ stalk</button>
                  <button type="button" class="btn small secondary" data-testid="remove-stalk"
                    disabled=${shown.stalks.length === 0} onClick=${removeStalk}>− stalk</button>`}
              </div>`}
              <p class="muted small" data-testid="camera-note">φ, d, roll and pitch from the server, with ${
                clip.calibration.default ? "the default camera (no calibration is set for this robot)" : "this robot's camera calibration"
              }.</p>
            `}
        </section>
        <${ReasonPanel} clip=${clip} reason=${reason} />
        <section class="panel">
          <h2>This frame</h2>
          <${FrameFacts} frame=${frame} t0=${t0} />
        </section>
      </aside>
    </div>
    <section class="panel">
      <h2>Telemetry</h2>
      <${ClipCharts} frames=${clip.frames} t0=${t0} index=${index} labels=${labels}
        onSeek=${(i) => {
          setPlaying(false);
          setIndex(i);
        }} />
    </section>
    <section class="panel keys" data-testid="keys">
      <h2>Keys on a laptop</h2>
      <dl class="summary">${KEYS.map(([k, what]) => html`<dt><kbd>${k}</kbd></dt><dd>${what}</dd>`)}</dl>
    </section>
  </main>`;
}
