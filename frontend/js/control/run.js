// Runs: start one with the specimen's name and notes (POST /api/runs), stop it
// with its exit status and reason (POST /api/runs/stop).

import { h } from "../core/dom.js";
import { actionButton, buttons, errorSlot, field, panel, selectInput } from "./ui.js";

const REFRESH_MS = 5000;

export function runPanel(ctx) {
  const slot = errorSlot();
  const name = h("input", { type: "text", maxlength: "200", "data-testid": "ctl-run-name" });
  const notes = h("textarea", { rows: "3", "data-testid": "ctl-run-notes" });
  const exit = selectInput([["success", "success"], ["aborted", "aborted"], ["failed", "failed"]], "success",
    { "data-testid": "ctl-run-exit" });
  const reason = h("input", { type: "text", maxlength: "2000", "data-testid": "ctl-run-reason" });
  const current = h("p", { class: "ctl-run-current", role: "status", "data-testid": "ctl-run-current" }, "–");
  let timer = null;

  async function refresh() {
    try {
      const runs = await ctx.api.get("/api/runs?limit=1");
      const open = runs.find((run) => !run.stopped_at);
      current.textContent = open
        ? `Run ${open.id} open since ${new Date(open.started_at).toLocaleString()}: `
          + `${open.specimen_name || "(no specimen name)"}`
        : "No run open: steps go to \"(steps outside a run)\".";
    } catch (error) {
      current.textContent = `Runs: ${error.message}`;
    }
  }

  async function start() {
    const body = { specimen_notes: notes.value };
    if (name.value.trim()) body.specimen_name = name.value.trim();
    const run = await ctx.api.post("/api/runs", body);
    ctx.toast(`run ${run.id} started`, "info");
    await refresh();
  }

  async function stop() {
    const run = await ctx.api.post("/api/runs/stop", { exit_status: exit.value, reason: reason.value });
    ctx.toast(`run ${run.id} stopped (${run.exit_status})`, "info");
    await refresh();
  }

  const element = panel("Run", "ctl-run", current,
    field("Specimen", name), field("Specimen notes", notes),
    buttons(actionButton("Start run", start, slot, { className: "ctl-run-start" })),
    h("div", { class: "ctl-row" }, field("Exit status", exit), field("Reason", reason)),
    buttons(actionButton("Stop run", stop, slot, { className: "ctl-run-stop" })),
    slot);

  refresh();
  timer = setInterval(refresh, REFRESH_MS);
  return { element, update() {}, close() { clearInterval(timer); } };
}
