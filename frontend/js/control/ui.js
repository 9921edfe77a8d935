// Form pieces shared by the control panels: labelled inputs, error slots and the
// buttons that send something (data-needs, errors shown beside them, one send at a time).

import { h } from "../core/dom.js";

let nextId = 0;

/** A unique element id with a readable prefix. */
export function uid(prefix) {
  nextId += 1;
  return `ctl-${prefix}-${nextId}`;
}

/** A panel: <section> with a heading and its body. */
export function panel(title, className, ...children) {
  const headingId = uid("h");
  return h("section", { class: `panel ctl-panel ${className}`, "aria-labelledby": headingId },
    h("h2", { id: headingId }, title), ...children);
}

/** ``<label for>`` + control in one row. */
export function field(label, control, hint) {
  if (!control.id) control.id = uid("f");
  return h("div", { class: "ctl-field" }, h("label", { for: control.id }, label), control,
    hint ? h("span", { class: "ctl-hint" }, hint) : null);
}

/** A number input (``step="any"``). */
export function numberInput(value, attrs = {}) {
  return h("input", { type: "number", step: "any", inputmode: "decimal", value: String(value), ...attrs });
}

/** A <select> of ``[value, label]`` pairs. */
export function selectInput(options, selected, attrs = {}) {
  const select = h("select", attrs, ...options.map(([value, label]) => h("option", { value }, label)));
  if (selected !== undefined) select.value = selected;
  return select;
}

/** Where a control's error is shown: next to it, announced to screen readers. */
export function errorSlot() {
  return h("p", { class: "ctl-error", role: "alert", hidden: "" });
}

export function showError(slot, message) {
  slot.textContent = message;
  slot.hidden = !message;
}

/**
 * A button that sends something: ``data-needs`` (the shell disables it for those
 * who may not), ``run()`` awaited on click with one send at a time; a thrown error's
 * message goes to ``slot`` (an ApiError's is the server's), and is cleared on the next try.
 */
export function actionButton(label, run, slot, { needs = "control", className = "" } = {}) {
  const button = h("button", { type: "button", class: `ctl-action ${className}`, "data-needs": needs }, label);
  button.addEventListener("click", async () => {
    if (button.getAttribute("aria-busy") === "true") return;
    showError(slot, "");
    button.setAttribute("aria-busy", "true");
    try {
      await run();
    } catch (error) {
      showError(slot, error.message || String(error));
    } finally {
      button.removeAttribute("aria-busy");
    }
  });
  return button;
}

/** A row of buttons. */
export function buttons(...children) {
  return h("div", { class: "ctl-buttons" }, ...children);
}
