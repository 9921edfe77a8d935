// Monitoring: actuator and Cartesian waveforms (command, measured, servo error), numeric
// readouts with min/max/peak, an X–Y plot of any two channels, limit usage, the stiffness
// Jacobian and the live event log. The page keeps its own telemetry subscription at the
// monitoring rate the viewer picks (independent of the control rate), seeded with the
// server's history so the charts survive a reload. On a station of several boxes a selector
// in the toolbar picks the box whose telemetry (/ws/telemetry?box=X) and limits are shown.

import { h } from "../core/dom.js";
import {
  CHANNELS, GROUPS, MONITOR_SIGNALS, PHASES, LIMIT_KINDS, STORE_COLUMNS, channelByColumn, columnOf,
  historyRows, sampleRow, toDisplay,
} from "../charts/channels.js";
import { EventLog } from "../charts/event_log.js";
import { LimitBars } from "../charts/limit_bars.js";
import { Readouts } from "../charts/readouts.js";
import { RollingStore } from "../charts/rolling_store.js";
import { SignalStream } from "../charts/signal_stream.js";
import { StiffnessTable } from "../charts/stiffness_table.js";
import { TimeSeriesChart } from "../charts/time_series.js";
import { XYChart } from "../charts/xy_chart.js";
import { boxSelector, chosenBox, limitsPath } from "../station/box_context.js";

const RATES_HZ = [1, 2, 5, 10, 20, 50];
const DEFAULT_RATE_HZ = 20;
const WAVEFORM_POINTS = 400;      // rows in each time-series chart
const STORE_ROWS = 1200;          // rows kept: the X–Y plot shows them all (60 s at 20 Hz)
const HISTORY_S = 20;             // seed on (re)connection (the server decimates to ≤ 500 rows)
const PANEL_PERIOD_MS = 250;      // readouts, bars and K rewritten at most this often
const EVENTS_PERIOD_MS = 3000;    // audit log poll
const LIMITS_PERIOD_MS = 10000;   // limits in force re-read (an admin may change them)

function select(id, options, value, onchange) {
  return h("select", { id, onchange: (e) => onchange(e.target.value) },
    options.map(([v, label]) => h("option", { value: v, selected: v === value }, label)));
}

/** Time-series traces of a group, rotations or moments on the right axis. */
function traces(group, units) {
  return group.names.map((name, i) => ({
    column: columnOf(group, i), label: name, axis: i >= 3 && group.space === "cartesian" ? "right" : "left",
    toDisplay: toDisplay(units, group.kinds[i]),
  }));
}

/** Axis labels: the elements on each axis and their unit (rotations or moments: right, dashed). */
function axesOf(group, units) {
  const unit = (i) => units.label(group.kinds[i]);
  if (group.space !== "cartesian") return { left: `${group.short} (${unit(0)})` };
  return { left: `${group.names.slice(0, 3).join(" ")} (${unit(0)})`,
    right: `${group.names.slice(3).join(" ")} (${unit(3)}), dashed` };
}

export function mount(root, ctx) {
  const { station } = ctx;
  let shown = null;

  function show(box) {
    shown?.unmount();
    shown = mountBox(root, ctx, box, boxSelector(station, box, "monitor-box", show));
  }

  show(chosenBox(station));
  const offStation = station.onChange(() => show(chosenBox(station)));
  return {
    unmount() {
      offStation();
      shown?.unmount();
    },
  };
}

/** The page for box `box` (A: carrying the shell's signals), `selector` (or null) in its toolbar. */
function mountBox(root, ctx, box, selector) {
  const { api, units, toast } = ctx;
  const store = new RollingStore(STORE_COLUMNS, STORE_ROWS);
  const charts = {};
  const timers = [];
  let lastPhase = null;
  let lastBits = 0;
  let unmounted = false;

  // ---- layout -------------------------------------------------------------------------
  const actuatorChart = h("div", { id: "monitor-actuator-chart" });
  const cartesianChart = h("div", { id: "monitor-cartesian-chart" });
  const xyChart = h("div", { id: "monitor-xy-chart" });
  const readoutsBox = h("div", { class: "readouts-box" });
  const barsBox = h("div");
  const stiffnessBox = h("div");
  const logBox = h("div", { class: "event-log-box" });
  const status = h("span", { class: "stream-state muted", "aria-live": "polite" }, "connecting…");

  const actuatorGroups = GROUPS.filter((g) => g.space === "actuator");
  const cartesianGroups = GROUPS.filter((g) => g.space === "cartesian");
  const state = { actuator: "stroke", cartesian: "measured_displacement",
    x: "measured_displacement.x", y: "measured_load.Fx", rate: DEFAULT_RATE_HZ };

  const channelOptions = CHANNELS.map((c) => [c.column, c.label]);
  const toolbar = h("div", { class: "monitor-toolbar" },
    selector,
    h("label", { for: "monitor-rate" }, "Monitoring rate"),
    select("monitor-rate", RATES_HZ.map((r) => [String(r), `${r} Hz`]), String(state.rate), (v) => {
      state.rate = Number(v);
      stream.setRate(state.rate);
    }),
    h("button", { type: "button", id: "monitor-reset-extremes", onclick: () => readouts.reset() },
      "Reset min/max/peak"),
    status);

  const page = h("div", { class: "monitor-page" },
    toolbar,
    h("div", { class: "monitor-grid" },
      h("section", { class: "chart-panel" },
        h("div", { class: "chart-panel-head" }, h("h3", null, "Actuators"),
          h("label", { for: "monitor-actuator-quantity", class: "muted" }, "Show"),
          select("monitor-actuator-quantity", actuatorGroups.map((g) => [g.signal, g.label]), state.actuator,
            (v) => { state.actuator = v; buildWaveform("actuator"); })),
        actuatorChart),
      h("section", { class: "chart-panel" },
        h("div", { class: "chart-panel-head" }, h("h3", null, "Cartesian (control point)"),
          h("label", { for: "monitor-cartesian-quantity", class: "muted" }, "Show"),
          select("monitor-cartesian-quantity", cartesianGroups.map((g) => [g.signal, g.label]), state.cartesian,
            (v) => { state.cartesian = v; buildWaveform("cartesian"); })),
        cartesianChart),
      h("section", { class: "chart-panel" },
        h("div", { class: "chart-panel-head" }, h("h3", null, "X–Y plot"),
          h("button", { type: "button", id: "monitor-xy-clear", onclick: () => charts.xy.clear() },
            "Clear")),
        h("div", { class: "xy-selectors" },
          h("label", { for: "monitor-xy-x" }, "X"),
          select("monitor-xy-x", channelOptions, state.x, (v) => { state.x = v; buildXY(); }),
          h("label", { for: "monitor-xy-y" }, "Y"),
          select("monitor-xy-y", channelOptions, state.y, (v) => { state.y = v; buildXY(); })),
        xyChart),
      h("section", { class: "chart-panel" }, h("h3", null, "Readouts"), readoutsBox),
      h("section", { class: "chart-panel" }, h("h3", null, "Limit usage"), barsBox),
      h("section", { class: "chart-panel" }, h("h3", null, "Stiffness Jacobian (mixed mode)"), stiffnessBox),
      h("section", { class: "chart-panel chart-panel-wide" }, h("h3", null, "Event log"), logBox)));
  root.append(page);

  const readouts = new Readouts(readoutsBox, units);
  const bars = new LimitBars(barsBox);
  const stiffness = new StiffnessTable(stiffnessBox, units);
  const log = new EventLog(logBox);

  // ---- charts -------------------------------------------------------------------------
  function buildWaveform(space) {
    const element = space === "actuator" ? actuatorChart : cartesianChart;
    const group = GROUPS.find((g) => g.signal === state[space]);
    if (charts[space]) charts[space].destroy();
    element.replaceChildren();
    charts[space] = new TimeSeriesChart(element, {
      store, traces: traces(group, units), axes: axesOf(group, units), points: WAVEFORM_POINTS,
    });
  }

  function buildXY() {
    const x = channelByColumn.get(state.x);
    const y = channelByColumn.get(state.y);
    if (charts.xy) charts.xy.destroy();
    xyChart.replaceChildren();
    charts.xy = new XYChart(xyChart, {
      store,
      x: { column: x.column, label: `${x.label} (${units.label(x.kind)})`, toDisplay: toDisplay(units, x.kind) },
      y: { column: y.column, label: `${y.label} (${units.label(y.kind)})`, toDisplay: toDisplay(units, y.kind) },
    });
  }

  function redrawAll() {
    for (const chart of Object.values(charts)) chart.update();
  }

  function buildCharts() {
    buildWaveform("actuator");
    buildWaveform("cartesian");
    buildXY();
  }
  buildCharts();
  const stopUnits = units.onChange(() => {
    buildCharts();
    readouts.changed = true;
    stiffness.changed = stiffness.matrix !== null;
  });

  // ---- telemetry ----------------------------------------------------------------------
  let samples = 0;
  function onSample(values) {
    samples += 1;
    page.dataset.samples = String(samples);          // received since mount (the dashboard benchmark)
    const row = sampleRow(values);
    store.push(row);
    STORE_COLUMNS.forEach((column, i) => { if (i > 0) readouts.add(column, row[i]); });
    const bits = Array.isArray(values.limit_state) ? values.limit_state[0] : values.limit_state;
    bars.set(values, bits | 0);
    stiffness.set(values.stiffness);
    noteTransitions(values.phase, bits | 0);
    redrawAll();
  }

  function noteTransitions(phase, bits) {
    if (phase !== lastPhase && lastPhase !== null) {
      log.addLive("phase", `${PHASES[lastPhase] ?? lastPhase} → ${PHASES[phase] ?? phase}`);
    }
    lastPhase = phase;
    const changed = bits ^ lastBits;
    LIMIT_KINDS.forEach((kind, bit) => {
      if (changed & (1 << bit)) log.addLive("limit", `${kind} ${bits & (1 << bit) ? "latched" : "cleared"}`);
    });
    lastBits = bits;
  }

  const stream = new SignalStream({
    signals: MONITOR_SIGNALS,
    box,
    carryShell: box === "A",
    rateHz: state.rate,
    historyS: HISTORY_S,
    onHistory: (values) => {
      store.clear();
      const rows = historyRows(values);
      for (const row of rows) store.push(row);
      page.dataset.seeded = String(rows.length);     // rows the server's history gave
      redrawAll();
    },
    onSample,
    onRestart: () => {
      store.clear();
      readouts.forget();
      redrawAll();
    },
    onConnection: (connected) => {
      status.textContent = connected ? `live at ${state.rate} Hz` : "reconnecting…";
      status.classList.toggle("stale", !connected);
    },
  });

  // ---- periodic panels ----------------------------------------------------------------
  timers.push(setInterval(() => {
    if (document.hidden) return;
    readouts.render();
    bars.render();
    stiffness.render();
  }, PANEL_PERIOD_MS));

  // The server away (status 0) or the session ended (401): the shell says so once.
  const worthSaying = (error) => !unmounted && error.status !== 0 && error.status !== 401;

  async function loadLimits() {
    try {
      bars.setLimits(await api.get(limitsPath(box)));
    } catch (error) {
      if (worthSaying(error)) toast(`limits: ${error.message}`, "error");
    }
  }

  async function pollEvents() {
    const newest = log.newestAudit();
    const query = newest ? `?limit=100&since=${encodeURIComponent(newest.toISOString())}` : "?limit=50";
    try {
      log.addAudit(await api.get(`/api/events${query}`));
    } catch (error) {
      if (worthSaying(error)) toast(`events: ${error.message}`, "error");
    }
  }

  loadLimits();
  pollEvents();
  timers.push(setInterval(loadLimits, LIMITS_PERIOD_MS));
  timers.push(setInterval(pollEvents, EVENTS_PERIOD_MS));

  return {
    unmount() {
      unmounted = true;
      stream.close();
      stopUnits();
      timers.forEach(clearInterval);
      for (const chart of Object.values(charts)) chart.destroy();
      page.remove();
    },
  };
}
