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

let faulted = false;        // the box now: in a fault or e-stop, or with a latched trip

/**
 * Show ``message`` in ``slot`` ("" hides it). ``kind``: the kind of command it came
 * from ("motion", "pressure", "remote", …); a message shown while the box is faulted
 * is marked so, and cleared once the fault is reset (:func:`messagesFollow`).
 */
export function showError(slot, message, kind = "") {
  slot.textContent = message;
  slot.hidden = !message;
  if (message) {
    slot.dataset.kind = kind;
    // The worker refuses every motion while a fault or e-stop is latched with "… reset the fault first".
    slot.dataset.faulted = String(faulted || message.includes("reset the fault first"));
  } else {
    delete slot.dataset.kind;
    delete slot.dataset.faulted;
  }
}

/**
 * The messages an accepted command of ``kind`` makes stale: every panel's of that kind.
 * Every command that moves the box (step, jog, function, playlist, probe, calibration)
 * is of the kind "motion": once one is accepted the box moved on, and "x reaches 40 mm"
 * shown beside another panel's button no longer holds.
 */
function clearAfterSuccess(kind) {
  document.querySelectorAll(".ctl-error[data-kind]").forEach((slot) => {
    if (slot.dataset.kind === kind) showError(slot, "");
  });
}

/**
 * The rule for stale messages, given the box's state: a message shown while the box
 * was faulted ("fault: e-stop: reset the fault first") is cleared once it is not.
 * Called by the control page on every state change.
 */
export function messagesFollow(isFaulted) {
  faulted = isFaulted;
  if (faulted) return;
  document.querySelectorAll('.ctl-error[data-faulted="true"]').forEach((slot) => showError(slot, ""));
}

/**
 * A button that sends something: ``data-needs`` (the shell disables it for those
 * who may not), ``run()`` awaited on click with one send at a time; a thrown error's
 * message goes to ``slot`` (an ApiError's is the server's), and is cleared on the next try.
 * ``kind`` says what it sends: when ``run()`` succeeds (it returns anything but false,
 * which means the operator cancelled), the page's messages of that kind are cleared.
 */
export function actionButton(label, run, slot, { needs = "control", className = "", kind = "" } = {}) {
  const button = h("button", { type: "button", class: `ctl-action ${className}`, "data-needs": needs }, label);
  button.addEventListener("click", async () => {
    if (button.getAttribute("aria-busy") === "true") return;
    showError(slot, "");
    button.setAttribute("aria-busy", "true");
    try {
      if ((await run()) !== false && kind) clearAfterSuccess(kind);
    } catch (error) {
      showError(slot, error.message || String(error), kind);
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
