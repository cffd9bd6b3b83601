// @ts-check
// Admin: users (add, role, disable, reset password), robots (register — the key shown once
// with a copy button —, disable, new key) and the audit log with filters. Others see the
// controls disabled with the reason; the server refuses them anyway.

import { can, get, getAll, patch, post, session } from "../lib/api.js";
import { html, useEffect, useRef, useState } from "../lib/preact.js";
import { onCatchUp } from "../lib/stream.js";
import { ConfirmButton } from "../components/confirm-button.js";
import { GatedButton, roleReason } from "../components/gated.js";
import { DataTable } from "../components/table.js";

const ROLES = ["viewer", "agronomist", "admin"];
const AUDIT_PAGE = 100;
const DAY_MS = 86_400_000;
const when = (utc) => (utc ? utc.slice(0, 19).replace("T", " ") : "");

/** Copy text: the Clipboard API needs HTTPS; on a farm LAN over HTTP select-and-copy works. */
async function copyText(input) {
  try {
    await navigator.clipboard.writeText(input.value);
    return true;
  } catch {
    input.select();
    return document.execCommand("copy");
  }
}

/** A robot key, shown this once, with a copy button. */
function KeyOnce({ title, robotKey, onDismiss }) {
  const ref = useRef(/** @type {HTMLInputElement | null} */ (null));
  const [copied, setCopied] = useState("");
  return html`<div class="notice key-once" data-testid="robot-key">
    <strong>${title}</strong>
    <p>This key is shown once: put it on the robot now. The server keeps only its hash.</p>
    <div class="buttons">
      <input ref=${ref} readonly value=${robotKey} data-testid="robot-key-value" class="key-text"
        onFocus=${(e) => e.currentTarget.select()} />
      <button type="button" class="btn" data-testid="copy-key"
        onClick=${async () => setCopied((await copyText(ref.current)) ? "Copied." : "Select the key and copy it by hand.")}>
        Copy</button>
      <button type="button" class="btn secondary" onClick=${onDismiss}>I have stored it</button>
    </div>
    ${copied && html`<p class="ok">${copied}</p>`}
  </div>`;
}

function UserRow({ u, onChanged }) {
  const [password, setPassword] = useState("");
  const [msg, setMsg] = useState(/** @type {{ok: boolean, text: string} | null} */ (null));
  const reason = roleReason("admin", "manage users");
  // the server refuses it too: an admin cannot disable or demote themself
  const self = session()?.name?.toLowerCase() === u.name.toLowerCase();
  const selfReason = self ? "you cannot disable or demote yourself; ask another admin" : "";
  const change = (body, done) =>
    patch(`/users/${u.id}`, body)
      .then(() => {
        setMsg({ ok: true, text: done });
        onChanged();
      })
      .catch((e) => setMsg({ ok: false, text: e.message }));
  return html`<tr data-testid="user-row" data-name=${u.name}>
    <td><strong>${u.name}</strong>${u.disabled && html` <span class="state offline">disabled</span>`}</td>
    <td>
      <select aria-label=${`role of ${u.name}`} value=${u.role} disabled=${!!(reason || selfReason)}
        title=${reason || selfReason}
        onChange=${(e) => change({ role: e.currentTarget.value }, `role is now ${e.currentTarget.value}`)}>
        ${ROLES.map((r) => html`<option value=${r}>${r}</option>`)}
      </select>
    </td>
    <td>
      ${u.disabled
        ? html`<${GatedButton} role="admin" what="manage users"
            onClick=${() => change({ disabled: false }, "enabled")}>Enable</${GatedButton}>`
        : html`<span data-testid="disable-user" class="gated"><${ConfirmButton}
            disabled=${!!(reason || selfReason)} reason=${reason || selfReason}
            confirmText=${`Tap again to disable ${u.name}`}
            onConfirm=${() => change({ disabled: true }, "disabled: their sessions are ended")}>Disable</${ConfirmButton}>
            ${selfReason && html`<small class="reason">${selfReason}</small>`}</span>`}
    </td>
    <td>
      <div class="buttons">
        <input type="password" aria-label=${`new password for ${u.name}`} placeholder="new password"
          autocomplete="new-password" value=${password} disabled=${!!reason}
          onInput=${(e) => setPassword(e.currentTarget.value)} />
        <${GatedButton} role="admin" what="manage users" disabled=${!password}
          onClick=${() => change({ password }, "password reset: their sessions are ended").then(() => setPassword(""))}>
          Reset password</${GatedButton}>
      </div>
      ${msg && html`<small class=${msg.ok ? "ok" : "bad"}>${msg.text}</small>`}
    </td>
  </tr>`;
}

function Users() {
  const [users, setUsers] = useState(/** @type {any[] | null} */ (null));
  const [error, setError] = useState("");
  const [form, setForm] = useState({ name: "", role: "viewer", password: "" });
  const [addMsg, setAddMsg] = useState(/** @type {{ok: boolean, text: string} | null} */ (null));
  const reason = roleReason("admin", "manage users");
  const load = () => {
    if (!can("admin")) return;
    getAll("/users").then(setUsers).catch((e) => setError(e.message));
  };
  useEffect(load, []);
  return html`<section class="panel" data-testid="users">
    <h2>Users</h2>
    ${reason && html`<p class="muted">${reason}: the list is theirs to see.</p>`}
    ${error && html`<p class="notice error">${error}</p>`}
    ${users &&
    html`<div class="table-scroll"><table class="stack">
      <thead><tr><th>Name</th><th>Role</th><th>Account</th><th>Password</th></tr></thead>
      <tbody>${users.map((u) => html`<${UserRow} key=${u.id} u=${u} onChanged=${load} />`)}</tbody>
    </table></div>`}
    <fieldset>
      <legend>Add a user</legend>
      <div class="inline-form">
        <div><label for="nu-name">Name</label>
          <input id="nu-name" value=${form.name} disabled=${!!reason} autocomplete="off"
            onInput=${(e) => setForm({ ...form, name: e.currentTarget.value })} /></div>
        <div><label for="nu-role">Role</label>
          <select id="nu-role" value=${form.role} disabled=${!!reason}
            onChange=${(e) => setForm({ ...form, role: e.currentTarget.value })}>
            ${ROLES.map((r) => html`<option value=${r}>${r}</option>`)}
          </select></div>
        <div><label for="nu-pass">Password</label>
          <input id="nu-pass" type="password" autocomplete="new-password" value=${form.password}
            disabled=${!!reason} onInput=${(e) => setForm({ ...form, password: e.currentTarget.value })} /></div>
      </div>
      <div class="buttons">
        <${GatedButton} role="admin" what="manage users" testid="add-user"
          disabled=${!form.name || !form.password}
          onClick=${() =>
            post("/users", form)
              .then((u) => {
                setAddMsg({ ok: true, text: `Added ${u.name} (${u.role}).` });
                setForm({ name: "", role: "viewer", password: "" });
                load();
              })
              .catch((e) => setAddMsg({ ok: false, text: e.message }))}>Add user</${GatedButton}>
      </div>
      ${addMsg && html`<p class=${addMsg.ok ? "ok" : "notice error"}>${addMsg.text}</p>`}
    </fieldset>
  </section>`;
}

function Robots() {
  const [robots, setRobots] = useState(/** @type {any[] | null} */ (null));
  const [error, setError] = useState("");
  const [name, setName] = useState("");
  const [key, setKey] = useState(/** @type {{title: string, key: string} | null} */ (null));
  const reason = roleReason("admin", "manage robots");
  const load = () => getAll("/robots").then(setRobots).catch((e) => setError(e.message));
  useEffect(() => {
    load();
    return onCatchUp(load);
  }, []);
  const fail = (e) => setError(e.message);
  return html`<section class="panel" data-testid="robots">
    <h2>Robots</h2>
    ${error && html`<p class="notice error">${error}</p>`}
    ${key && html`<${KeyOnce} title=${key.title} robotKey=${key.key} onDismiss=${() => setKey(null)} />`}
    ${robots &&
    html`<div class="table-scroll"><table class="stack">
      <thead><tr><th>Name</th><th>Link</th><th>Model</th><th>Account</th><th>Key</th></tr></thead>
      <tbody>
        ${robots.map(
          (r) => html`<tr key=${r.id} data-testid="robot-row" data-name=${r.name}>
            <td><strong>${r.name}</strong>${r.disabled && html` <span class="state offline">disabled</span>`}</td>
            <td>${r.link}</td>
            <td>${r.model_version ?? "—"}</td>
            <td>${r.disabled
              ? html`<${GatedButton} role="admin" what="manage robots"
                  onClick=${() => patch(`/robots/${r.id}`, { disabled: false }).then(load).catch(fail)}>Enable</${GatedButton}>`
              : html`<${ConfirmButton} disabled=${!!reason} reason=${reason}
                  confirmText=${`Tap again to disable ${r.name}`}
                  onConfirm=${() => patch(`/robots/${r.id}`, { disabled: true }).then(load).catch(fail)}>Disable</${ConfirmButton}>`}</td>
            <td><${ConfirmButton} disabled=${!!reason} reason=${reason}
              confirmText="Tap again: the old key stops working"
              onConfirm=${() =>
                post(`/robots/${r.id}/key`)
                  .then((k) => setKey({ title: `New key for ${k.name}`, key: k.key }))
                  .catch(fail)}>New key</${ConfirmButton}></td>
          </tr>`,
        )}
      </tbody>
    </table></div>`}
    ${reason && html`<p class="reason">${reason}</p>`}
    <fieldset>
      <legend>Register a robot</legend>
      <label for="nr-name">Name (letters, digits, . _ -)</label>
      <div class="buttons">
        <input id="nr-name" value=${name} disabled=${!!reason} autocomplete="off"
          onInput=${(e) => setName(e.currentTarget.value)} />
        <${GatedButton} role="admin" what="manage robots" testid="register-robot" disabled=${!name}
          onClick=${() =>
            post("/robots", { name })
              .then((r) => {
                setKey({ title: `Registered ${r.name}`, key: r.key });
                setName("");
                setError("");
                load();
              })
              .catch(fail)}>Register</${GatedButton}>
      </div>
    </fieldset>
  </section>`;
}

function Audit() {
  const [filters, setFilters] = useState({ actor: "", action: "", from: "", to: "" });
  const [items, setItems] = useState(/** @type {any[]} */ ([]));
  const [total, setTotal] = useState(0);
  const [error, setError] = useState("");
  const allowed = can("admin");
  const query = (offset) => ({
    actor: filters.actor.trim(),
    action: filters.action.trim(),
    since: filters.from ? `${filters.from}T00:00:00Z` : "",
    until: filters.to ? new Date(Date.parse(`${filters.to}T00:00:00Z`) + DAY_MS).toISOString() : "",
    limit: AUDIT_PAGE,
    offset,
  });
  const load = (offset = 0) => {
    if (!allowed) return;
    get("/audit", query(offset))
      .then((p) => {
        setItems((old) => (offset === 0 ? p.items : [...old, ...p.items]));
        setTotal(p.total);
        setError("");
      })
      .catch((e) => setError(e.message));
  };
  useEffect(() => load(0), [filters.actor, filters.action, filters.from, filters.to]);
  const set = (k) => (e) => setFilters({ ...filters, [k]: e.currentTarget.value });
  return html`<section class="panel" data-testid="audit">
    <h2>Audit log</h2>
    ${!allowed && html`<p class="reason">only admins can read the audit log</p>`}
    <form class="filters" onSubmit=${(e) => e.preventDefault()}>
      <div><label for="au-actor">Actor (exact, e.g. user:ann)</label>
        <input id="au-actor" data-testid="audit-actor" value=${filters.actor} disabled=${!allowed}
          onChange=${set("actor")} /></div>
      <div><label for="au-action">Action (exact, e.g. help.answer)</label>
        <input id="au-action" data-testid="audit-action" value=${filters.action} disabled=${!allowed}
          onChange=${set("action")} /></div>
      <div><label for="au-from">From (UTC day)</label>
        <input id="au-from" type="date" value=${filters.from} disabled=${!allowed} onChange=${set("from")} /></div>
      <div><label for="au-to">To (UTC day)</label>
        <input id="au-to" type="date" value=${filters.to} disabled=${!allowed} onChange=${set("to")} /></div>
    </form>
    ${error && html`<p class="notice error">${error}</p>`}
    ${allowed &&
    html`<${DataTable}
        testid="audit-table"
        caption=${`${items.length} of ${total} entries`}
        filename="audit.csv"
        rows=${items}
        rowKey=${(a) => a.id}
        columns=${[
          { key: "time_utc", label: "Time (UTC)", format: (a) => when(a.time_utc) },
          { key: "actor", label: "Actor" },
          { key: "action", label: "Action" },
          { key: "target", label: "Target" },
          { key: "detail", label: "Detail" },
        ]}
      />
      ${items.length < total &&
      html`<button type="button" class="btn secondary" onClick=${() => load(items.length)}>
        Show ${Math.min(AUDIT_PAGE, total - items.length)} more</button>`}`}
  </section>`;
}

export default function Admin() {
  return html`<main class="page admin-page">
    <h1>Admin</h1>
    <${Users} />
    <${Robots} />
    <${Audit} />
  </main>`;
}
