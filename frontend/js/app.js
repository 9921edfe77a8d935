// The shell: login, the hash router with lazily imported pages (a "Loading…" placeholder
// until a page has something to show), the header (navigation, units, user, Hold and
// E-STOP), the status bar, the connection and restart banners and toasts. A station of
// several boxes (core/station.js) adds the Station page to the navigation, and its Hold and
// E-STOP act on every box.

import { api } from "./core/api.js";
import { sendCommand, startCommands, stopCommands } from "./core/commands.js";
import { boxCommand, emergencyStopAll, station } from "./core/station.js";
import { clear, h } from "./core/dom.js";
import { live } from "./core/live.js";
import { session } from "./core/session.js";
import { units } from "./core/units.js";
import { mountLogin } from "./core/login.js";
import { mountStatusBar } from "./core/statusbar.js";
import { watchRestarts } from "./core/restart_banner.js";
import { toast } from "./core/toasts.js";
import { watchPermissions } from "./core/permissions.js";

const ROUTES = {
  monitor: "Monitor",
  control: "Control",
  station: "Station",
  hybrid: "Hybrid",
  settings: "Settings",
  archive: "Archive",
  view3d: "3D view",
  invitations: "Invitations",
  users: "Users",
};
const ADMIN_ROUTES = new Set(["invitations", "users"]);   // not in the navigation of other roles
const STATION_ROUTES = new Set(["station"]);              // in the navigation of a station of several boxes
const DEFAULT_ROUTE = "monitor";
const STALE_CHECK_MS = 250;

const ctx = { api, live, sendCommand, units, session, toast, station };
const els = {
  login: document.getElementById("login"),
  shell: document.getElementById("shell"),
  header: document.getElementById("header"),
  statusbar: document.getElementById("statusbar"),
  banner: document.getElementById("banner"),
  restart: document.getElementById("restart"),
  main: document.getElementById("main"),
};
let current = null;          // {name, page} of the mounted page
let routing = 0;             // increments per navigation: a slow import never mounts over a newer page
let statusBar = null;
let restarts = null;
let loading = null;          // {placeholder, observer} while a page has nothing to show
let staleTimer = 0;
const offs = [];

function routeName() {
  const name = location.hash.replace(/^#\/?/, "").split(/[/?]/)[0];
  return name in ROUTES ? name : null;
}

async function navigate() {
  const name = routeName();
  if (name === null) {
    location.replace(`#/${DEFAULT_ROUTE}`);
    return;
  }
  if (current && current.name === name) return;
  const token = ++routing;
  unmountPage();
  for (const link of els.header.querySelectorAll("nav a")) {
    if (link.dataset.route === name) link.setAttribute("aria-current", "page");
    else link.removeAttribute("aria-current");
  }
  document.title = `${ROUTES[name]} · LBCB Operation Manager`;
  const root = h("section", { class: "page", id: `page-${name}`, "aria-label": ROUTES[name] });
  showLoading(name, root);
  els.main.append(root);
  try {
    const module = await import(`./pages/${name}.js`);
    if (token !== routing) return;
    current = { name, root, page: module.mount(root, ctx) };
  } catch (error) {
    if (token !== routing) return;
    console.error(error);
    root.append(h("p", { class: "page-error" }, `The ${ROUTES[name]} page could not be loaded: ${error.message}`));
    current = { name, root, page: null };
  }
  if (root.childElementCount > 0) doneLoading();
}

/** "Loading…" in <main> (aria-busy) until the page's section has its first element: its
 * module imported and mounted, or, for a page that renders once its data has come, then. */
function showLoading(name, root) {
  doneLoading();
  const placeholder = h("p", { class: "page-loading", id: "page-loading", role: "status" },
    `Loading the ${ROUTES[name]} page…`);
  const observer = new MutationObserver(() => {
    if (root.childElementCount > 0) doneLoading();
  });
  observer.observe(root, { childList: true });
  loading = { placeholder, observer };
  els.main.setAttribute("aria-busy", "true");
  els.main.append(placeholder);
}

function doneLoading() {
  if (!loading) return;
  loading.observer.disconnect();
  loading.placeholder.remove();
  loading = null;
  els.main.removeAttribute("aria-busy");
}

function unmountPage() {
  doneLoading();
  if (current) {
    try { current.page?.unmount(); } catch (error) { console.error("unmount failed", error); }
    current = null;
  }
  clear(els.main);
}

function renderHeader() {
  const nav = h("nav", { class: "nav", "aria-label": "Pages" },
    Object.entries(ROUTES).filter(([route]) => !ADMIN_ROUTES.has(route) || session.isAdmin())
      .map(([route, label]) => h("a", { href: `#/${route}`, dataset: { route },
        hidden: STATION_ROUTES.has(route) && !station.multi }, label)));
  const unitSelect = h("select", { id: "units", "aria-label": "Units", onchange: (e) => units.set(e.target.value) },
    h("option", { value: "lab", selected: units.system === "lab" }, "mm · deg · kN"),
    h("option", { value: "si", selected: units.system === "si" }, "SI: m · rad · N"));
  const estop = h("button", {
    id: "estop", class: "estop", type: "button", dataset: { needs: "operator" }, onclick: emergencyStop,
  });
  const hold = h("button", {
    id: "hold", class: "hold", type: "button", dataset: { needs: "control" }, onclick: holdMotion,
  }, "Hold");
  clear(els.header).append(
    h("a", { class: "brand", href: `#/${DEFAULT_ROUTE}` }, "LBCB OM"),
    nav,
    h("div", { class: "header-tools" },
      h("label", { class: "units-label", for: "units" }, "Units"), unitSelect,
      h("span", { class: "who", id: "who" }, `${session.user.username} (${session.user.role})`),
      h("button", { type: "button", id: "logout", class: "quiet", onclick: logout }, "Log out"),
      h("div", { class: "stop-buttons" }, hold, estop)));
  showStation();
}

/** The station's boxes in the header: the Station page's link, and what Hold and E-STOP stop. */
function showStation() {
  const estop = document.getElementById("estop");
  const hold = document.getElementById("hold");
  if (!estop || !hold) return;
  const link = els.header.querySelector('nav a[data-route="station"]');
  if (link) link.hidden = !station.multi;
  const boxes = station.ids.join(", ");
  estop.textContent = station.multi ? "E-STOP ALL" : "E-STOP";
  estop.dataset.scope = station.multi ? "station" : "box";
  estop.title = station.multi ? `Emergency stop of every box (${boxes}): hydraulics off at once`
    : "Emergency stop: hydraulics off at once";
  hold.title = station.multi ? `Hold: cancel the motion of every box (${boxes}); each holds where it is, pressure stays`
    : "Hold: cancel the motion; the box holds where it is, pressure stays";
}

/** The station's layout; the shell keeps what it had when the server does not answer. */
async function loadStation() {
  try {
    await station.load();
  } catch (error) {
    if (error.status !== 0 && error.status !== 401) toast(`station: ${error.message}`, "error");
  }
}

async function emergencyStop() {
  try {
    await emergencyStopAll();
    // the status bar's toast of the e-stop phase is the same event (core/toasts.js keys)
    toast(station.multi ? `E-STOP: hydraulics off on every box (${station.ids.join(", ")})`
      : "E-STOP: hydraulics off", "error", { key: "estop" });
  } catch (error) {
    toast(`E-STOP refused: ${error.message}`, "error");
  }
}

/** The workers' cancel: the motion (step, plan, function) ends and each box holds where it is. */
async function holdMotion() {
  const ids = station.ids;
  const answers = await Promise.allSettled(ids.map((box) => boxCommand(box, "cancel")));
  const refused = answers.map((answer, k) => [ids[k], answer]).filter(([, answer]) => answer.status === "rejected");
  if (!refused.length) {
    toast("Holding: motion cancelled", "info");
    return;
  }
  const reasons = refused.map(([box, answer]) => (ids.length > 1 ? `box ${box}: ` : "") + answer.reason.message);
  toast(`Hold refused: ${reasons.join("; ")}`, "error");
}

function showBanner(connected) {
  els.banner.hidden = connected;
  els.banner.textContent = connected ? "" : "Connection to the server lost: reconnecting…";
  document.body.classList.toggle("disconnected", !connected);
}

function checkStale() {
  document.body.classList.toggle("stale", live.isStale());
}

async function enter(user) {
  session.setUser(user);
  document.body.dataset.user = user.username;
  document.body.dataset.role = user.role;
  els.login.hidden = true;
  clear(els.login);
  els.shell.hidden = false;
  renderHeader();
  live.start();
  startCommands();
  statusBar = mountStatusBar(els.statusbar, ctx);
  restarts = watchRestarts(els.restart, ctx);
  offs.push(live.onConnection(showBanner));
  offs.push(live.onConnection((connected) => { if (connected) loadStation(); }));
  offs.push(station.onChange(showStation));
  showBanner(true);
  staleTimer = setInterval(checkStale, STALE_CHECK_MS);
  window.addEventListener("hashchange", navigate);
  loadStation();            // the pages follow when it turns out to have several boxes
  await navigate();
}

function leave(message) {
  window.removeEventListener("hashchange", navigate);
  unmountPage();
  statusBar?.unmount();
  statusBar = null;
  restarts?.stop();
  restarts = null;
  offs.splice(0).forEach((off) => off());
  clearInterval(staleTimer);
  live.stop();
  stopCommands();
  session.setHolder(null);
  session.setUser(null);
  station.forget();
  delete document.body.dataset.user;
  delete document.body.dataset.role;
  document.body.classList.remove("stale", "disconnected");
  els.shell.hidden = true;
  els.banner.hidden = true;
  showLogin(message);
}

async function logout() {
  try {
    await api.post("/api/auth/logout");
  } catch (error) {
    if (error.status !== 401) toast(`Logout: ${error.message}`, "error");
  }
  leave("Logged out.");
}

function showLogin(message = "") {
  els.login.hidden = false;
  mountLogin(els.login, { api, message, onLoggedIn: enter });
}

api.onUnauthorized(() => {
  if (session.user) leave("Your session has ended: log in again.");
});
live.onSessionEnded = () => {
  if (session.user) leave("Your session has ended: log in again.");
};
watchPermissions(document.body, session);

async function boot() {
  try {
    await enter(await api.get("/api/auth/me"));
  } catch {
    if (!session.user) showLogin();
  }
}

boot();
