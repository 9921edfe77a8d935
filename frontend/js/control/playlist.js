// Step-wise playlists (worker ``playlist {targets}``) from an uploaded CSV or a
// typed table, previewed (table and plot against the limits) before the run.

import { h, clear } from "../core/dom.js";
import { confirmAction } from "../core/confirm.js";
import { actionButton, buttons, errorSlot, field, panel, showError } from "./ui.js";
import { DOF_LABELS, DOF_NAMES, LOAD_LABELS, inUnits, show } from "./quantities.js";
import { EXAMPLE_CSV, parsePlaylist } from "./playlist_csv.js";
import { outsideBand } from "./limits_check.js";
import { drawPaths } from "./path_plot.js";

const MAX_FILE_BYTES = 1 << 20;
const TABLE_ROWS_SHOWN = 200;

/** Problems of a parsed playlist against the limits: bands, and the step increments from target to target. */
function playlistProblems(parsed, limits, units) {
  if (!limits) return ["the limits could not be read: nothing is started"];
  const problems = [];
  const format = (kind) => (j, v) => `${inUnits(units, kind(j), v)} ${units.label(kind(j))}`;
  parsed.items.forEach((item, k) => {
    const axes = DOF_NAMES.map((name, i) => [i, item.load_axes.includes(name)]);
    const loads = axes.filter(([, load]) => load).map(([i]) => i);
    const shown = axes.filter(([, load]) => !load).map(([i]) => i);
    for (const p of outsideBand(limits.displacement, [item.target], DOF_LABELS, format(units.poseKind), shown)) {
      problems.push(`step ${k + 1}: ${p}`);
    }
    for (const p of outsideBand(limits.load, [item.target], LOAD_LABELS, format(units.loadKind), loads)) {
      problems.push(`step ${k + 1}: ${p}`);
    }
  });
  const increment = limits.increment_cartesian;
  for (let k = 1; k < parsed.items.length; k += 1) {
    for (let i = 0; i < 6; i += 1) {
      const [a, b] = [parsed.items[k - 1], parsed.items[k]];
      if (a.load_axes.includes(DOF_NAMES[i]) || b.load_axes.includes(DOF_NAMES[i])) continue;
      const change = Math.abs(b.target[i] - a.target[i]);
      if (change > increment[i]) {
        const kind = units.poseKind(i);
        problems.push(`step ${k + 1}: ${DOF_LABELS[i]} changes by ${inUnits(units, kind, change)} `
          + `${units.label(kind)}, `
          + `more than the increment limit ${inUnits(units, kind, increment[i])}`);
      }
    }
  }
  return problems;
}

export function playlistPanel(ctx, machine) {
  const { units } = ctx;
  const slot = errorSlot();
  const previewSlot = errorSlot();
  const file = h("input", { type: "file", accept: ".csv,text/csv", "data-testid": "ctl-pl-file" });
  const text = h("textarea", { rows: "6", spellcheck: "false", class: "ctl-csv", "data-testid": "ctl-pl-text" });
  text.value = EXAMPLE_CSV;
  const tableBox = h("div", { class: "ctl-scroll ctl-pl-table" });
  const canvas = h("canvas", { class: "ctl-plot", "data-testid": "ctl-pl-preview", role: "img",
    "aria-label": "playlist targets against the limits" });
  const verdict = h("p", { class: "ctl-verdict", role: "status", "data-testid": "ctl-pl-verdict" },
    "Preview the playlist before running it.");
  const plotBox = h("div", { class: "ctl-plot-box", hidden: "" }, canvas);     // shown once previewed
  let previewed = null;          // {text, parsed, problems} of the last preview
  let running = null;            // {text, since}: the playlist this page started (worker time), while it runs
  const progress = h("p", { class: "ctl-progress-text", role: "status", hidden: "", "data-testid": "ctl-pl-progress" });

  file.addEventListener("change", async () => {
    showError(previewSlot, "");
    const chosen = file.files && file.files[0];
    if (!chosen) return;
    if (chosen.size > MAX_FILE_BYTES) {
      showError(previewSlot, `${chosen.name} is larger than 1 MiB`);
      return;
    }
    text.value = await chosen.text();
    preview();
  });

  function unitsHeader(i) {
    return `${DOF_LABELS[i]} (${units.label(units.poseKind(i))} | ${units.label(units.loadKind(i))})`;
  }

  function preview() {
    showError(previewSlot, "");
    clear(tableBox);
    previewed = null;
    let parsed;
    try {
      parsed = parsePlaylist(text.value, units);
    } catch (error) {
      showError(previewSlot, error.message);
      verdict.textContent = "Fix the playlist, then preview it again.";
      verdict.className = "ctl-verdict ctl-bad";
      plotBox.hidden = true;
      return;
    }
    plotBox.hidden = false;
    const problems = playlistProblems(parsed, machine.state.limits, units);
    previewed = { text: text.value, parsed, problems };
    tableBox.append(h("table", { class: "ctl-table", "data-testid": "ctl-pl-rows" },
      h("thead", {}, h("tr", {}, h("th", { scope: "col" }, "Step"),
        ...DOF_NAMES.map((n, i) => h("th", { scope: "col" }, unitsHeader(i))), h("th", { scope: "col" }, "Load axes"))),
      h("tbody", {}, ...parsed.rows.slice(0, TABLE_ROWS_SHOWN).map((row, k) => h("tr", {},
        h("th", { scope: "row" }, String(k + 1)),
        ...row.map((v, i) => h("td",
          { class: parsed.loadAxes[k].includes(DOF_NAMES[i]) ? "ctl-load-cell" : "" }, show(v))),
        h("td", {}, parsed.loadAxes[k].join(" ") || "–"))))));
    if (parsed.rows.length > TABLE_ROWS_SHOWN) {
      tableBox.append(h("p", { class: "ctl-hint" }, `first ${TABLE_ROWS_SHOWN} of ${parsed.rows.length} steps shown`));
    }
    const limits = machine.state.limits;
    const channels = [];
    DOF_NAMES.forEach((name, i) => {
      const steps = parsed.items.map((item, k) => [k + 1, item]).filter(([, item]) => !item.load_axes.includes(name));
      if (!steps.length || steps.every(([, item]) => item.target[i] === 0)) return;
      const kind = units.poseKind(i);
      channels.push({ label: DOF_LABELS[i], unit: units.label(kind), xs: steps.map(([k]) => k),
        ys: steps.map(([, item]) => units.fromSI(kind, item.target[i])),
        lower: limits ? units.fromSI(kind, limits.displacement.lower[i]) : null,
        upper: limits ? units.fromSI(kind, limits.displacement.upper[i]) : null });
    });
    drawPaths(canvas, channels, "step");
    verdict.textContent = problems.length ? `Refused: ${problems.slice(0, 5).join("; ")}`
      + (problems.length > 5 ? ` (and ${problems.length - 5} more)` : "")
      : `${parsed.items.length} steps within the limits: ready to run.`;
    verdict.className = `ctl-verdict ${problems.length ? "ctl-bad" : "ctl-good"}`;
  }

  async function run() {
    if (!previewed || previewed.text !== text.value) throw new Error("preview the playlist first (it changed since)");
    if (previewed.problems.length) throw new Error(`not started: ${previewed.problems[0]}`);
    const { items } = previewed.parsed;
    const mixed = items.filter((item) => item.load_axes.length).length;
    const status = machine.state.status;
    const confirmed = await confirmAction({
      title: `Run the playlist of ${items.length} steps?`,
      details: [`the box steps through the ${items.length} targets in order, each ramped and held`,
        mixed ? `${mixed} of them in mixed mode (load-controlled axes)` : "all in displacement control",
        `pressure stays ${status ? status.pressure : "as it is"}`],
      confirm: "Run playlist",
    });
    if (!confirmed) return false;
    const started = await ctx.sendCommand("playlist", { targets: items });
    running = { text: previewed.text, since: started.time };
    await machine.refresh();
    return true;
  }

  /** "row k of N" while a playlist runs, and its row highlighted when it is the one previewed here. */
  function update(state) {
    const plan = state.status && state.status.plan;
    const at = plan && plan.name === "playlist" && plan.progress ? plan.progress : null;
    progress.hidden = !at;
    if (at) progress.textContent = `running: ${at.of} ${at.index} of ${at.count}`;
    const rowsShown = tableBox.querySelectorAll("tbody tr");
    rowsShown.forEach((tr, k) => {
      const current = Boolean(at && running && previewed && running.text === previewed.text && k === at.index - 1);
      tr.classList.toggle("ctl-running", current);
      if (current) tr.setAttribute("aria-current", "step");
      else tr.removeAttribute("aria-current");
    });
    // A status from after the start that shows no playlist: it ended (one from before it says nothing).
    if (!at && running && state.status && state.status.time > running.since) running = null;
  }

  const previewButton = h("button", { type: "button", class: "ctl-secondary", "data-testid": "ctl-pl-preview-button" },
    "Preview");
  previewButton.addEventListener("click", preview);

  const element = panel("Playlist", "ctl-playlist",
    field("CSV file", file),
    field("Targets (CSV: x,y,z,rx,ry,rz[,load_axes])", text,
      `displacements in ${units.label("length")} / ${units.label("angle")}, `
        + `loads in ${units.label("force")} / ${units.label("moment")}`),
    buttons(previewButton), previewSlot,
    tableBox, plotBox, verdict,
    buttons(actionButton("Run playlist", run, slot, { className: "ctl-pl-run", kind: "motion" })),
    progress,
    slot);

  const redraw = () => { if (previewed && previewed.text === text.value) preview(); };   // the plot follows the width
  window.addEventListener("resize", redraw);
  return { element, update, close() { window.removeEventListener("resize", redraw); } };
}
