// The open hybrid run: where each substructure runs, its progress (step k of N, model
// time, steps/s, time remaining, status, why a run halted or failed) and start / pause / resume / abort
// (POST /api/hybrid/runs/{id}/<action>). The buttons need control (data-needs, like the
// other control pages) and are enabled only in the statuses that allow them; Start and
// Resume ask first, saying how many steps run and where each substructure runs. A halted
// run (a site failed a step: a limit, the worker restarted, a station lost) says why and
// offers Resume, once the cause is fixed, and Abort; a failed one is final. The run's model
// response (its committed steps) downloads as MATLAB (.mat) or HDF5 (.h5) once it has a step.

import { confirmAction } from "../core/confirm.js";
import { h } from "../core/dom.js";
import { actionButton, buttons, errorSlot, panel, showError } from "../control/ui.js";
import { movesStationBox, siteText, sitesList } from "./sites.js";

/** The statuses in which each action is offered (backend/services/hybrid_runs.py). */
const ACTIONS = [
  { action: "start", label: "Start", allowed: ["created"], className: "primary" },
  { action: "pause", label: "Pause", allowed: ["running"] },
  { action: "resume", label: "Resume", allowed: ["paused", "interrupted", "halted"], className: "primary" },
  { action: "abort", label: "Abort", allowed: ["created", "running", "paused", "interrupted", "halted"],
    className: "danger" },
];

/** Statuses in which a resume rebuilds the run from its stored steps (its sites go back first). */
const REBUILT = ["interrupted", "halted"];

/** What the run's error line says: why it halted (and what to do), or why it failed. */
export function errorText(run) {
  if (!run?.error) return "";
  if (run.status === "halted") {
    return `Halted: ${run.error}. Fix the cause, then Resume (from step ${run.step}) or Abort.`;
  }
  return `Error: ${run.error}`;
}

/** A duration for people: "42 s", "3 min 05 s", "1 h 02 min". */
export function formatDuration(seconds) {
  if (typeof seconds !== "number" || !Number.isFinite(seconds) || seconds < 0) return "–";
  const s = Math.round(seconds);
  if (s < 60) return `${s} s`;
  if (s < 3600) return `${Math.floor(s / 60)} min ${String(s % 60).padStart(2, "0")} s`;
  return `${Math.floor(s / 3600)} h ${String(Math.floor((s % 3600) / 60)).padStart(2, "0")} min`;
}

/**
 * The "Run" panel.
 * @param {object} ctx the shell's context (api, session)
 * @param {(run: object) => void} onChanged called with the run after an accepted action
 * @returns {{element: HTMLElement, show(run: object|null): void, showSites(model: object|null): void,
 *   close(): void}}
 */
export function runPanel(ctx, onChanged) {
  const slot = errorSlot();
  slot.id = "hybrid-action-error";
  let run = null;
  const title = h("h3", { id: "hybrid-run-title" }, "No run open");
  let sites = sitesList(null, "hybrid-run-sites");
  let model = null;             // the open run's saved model, once known
  const value = (id) => h("dd", { id }, "–");
  const status = value("hybrid-status");
  status.setAttribute("aria-live", "polite");
  const step = value("hybrid-step");
  const modelTime = value("hybrid-model-time");
  const rate = value("hybrid-rate");
  const eta = value("hybrid-eta");
  const progress = h("progress", { id: "hybrid-progress", class: "ctl-progress", max: "1", value: "0",
    "aria-labelledby": "hybrid-run-title" });
  const failure = h("p", { class: "ctl-fault", id: "hybrid-run-error", role: "alert", hidden: "" });
  const downloads = ["mat", "h5"].map((kind) => h("button", { type: "button", id: `hybrid-download-${kind}`,
    disabled: true, onclick: () => download(kind) }, kind === "mat" ? "MATLAB (.mat)" : "HDF5 (.h5)"));
  const controls = ACTIONS.map((spec) => ({
    ...spec,
    button: actionButton(spec.label, () => act(spec.action), slot,
      { className: `hybrid-${spec.action} ${spec.className || ""}` }),
  }));

  /** What Start or Resume will do, for the confirmation. */
  function consequences(action) {
    const left = run.total_steps - run.step;
    const lines = [`${action === "start" ? "Runs" : "Goes on with"} ${left} step${left === 1 ? "" : "s"} `
      + `(${(left * run.dt_s).toFixed(2)} s of model time) from step ${run.step}.`];
    const subs = model?.substructures ?? [];
    if (action === "resume" && REBUILT.includes(run.status) && subs.some((sub) => sub.kind === "experimental")) {
      lines.push(`Each box first goes back to where step ${run.step} left it (one step, within the step `
        + "increment limits; a box further away is refused and the run halts again).");
    }
    if (!model) lines.push("Where its substructures run is not known yet.");
    else if (!subs.length) lines.push("All numerical: no box moves.");
    for (const sub of subs) lines.push(`${sub.name}: ${siteText(sub)}.`);
    if (movesStationBox(model)) lines.push("This station's box moves under the run until it ends, is paused or aborted.");
    return lines;
  }

  async function act(action) {
    if (!run) return;
    if (action === "start" || action === "resume") {
      const verb = action === "start" ? "Start" : "Resume";
      const ok = await confirmAction({ title: `${verb} hybrid run ${run.id}?`, details: consequences(action),
        confirm: `${verb} run` });
      if (!ok) return;
    }
    const answer = await ctx.api.post(`/api/hybrid/runs/${run.id}/${action}`);
    onChanged(answer && typeof answer === "object" && "status" in answer ? answer : run);
  }

  async function download(kind) {
    if (!run) return;
    try {
      await ctx.api.download(`/api/hybrid/runs/${run.id}/export.${kind}`, `hybrid-run-${run.id}.${kind}`);
    } catch (error) {
      showError(slot, `export ${kind}: ${error.message}`);
    }
  }

  function enable() {
    const allowedNow = ctx.session.allows("control");
    for (const { button, allowed } of controls) {
      button.disabled = !(run && allowed.includes(run.status) && allowedNow);
    }
    for (const button of downloads) button.disabled = !(run && run.step > 0);
  }

  function show(next) {
    if (next?.id !== run?.id) showError(slot, "");
    if (next?.id !== run?.id) showSites(null);
    run = next;
    if (!run) {
      title.textContent = "No run open";
      [status, step, modelTime, rate, eta].forEach((el) => { el.textContent = "–"; });
      progress.value = 0;
      failure.hidden = true;
      enable();
      return;
    }
    title.textContent = `Run ${run.id}: ${run.name || "hybrid run"}`;
    status.textContent = run.status;
    status.dataset.status = run.status;
    step.textContent = `${run.step} of ${run.total_steps}`;
    const total = run.total_steps * run.dt_s;
    modelTime.textContent = `${(run.step * run.dt_s).toFixed(2)} s of ${total.toFixed(2)} s`;
    rate.textContent = typeof run.steps_per_s === "number" ? `${run.steps_per_s.toFixed(1)} steps/s` : "–";
    eta.textContent = run.status === "running" ? formatDuration(run.eta_s) : "–";
    progress.max = Math.max(run.total_steps, 1);
    progress.value = run.step;
    progress.dataset.step = String(run.step);
    failure.textContent = errorText(run);
    failure.hidden = !run.error;
    enable();
  }

  /** Where the open run's substructures run, from its saved model (null: not known yet). */
  function showSites(saved) {
    model = saved;
    const next = sitesList(saved, "hybrid-run-sites");
    sites.replaceWith(next);
    sites = next;
  }

  const element = panel("Run", "hybrid-run",
    title,
    sites,
    progress,
    h("dl", { class: "ctl-readout hybrid-progress-readout" },
      h("dt", null, "Status"), status, h("dt", null, "Step"), step, h("dt", null, "Model time"), modelTime,
      h("dt", null, "Speed"), rate, h("dt", null, "Time remaining"), eta),
    failure,
    buttons(...controls.map((c) => c.button)),
    h("div", { class: "run-actions hybrid-downloads" }, h("span", { class: "muted" }, "Response:"), ...downloads),
    slot);
  element.id = "hybrid-run";
  const offSession = ctx.session.onChange(enable);
  show(null);
  return { element, show, showSites, close() { offSession(); } };
}
