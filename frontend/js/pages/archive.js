// The run archive: the runs; one run's steps (numbered 1..N in the run), its functions and
// playlists, its continuous data over a chosen window (archive/samples_panel.js), X–Y plots
// of its steps (hysteresis: a load against a displacement; axial displacement against
// lateral, as docs/mixed-mode-*.png), its events, and the run's exports: CSV and JSON of its
// steps, MATLAB (.mat) and HDF5 (.h5) of its steps and every continuous sample.
// A station run (steps or samples of more than one box) has a box filter: All, or one box,
// whose steps, plots and continuous data are then shown alone; its steps table says each
// step's box (and, on hover, its station step). The exports hold every box.
// In a lab's shared database the runs are this station's by default; the station filter
// shows another station's, or every station's (with a station column).

import { clear, h } from "../core/dom.js";
import { DOFS, LOAD_KINDS, LOADS, POSE_KINDS } from "../charts/channels.js";
import { EventLog } from "../charts/event_log.js";
import { formatNumber } from "../charts/readouts.js";
import { RollingStore } from "../charts/rolling_store.js";
import { XYChart } from "../charts/xy_chart.js";
import { runWindows, SamplesPanel } from "../archive/samples_panel.js";

const RUNS_PAGE = 50;
const STEPS_PAGE = 100;
const STEPS_PLOTTED = 10000;     // steps fetched for the plots (in pages of 1000)
const FETCH_PAGE = 1000;         // the API's largest page
const STEP_WINDOWS = 1000;       // steps offered as windows of the continuous data (the first ones)

/** The plottable step quantities: measured pose, loads and the Cartesian command. */
const STEP_CHANNELS = [
  ...DOFS.map((d, i) => ({ column: `measured.${d}`, field: "measured_cartesian", index: i, label: `measured ${d}`,
    kind: POSE_KINDS[i] })),
  ...LOADS.map((f, i) => ({ column: `load.${f}`, field: "loads", index: i, label: f, kind: LOAD_KINDS[i] })),
  ...DOFS.map((d, i) => ({ column: `command.${d}`, field: "command", index: i, label: `command ${d}`,
    kind: POSE_KINDS[i] })),
];
const channelByColumn = new Map(STEP_CHANNELS.map((c) => [c.column, c]));
const PLOTS = [
  { id: "archive-hysteresis", title: "Hysteresis", x: "measured.x", y: "load.Fx" },
  { id: "archive-axial", title: "Axial against lateral displacement", x: "measured.x", y: "measured.z" },
];

function when(iso) {
  return iso ? new Date(iso).toLocaleString() : "–";
}

export function mount(root, ctx) {
  const { api, units, toast } = ctx;
  let runsOffset = 0;
  let selected = null;         // the run shown
  let stepsOffset = 0;
  let stepsTotal = 0;
  let unmounted = false;
  const charts = [];
  let store = null;
  let samples = null;          // the run's continuous data panel
  let activityNames = new Map();   // activity id -> "playlist 2", once the run's are loaded
  let boxes = [];              // the boxes the run holds steps or samples of (the steps' answer)
  let boxFilter = "";          // "" (all) or the one box shown
  let boxPicker = null;
  let runActivities = [];      // the run's functions and playlists, once loaded
  let stationFilter = "";      // "" (this station), a station's name, or "all"

  const stationPicker = h("select", { id: "archive-station", "aria-label": "Station",
    onchange: (e) => { stationFilter = e.target.value; runsOffset = 0; loadRuns(); } });
  const stationRow = h("div", { class: "run-actions", id: "archive-station-filter", hidden: true },
    h("label", { for: "archive-station" }, "Station"), stationPicker);
  const runsBox = h("div", { class: "runs-box" });
  const runsPager = h("div", { class: "run-actions" });
  const detail = h("div", { class: "run-detail" }, h("p", { class: "muted" }, "Choose a run."));
  root.append(h("div", { class: "archive-page" },
    h("div", { class: "archive-toolbar" }, h("h2", null, "Run archive"),
      h("button", { type: "button", id: "archive-refresh", onclick: () => { loadStations(); loadRuns(); } },
        "Refresh")),
    h("section", { class: "chart-panel" }, h("h3", null, "Runs"), stationRow, runsBox, runsPager),
    h("section", { class: "chart-panel", id: "archive-run" }, detail)));

  function fail(what, error) {
    // The server away (status 0) or the session ended (401): the shell says so once.
    if (!unmounted && error.status !== 0 && error.status !== 401) toast(`${what}: ${error.message}`, "error");
  }

  // ---- runs ---------------------------------------------------------------------------
  async function loadStations() {
    let answer;
    try {
      answer = await api.get("/api/runs/stations");
    } catch (error) {
      fail("stations", error);
      return;
    }
    if (unmounted) return;
    // One station in the database (SQLite, or a lab's database with one station so far): no filter.
    stationRow.hidden = answer.stations.length < 2;
    clear(stationPicker).append(
      h("option", { value: "" }, `this station (${answer.this})`),
      ...answer.stations.filter((name) => name !== answer.this).map((name) => h("option", { value: name }, name)),
      h("option", { value: "all" }, "all stations"));
    stationPicker.value = stationFilter;
  }

  async function loadRuns() {
    let runs;
    const station = stationFilter ? `&station=${encodeURIComponent(stationFilter)}` : "";
    try {
      runs = await api.get(`/api/runs?offset=${runsOffset}&limit=${RUNS_PAGE}${station}`);
    } catch (error) {
      fail("runs", error);
      return;
    }
    if (unmounted) return;
    const showStation = stationFilter === "all";
    const rows = runs.map((run) => h("tr", { "aria-selected": String(selected?.id === run.id) },
      h("td", { class: "num" }, String(run.id)),
      ...(showStation ? [h("td", { class: "text station" }, run.station)] : []),
      h("td", { class: "text" }, run.specimen_name || "–"),
      h("td", { class: "text" }, when(run.started_at)),
      h("td", { class: "text" }, run.stopped_at ? run.exit_status || "stopped" : "open"),
      h("td", null, h("button", { type: "button", class: "open-run", dataset: { run: String(run.id) },
        "aria-label": `Open run ${run.id}`, onclick: () => openRun(run) }, "Open"))));
    clear(runsBox).append(runs.length
      ? h("table", { class: "steps", id: "archive-runs" },
        h("thead", null, h("tr", null, ...["run", ...(showStation ? ["station"] : []), "specimen", "started",
          "state", ""].map((t, i) =>
          h("th", { scope: "col", class: i === 0 ? "" : "text" }, t)))),
        h("tbody", null, ...rows))
      : h("p", { class: "muted" }, runsOffset ? "No older runs." : "No runs yet."));
    clear(runsPager).append(
      h("button", { type: "button", disabled: runsOffset === 0,
        onclick: () => { runsOffset = Math.max(0, runsOffset - RUNS_PAGE); loadRuns(); } }, "Newer"),
      h("button", { type: "button", disabled: runs.length < RUNS_PAGE,
        onclick: () => { runsOffset += RUNS_PAGE; loadRuns(); } }, "Older"));
  }

  // ---- one run ------------------------------------------------------------------------
  async function openRun(run) {
    selected = run;
    stepsOffset = 0;
    boxes = [];
    boxFilter = "";
    runActivities = [];
    for (const chart of charts.splice(0)) chart.destroy();
    if (samples) samples.destroy();
    samples = new SamplesPanel({ api, units, fail, run });
    activityNames = new Map();
    boxPicker = h("select", { id: "archive-box", "aria-label": "Box",
      onchange: (e) => { boxFilter = e.target.value; showBox(run, parts); } });
    const boxFilterRow = h("div", { class: "run-actions", id: "archive-box-filter", hidden: true },
      h("label", { for: "archive-box" }, "Box"), boxPicker);
    const activitiesBox = h("div", { class: "steps-box" });
    const stepsBox = h("div", { class: "steps-box" });
    const stepsPager = h("div", { class: "run-actions" });
    const eventsBox = h("div", { class: "event-log-box" });
    const plots = PLOTS.map((plot) => ({ ...plot, element: h("div", { id: plot.id }) }));
    const parts = { stepsBox, stepsPager, plots };       // what the box filter redraws
    const download = (kind) => async () => {
      try {
        await api.download(`/api/runs/${run.id}/export.${kind}`, `run-${run.id}.${kind}`);
      } catch (error) {
        fail(`export ${kind}`, error);
      }
    };
    clear(detail).append(
      h("div", { class: "chart-panel-head" }, h("h3", null, `Run ${run.id}`),
        h("div", { class: "run-actions" },
          h("button", { type: "button", id: "archive-download-csv", onclick: download("csv") }, "Download CSV"),
          h("button", { type: "button", id: "archive-download-json", onclick: download("json") }, "Download JSON"),
          h("button", { type: "button", id: "archive-download-mat", onclick: download("mat"),
            title: "steps and every continuous sample, MATLAB v5" }, "MATLAB (.mat)"),
          h("button", { type: "button", id: "archive-download-h5", onclick: download("h5"),
            title: "steps and every continuous sample, HDF5" }, "HDF5 (.h5)"))),
      h("p", null, `${run.specimen_name || "no specimen name"} · started ${when(run.started_at)} · `
        + (run.stopped_at ? `stopped ${when(run.stopped_at)} (${run.exit_status || ""})` : "open")),
      // (a null child would be appended as the text "null": the notes' paragraph is always there)
      h("p", { class: "muted", hidden: !run.specimen_notes }, run.specimen_notes || ""),
      boxFilterRow,
      h("h4", null, "Steps"), stepsBox, stepsPager,
      h("h4", null, "Functions and playlists"), activitiesBox,
      h("h4", null, "Continuous data"), samples.element,
      h("div", { class: "archive-grid" }, ...plots.map((plot) => h("div", { class: "archive-plot" },
        h("h4", null, plot.title), plotSelectors(plot), plot.element))),
      h("h4", null, "Events"), eventsBox);
    loadRuns();
    const [, , plotted, activities] = await Promise.all([showSteps(run, stepsBox, stepsPager),
      showEvents(run, eventsBox), showPlots(run, plots), showActivities(run, activitiesBox)]);
    if (unmounted || selected !== run) return;
    runActivities = activities || [];
    await showSamples(plotted);
  }

  /** The continuous data of the box shown (every box's for All), with the windows of its steps. */
  async function showSamples(plotted) {
    samples.setBox(boxFilter);
    samples.setWindows(runWindows((plotted || []).slice(0, STEP_WINDOWS), runActivities, boxes.length > 1));
    await samples.load();
  }

  /** The box filter changed: the steps, plots and continuous data of the box chosen. */
  async function showBox(run, parts) {
    stepsOffset = 0;
    const filter = boxFilter;
    const [, plotted] = await Promise.all([showSteps(run, parts.stepsBox, parts.stepsPager),
      showPlots(run, parts.plots)]);
    if (unmounted || selected !== run || filter !== boxFilter) return;
    await showSamples(plotted);
  }

  /** The box filter: shown once the run has more than one box, with All and each of them. */
  function renderBoxFilter(runBoxes) {
    boxes = runBoxes;
    const row = detail.querySelector("#archive-box-filter");
    if (!row) return;
    row.hidden = boxes.length < 2;
    clear(boxPicker).append(h("option", { value: "", selected: boxFilter === "" }, "All"),
      ...boxes.map((b) => h("option", { value: b, selected: boxFilter === b }, `Box ${b}`)));
  }

  /** The query of the box shown ("" for every box). */
  function boxQuery() {
    return boxFilter ? `&box=${boxFilter}` : "";
  }

  async function showActivities(run, box) {
    let activities;
    try {
      activities = await api.get(`/api/runs/${run.id}/activities`);
    } catch (error) {
      fail("functions and playlists", error);
      return null;
    }
    if (unmounted || selected !== run) return null;
    const duration = (a) => (a.t_end == null ? "running" : `${(a.t_end - a.t_start).toFixed(1)} s`);
    const rows = activities.map((a) => h("tr", { dataset: { activity: String(a.id) } },
      h("td", { class: "num" }, String(a.id)), h("td", { class: "text" }, a.kind),
      h("td", { class: "text activity-summary" }, a.summary),
      h("td", { class: "text" }, when(a.started_at)),
      h("td", { class: "text" }, a.outcome ? a.outcome + (a.reason ? `: ${a.reason}` : "") : "running"),
      h("td", { class: "num" }, duration(a)), h("td", { class: "num" }, String(a.steps)),
      h("td", null, h("button", { type: "button", class: "activity-data",
        "aria-label": `Show the continuous data of ${a.kind} ${a.id}`,
        onclick: () => samples.choose(`activity-${a.id}`) }, "Show data"))));
    clear(box).append(activities.length
      ? h("table", { class: "steps", id: "archive-activities" },
        h("thead", null, h("tr", null, ...["#", "kind", "what", "started", "end", "duration", "steps", ""].map(
          (t, i) => h("th", { scope: "col", class: [1, 2, 3, 4].includes(i) ? "text" : "" }, t)))),
        h("tbody", null, ...rows))
      : h("p", { class: "muted" }, "No function or playlist in this run."));
    activityNames = new Map(activities.map((a) => [a.id, `${a.kind} ${a.id}`]));
    for (const cell of detail.querySelectorAll("#archive-steps td[data-activity]")) {
      cell.textContent = activityNames.get(Number(cell.dataset.activity)) || cell.textContent;
    }
    return activities;
  }

  function plotSelectors(plot) {
    const options = (value) => STEP_CHANNELS.map((c) => h("option", { value: c.column, selected: c.column === value },
      `${c.label} (${units.label(c.kind)})`));
    const picker = (axis) => h("select", { id: `${plot.id}-${axis}`,
      onchange: (e) => { plot[axis] = e.target.value; drawPlot(plot); } }, options(plot[axis]));
    return h("div", { class: "xy-selectors" },
      h("label", { for: `${plot.id}-x` }, "X"), picker("x"), h("label", { for: `${plot.id}-y` }, "Y"), picker("y"));
  }

  async function showSteps(run, box, pager) {
    const filter = boxFilter;
    let page;
    try {
      page = await api.get(`/api/runs/${run.id}/steps?offset=${stepsOffset}&limit=${STEPS_PAGE}${boxQuery()}`);
    } catch (error) {
      fail("steps", error);
      return;
    }
    if (unmounted || selected !== run || filter !== boxFilter) return;     // a later choice is shown
    renderBoxFilter(page.boxes || []);
    stepsTotal = page.total;
    const l = units.label("length");
    const f = units.label("force");
    const station = boxes.length > 1;
    const head = ["step", ...(station ? ["box"] : []), "kind", "part of", "iter.", "conv.", "t (s)",
      `x (${l})`, `y (${l})`, `z (${l})`, `Fx (${f})`, `Fy (${f})`, `Fz (${f})`];
    const textColumns = station ? [1, 2, 3, 5] : [1, 2, 4];
    const boxCell = (s) => h("td", { class: "text step-box",
      title: s.station_step == null ? "a step of this box alone" : `station step ${s.station_step}` }, s.box);
    const rows = page.items.map((s) => h("tr", { dataset: { box: s.box } },
      h("td", { class: "num", title: `the worker's step ${s.worker_step}` }, String(s.step)),
      station ? boxCell(s) : null,
      h("td", { class: "text" }, s.kind),
      s.activity_id == null ? h("td", { class: "text" })
        : h("td", { class: "text", dataset: { activity: String(s.activity_id) } },
          activityNames.get(s.activity_id) || `#${s.activity_id}`),
      h("td", { class: "num" }, String(s.iteration)), h("td", { class: "text" }, s.converged ? "yes" : "no"),
      h("td", { class: "num" }, s.time_s.toFixed(2)),
      ...[0, 1, 2].map((i) => h("td", { class: "num" }, formatNumber(units.length(s.measured_cartesian[i] ?? NaN)))),
      ...[0, 1, 2].map((i) => h("td", { class: "num" }, formatNumber(units.force(s.loads[i] ?? NaN))))));
    clear(box).append(page.items.length
      ? h("table", { class: "steps", id: "archive-steps" },
        h("thead", null, h("tr", null, ...head.map((t, i) =>
          h("th", { scope: "col", class: textColumns.includes(i) ? "text" : "" }, t)))), h("tbody", null, ...rows))
      : h("p", { class: "muted" }, "No steps in this run."));
    const last = Math.min(stepsOffset + STEPS_PAGE, stepsTotal);
    clear(pager).append(
      h("button", { type: "button", disabled: stepsOffset === 0,
        onclick: () => { stepsOffset = Math.max(0, stepsOffset - STEPS_PAGE); showSteps(run, box, pager); } },
      "Previous"),
      h("span", { class: "muted" }, stepsTotal ? `steps ${stepsOffset + 1}–${last} of ${stepsTotal}` : ""),
      h("button", { type: "button", disabled: last >= stepsTotal,
        onclick: () => { stepsOffset += STEPS_PAGE; showSteps(run, box, pager); } }, "Next"));
  }

  async function showEvents(run, box) {
    try {
      const events = await api.get(`/api/events?run_id=${run.id}&limit=200`);
      if (unmounted || selected !== run) return;
      const log = new EventLog(box);
      log.addAudit(events);
    } catch (error) {
      fail("events", error);
    }
  }

  async function showPlots(run, plots) {
    const filter = boxFilter;
    const steps = [];
    try {
      while (steps.length < STEPS_PLOTTED) {
        const page = await api.get(`/api/runs/${run.id}/steps?offset=${steps.length}&limit=${FETCH_PAGE}${boxQuery()}`);
        steps.push(...page.items);
        if (page.items.length < FETCH_PAGE) break;
      }
    } catch (error) {
      fail("steps", error);
      return null;
    }
    if (unmounted || selected !== run || filter !== boxFilter) return null;
    store = new RollingStore(STEP_CHANNELS.map((c) => c.column), Math.max(2, steps.length));
    for (const s of steps) store.push(STEP_CHANNELS.map((c) => s[c.field]?.[c.index]));
    for (const plot of plots) drawPlot(plot);
    return steps;
  }

  function drawPlot(plot) {
    if (!store) return;
    const index = charts.findIndex((c) => c.root === plot.element);
    if (index >= 0) charts.splice(index, 1)[0].destroy();
    plot.element.replaceChildren();
    const axis = (column) => {
      const c = channelByColumn.get(column);
      return { column, label: `${c.label} (${units.label(c.kind)})`, toDisplay: (si) => units.fromSI(c.kind, si) };
    };
    const chart = new XYChart(plot.element, { store, x: axis(plot.x), y: axis(plot.y), height: 280, markers: true });
    charts.push(chart);
  }

  loadStations();
  loadRuns();
  const stopUnits = units.onChange(() => { if (selected) openRun(selected); });
  return {
    unmount() {
      unmounted = true;
      stopUnits();
      for (const chart of charts.splice(0)) chart.destroy();
      if (samples) samples.destroy();
    },
  };
}
