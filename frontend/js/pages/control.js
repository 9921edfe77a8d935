// The control page: safe start, jog, Cartesian move, function
// generator, playlists, the initial stiffness, runs, remote control and the calibration, each a panel of its own module.
// On a station of several boxes a selector picks the box the panels command (station/box_context.js)
// and a link leads to the station step; remote control and the calibration are box A's.

import { h } from "../core/dom.js";
import { createMachineState, latchedKinds } from "../control/machine_state.js";
import { messagesFollow } from "../control/ui.js";
import { safeStartPanel } from "../control/safe_start.js";
import { jogPanel } from "../control/jog.js";
import { cartesianPanel } from "../control/cartesian.js";
import { functionPanel } from "../control/function_gen.js";
import { playlistPanel } from "../control/playlist.js";
import { runPanel } from "../control/run.js";
import { remotePanel } from "../control/remote.js";
import { calibrationPanel } from "../control/calibration.js";
import { stiffnessPanel } from "../control/stiffness.js";
import { boxContext, boxSelector, chosenBox } from "../station/box_context.js";

/**
 * Mount the control page into ``root``; returns ``{ unmount() }``.
 * @param {HTMLElement} root
 * @param {object} ctx the shell's context (api, live, sendCommand, units, session, toast, station)
 */
export function mount(root, ctx) {
  const { station } = ctx;
  let shown = null;          // {box, page, context} mounted now

  function show(box) {
    shown?.page.unmount();
    shown?.context.close();
    root.replaceChildren();
    const context = boxContext(ctx, box);
    const selector = boxSelector(station, box, "control-box", show);
    if (selector) {
      root.append(h("div", { class: "box-toolbar" }, selector,
        h("a", { href: "#/station", id: "control-station-step" }, "Station step: every box at once →")));
    }
    shown = { box, context, page: mountBox(root, context.ctx) };
  }

  show(chosenBox(station));
  const offStation = station.onChange(() => show(chosenBox(station)));
  return {
    unmount() {
      offStation();
      shown?.page.unmount();
      shown?.context.close();
      root.replaceChildren();
    },
  };
}

/** The panels of one box (``ctx.box``) into ``root``; returns ``{ unmount() }``. */
function mountBox(root, ctx) {
  const machine = createMachineState(ctx);
  let panels = [];
  const side = h("div", { class: "ctl-column ctl-side" });
  const main = h("div", { class: "ctl-column ctl-main" });
  const wide = h("div", { class: "ctl-column ctl-wide" });
  const grid = h("div", { class: "ctl-grid", dataset: { box: ctx.box } }, side, main, wide);
  root.append(grid);

  function build() {
    [side, main, wide].forEach((column) => column.replaceChildren());
    // Remote control (the gateway) and the calibration (accepted into box A's configuration) are box A's.
    const boxA = ctx.box === "A";
    const layout = [
      [side, safeStartPanel(ctx, machine)], [side, jogPanel(ctx, machine)], [side, runPanel(ctx)],
      ...(boxA ? [[side, remotePanel(ctx)]] : []),
      [main, cartesianPanel(ctx, machine)], [main, functionPanel(ctx, machine)], [main, playlistPanel(ctx, machine)],
      [main, stiffnessPanel(ctx, machine)],
      ...(boxA ? [[wide, calibrationPanel(ctx, machine)]] : []),
    ];
    layout.forEach(([column, p]) => column.append(p.element));
    panels = layout.map(([, p]) => p);
    panels.forEach((p) => p.update(machine.state));
  }

  build();
  // The phases a fault or e-stop leaves the box in (motion refused until fault_reset).
  const FAULTED = new Set(["fault", "e-stop", "stopped", "watchdog-hold"]);
  const offMachine = machine.onChange((state) => {
    messagesFollow(FAULTED.has(machine.phase()) || Boolean(state.status && state.status.fault)
      || latchedKinds(state.values.limit_state || 0).length > 0);
    panels.forEach((p) => p.update(state));
  });
  // A change of unit system rebuilds the panels: every label and typed value follows it.
  const offUnits = ctx.units.onChange(() => {
    panels.forEach((p) => p.close && p.close());
    build();
  });

  return {
    unmount() {
      offUnits();
      offMachine();
      panels.forEach((p) => p.close && p.close());
      machine.close();
      grid.remove();
    },
  };
}
