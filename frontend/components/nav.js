// @ts-check
// The top bar: where to go, who is logged in, log out.
import { logout, session } from "../lib/api.js";
import { html } from "../lib/preact.js";
import { navigate } from "../lib/router.js";
import { useStore } from "../lib/store.js";

const LINKS = [
  ["/", "Fleet"],
  ["/start", "Start a row"],
  ["/help", "Help"],
  ["/dashboard", "Dashboard"],
  ["/models", "Models"],
  ["/clips", "Clips"],
  ["/admin", "Admin"],
];

/** A link that routes inside the app (no page load). */
export function Link({ href, children, ...rest }) {
  return html`<a
    href=${href}
    ...${rest}
    onClick=${(e) => {
      if (e.ctrlKey || e.metaKey || e.shiftKey || e.button !== 0) return;
      e.preventDefault();
      navigate(href);
    }}
    >${children}</a
  >`;
}

/** @param {{path: string}} props */
export function Nav({ path }) {
  const s = session();
  const openHelp = useStore((st) => [...st.help.values()].filter((h) => h.state === "open").length);
  const active = (href) => (href === "/" ? path === "/" || path.startsWith("/robots") : path.startsWith(href));
  return html`<header class="topbar">
    <${Link} href="/" class="brand">CropFollow</${Link}>
    <nav>
      ${LINKS.map(
        ([href, label]) =>
          html`<${Link} href=${href} class=${active(href) ? "active" : ""}
            >${label}${href === "/help" && openHelp > 0
              ? html` <span class="badge" data-testid="help-count">${openHelp}</span>`
              : ""}</${Link}
          >`,
      )}
    </nav>
    <div class="who">
      ${s && html`<span class="user">${s.name} <small>(${s.role})</small></span>`}
      <button
        type="button"
        class="btn small"
        data-testid="logout"
        onClick=${async () => {
          await logout().catch(() => {}); // app.js stops the stream and clears the state
          navigate("/login");
        }}
      >
        Log out
      </button>
    </div>
  </header>`;
}
