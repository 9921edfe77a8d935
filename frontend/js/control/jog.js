// Actuator jog: one actuator, a step size, − or +: a stroke step of that size (worker ``jog``).

import { h } from "../core/dom.js";
import { actionButton, buttons, errorSlot, field, panel, selectInput } from "./ui.js";
import { ACTUATOR_NAMES, inUnits } from "./quantities.js";

// Step sizes offered, in mm (shown in the user's length unit).
const STEPS_MM = [0.01, 0.1, 0.5, 1, 5];

export function jogPanel(ctx, machine) {
  const { units } = ctx;
  const slot = errorSlot();
  const actuator = selectInput(ACTUATOR_NAMES.map((n) => [n, n]), "X1", { "data-testid": "ctl-jog-actuator" });
  const size = selectInput(STEPS_MM.map((mm) => [String(mm / 1000),
    `${inUnits(units, "length", mm / 1000)} ${units.label("length")}`]), String(0.1 / 1000),
  { "data-testid": "ctl-jog-size" });
  const stroke = h("output", { class: "live-value", "data-testid": "ctl-jog-stroke" }, "–");

  const jog = (sign) => async () => {
    await ctx.sendCommand("jog", { actuator: actuator.value, delta_m: sign * Number(size.value) });
    await machine.refresh();
  };

  const element = panel("Actuator jog", "ctl-jog",
    h("div", { class: "ctl-row" }, field("Actuator", actuator), field("Step", size),
      h("div", { class: "ctl-field" }, h("span", {}, "Stroke"), stroke)),
    buttons(actionButton("− Jog", jog(-1), slot, { className: "ctl-jog-minus", kind: "motion" }),
      actionButton("+ Jog", jog(1), slot, { className: "ctl-jog-plus", kind: "motion" })),
    slot);

  function update(state) {
    const strokes = state.values.stroke;
    const k = ACTUATOR_NAMES.indexOf(actuator.value);
    stroke.textContent = Array.isArray(strokes)
      ? `${inUnits(units, "length", strokes[k])} ${units.label("length")}` : "–";
  }

  return { element, update };
}
