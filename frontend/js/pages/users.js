// Users (admin): the accounts with their role, state, last login and open sessions;
// create one (name, password, role), change a role, disable or enable, and set a new
// password. Each change is confirmed first and audited by the backend
// (backend/services/users.py), which keeps the last enabled admin (409) and ends the
// sessions of a user disabled or given a new password.

import { confirmAction } from "../core/confirm.js";
import { clear, h } from "../core/dom.js";

const ROLES = [
  ["viewer", "viewer", "watches and reads the archive"],
  ["operator", "operator", "also takes control, moves the box, runs tests"],
  ["admin", "admin", "also manages users, limits, calibration and keys"],
];
const USERNAME_PATTERN = "[a-z0-9_.\\-]{3,32}";
const MIN_PASSWORD = 10;
const MAX_PASSWORD = 1024;

function when(iso) {
  return iso ? new Date(iso).toLocaleString() : "never";
}

function roleSelect(id, selected, attrs = {}) {
  const select = h("select", { id, ...attrs },
    ...ROLES.map(([value, label]) => h("option", { value }, label)));
  select.value = selected;
  return select;
}

function passwordInput(id, label) {
  return h("input", { id, type: "password", autocomplete: "new-password", required: true,
    minlength: MIN_PASSWORD, maxlength: MAX_PASSWORD, "aria-label": label });
}

export function mount(root, ctx) {
  const { api, session, toast } = ctx;
  let unmounted = false;

  const username = h("input", { id: "user-new-name", type: "text", required: true, maxlength: 32,
    pattern: USERNAME_PATTERN, autocomplete: "off", placeholder: "e.g. operator2",
    title: "3-32 characters: a-z, 0-9, '_', '.', '-'" });
  const password = passwordInput("user-new-password", "Password");
  const role = roleSelect("user-new-role", "viewer");
  const error = h("p", { class: "ctl-error", id: "users-error", role: "alert", hidden: true });
  const resetBox = h("div", { id: "user-reset-box" });
  const listBox = h("div", { id: "users-list" });

  root.append(h("div", { class: "users-page" },
    h("h2", null, "Users"),
    h("p", { class: "muted" }, ROLES.map(([name, , what]) => `${name}: ${what}`).join(" · "),
      ". Users are disabled, not deleted, so the event log keeps naming them."),
    h("form", { class: "chart-panel inline-form users-create", id: "user-create-form",
      onsubmit: (event) => { event.preventDefault(); create(); } },
    h("h3", null, "New user"),
    h("label", null, "Name ", username), " ",
    h("label", null, "Password ", password, h("span", { class: "muted" }, ` (${MIN_PASSWORD}+ characters)`)), " ",
    h("label", null, "Role ", role), " ",
    h("button", { type: "submit", id: "user-create", class: "primary", dataset: { needs: "admin" } }, "Create user")),
    error,
    resetBox,
    h("section", { class: "chart-panel" }, h("h3", null, "Accounts"), listBox)));

  function say(message) {
    error.textContent = message;
    error.hidden = !message;
  }

  function fail(what, err) {
    if (unmounted || err.status === 0 || err.status === 401) return;
    say(`${what}: ${err.message}`);
  }

  async function create() {
    say("");
    if (!username.checkValidity() || !password.checkValidity()) {
      say("Name: 3-32 characters from a-z, 0-9, '_', '.', '-'; password: at least 10 characters");
      return;
    }
    try {
      const user = await api.post("/api/users", { username: username.value, password: password.value,
        role: role.value });
      toast(`User ${user.username} created (${user.role})`, "info");
      username.value = "";
      password.value = "";
      await load();
    } catch (err) {
      fail("Create user", err);
    }
  }

  async function patch(user, body, done) {
    say("");
    try {
      await api.patch(`/api/users/${encodeURIComponent(user.username)}`, body);
      toast(done, "info");
    } catch (err) {
      fail(`${user.username}`, err);
    }
    await load();
  }

  async function changeRole(user, select) {
    const to = select.value;
    const details = [`${user.username} becomes ${to}: ${ROLES.find(([name]) => name === to)[2]}.`];
    if (to === "viewer") details.push("If they hold control, they lose it (the box holds).");
    const ok = await confirmAction({ title: `Make ${user.username} ${/^[aeiou]/.test(to) ? "an" : "a"} ${to}?`,
      details, confirm: `Make ${to}` });
    if (!ok) {
      select.value = user.role;
      return;
    }
    await patch(user, { role: to }, `${user.username} is now ${to}`);
  }

  async function toggleDisabled(user) {
    const disable = !user.disabled;
    const ok = await confirmAction({
      title: `${disable ? "Disable" : "Enable"} ${user.username}?`,
      details: disable
        ? [`${user.username} can no longer log in; their ${user.open_sessions} open session(s) end now.`,
          "If they hold control, they lose it (the box holds)."]
        : [`${user.username} can log in again with their password.`],
      confirm: disable ? "Disable" : "Enable",
      danger: disable,
    });
    if (ok) await patch(user, { disabled: disable }, `${user.username} ${disable ? "disabled" : "enabled"}`);
  }

  function showReset(user) {
    say("");
    const input = passwordInput("user-reset-password", `New password for ${user.username}`);
    const form = h("form", { class: "chart-panel inline-form users-reset", id: "user-reset-form",
      onsubmit: async (event) => {
        event.preventDefault();
        if (!input.checkValidity()) {
          say(`A password needs ${MIN_PASSWORD}-${MAX_PASSWORD} characters`);
          return;
        }
        const ok = await confirmAction({ title: `Set a new password for ${user.username}?`,
          details: [`Their ${user.open_sessions} open session(s) end now; they log in with the new one.`],
          confirm: "Set password" });
        if (!ok) return;
        clear(resetBox);
        await patch(user, { password: input.value }, `New password set for ${user.username}: their sessions ended`);
      } },
    h("label", null, `New password for ${user.username} `, input), " ",
    h("button", { type: "submit", id: "user-reset-set", class: "primary", dataset: { needs: "admin" } },
      "Set password"), " ",
    h("button", { type: "button", id: "user-reset-cancel", onclick: () => clear(resetBox) }, "Cancel"));
    clear(resetBox).append(form);
    input.focus();
  }

  function row(user) {
    const me = session.user && session.user.username === user.username;
    const select = roleSelect(`user-role-${user.username}`, user.role,
      { class: "user-role", dataset: { needs: "admin" }, "aria-label": `Role of ${user.username}` });
    select.addEventListener("change", () => changeRole(user, select));
    return h("tr", { dataset: { user: user.username, disabled: String(user.disabled) } },
      h("td", { class: "text" }, user.username, me ? h("span", { class: "muted" }, " (you)") : null),
      h("td", { class: "text" }, select),
      h("td", { class: "text user-state" }, user.disabled ? "disabled" : "enabled"),
      h("td", { class: "text" }, when(user.last_login)),
      h("td", { class: "num" }, String(user.open_sessions)),
      h("td", { class: "text user-actions" },
        h("button", { type: "button", class: "user-toggle",
          dataset: { needs: "admin" }, onclick: () => toggleDisabled(user) },
        user.disabled ? "Enable" : "Disable"), " ",
        h("button", { type: "button", class: "user-reset", dataset: { needs: "admin" },
          onclick: () => showReset(user) }, "Reset password")));
  }

  async function load() {
    if (!session.isAdmin()) {
      clear(listBox).append(h("p", { class: "muted" }, "Only an admin manages users."));
      return;
    }
    let accounts;
    try {
      accounts = await api.get("/api/users");
    } catch (err) {
      fail("Users", err);
      return;
    }
    if (unmounted) return;
    clear(listBox).append(h("table", { class: "steps users-table", id: "users-table" },
      h("thead", null, h("tr", null, ...["user", "role", "state", "last login", "sessions", ""].map((t) =>
        h("th", { scope: "col", class: t === "sessions" ? "num" : "text" }, t)))),
      h("tbody", null, ...accounts.map(row))));
  }

  load();
  return { unmount() { unmounted = true; } };
}
