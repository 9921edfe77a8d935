// One box's panels on the control and monitor pages of a station of several boxes: the box
// selector (shown only then; a station of one box keeps its pages as they are) and the
// page context of the box chosen: its commands (core/station.js boxCommand), its
// telemetry (box A: the shell's; another box: its own socket, station/box_live.js) and
// where its limits are read. The choice is kept while the dashboard stays open, so the
// control and monitor pages show the same box.

import { h } from "../core/dom.js";
import { boxCommand } from "../core/station.js";
import { boxLive } from "./box_live.js";

let chosen = "A";

/** The box the pages show: the one chosen last, or A when the station no longer has it. */
export function chosenBox(station) {
  return station.ids.includes(chosen) ? chosen : "A";
}

/** Where the limits in force of `box` are read (SI). */
export function limitsPath(box) {
  return box === "A" ? "/api/settings/limits" : `/api/boxes/${encodeURIComponent(box)}/settings/limits`;
}

/**
 * The page context of `box`: `ctx` with `box`, `sendCommand`, `live` and `limitsPath` of that
 * box; `close()` ends its telemetry.
 * @returns {{ctx: object, close(): void}}
 */
export function boxContext(ctx, box) {
  if (box === "A") return { ctx: { ...ctx, box, limitsPath: limitsPath(box) }, close() {} };
  const live = boxLive(box, { onSessionEnded: () => ctx.live.onSessionEnded() });
  return {
    ctx: { ...ctx, box, live, limitsPath: limitsPath(box),
      sendCommand: (method, params = {}) => boxCommand(box, method, params) },
    close: () => live.close(),
  };
}

/**
 * The box selector (null for a station of one box): a labelled <select> of the boxes,
 * `onSelect(box)` on a change.
 * @param {object} station core/station.js
 * @param {string} box the box shown now
 * @param {string} id the select's id
 * @param {(box: string) => void} onSelect
 */
export function boxSelector(station, box, id, onSelect) {
  if (!station.multi) return null;
  const select = h("select", { id, onchange: (event) => { chosen = event.target.value; onSelect(chosen); } },
    station.ids.map((b) => h("option", { value: b, selected: b === box }, `Box ${b}`)));
  return h("div", { class: "box-selector" }, h("label", { for: id }, "Box"), select);
}
