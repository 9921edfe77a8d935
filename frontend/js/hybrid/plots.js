// A hybrid run's plots (the report's Figs. 8.4-8.9) over one RollingStore of its step
// records: time histories of a chosen group's DOFs (global displacement or restoring force,
// a substructure's measured pose, target, control error or loads), a hysteresis loop of any
// two channels, and a substructure's trajectory (its measured local x against y); a continuous
// run adds its error indicators above them. Values are stored in SI and shown in the user's
// units; a change of units redraws.

import { h } from "../core/dom.js";
import { TimeSeriesChart } from "../charts/time_series.js";
import { XYChart } from "../charts/xy_chart.js";
import { channelsOf, columnOf } from "./step_channels.js";
import { TrajectoryChart } from "./trajectory_chart.js";

const HISTORY_HEIGHT = 260;        // px
const XY_HEIGHT = 300;             // px
const HISTORY_CHECKED = 4;         // DOFs shown at first in the time history
const AXIS_NAMES_CHARS = 14;       // longer lists of DOF names: an axis says the quantity instead
const KIND_WORDS = { length: "displacement", angle: "rotation", force: "force", moment: "moment" };

function select(id, options, value, onchange) {
  return h("select", { id, onchange: (e) => onchange(e.target.value) },
    options.map(([v, label]) => h("option", { value: v, selected: v === value }, label)));
}

/** The substructure the X–Y plots start from: the first experimental one, else the first one, else null. */
function preferredSubstructure(groups) {
  return (groups.find((g) => g.experimental) ?? groups.find((g) => g.substructure))?.substructure ?? null;
}

export class HybridPlots {
  /**
   * @param {HTMLElement} root where the three panels go
   * @param {object} options
   * @param {import("../charts/rolling_store.js").RollingStore} options.store one row per step
   * @param {ReturnType<import("./step_channels.js").channelGroups>} options.groups
   * @param {object} options.units core/units.js
   * @param {object|null} [options.bounds] a continuous run's indicator bounds (model.continuous.bounds)
   */
  constructor(root, { store, groups, units, bounds = null }) {
    this.store = store;
    this.groups = groups;
    this.units = units;
    this.channels = channelsOf(groups);
    this.byColumn = new Map(this.channels.map((c) => [c.column, c]));
    this.charts = {};
    const sub = preferredSubstructure(groups);
    const groupOf = (field) => this.groupOf(sub, field);
    this.state = {
      history: groups[0].id,
      checked: new Set(groups[0].names.slice(0, HISTORY_CHECKED).map((_, i) => i)),
      x: columnOf(groupOf(sub ? "measured" : "displacement"), 0),
      y: columnOf(groupOf(sub ? "loads" : "restoring_force"), 0),
      trajectory: sub,
    };
    this.historyBox = h("div", { id: "hybrid-history" });
    this.historyPicks = h("div", { class: "hybrid-dof-picks", role: "group", "aria-label": "DOFs shown" });
    this.historyNote = h("p", { class: "muted", id: "hybrid-history-note", hidden: "" });
    this.hysteresisBox = h("div", { id: "hybrid-hysteresis" });
    this.trajectoryBox = h("div", { id: "hybrid-trajectory" });
    this.indicatorsBox = h("div", { id: "hybrid-indicators" });
    this.root = root;
    this.bounds = bounds;
    this.render();
  }

  render() {
    const { units } = this;
    const channelOptions = this.channels.map((c) => [c.column, `${c.label} (${units.label(c.kind)})`]);
    const substructures = [...new Set(this.groups.filter((g) => g.substructure).map((g) => g.substructure))];
    const trajectoryPanel = substructures.length
      ? [h("div", { class: "chart-panel-head" }, h("h3", null, "Trajectory (measured local x against y)"),
        h("label", { for: "hybrid-trajectory-of", class: "muted" }, "Substructure"),
        select("hybrid-trajectory-of", substructures.map((s) => [s, s]), this.state.trajectory,
          (v) => { this.state.trajectory = v; this.buildTrajectory(); })),
      this.trajectoryBox]
      : [h("h3", null, "Trajectory"), h("p", { class: "muted" }, "This model has no substructure.")];
    const indicators = this.groups.find((g) => g.indicators);
    this.root.replaceChildren(
      ...(indicators ? [h("section", { class: "chart-panel chart-panel-wide", id: "hybrid-indicators-panel" },
        h("div", { class: "chart-panel-head" }, h("h3", null, "Error indicators (continuous test)"),
          h("span", { class: "muted", id: "hybrid-indicator-bounds" }, this.boundsText())),
        this.indicatorsBox)] : []),
      h("section", { class: "chart-panel chart-panel-wide" },
        h("div", { class: "chart-panel-head" }, h("h3", null, "Time histories"),
          h("label", { for: "hybrid-history-of", class: "muted" }, "Show"),
          select("hybrid-history-of", this.groups.map((g) => [g.id, g.label]), this.state.history, (v) => {
            this.state.history = v;
            this.state.checked = new Set(this.historyGroup().names.slice(0, HISTORY_CHECKED).map((_, i) => i));
            this.buildHistory();
          })),
        this.historyPicks, this.historyNote, this.historyBox),
      h("section", { class: "chart-panel" },
        h("div", { class: "chart-panel-head" }, h("h3", null, "Hysteresis")),
        h("div", { class: "xy-selectors" }, ...["x", "y"].flatMap((axis) => [
          h("label", { for: `hybrid-hysteresis-${axis}` }, axis.toUpperCase()),
          select(`hybrid-hysteresis-${axis}`, channelOptions, this.state[axis],
            (v) => { this.state[axis] = v; this.buildHysteresis(); })])),
        this.hysteresisBox),
      h("section", { class: "chart-panel" }, ...trajectoryPanel));
    this.buildHistory();
    this.buildHysteresis();
    if (substructures.length) this.buildTrajectory();
    if (indicators) this.buildIndicators(indicators);
  }

  /** The bounds a continuous run stops at, in display units ("none" where not set). */
  boundsText() {
    const b = this.bounds || {};
    const shown = (kind, v) => (v == null ? "none" : this.units.format(kind, v, kind === "ratio" ? 2 : 3));
    return `stops at: tracking ${shown("length", b.tracking_error_m)}, held load ${shown("ratio", b.load_error_ratio)}, `
      + `energy ${shown("ratio", b.energy_error_ratio)}`;
  }

  /** The tracking error (left axis, a length) and the two ratios (right axis, %) step by step. */
  buildIndicators(group) {
    const { units } = this;
    const traces = group.names.map((name, i) => ({
      column: columnOf(group, i), label: name, axis: group.kinds[i] === "length" ? "left" : "right",
      toDisplay: (si) => units.fromSI(group.kinds[i], si),
    }));
    const axes = { left: `tracking error (${units.label("length")})`,
      right: `load, energy error (${units.label("ratio")}), dashed` };
    this.replace("indicators", this.indicatorsBox, () => new TimeSeriesChart(this.indicatorsBox, {
      store: this.store, traces, axes, points: this.store.capacity, height: HISTORY_HEIGHT,
    }));
  }

  /** The group of `field` of `substructure` (null: the global DOFs). */
  groupOf(substructure, field) {
    return this.groups.find((g) => g.substructure === substructure && g.field === field);
  }

  historyGroup() {
    return this.groups.find((g) => g.id === this.state.history);
  }

  buildHistory() {
    const group = this.historyGroup();
    const { units } = this;
    this.historyPicks.replaceChildren(...group.names.map((name, i) => {
      const id = `hybrid-history-dof-${i}`;
      return h("label", { class: "hybrid-dof-pick", for: id },
        h("input", { type: "checkbox", id, checked: this.state.checked.has(i), onchange: (e) => {
          if (e.target.checked) this.state.checked.add(i);
          else this.state.checked.delete(i);
          this.buildHistory();
        } }), name);
    }));
    // Two axes, so two units at most: the first checked DOF's on the left, the next unit on the right.
    const checked = group.names.map((_, i) => i).filter((i) => this.state.checked.has(i));
    const [leftKind = group.kinds[0], rightKind] = [...new Set(checked.map((i) => group.kinds[i]))];
    const shown = checked.filter((i) => group.kinds[i] === leftKind || group.kinds[i] === rightKind);
    const traces = shown.map((i) => ({
      column: columnOf(group, i), label: group.names[i], axis: group.kinds[i] === leftKind ? "left" : "right",
      toDisplay: (si) => units.fromSI(group.kinds[i], si),
    }));
    const axisName = (axis, kind) => {
      const names = traces.filter((t) => t.axis === axis).map((t) => t.label).join(" ");
      return names && names.length <= AXIS_NAMES_CHARS ? names : KIND_WORDS[kind];
    };
    const axes = { left: `${axisName("left", leftKind)} (${units.label(leftKind)})` };
    if (rightKind) axes.right = `${axisName("right", rightKind)} (${units.label(rightKind)}), dashed`;
    const omitted = checked.filter((i) => !shown.includes(i)).map((i) => group.names[i]);
    this.historyNote.textContent = omitted.length ? `Not drawn (a third unit): ${omitted.join(", ")}` : "";
    this.historyNote.hidden = !omitted.length;
    if (!traces.length) {
      this.replace("history", this.historyBox, () => null);
      this.historyBox.append(h("p", { class: "muted" }, "Tick the DOFs to draw."));
      return;
    }
    this.replace("history", this.historyBox, () => new TimeSeriesChart(this.historyBox, {
      store: this.store, traces, axes, points: this.store.capacity, height: HISTORY_HEIGHT,
    }));
  }

  buildHysteresis() {
    this.replace("hysteresis", this.hysteresisBox, () => new XYChart(this.hysteresisBox, {
      store: this.store, x: this.axis(this.state.x), y: this.axis(this.state.y), height: XY_HEIGHT,
    }));
  }

  buildTrajectory() {
    const group = this.groupOf(this.state.trajectory, "measured");
    this.replace("trajectory", this.trajectoryBox, () => new TrajectoryChart(this.trajectoryBox, {
      store: this.store, x: this.axis(columnOf(group, 0)), y: this.axis(columnOf(group, 1)), height: XY_HEIGHT,
    }));
  }

  axis(column) {
    const c = this.byColumn.get(column);
    return { column, label: `${c.short} (${this.units.label(c.kind)})`,
      toDisplay: (si) => this.units.fromSI(c.kind, si) };
  }

  replace(name, box, make) {
    this.charts[name]?.destroy();
    box.replaceChildren();
    this.charts[name] = make();
  }

  /** New rows are in the store: redraw in the next frame. */
  update() {
    Object.values(this.charts).forEach((chart) => chart?.update());
  }

  destroy() {
    Object.values(this.charts).forEach((chart) => chart?.destroy());
    this.charts = {};
  }
}
