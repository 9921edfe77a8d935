// The calibration (worker ``calibrate``): the six-length method (report §4.3-4.4)
// on stroke paths (Table 4.1 for the box, scaled) or the full kinematic one;
// progress, the before/after tables, and an admin's accept into a configuration
// (POST /api/calibration/accept) or reject.

import { h, clear } from "../core/dom.js";
import { confirmAction } from "../core/confirm.js";
import { actionButton, buttons, errorSlot, field, numberInput, panel, selectInput, showError, uid } from "./ui.js";
import { ACTUATOR_NAMES, inUnits, readNumber, readSI, show } from "./quantities.js";
import { accuracyTable, crosstalkTable, errorTables, lengthsTable, parametersTable, sensitivityTables,
  stopsTable } from "./calibration_tables.js";
import { latchedKinds } from "./machine_state.js";

const POLL_MS = 1000;

export function calibrationPanel(ctx, machine) {
  const { units } = ctx;
  const slot = errorSlot();
  const resultSlot = errorSlot();
  const pathsBody = h("tbody", {});
  const scale = numberInput("1", { min: "0", "data-testid": "ctl-cal-scale" });
  const samples = numberInput("200", { min: "2", max: "10000", step: "1", "data-testid": "ctl-cal-samples" });
  const iterations = numberInput("3", { min: "1", max: "10", step: "1", "data-testid": "ctl-cal-iterations" });
  const rampTime = numberInput("0.5", { min: "0", "data-testid": "ctl-cal-ramp" });
  const holdTime = numberInput("0.3", { min: "0", "data-testid": "ctl-cal-hold" });
  const method = selectInput([["lengths", "six lengths (Table 4.1 paths)"], ["full", "full kinematic (pins, gains)"]],
    "lengths", { "data-testid": "ctl-cal-method" });
  const poses = numberInput("30", { min: "9", max: "200", step: "1", "data-testid": "ctl-cal-poses" });
  const posesField = field("Poses (full)", poses);
  const instrument = selectInput([["simulated", "simulated instrument"], ["import", "import readings (CSV)"]],
    "simulated", { "data-testid": "ctl-cal-instrument" });
  const progress = h("progress", { max: "1", value: "0", class: "ctl-progress", "aria-label": "calibration progress" });
  const progressText = h("span", { class: "ctl-hint", role: "status", "data-testid": "ctl-cal-state" }, "–");
  const result = h("div", { class: "ctl-cal-result", "data-testid": "ctl-cal-result" });
  let paths = [];               // rows of six inputs (user length unit)
  let shownState = "";
  let startedAt = null;
  let stepsAtStart = null;       // the worker's step count when this page started the calibration
  let timer = null;
  let stopped = false;

  async function loadPaths() {
    try {
      const answer = await ctx.api.get("/api/calibration/paths");
      setPaths(answer.paths_m);
    } catch (error) {
      setPaths([[0, 0, 0, 0, 0, 0]]);
    }
  }

  function setPaths(pathsM) {
    clear(pathsBody);
    paths = pathsM.map((path, k) => path.map((v, j) => numberInput(inUnits(units, "length", v),
      { id: uid(`cal-${k}-${j}`), "aria-label": `path ${k + 1} ${ACTUATOR_NAMES[j]}`,
        "data-testid": `ctl-cal-path-${k}-${j}` })));
    paths.forEach((row, k) => pathsBody.append(h("tr", {}, h("th", { scope: "row" }, `δl(${k + 1})`),
      ...row.map((input) => h("td", {}, input)))));
  }

  function request() {
    const params = {
      method: method.value,
      instrument: instrument.value,
      samples: Math.round(readNumber(samples, "samples", { min: 2, max: 10000 })),
      step: { ramp_time_s: readNumber(rampTime, "ramp time", { min: 1e-3, max: 600 }),
        hold_time_s: readNumber(holdTime, "hold time", { min: 0, max: 600 }) },
    };
    if (method.value === "full") {
      params.poses = Math.round(readNumber(poses, "poses", { min: 9, max: 200 }));
      return params;
    }
    const factor = readNumber(scale, "scale", { min: 0, max: 10 });
    params.paths_m = paths.map((row, k) => row.map((input, j) =>
      factor * readSI(units, "length", input, `path ${k + 1} ${ACTUATOR_NAMES[j]}`)));
    params.max_iterations = Math.round(readNumber(iterations, "iterations", { min: 1, max: 10 }));
    return params;
  }

  async function start() {
    const params = request();
    const status = machine.state.status;
    const what = params.method === "full"
      ? `the full kinematic calibration: the box moves through ${params.poses} designed poses`
      : `the six-length calibration: the box strokes through ${params.paths_m.length} paths and back to zero `
        + `after each, up to ${params.max_iterations} passes`;
    const confirmed = await confirmAction({
      title: "Start the calibration?",
      details: [what, `${params.samples} samples at every stop; ${params.instrument === "import"
        ? "the instrument's readings are imported afterwards" : "read by the simulated instrument"}`,
      "calibrate the box without a specimen (or with small paths)",
      `pressure stays ${status ? status.pressure : "as it is"}`],
      confirm: "Start calibration",
    });
    if (!confirmed) return false;
    stepsAtStart = status ? status.steps : null;
    await ctx.sendCommand("calibrate", params);
    startedAt = Date.now();
    await poll();
    return true;
  }

  /** Why a calibration that was running ended with no result: the phase and the latched trips. */
  function endedWithout() {
    const trips = latchedKinds(machine.state.values.limit_state || 0);
    return `the calibration ended without a result (phase ${machine.phase()}`
      + `${trips.length ? `, latched trips: ${trips.join(", ")}` : ""}); calibrate the box without a specimen `
      + "or with smaller paths";
  }

  async function configurationNames() {
    const list = await ctx.api.get("/api/configurations");
    return [...new Set(list.map((c) => c.name))];
  }

  function acceptSection() {
    const name = h("input", { type: "text", list: uid("cal-configs"), maxlength: "200", value: "calibrated",
      "data-testid": "ctl-cal-config-name" });
    const options = h("datalist", { id: name.getAttribute("list") });
    configurationNames().then((names) => names.forEach((n) => options.append(h("option", { value: n }))))
      .catch(() => {});
    async function accept() {
      const chosen = name.value.trim();
      if (!chosen) throw new Error("name the configuration that gets the calibration");
      if (!(await configurationNames()).includes(chosen)) {
        const document = await ctx.api.get("/api/settings");
        await ctx.api.post("/api/configurations",
          { name: chosen, document, comment: "settings in use, before the calibration" });
      }
      const answer = await ctx.api.post("/api/calibration/accept", { name: chosen });
      ctx.toast(`calibration accepted into ${answer.configuration.name} v${answer.configuration.version}`, "info");
      await poll();
    }
    async function reject() {
      await ctx.api.post("/api/calibration/reject", {});
      ctx.toast("calibration rejected", "info");
      await poll();
    }
    return h("div", { class: "ctl-cal-accept" },
      field("Configuration (new version with the calibration; created from the settings in use if new)", name),
      options,
      buttons(actionButton("Accept calibration", accept, resultSlot, { needs: "admin" }),
        actionButton("Reject calibration", reject, resultSlot, { needs: "admin" })));
  }

  function importSection() {
    const csv = h("textarea", { rows: "5", class: "ctl-csv", "data-testid": "ctl-cal-import-csv",
      placeholder: "stop,x_m,y_m,z_m,rx_rad,ry_rad,rz_rad" });
    const file = h("input", { type: "file", accept: ".csv,text/csv" });
    file.addEventListener("change", async () => {
      if (file.files && file.files[0]) csv.value = await file.files[0].text();
    });
    async function submit() {
      await ctx.sendCommand("calibration_import", { csv: csv.value });
      await poll();
    }
    return h("div", {}, field("Instrument readings (CSV file)", file), field("Instrument readings (CSV, SI)", csv),
      buttons(actionButton("Import readings", submit, resultSlot, { className: "ctl-cal-import" })));
  }

  function render(status) {
    clear(result);
    if (status.state === "pending") {
      result.append(lengthsTable(status, units));
      const lengths = status.method === "lengths";
      if (lengths) result.append(...errorTables(status, units));
      if (status.verification) {
        result.append(accuracyTable(status.verification, units), crosstalkTable(status.verification));
      }
      if (lengths) {
        result.append(h("p", { class: "ctl-hint ctl-cal-note" },
          `SU: rank ${status.rank}, condition number ${show(status.condition_number, 1)}`),
        ...sensitivityTables(status, units));
      } else if (status.parameters) {
        result.append(parametersTable(status));
      }
      result.append(acceptSection(), resultSlot);
    } else if (status.state === "awaiting-import") {
      result.append(stopsTable(status, units), importSection(), resultSlot);
    }
  }

  async function poll() {
    let status;
    try {
      status = await ctx.api.get("/api/calibration");
    } catch (error) {
      progressText.textContent = `calibration: ${error.message}`;
      return;
    }
    if (stopped) return;
    if (status.state === "running") {
      const elapsed = startedAt ? `, ${Math.round((Date.now() - startedAt) / 1000)} s` : "";
      const now = machine.state.status;
      const stops = stepsAtStart !== null && now ? `, ${now.steps - stepsAtStart} stops journaled` : "";
      const at = now && now.plan && now.plan.name === "calibrate" ? now.plan.progress : null;
      if (at) progress.value = (at.index - 1) / at.count;
      else progress.removeAttribute("value");
      const part = at ? `: ${at.of} ${at.index} of ${at.count}${at.of === "stop" ? " of this pass" : ""}` : "";
      progressText.textContent = `running${part} (${status.phase}${stops}${elapsed})`;
    } else {
      progress.value = status.state === "none" ? 0 : 1;
      progressText.textContent = { none: "no calibration pending", pending: "finished: pending an admin's decision",
        "awaiting-import": "stops done: import the instrument's readings" }[status.state] || status.state;
      if (startedAt !== null && status.state === "none") showError(slot, endedWithout());
      startedAt = null;
    }
    const key = JSON.stringify([status.state, status.initial_lengths_after_m, status.stops && status.stops.length]);
    if (key !== shownState) {
      shownState = key;
      try {
        render(status);
      } catch (error) {
        showError(slot, `the calibration's result could not be shown: ${error.message}`);
      }
    }
  }

  function schedule() {
    timer = setTimeout(async () => {
      await poll();
      if (!stopped) schedule();
    }, POLL_MS);
  }

  const pathsBox = h("div", { class: "ctl-scroll" }, h("table", { class: "ctl-table" },
    h("caption", {}, `Stroke paths δl(k) (Table 4.1 for this box, ${units.label("length")}), times the scale`),
    h("thead", {}, h("tr", {}, h("th", { scope: "col" }, "Path"),
      ...ACTUATOR_NAMES.map((n) => h("th", { scope: "col" }, n)))), pathsBody));

  const element = panel("Calibration", "ctl-calibration",
    pathsBox,
    h("div", { class: "ctl-row" }, field("Scale", scale), field("Samples per stop", samples),
      field("Iterations (max)", iterations), field("Ramp time (s)", rampTime), field("Hold time (s)", holdTime),
      field("Method", method), posesField, field("Instrument", instrument)),
    buttons(actionButton("Start calibration", start, slot, { className: "ctl-cal-start", kind: "motion" }),
      actionButton("Cancel calibration", async () => { await ctx.sendCommand("cancel", {}); await poll(); }, slot)),
    slot,
    h("div", { class: "ctl-field" }, progress, progressText),
    result);

  const lengthsOnly = [scale, iterations].map((input) => input.closest(".ctl-field"));
  const showMethod = () => {
    posesField.hidden = method.value !== "full";
    lengthsOnly.forEach((el) => { el.hidden = method.value === "full"; });
    pathsBox.hidden = method.value === "full";
  };
  method.addEventListener("change", showMethod);
  showMethod();
  loadPaths();
  poll().then(() => { if (!stopped) schedule(); });
  return {
    element,
    update() {},
    close() { stopped = true; clearTimeout(timer); },
  };
}
