// The confirmation every consequential action asks first: a modal <dialog> saying what
// will happen ("x moves +1.20 mm; pressure stays high"), with the action's own name on
// the confirm button and Cancel focused, so that Enter on a stray focus cancels.

import { h } from "./dom.js";

let open = null;      // the dialog shown now: a second request waits for its answer first

/**
 * Ask the operator to confirm an action.
 * @param {object} what
 * @param {string} what.title   the question, e.g. "Raise pressure to high?"
 * @param {string[]|string} [what.details]   what will happen, one line each
 * @param {string} [what.confirm]   the confirm button's label (the action: "Raise to high")
 * @param {boolean} [what.danger]   style the confirm button as dangerous
 * @returns {Promise<boolean>} true when confirmed; false on Cancel, Escape or a click outside
 */
export async function confirmAction({ title, details = [], confirm = "Confirm", danger = false }) {
  while (open) await open;
  let answer;
  open = new Promise((resolve) => { answer = resolve; });
  const lines = Array.isArray(details) ? details : [details];
  const cancelButton = h("button", { type: "button", class: "confirm-cancel", value: "cancel" }, "Cancel");
  const okButton = h("button", { type: "button", class: `confirm-ok ${danger ? "danger" : "primary"}`,
    value: "ok" }, confirm);
  const dialog = h("dialog", { class: "confirm", "aria-labelledby": "confirm-title" },
    h("h2", { id: "confirm-title" }, title),
    lines.length ? h("ul", { class: "confirm-details" }, lines.map((line) => h("li", null, line))) : null,
    h("div", { class: "confirm-buttons" }, cancelButton, okButton));
  document.body.append(dialog);
  const result = await new Promise((resolve) => {
    cancelButton.addEventListener("click", () => resolve(false));
    okButton.addEventListener("click", () => resolve(true));
    dialog.addEventListener("cancel", (event) => { event.preventDefault(); resolve(false); });
    dialog.addEventListener("click", (event) => { if (event.target === dialog) resolve(false); });
    dialog.showModal();
    cancelButton.focus();
  });
  dialog.close();
  dialog.remove();
  const done = open;
  open = null;
  answer();
  await done;
  return result;
}
