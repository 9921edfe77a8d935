// The station's hold-all policy: whether one box's e-stop, trip or fault holds every box
// (on by default: the boxes load one specimen). An admin switches it (PUT
// /api/station/hold-all) after a confirmation that says what the new policy means.

import { h } from "../core/dom.js";
import { confirmAction } from "../core/confirm.js";
import { actionButton, errorSlot } from "../control/ui.js";

const MEANING = {
  true: "one box's e-stop, limit trip or fault holds every box of the station within two ticks",
  false: "a box's e-stop, limit trip or fault stops that box alone; the others carry on "
    + "(the specimen is then loaded by the boxes still moving)",
};

/**
 * The policy's line and its switch; `update(overview)` takes each GET /api/station answer,
 * `onChanged()` after a switch.
 * @param {object} ctx the page context (api)
 */
export function holdPolicy(ctx, onChanged) {
  const slot = errorSlot();
  const text = h("span", { "data-testid": "station-hold-all" }, "–");
  let holdAll = null;
  let multi = false;

  async function toggle() {
    const next = !holdAll;
    const confirmed = await confirmAction({
      title: next ? "Hold every box when one stops?" : "Let each box stop alone?",
      details: [`From now on ${MEANING[next]}.`, "The change is kept in the event log."],
      confirm: next ? "Hold all" : "Each box alone",
      danger: !next,
    });
    if (!confirmed) return false;
    const answer = await ctx.api.put("/api/station/hold-all", { hold_all: next });
    holdAll = answer.hold_all;
    show();
    onChanged();
    return true;
  }

  const button = actionButton("Switch", toggle, slot, { needs: "admin", className: "small" });
  button.dataset.testid = "station-hold-all-switch";

  function show() {
    if (holdAll === null) text.textContent = "–";
    else if (!multi) text.textContent = "one box: no other box to hold";
    else text.textContent = `${holdAll ? "hold all" : "each box alone"}: ${MEANING[holdAll]}`;
    button.hidden = !multi;
  }

  return {
    element: h("div", { class: "station-hold-policy" }, h("span", { class: "sb-label" }, "Hold policy"), text,
      button, slot),
    update(overview) {
      holdAll = overview.hold_all;
      multi = overview.boxes.length > 1;
      show();
    },
  };
}
