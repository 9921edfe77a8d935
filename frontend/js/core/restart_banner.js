// The restart banner: when the backend or the control worker restarted, what restarted and
// when, and what that changed (pressure, balance, the step counter, the open run closed as
// interrupted, with buttons to reopen it or start a new one). It stays until dismissed, on
// every page; a page opened after a recent restart (RECENT_S) shows it too, unless this
// browser dismissed it (localStorage, by the backend's boot id and the worker's pid).

import { h, clear } from "./dom.js";

const RECENT_S = 600;
const DISMISSED_KEY = "lbcb-om.restart-dismissed";
const DISMISSED_KEPT = 20;
const OUTSIDE_A_RUN = "(steps outside a run)";
const STATUS_RETRY_MS = 1000;
const STATUS_TRIES = 20;

function dismissedKeys() {
  try {
    const keys = JSON.parse(localStorage.getItem(DISMISSED_KEY) ?? "[]");
    return Array.isArray(keys) ? keys : [];
  } catch {
    return [];
  }
}

function remember(key) {
  const keys = dismissedKeys().filter((k) => k !== key);
  keys.push(key);
  try {
    localStorage.setItem(DISMISSED_KEY, JSON.stringify(keys.slice(-DISMISSED_KEPT)));
  } catch { /* storage full or denied: dismissed for this page only */ }
}

function clock(iso) {
  return iso ? new Date(iso).toLocaleTimeString() : new Date().toLocaleTimeString();
}

/**
 * Watch for restarts and show the banner in `root`.
 * @param {HTMLElement} root the banner's element (outside <main>: it survives navigation)
 * @param {object} ctx {api, live, sendCommand, toast}
 * @returns {{stop(): void}}
 */
export function watchRestarts(root, ctx) {
  const { api, live, sendCommand, toast } = ctx;
  let shown = null;            // {backend, worker, key} of the banner on screen
  let stopped = false;
  let retryTimer = 0;

  /** A page that opens after a restart: recent, and a restart rather than the first start. */
  async function firstLook() {
    let boot;
    try {
      boot = (await api.get("/api/health")).boot;
    } catch {
      return;                  // the server is away: live's reconnection reads it later
    }
    const status = await workerStatus();
    const previousWorker = Boolean(status?.restarted?.previous_pid);
    const recent = (when) => when.uptime_s !== null && when.uptime_s < RECENT_S;
    const backend = recent(boot.backend) && (boot.worker.adopted || previousWorker);
    const worker = recent(boot.worker) && previousWorker && !boot.worker.adopted;
    if (backend || worker) await show({ backend, worker, boot }, status);
  }

  async function workerStatus() {
    try {
      return await sendCommand("status");
    } catch {
      return null;
    }
  }

  async function show(restart, status = undefined) {
    const { boot } = restart;
    if (stopped || !boot) return;
    const key = `${boot.backend.id}/${boot.worker.pid}`;
    if (dismissedKeys().includes(key)) return;
    const backend = restart.backend || (shown?.key === key && shown.backend);
    const worker = restart.worker || (shown?.key === key && shown.worker);
    shown = { backend, worker, key };
    const now = status === undefined ? await workerStatus() : status;
    // Runs are closed as interrupted by the backend's start only (a new worker under it does not).
    const runs = backend ? await interruptedRuns(boot.interrupted_runs ?? []) : [];
    if (stopped || shown?.key !== key) return;
    render(boot, now, runs);
    // The worker not connected yet: its state is said once it answers.
    if (now === null && (restart.tries ?? 0) < STATUS_TRIES) {
      retryTimer = setTimeout(() => show({ ...restart, tries: (restart.tries ?? 0) + 1 }), STATUS_RETRY_MS);
    }
  }

  async function interruptedRuns(ids) {
    const runs = [];
    for (const id of ids) {
      try {
        runs.push(await api.get(`/api/runs/${id}`));
      } catch { /* gone or unreadable: nothing to offer for it */ }
    }
    return runs;
  }

  function headline(boot) {
    const what = shown.backend && shown.worker ? "The server and the control worker restarted"
      : shown.backend ? "The server restarted" : "The control worker restarted";
    const when = shown.backend ? boot.backend.started_at : boot.worker.started_at;
    return `${what} at ${clock(when)}`;
  }

  function changes(boot, status) {
    const lines = [];
    if (status) {
      if (shown.worker) {
        lines.push(status.pressure === "off" ? "Pressure is now off." : `Pressure is ${status.pressure}.`);
        if (!status.balanced) lines.push("Balance is lost: run the auto-balance before raising the pressure.");
        lines.push(`The step counter started again (now ${status.steps}).`);
      } else {
        lines.push(`The control worker kept running: the box held where it was (pressure ${status.pressure}).`);
      }
      if (status.restarted?.reason) lines.push(`The worker says: ${status.restarted.reason}.`);
    } else {
      lines.push("The control worker's state cannot be read yet: see the status bar.");
    }
    return lines;
  }

  function runLine(run) {
    const name = run.specimen_name ? ` (${run.specimen_name})` : "";
    const slot = h("span", { class: "restart-run-state" });
    const reopen = h("button", { type: "button", class: "small", dataset: { needs: "control" },
      id: `restart-reopen-${run.id}`, onclick: () => reopenRun(run, line, slot) }, `Reopen run ${run.id}`);
    const fresh = h("button", { type: "button", class: "small", dataset: { needs: "control" },
      id: `restart-new-run-${run.id}`, onclick: () => newRun(run, line, slot) }, "Start a new run");
    const line = h("li", { class: "restart-run", dataset: { run: String(run.id) } },
      `Run ${run.id}${name} was closed as interrupted: new steps go to "${OUTSIDE_A_RUN}" until a run is open. `,
      h("span", { class: "restart-run-buttons" }, reopen, fresh), slot);
    return line;
  }

  async function reopenRun(run, line, slot) {
    try {
      await api.post(`/api/runs/${run.id}/reopen`);
    } catch (error) {
      slot.textContent = ` Reopen refused: ${error.message}`;
      return;
    }
    settled(line, `Run ${run.id} is open again: new steps go to it.`);
    toast(`Run ${run.id} reopened`, "info");
  }

  async function newRun(run, line, slot) {
    const body = { specimen_notes: `continues run ${run.id}, closed as interrupted by a restart` };
    if (run.specimen_name) body.specimen_name = run.specimen_name;
    let started;
    try {
      started = await api.post("/api/runs", body);
    } catch (error) {
      slot.textContent = ` Start refused: ${error.message}`;
      return;
    }
    settled(line, `Run ${started.id} started (run ${run.id} stays closed): new steps go to it.`);
    toast(`Run ${started.id} started`, "info");
  }

  function settled(line, text) {
    line.replaceChildren(text);
    line.classList.add("restart-run-done");
  }

  function render(boot, status, runs) {
    const title = h("strong", { id: "restart-title" }, headline(boot));
    const dismiss = h("button", { type: "button", id: "restart-dismiss", class: "small", onclick: dismissBanner },
      "Dismiss");
    clear(root).append(
      h("div", { class: "restart-head" }, title, dismiss),
      h("ul", { class: "restart-changes" }, ...changes(boot, status).map((text) => h("li", null, text)),
        ...runs.filter((run) => run.exit_status === "interrupted" && run.stopped_at).map(runLine)));
    root.dataset.backend = String(shown.backend);
    root.dataset.worker = String(shown.worker);
    root.hidden = false;
  }

  function dismissBanner() {
    clearTimeout(retryTimer);
    if (shown) remember(shown.key);
    shown = null;
    root.hidden = true;
    clear(root);
  }

  const off = live.onRestart((restart) => show(restart));
  firstLook();
  return {
    stop() {
      stopped = true;
      clearTimeout(retryTimer);
      off();
      shown = null;
      root.hidden = true;
      clear(root);
    },
  };
}
