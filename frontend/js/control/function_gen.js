// The function generator (worker ``function``): shape, space, amplitude and offset
// per axis, frequency, cycles; a preview of the path against the limits, and a
// start that is refused while the path leaves them (the worker checks again).

import { h } from "../core/dom.js";
import { confirmAction } from "../core/confirm.js";
import { actionButton, buttons, errorSlot, field, numberInput, panel, selectInput, uid } from "./ui.js";
import { ACTUATOR_NAMES, DOF_LABELS, inUnits, readNumber, readSI, show } from "./quantities.js";
import { durationS, envelopeExtremes, samplePath } from "./waveform.js";
import { outsideBand } from "./limits_check.js";
import { drawPaths } from "./path_plot.js";

const SHAPES = ["sine", "triangle", "square", "ramp", "sweep"];
const PREVIEW_CYCLES = 5;     // at most this many cycles are drawn (the limits cover all of them)

export function functionPanel(ctx, machine) {
  const { units } = ctx;
  const slot = errorSlot();
  const shape = selectInput(SHAPES.map((s) => [s, s]), "sine", { "data-testid": "ctl-fg-shape" });
  const space = selectInput([["cartesian", "Cartesian"], ["actuator", "actuator"]], "cartesian",
    { "data-testid": "ctl-fg-space" });
  const frequency = numberInput("0.5", { min: "0", max: "20", "data-testid": "ctl-fg-frequency" });
  const endFrequency = numberInput("1", { min: "0", max: "20", "data-testid": "ctl-fg-end-frequency" });
  const cycles = numberInput("2", { min: "0", "data-testid": "ctl-fg-cycles" });
  const endField = field("End frequency (Hz)", endFrequency);
  const axes = [0, 1, 2, 3, 4, 5].map((i) => ({
    i,
    label: h("span", {}, ""),
    unit: h("span", { class: "ctl-unit" }, ""),
    amplitude: numberInput("0", { id: uid(`fg-amp-${i}`), "data-testid": `ctl-fg-amplitude-${i}` }),
    offset: numberInput("0", { id: uid(`fg-off-${i}`), "data-testid": `ctl-fg-offset-${i}`,
      "aria-label": `offset ${i + 1}` }),
  }));
  const canvas = h("canvas", { class: "ctl-plot", "data-testid": "ctl-fg-preview", role: "img",
    "aria-label": "function generator path against the limits" });
  const verdict = h("p", { class: "ctl-verdict", "data-testid": "ctl-fg-verdict", role: "status" }, "");
  const progress = h("p", { class: "ctl-progress-text", role: "status", hidden: "", "data-testid": "ctl-fg-progress" });
  let lastCentre = "";
  let problems = [];

  const kindOf = (i) => (space.value === "actuator" ? "length" : units.poseKind(i));
  const names = () => (space.value === "actuator" ? ACTUATOR_NAMES : DOF_LABELS);

  /** The centre of the motion before the offset (SI): the target pose, or the actuator commands. */
  function base() {
    const { status } = machine.state;
    if (!status) return null;
    const centre = space.value === "cartesian" ? status.target_pose : status.command;
    return Array.isArray(centre) ? centre : null;
  }

  /** The ``function`` parameters from the form (SI); throws on bad input. */
  function settings() {
    const s = {
      shape: shape.value,
      space: space.value,
      amplitude: axes.map((a) => readSI(units, kindOf(a.i), a.amplitude, `${names()[a.i]} amplitude`)),
      offset: axes.map((a) => readSI(units, kindOf(a.i), a.offset, `${names()[a.i]} offset`)),
      frequency_hz: readNumber(frequency, "frequency", { min: 1e-6, max: 20 }),
      cycles: readNumber(cycles, "cycles", { min: 1e-6, max: 100000 }),
    };
    if (s.shape === "sweep") s.end_frequency_hz = readNumber(endFrequency, "end frequency", { min: 1e-6, max: 20 });
    return s;
  }

  function preview() {
    endField.hidden = shape.value !== "sweep";
    axes.forEach((a) => {
      a.label.textContent = names()[a.i];
      a.offset.setAttribute("aria-label", `${names()[a.i]} offset`);
      a.unit.textContent = units.label(kindOf(a.i));
    });
    let s;
    try {
      s = settings();
    } catch (error) {
      problems = [error.message];
      verdict.textContent = error.message;
      verdict.className = "ctl-verdict ctl-bad";
      drawPaths(canvas, [], "t (s)");
      return;
    }
    const start = base();
    if (!start) {
      problems = ["waiting for the box's position"];
      verdict.textContent = problems[0];
      verdict.className = "ctl-verdict";
      return;
    }
    const centre = start.map((c, j) => c + s.offset[j]);
    const total = durationS(s);
    const shownS = s.shape === "sweep" ? total : Math.min(total, PREVIEW_CYCLES / s.frequency_hz);
    const path = samplePath(s, centre, shownS);
    const limits = machine.state.limits;
    const band = limits ? (s.space === "actuator" ? limits.stroke : limits.displacement) : null;
    const format = (j, v) => `${inUnits(units, kindOf(j), v)} ${units.label(kindOf(j))}`;
    problems = outsideBand(band, envelopeExtremes(s, centre), names(), format);
    const moving = axes.filter((a) => s.amplitude[a.i] !== 0 || s.offset[a.i] !== 0);
    drawPaths(canvas, moving.map((a) => ({
      label: names()[a.i],
      unit: units.label(kindOf(a.i)),
      xs: path.times,
      ys: path.targets.map((p) => units.fromSI(kindOf(a.i), p[a.i])),
      lower: band ? units.fromSI(kindOf(a.i), band.lower[a.i]) : null,
      upper: band ? units.fromSI(kindOf(a.i), band.upper[a.i]) : null,
    })), "t (s)");
    const shown = shownS < total ? ` (first ${PREVIEW_CYCLES} of ${show(s.cycles, 0)} cycles drawn)` : "";
    if (!limits) {
      problems = ["the limits could not be read: nothing is started"];
    }
    verdict.textContent = problems.length ? `Leaves the limits: ${problems.join("; ")}`
      : `Within the limits. Duration ${show(total, 1)} s${shown}.`;
    verdict.className = `ctl-verdict ${problems.length ? "ctl-bad" : "ctl-good"}`;
  }

  async function start() {
    preview();
    if (problems.length) throw new Error(`not started: ${problems.join("; ")}`);
    const s = settings();
    const moving = axes.filter((a) => s.amplitude[a.i] !== 0 || s.offset[a.i] !== 0).map((a) => {
      const kind = kindOf(a.i);
      const offset = s.offset[a.i] ? `, offset ${inUnits(units, kind, s.offset[a.i])} ${units.label(kind)}` : "";
      return `${names()[a.i]} ±${inUnits(units, kind, Math.abs(s.amplitude[a.i]))} ${units.label(kind)}${offset}`;
    });
    const frequencies = s.shape === "sweep" ? `${show(s.frequency_hz, 2)} → ${show(s.end_frequency_hz, 2)} Hz`
      : `${show(s.frequency_hz, 2)} Hz`;
    const status = machine.state.status;
    const confirmed = await confirmAction({
      title: "Start the function generator?",
      details: [`${s.shape}, ${show(s.cycles, 1)} cycles at ${frequencies}: ${show(durationS(s), 1)} s`,
        moving.length ? `moves ${moving.join("; ")}` : "no amplitude: the box holds where it is",
        `${s.space === "actuator" ? "actuator strokes" : "Cartesian pose"} about the present target`,
        `pressure stays ${status ? status.pressure : "as it is"}`],
      confirm: "Start function",
    });
    if (!confirmed) return false;
    await ctx.sendCommand("function", s);
    await machine.refresh();
    return true;
  }

  const axisTable = h("table", { class: "ctl-table" },
    h("thead", {}, h("tr", {}, h("th", { scope: "col" }, "Axis"), h("th", { scope: "col" }, "Amplitude"),
      h("th", { scope: "col" }, "Offset"), h("th", { scope: "col" }, "Unit"))),
    h("tbody", {}, ...axes.map((a) => h("tr", {},
      h("th", { scope: "row" }, h("label", { for: a.amplitude.id }, a.label)),
      h("td", {}, a.amplitude), h("td", {}, a.offset), h("td", {}, a.unit)))));

  const element = panel("Function generator", "ctl-function",
    h("div", { class: "ctl-row" }, field("Shape", shape), field("Space", space),
      field("Frequency (Hz)", frequency), endField, field("Cycles", cycles)),
    h("div", { class: "ctl-scroll" }, axisTable),
    h("div", { class: "ctl-plot-box" }, canvas),
    verdict,
    buttons(actionButton("Start function", start, slot, { className: "ctl-fg-start", kind: "motion" })),
    progress,
    slot);
  element.addEventListener("input", preview);
  element.addEventListener("change", preview);

  function update(state) {
    const plan = state.status && state.status.plan;
    const running = plan && plan.name === "function" && plan.function;
    progress.hidden = !running;
    if (running) {
      const cycle = running.cycle ? `cycle ${running.cycle} of ${running.cycles} · ` : "";
      progress.textContent = `running: ${cycle}${show(running.time_left_s, 1)} s left`;
    }
    const centre = JSON.stringify((base() || []).map((v) => Math.round(v * 1e6)));
    const key = `${centre}|${state.limits ? "limits" : ""}`;
    if (key !== lastCentre) {
      lastCentre = key;
      preview();
    }
  }

  window.addEventListener("resize", preview);       // the plot follows the panel's width
  return { element, update, close() { window.removeEventListener("resize", preview); } };
}
