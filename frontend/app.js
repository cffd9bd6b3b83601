// @ts-check
// The app's shell: routes → views (each loaded on first use with import()), the top bar,
// the stream banner and the e-stop dock on every screen but the login page.

import { onSessionChange, session, toLogin } from "./lib/api.js";
import { html, render, useEffect, useState } from "./lib/preact.js";
import { match, parseQuery, useLocation } from "./lib/router.js";
import * as store from "./lib/store.js";
import * as stream from "./lib/stream.js";
import { EStopButton } from "./components/estop.js";
import { Nav } from "./components/nav.js";
import { StreamBanner } from "./components/stream-banner.js";

/** @type {Map<string, Promise<any>>} */
const modules = new Map();
function load(view) {
  if (!modules.has(view)) modules.set(view, import(`./views/${view}.js`));
  return /** @type {Promise<any>} */ (modules.get(view));
}

function NotFound({ path }) {
  return html`<main class="page"><h1>No such page</h1><p>There is no screen at ${path}.</p>
    <p><a href="/">Back to the fleet</a></p></main>`;
}

/** The e-stop's targets: the robot of a robot screen, otherwise every robot (stop all). */
function EStopDock({ view, params }) {
  const ids = store.useStore((s) =>
    [...s.robots.values()].filter((r) => !r.disabled).map((r) => r.id),
  );
  if (view === "robot" && params.id) {
    const id = Number(params.id);
    return html`<${EStopButton} key=${"robot" + id} robotIds=${[id]} />`;
  }
  return html`<${EStopButton} key="all" robotIds=${ids} label="STOP ALL" />`;
}

function App() {
  const { path, search } = useLocation();
  const [, setSessionVersion] = useState(0);
  const [loaded, setLoaded] = useState(/** @type {{view: string, View: any} | null} */ (null));
  const [failed, setFailed] = useState("");
  const found = match(path);
  const authed = !!session();

  useEffect(() => onSessionChange(() => setSessionVersion((n) => n + 1)), []);
  useEffect(() => {
    if (found?.view !== "login" && !authed) toLogin();
  }, [path, authed]);
  useEffect(() => {
    if (authed) {
      stream.start();
    } else {
      stream.stop();
      store.reset(); // the next person must not see the last one's live state
    }
  }, [authed]);
  useEffect(() => {
    if (!found) return;
    let live = true;
    setFailed("");
    load(found.view)
      .then((m) => live && setLoaded({ view: found.view, View: m.default }))
      .catch((err) => live && setFailed(`${found.view}: ${err.message}`));
    return () => {
      live = false;
    };
  }, [found?.view]);

  if (!found) return html`<${NotFound} path=${path} />`;
  const query = parseQuery(search);
  const page = failed
    ? html`<main class="page"><h1>This screen did not load</h1><p class="error">${failed}</p>
        <button class="btn" onClick=${() => location.reload()}>Reload</button></main>`
    : loaded && loaded.view === found.view
      ? html`<${loaded.View} key=${path} params=${found.params} query=${query} />`
      : html`<main class="page"><p class="boot">Loading…</p></main>`;
  if (found.view === "login") return page;
  if (!authed) return null;
  return html`<div class="shell">
    <${Nav} path=${path} />
    <${StreamBanner} />
    ${page}
    <${EStopDock} view=${found.view} params=${found.params} />
  </div>`;
}

const root = /** @type {HTMLElement} */ (document.getElementById("app"));
root.textContent = ""; // the "Loading…" line index.html shows until this module runs
render(html`<${App} />`, root);
