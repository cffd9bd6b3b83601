// @ts-check
// Log in (the OAuth2 password flow). The token is kept for this tab; after login the person
// goes back to the page they were on (?next=), e.g. when their session expired.
import { ApiError, login, session } from "../lib/api.js";
import { html, useEffect, useRef, useState } from "../lib/preact.js";
import { navigate } from "../lib/router.js";

/** Only a path inside this app: never an open redirect to another site. */
function safeNext(next) {
  return typeof next === "string" && next.startsWith("/") && !next.startsWith("//") && !next.startsWith("/login")
    ? next
    : "/";
}

export default function Login({ query }) {
  const [name, setName] = useState("");
  const [password, setPassword] = useState("");
  const [error, setError] = useState("");
  const [busy, setBusy] = useState(false);
  const nameRef = useRef(/** @type {HTMLInputElement | null} */ (null));
  const next = safeNext(query.next);

  useEffect(() => {
    if (session()) navigate(next, true);
    else nameRef.current?.focus();
  }, []);

  async function submit(e) {
    e.preventDefault();
    setBusy(true);
    setError("");
    try {
      await login(name.trim(), password);
      navigate(next, true);
    } catch (err) {
      setPassword("");
      if (err instanceof ApiError && err.status === 401) setError("Wrong user name or password.");
      else if (err instanceof ApiError && err.status === 429) setError(`Too many tries: ${err.message}`);
      else setError(err instanceof Error ? err.message : String(err));
    } finally {
      setBusy(false);
    }
  }

  return html`<main class="page">
    <form class="login" onSubmit=${submit} data-testid="login-form">
      <h1>CropFollow</h1>
      ${query.reason && !error && html`<p class="notice" data-testid="login-reason">${query.reason}</p>`}
      ${error && html`<p class="notice error" role="alert" data-testid="login-error">${error}</p>`}
      <label for="login-name">User name</label>
      <input
        id="login-name"
        ref=${nameRef}
        autocomplete="username"
        autocapitalize="none"
        spellcheck="false"
        required
        value=${name}
        onInput=${(e) => setName(e.currentTarget.value)}
      />
      <label for="login-password">Password</label>
      <input
        id="login-password"
        type="password"
        autocomplete="current-password"
        required
        value=${password}
        onInput=${(e) => setPassword(e.currentTarget.value)}
      />
      <button class="btn primary" type="submit" disabled=${busy}>${busy ? "Logging in…" : "Log in"}</button>
    </form>
  </main>`;
}
