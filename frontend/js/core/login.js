// The login screen: username and password to POST /api/auth/login (the session
// cookie is set by the server, never stored by the page); refusals shown as the
// server words them (wrong password, too many failed logins).

import { h, clear } from "./dom.js";

/**
 * Render the login form into `root`.
 * @param {HTMLElement} root
 * @param {{api: object, message?: string, onLoggedIn: (user: object) => void}} options
 */
export function mountLogin(root, { api, message = "", onLoggedIn }) {
  const username = h("input", { id: "login-username", name: "username", autocomplete: "username", required: true,
    autocapitalize: "none", spellcheck: "false" });
  const password = h("input", { id: "login-password", name: "password", type: "password",
    autocomplete: "current-password", required: true });
  const error = h("p", { id: "login-error", class: "form-error", role: "alert", hidden: !message }, message);
  const submit = h("button", { type: "submit", id: "login-submit", class: "primary" }, "Log in");

  async function onSubmit(event) {
    event.preventDefault();
    submit.disabled = true;
    error.hidden = true;
    try {
      const reply = await api.post("/api/auth/login", { username: username.value.trim(), password: password.value });
      onLoggedIn(reply.user);
    } catch (failure) {
      password.value = "";
      error.textContent = failure.status === 429
        ? "Too many failed logins: wait a moment before trying again."
        : failure.message;
      error.hidden = false;
      password.focus();
    } finally {
      submit.disabled = false;
    }
  }

  clear(root).append(
    h("form", { class: "login-card", onsubmit: onSubmit, "aria-labelledby": "login-title" },
      h("h1", { id: "login-title" }, "LBCB Operation Manager"),
      h("p", { class: "muted" }, "Log in to operate or watch the box."),
      h("label", { for: "login-username" }, "Username"), username,
      h("label", { for: "login-password" }, "Password"), password,
      error,
      submit));
  username.focus();
}
